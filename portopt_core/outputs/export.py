"""Files for other tools: exported port (portopt.port/1), trajectory (portopt.trajectory/1)."""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any

import numpy as np

from .. import __version__
from ..case.scene import Scene
from ..clearance.check import collides
from ..clearance.summary import organ_infeasible
from ..errors import InputError
from ..search import key
from ..search.document import (
    MetricsBlock,
    PortEntry,
    ResilienceBlock,
    SearchDocument,
    as_port_entry,
    as_search_document,
)
from .bedside import bedside

PORT_SCHEMA = "portopt.port/1"
TRAJECTORY_SCHEMA = "portopt.trajectory/1"


def _num(v: Any) -> Any:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _list(a: np.ndarray) -> list:
    """Nested lists with NaN/inf as null (strict JSON)."""
    arr = np.asarray(a, dtype=float)
    out = arr.tolist()

    def fix(x: Any) -> Any:
        if isinstance(x, list):
            return [fix(y) for y in x]
        return x if math.isfinite(x) else None

    return fix(out)


def search_entry(
    search_doc: SearchDocument | dict[str, Any], z_m: float, alpha_deg: float
) -> dict[str, Any] | None:
    """The search's whole entry of the port at (z [m], α [deg]) as JSON
    (:meth:`.SearchDocument.entry`: a port, or the refined optimum); None if neither."""
    p = as_search_document(search_doc).entry(z_m, alpha_deg)
    return None if p is None else p.to_dict()


def is_optimum(
    search_doc: SearchDocument | dict[str, Any], port: PortEntry | dict[str, Any]
) -> bool:
    """Whether ``port`` is the search's resilient optimum: ``best``, or ``best_refined``
    (the optimum of the refined lattice, with ``--refine``)."""
    return as_search_document(search_doc).is_optimum(as_port_entry(port))


def find_port(
    search_doc: SearchDocument | dict[str, Any],
    z_m: float | None = None,
    alpha_deg: float | None = None,
    base: tuple[float, float, float] | None = None,
) -> tuple[dict[str, Any], bool]:
    """The port of a search at (z [m], α [deg]) (:meth:`.SearchDocument.entry`), or its
    resilient optimum (``best``) when both are None. In a search over robot bases,
    ``base`` (dx [m], dy [m], dyaw [deg]) picks the pair's base (None: the best-ranked).

    Returns (the port's JSON entry, whether it is the resilient optimum). Raises
    InputError if absent, or if the robot collides or the tool crosses an organ there.
    """
    doc = as_search_document(search_doc)
    if z_m is None and alpha_deg is None:
        if doc.best is None:
            raise InputError("--run: the search has no feasible port to export")
        z_m, alpha_deg, base = doc.best.z_m, doc.best.alpha_deg, doc.best.pair[1]
    elif z_m is None or alpha_deg is None:
        raise InputError("--z and --alpha must be given together")
    # A search over robot bases: the best pair's base, or the best-ranked pair at --z/--alpha.
    p = doc.entry(z_m, alpha_deg, base)
    if p is None:
        k = key(z_m, alpha_deg)
        if any(q.key == k for q in (doc.refined.ports if doc.refined else None) or ()):
            r = doc.best_refined
            raise InputError(
                f"--z/--alpha: z={z_m} m, alpha={alpha_deg} deg is a refined lattice port; "
                "only the refined optimum is kept whole: export it with "
                f"--z {r.z_m:g} --alpha {r.alpha_deg:g}"
            )
        raise InputError(f"--z/--alpha: no port at z={z_m} m, alpha={alpha_deg} deg in this search")
    entry = p.to_dict()
    if collides(entry):
        raise InputError(
            f"--z/--alpha: the robot collides at z={z_m} m, alpha={alpha_deg} deg "
            f"({p.reason}); such a port is not exported"
        )
    if organ_infeasible(entry):
        raise InputError(
            f"--z/--alpha: the tool crosses an organ at z={z_m} m, alpha={alpha_deg} deg "
            f"({p.reason}); such a port is not exported"
        )
    return entry, doc.is_optimum(p)


def search_summary(
    search_doc: SearchDocument | dict[str, Any], scene: Scene | None = None
) -> dict[str, Any]:
    """How complete a ``portopt.search/1`` document is: the exported port's ``search``.

    ``ports_total`` is the region's candidate ports, ``ports_scored`` those with their
    ranking score (with resilience: the port and all 12 neighbours simulated);
    ``complete`` is False for a cancelled search or one that lacks ports (a reopened
    cancelled case), whose best is only the best so far.
    """
    from ..case.scene import scene_from_dict

    doc = as_search_document(search_doc)
    if scene is None:
        scene = scene_from_dict(doc.scene)
    ports = doc.ports or ()
    scored = sum(1 for p in ports if not doc.resilience_enabled or p.resilience is not None)
    total = scene.region.size * len(scene.robot.bases())  # (port, base) pairs
    cancelled = bool(doc.cancelled)
    return {
        "complete": not cancelled and scored == total,
        "cancelled": cancelled,
        "ports_scored": scored,
        "ports_total": total,
    }


def _json_list(v: tuple | None) -> list | None:
    return None if v is None else list(v)


def port_document(
    port: PortEntry | dict[str, Any],
    scene: Scene,
    resilient: bool,
    created: str | None = None,
    search: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``portopt.port/1`` document of one port of a search.

    ``resilient`` says whether this port is the search's resilient optimum; ``search``
    (:func:`search_summary`) says whether that search was complete, so that the best
    of a cancelled search is not taken for the answer.
    """
    p = as_port_entry(port)
    m = p.metrics or MetricsBlock()
    r = p.resilience or ResilienceBlock()
    extra = {"search": dict(search)} if search is not None else {}
    return {
        "schema": PORT_SCHEMA,
        "scene": {"name": scene.name, "hash": scene.hash()},
        "z_m": p.z_m,
        "alpha_deg": p.alpha_deg,
        "position_base_m": _json_list(p.position_m),
        # A skin port's outward skin normal (the hole frame's z); absent for cylinder ports.
        **({"skin_normal": _json_list(p.normal)} if p.has("normal") else {}),
        "insertion_direction": _json_list(p.direction),
        # The port in bedside terms (outputs/bedside.py): depth, angle, landmarks.
        **(
            {"bedside": bedside(scene, p.position_m, p.direction, p.normal)}
            if p.position_m is not None and p.direction is not None
            else {}
        ),
        "resilient": bool(resilient),
        "feasible": p.feasible,
        "reason": p.reason,
        "metrics": {
            "c_mean": m.c_mean,
            "c_max": m.c_max,
            "dex_mean": m.dex_mean,
            "dex_min": m.dex_min,
            "s_mean": m.s_mean,
            "s_max": m.s_max,
            "F": m.F,
            "F_star": r.F_star,
            "deltas": _json_list(r.deltas),
            # The tool's least clearance to the organs it must not cross [m].
            **({"organ_clearance_m": m.organ_clearance_m} if m.has("organ_clearance_m") else {}),
        },
        **({"warnings": list(p.warnings)} if p.warnings else {}),
        "errors": None if p.errors is None else p.errors.to_dict(),
        "robot": robot_block(scene, p),
        "created": created or datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "software": __version__,
        **extra,
    }


def port_base(scene: Scene, port: PortEntry | dict[str, Any]) -> tuple[list[float], list[float]]:
    """(xyz [m], rpy [deg]) of the base ``port`` was simulated from, in the scene's world
    frame: its ``base`` block in a search over robot bases, else the scene's base."""
    p = as_port_entry(port)
    if p is not None and p.base is not None and p.base.xyz_m is not None:
        return [float(v) for v in p.base.xyz_m], [float(v) for v in p.base.rpy_deg or ()]
    return [float(v) for v in scene.robot.base_xyz_m], [float(v) for v in scene.robot.base_rpy_deg]


def port_scene(scene: Scene, port: PortEntry | dict[str, Any]) -> Scene:
    """``scene`` with its robot where ``port`` was simulated from (:func:`port_base`; the
    scene itself for a port of a search of its base alone): the case that re-simulates
    the port."""
    p = as_port_entry(port)
    if p is None or p.base is None:
        return scene
    import dataclasses

    from ..case.scene import RobotPlacement

    xyz, rpy = port_base(scene, p)
    return dataclasses.replace(scene, robot=RobotPlacement(scene.robot.name, xyz, rpy))


def robot_block(scene: Scene, port: PortEntry | dict[str, Any]) -> dict[str, Any]:
    """The exported port's ``robot``: its name, ``base_pose`` (world frame) and
    ``docking``: that pose in the operating table's terms (:mod:`.docking`)."""
    from .docking import docking

    xyz, rpy = port_base(scene, port)
    out: dict[str, Any] = {"name": scene.robot.name, "base_pose": {"xyz_m": xyz, "rpy_deg": rpy}}
    p = as_port_entry(port)
    if p is not None and p.base is not None:
        out["base_offset"] = dict(p.base.offset or {})
    out["docking"] = docking(scene, xyz, rpy)
    return out


def trajectory_document(run, lower: np.ndarray, upper: np.ndarray) -> dict[str, Any]:
    """The ``portopt.trajectory/1`` document of a recorded :class:`PortRun`."""
    tr = run.trajectory
    if tr is None:
        raise ValueError("run was not recorded")
    g = run.geometry
    from ..search import summarise

    summ = summarise(run)
    return {
        "schema": TRAJECTORY_SCHEMA,
        "software": __version__,
        "z_m": g.z_m,
        "alpha_deg": g.alpha_deg,
        "position_m": summ["position_m"],
        "direction": summ["direction"],
        "feasible": run.feasible,
        "reason": run.reason,
        "dt_s": tr.dt_s,
        "phases": [{"name": n, "start": a, "end": b} for n, a, b in tr.phases],
        "q": _list(tr.q),
        "x": _list(tr.x),
        "tip_m": _list(tr.tip),
        "tip_ref_m": _list(tr.tip_ref),
        "rcm_point_m": _list(tr.rcm_point),
        "rcm_error_m": _list(tr.rcm_error),
        "c": _list(tr.c),
        "dex": _list(tr.dex),
        "s": _list(tr.s),
        "nearest_points_m": _list(tr.nearest),
        "v_rep": _list(tr.v_rep),
        "metrics": summ["metrics"],
        "errors": summ["errors"],
        "joint_limits": {"lower": _list(lower), "upper": _list(upper)},
        # The robot's clearance to the table and the body at every step [m] and its
        # closest pair (robot point, obstacle point) [m], world frame.
        **(
            {
                "clearance_m": _list(tr.clearance),
                "closest_pair_m": _list(tr.closest),
                "closest_link": list(tr.closest_link or []),
                "clearance": summ.get("clearance"),
            }
            if tr.clearance is not None
            else {}
        ),
        # With avoidance: the rows binding at each step (0 over the replayed reach).
        **(
            {"avoidance_rows": [int(v) for v in tr.avoidance_rows]}
            if tr.avoidance_rows is not None
            else {}
        ),
    }
