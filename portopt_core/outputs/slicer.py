"""A port as 3D Slicer markups (``.mrk.json``, Slicer's markups schema v1.0.3).

One file, three markups: a point list (``Fiducial``: the port, labelled with z and α, the
tumour centre and the RCM, which coincides with the port), a ``Line`` (the insertion axis,
port → tumour centre) and a ``Curve`` (the task plan's tool-tip path, at most
:data:`CURVE_POINTS` points). Control points in millimetres, ``coordinateSystem`` LPS:
with ``frame.to_base`` (a case from an image) in the patient frame, p_RAS = to_base⁻¹ ·
p_base [m], then LPS = (−R, −A, S) × 1000 [mm]; without one in the robot base frame with
the same x, y flip. Each markup's description names its frame. Details: docs/method.md,
``outputs/slicer.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import __version__
from ..case.scene import Scene

#: The schema URL Slicer writes in ``@schema`` (v1.0.3).
SCHEMA_URL = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
#: The planned tip path is written with at most this many control points.
CURVE_POINTS = 200
#: RAS (or base) → LPS: the first two axes negated.
_TO_LPS = np.array([-1.0, -1.0, 1.0])


def base_to_patient(scene: Scene) -> np.ndarray:
    """4×4 taking base-frame metres to the frame the markups are written in (metres):
    to_base⁻¹ for a case from an image, the identity otherwise."""
    T = scene.frame_to_base
    return np.eye(4) if T is None else np.linalg.inv(np.asarray(T, dtype=float))


def to_lps_mm(points_base_m: np.ndarray, scene: Scene) -> np.ndarray:
    """(n, 3) base-frame points [m] → the markups' LPS millimetres (see the module)."""
    P = np.atleast_2d(np.asarray(points_base_m, dtype=float))
    M = base_to_patient(scene)
    Q = P @ M[:3, :3].T + M[:3, 3]
    return Q * _TO_LPS * 1000.0


def lps_mm_to_base(points_lps_mm: np.ndarray, scene: Scene) -> np.ndarray:
    """The inverse of :func:`to_lps_mm`: LPS millimetres → base-frame metres."""
    Q = np.atleast_2d(np.asarray(points_lps_mm, dtype=float)) * _TO_LPS / 1000.0
    T = np.eye(4) if scene.frame_to_base is None else np.asarray(scene.frame_to_base, float)
    return Q @ T[:3, :3].T + T[:3, 3]


def frame_words(scene: Scene) -> str:
    """Which frame the markups are in, for their descriptions."""
    if scene.frame_to_base is not None:
        return "patient (image) frame: to_base^-1 of the base frame, LPS, mm"
    return (
        "robot base frame (the case has no image frame), written as LPS mm with x and y "
        "negated so that Slicer's RAS shows the base frame's own coordinates"
    )


def _point(i: int, label: str, p: np.ndarray, description: str = "") -> dict[str, Any]:
    return {
        "id": str(i),
        "label": label,
        "description": description,
        "associatedNodeID": "",
        "position": [float(v) for v in p],
        "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
        "selected": True,
        "locked": True,
        "visibility": True,
        "positionStatus": "defined",
    }


def _markup(kind: str, name: str, points: list[dict], description: str, rgb) -> dict:
    return {
        "type": kind,
        "name": name,
        "description": description,
        "coordinateSystem": "LPS",
        "coordinateUnits": "mm",
        "locked": True,
        "fixedNumberOfControlPoints": True,
        "labelFormat": "%N-%d",
        "controlPoints": points,
        "display": {"visibility": True, "color": list(rgb), "pointLabelsVisibility": True},
    }


def planned_tip_path(scene: Scene, z_m: float, alpha_deg: float) -> np.ndarray:
    """(n, 3) the task plan's tip reference [m], base frame: insertion, orientation, cut
    (the reach IK gives the starting orientation, as in a simulation)."""
    from ..robot.model import Robot
    from ..sim.reach import solve_reach
    from ..sim.task_plan import build_plan, port_geometry

    geom = port_geometry(scene, z_m, alpha_deg)
    robot = Robot(base_transform=scene.robot.base_transform())
    reach = solve_reach(robot, geom.position_m, geom.direction)
    robot.update(reach.x)
    plan = build_plan(scene, geom, robot.tip_pose().rotation.copy())
    P = np.vstack([geom.position_m, plan.p_ref])
    idx = np.unique(np.linspace(0, len(P) - 1, min(CURVE_POINTS, len(P))).round().astype(int))
    return P[idx]


def slicer_markups(port: dict[str, Any], scene: Scene, resilient: bool) -> dict[str, Any]:
    """The ``.mrk.json`` document of one port of a search (see the module); a fourth
    markup is the robot's base (the port's own, in a search over bases) with where to
    dock it in the table's terms."""
    from .docking import docking, docking_words
    from .export import port_base, port_scene

    xyz, rpy = port_base(scene, port)
    at_base = port_scene(scene, port)
    from .bedside import bedside, bedside_words

    z, a = float(port["z_m"]), float(port["alpha_deg"])
    port_b = np.asarray(port["position_m"], dtype=float)
    where = bedside_words(
        bedside(scene, port_b, port.get("direction") or (scene.tumor.center_m - port_b),
                port.get("normal"))
    )  # fmt: skip
    tumour_b = np.asarray(scene.tumor.center_m, dtype=float)
    frame = frame_words(scene)
    what = "resilient optimum" if resilient else "port"
    name = f"z {z * 100:+.1f} cm, alpha {a:g} deg"
    pts = to_lps_mm(np.vstack([port_b, tumour_b, port_b]), scene)
    tip = to_lps_mm(planned_tip_path(at_base, z, a), scene)
    common = f"portopt {__version__}, scene {scene.name!r} ({scene.hash()}); {frame}"
    points = _markup(
        "Fiducial",
        f"portopt {what}",
        [
            _point(0, f"port {name}", pts[0], f"insertion point on the skin; {where}"),
            _point(1, "tumour centre", pts[1]),
            _point(2, "RCM", pts[2], "remote centre of motion (held on the port)"),
        ],
        f"The {what} {name} of a portopt search. {common}.",
        (1.0, 0.85, 0.1),
    )
    line = _markup(
        "Line",
        "insertion axis",
        [_point(0, "port", pts[0]), _point(1, "tumour centre", pts[1])],
        f"Insertion axis from the port {name} to the tumour centre. {common}.",
        (0.2, 0.8, 1.0),
    )
    curve = _markup(
        "Curve",
        "planned tool-tip path",
        [_point(i, f"tip {i}", p) for i, p in enumerate(tip)],
        f"Planned tool-tip path (insertion, orientation, cut) from the port {name}. {common}.",
        (0.2, 1.0, 0.3),
    )
    dock = docking(scene, xyz, rpy)
    base = _markup(
        "Fiducial",
        "robot base",
        [
            _point(
                0,
                "robot base",
                to_lps_mm(np.asarray(xyz), scene)[0],
                f"base origin; world pose xyz {[round(v, 4) for v in xyz]} m, rpy "
                f"{[round(v, 2) for v in rpy]} deg",
            )
        ],
        f"{docking_words(dock)} From the head end {dock['from_head_end_m'] * 1000:.0f} mm, "
        f"from the edge {dock['from_edge_m'] * 1000:.0f} mm, yaw {dock['yaw_deg']:.1f} deg "
        f"(towards the head: +). {common}.",
        (0.95, 0.45, 0.1),
    )
    return {"@schema": SCHEMA_URL, "markups": [points, line, curve, base]}
