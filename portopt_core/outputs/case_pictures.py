"""A static 3D picture of a case for the printed report: torso (or skin), organs, tumour,
the permitted region's ports, the chosen port with its insertion axis, the operating
table and the robot (its collision capsules) at the port.

Drawn with matplotlib's mplot3d on an Agg canvas (no pyplot: no global state, safe in a
worker thread) and returned as PNG bytes. A static image rather than WebGL: a report must
print, and headless/software WebGL can come out blank on paper. All inputs are in the
robot base frame [m]; the pictures are labelled in cm.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..case.scene import Organ, Scene

#: Colours (matplotlib RGB 0..1) of the picture's parts.
TORSO_RGB = (0.93, 0.76, 0.64)
ORGAN_RGB = (0.62, 0.18, 0.20)
TUMOUR_RGB = (0.95, 0.75, 0.05)
PORT_RGB = (0.0, 0.55, 0.85)
TABLE_RGB = (0.55, 0.58, 0.62)
ROBOT_RGB = (0.35, 0.37, 0.42)
SHAFT_RGB = (0.10, 0.10, 0.12)
REGION_RGB = {"feasible": (0.17, 0.55, 0.24), "infeasible": (0.35, 0.35, 0.38)}
COLLIDES_RGB = (214 / 255, 22 / 255, 48 / 255)
CROSSES_RGB = (205 / 255, 100 / 255, 20 / 255)  # measures.ORGAN_RGB


@dataclass(frozen=True)
class View:
    """One camera: a title, matplotlib's elevation and azimuth [deg], and whether the
    robot is in the picture (a close-up of the patient leaves it out)."""

    title: str
    elev_deg: float
    azim_deg: float
    with_robot: bool


#: The report's views: two close-ups of the patient (from above: the robot stands at the
#: base frame's origin, to the picture's left, the head at the top; and obliquely from the
#: robot's side) and the whole set-up with the robot, seen from behind it.
VIEWS: tuple[View, ...] = (
    View("Patient from above (robot to the left, head up)", 90.0, -90.0, False),
    View("Patient from the robot's side", 30.0, -160.0, False),
    View("Set-up from behind the robot", 22.0, -145.0, True),
)


def _sphere(c: np.ndarray, r: float, n: int = 18) -> tuple[np.ndarray, ...]:
    u = np.linspace(0.0, 2.0 * np.pi, n)
    v = np.linspace(0.0, np.pi, n // 2 + 1)
    x = c[0] + r * np.outer(np.cos(u), np.sin(v))
    y = c[1] + r * np.outer(np.sin(u), np.sin(v))
    z = c[2] + r * np.outer(np.ones_like(u), np.cos(v))
    return x, y, z


def _cylinder(scene: Scene, n_a: int = 48, n_z: int = 10) -> tuple[np.ndarray, ...]:
    t = scene.torso
    R = t.frame()
    a = np.linspace(0.0, 2.0 * np.pi, n_a)
    z = np.linspace(-t.half_length_m, t.half_length_m, n_z)
    A, Z = np.meshgrid(a, z)
    pts = (
        t.center_m[:, None, None]
        + R[:, 1][:, None, None] * Z
        + t.radius_m * (np.cos(A) * R[:, 0][:, None, None] + np.sin(A) * R[:, 2][:, None, None])
    )
    return pts[0], pts[1], pts[2]


def _subsample_faces(faces: np.ndarray, max_faces: int) -> np.ndarray:
    """At most ``max_faces`` of a mesh's triangles, evenly spread (a picture, not a model)."""
    if len(faces) <= max_faces:
        return faces
    idx = np.linspace(0, len(faces) - 1, max_faces).astype(int)
    return faces[idx]


def _radius(org: Any) -> float:
    """A sphere organ's radius, a mesh organ's half extent [m] (to place its label)."""
    if isinstance(org, Organ):
        return org.radius_m
    b = org.bounds_m
    return 0.5 * float(np.max(b[1] - b[0]))


def _up_on_picture(view: View) -> np.ndarray:
    """The world direction that points up on the picture of ``view`` (approximately)."""
    if view.elev_deg >= 89:  # from above, azimuth −90: y is up
        return np.array([0.0, 1.0, 0.0])
    return np.array([0.0, 0.0, 1.0])


def _extent(scene: Scene, port: np.ndarray, tumour: np.ndarray, capsules) -> tuple[np.ndarray, ...]:
    """(lo, hi) [m] of the box to show: the torso, the port and the tumour, padded, and
    the robot's capsules when it is drawn; a cube (equal scales on the three axes)."""
    t = scene.torso
    pts = [t.center_m + s * t.half_length_m * t.axis for s in (-1, 1)] + [port, tumour]
    pad = t.radius_m * (1.3 if capsules else 0.9)
    lo = np.min(pts, axis=0) - pad
    hi = np.max(pts, axis=0) + pad
    if capsules:
        ends = np.array([e for _l, a, b, _r in capsules for e in (a, b)])
        lo = np.minimum(lo, ends.min(axis=0) - 0.05)
        hi = np.maximum(hi, ends.max(axis=0) + 0.05)
    half = 0.5 * float(np.max(hi - lo))
    mid = 0.5 * (lo + hi)
    return mid - half, mid + half


def _port_category(p: dict[str, Any]) -> str:
    from ..clearance.summary import collision_infeasible, organ_infeasible

    if p.get("feasible"):
        return "feasible"
    if collision_infeasible(p):
        return "collides"
    return "crosses" if organ_infeasible(p) else "infeasible"


def render_views(
    scene: Scene,
    ports: Sequence[dict[str, Any]],
    chosen: dict[str, Any],
    capsules: Sequence[tuple[str, np.ndarray, np.ndarray, float]] | None = None,
    views: Sequence[View] = VIEWS,
    size_in: tuple[float, float] = (5.6, 4.6),
    dpi: int = 130,
) -> list[tuple[str, bytes]]:
    """(title, PNG bytes) of each of ``views`` of the case.

    Args:
        scene: the case (torso or skin, organs, tumour, robot base) [m].
        ports: the search's ports (``position_m``, ``feasible``, clearance block): drawn as
            dots coloured feasible / infeasible / the robot collides.
        chosen: the chosen port (``position_m``, ``direction``).
        capsules: the robot's collision capsules at the port, (label, a, b, radius) [m]
            (``CollisionModel.capsules_world``); None: no robot.
        views: the cameras; size_in: each picture's size [in]; dpi: its resolution.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from ..clearance.geometry import table_box

    port = np.asarray(chosen["position_m"], dtype=float)
    u = np.asarray(chosen["direction"], dtype=float)
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    tumour = scene.tumor.center_m
    depth = float(np.dot(tumour - port, u))
    contour = scene.tumor.contour(64)
    extents, T = table_box(scene)
    out: list[tuple[str, bytes]] = []
    for view in views:
        fig = Figure(figsize=size_in, dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(projection="3d", computed_zorder=False)
        ax.set_proj_type("ortho" if view.elev_deg >= 89 else "persp", focal_length=None)
        cm = 100.0  # draw in cm: the axes' numbers read as a surgeon's ruler

        # The table: its top face only (the box's +x local face is the top).
        h = 0.5 * extents
        top = np.array([[h[0], -h[1], -h[2]], [h[0], h[1], -h[2]], [h[0], h[1], h[2]],
                        [h[0], -h[1], h[2]]])  # fmt: skip
        top_w = (T[:3, :3] @ top.T).T + T[:3, 3]
        lo, hi = _extent(scene, port, tumour, capsules if view.with_robot else None)
        # Clamped to the picture's box (exact for the default's axis-aligned table; a
        # rotated table's top is only trimmed roughly, which is enough for a picture).
        top_w = np.clip(top_w, lo, hi)
        ax.add_collection3d(
            Poly3DCollection(
                [top_w * cm], facecolor=(*TABLE_RGB, 0.25), edgecolor=(*TABLE_RGB, 0.8), lw=0.6
            )
        )
        # The body: the skin mesh if the case has one, else the torso cylinder.
        if scene.skin is not None:
            v, f = scene.skin.data.vertices, _subsample_faces(scene.skin.data.faces, 3000)
            ax.add_collection3d(
                Poly3DCollection(v[f] * cm, facecolor=(*TORSO_RGB, 0.18), edgecolor="none")
            )
        else:
            X, Y, Z = _cylinder(scene)
            ax.plot_surface(X * cm, Y * cm, Z * cm, color=(*TORSO_RGB, 0.22), shade=False, lw=0)
            ax.plot_wireframe(X * cm, Y * cm, Z * cm, color=(*TORSO_RGB, 0.9), lw=0.3, rstride=3,
                              cstride=4)  # fmt: skip
        for org in scene.organs:
            if isinstance(org, Organ):
                X, Y, Z = _sphere(org.center_m, org.radius_m)
                ax.plot_surface(X * cm, Y * cm, Z * cm, color=(*ORGAN_RGB, 0.55), shade=True, lw=0)
                c = org.center_m
            else:
                f = _subsample_faces(org.faces, 2500)
                ax.add_collection3d(
                    Poly3DCollection(
                        org.vertices_m[f] * cm, facecolor=(*ORGAN_RGB, 0.5), edgecolor="none"
                    )
                )
                c = org.center_m
            if not view.with_robot:
                below = c - 0.8 * _radius(org) * _up_on_picture(view)
                ax.text(*(below * cm), org.name, fontsize=6.5, color=ORGAN_RGB, zorder=20,
                        ha="center", va="top")  # fmt: skip
        ax.plot(*(contour.T * cm), color=TUMOUR_RGB, lw=1.8, zorder=15)
        ax.scatter(*(tumour * cm), color=TUMOUR_RGB, edgecolor="k", s=28, lw=0.5, zorder=16)
        if not view.with_robot:
            ax.text(*(tumour * cm), "   tumour", fontsize=6.5, color="#6b5500", zorder=20,
                    ha="left", va="bottom")  # fmt: skip
        # The permitted region's ports.
        for cat, rgb in (
            *REGION_RGB.items(), ("collides", COLLIDES_RGB), ("crosses", CROSSES_RGB)
        ):  # fmt: skip
            pts = np.array(
                [p["position_m"] for p in ports if _port_category(p) == cat and p.get("position_m")]
            )
            if len(pts):
                name = {"collides": "robot collides", "crosses": "tool crosses an organ"}.get(
                    cat, cat
                )
                ax.scatter(*(pts.T * cm), color=rgb, s=5, depthshade=False, zorder=12,
                           label=f"ports: {name}")  # fmt: skip
        # The insertion axis: inside the body to the tumour (solid), outside (dashed).
        inside = np.array([port, port + depth * u])
        outside = np.array([port - 0.12 * u, port])
        ax.plot(*(inside.T * cm), color=PORT_RGB, lw=1.6, zorder=17, label="insertion axis")
        ax.plot(*(outside.T * cm), color=PORT_RGB, lw=1.0, ls="--", zorder=17)
        ax.scatter(*(port * cm), marker="*", s=150, color=PORT_RGB, edgecolor="k", lw=0.5,
                   zorder=18, label="chosen port")  # fmt: skip
        if view.with_robot and capsules:
            for label, a, b, r in capsules:
                shaft = "shaft" in label
                ax.plot(*(np.array([a, b]).T * cm), color=SHAFT_RGB if shaft else ROBOT_RGB,
                        lw=max(1.2, r * 170.0), solid_capstyle="round", zorder=14,
                        alpha=0.85)  # fmt: skip
            ax.plot([], [], color=ROBOT_RGB, lw=4, label="robot (collision capsules)")
        span = float(np.max(hi - lo))
        mid = 0.5 * (lo + hi)
        ax.set_xlim((mid[0] - span / 2) * cm, (mid[0] + span / 2) * cm)
        ax.set_ylim((mid[1] - span / 2) * cm, (mid[1] + span / 2) * cm)
        ax.set_zlim((mid[2] - span / 2) * cm, (mid[2] + span / 2) * cm)
        ax.set_box_aspect((1, 1, 1), zoom=1.45 if view.elev_deg >= 89 else 1.25)
        ax.view_init(elev=view.elev_deg, azim=view.azim_deg)
        for setl, name in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
            setl(f"{name} [cm]", fontsize=7, labelpad=-2)
        ax.tick_params(labelsize=6, pad=0)
        if view.elev_deg >= 89:
            ax.set_zticks([])
            ax.set_zlabel("")
        ax.legend(loc="lower left", fontsize=6, frameon=True, framealpha=0.85, markerscale=0.8)
        fig.subplots_adjust(left=0.0, right=1.0, bottom=0.0, top=1.0)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        out.append((view.title, buf.getvalue()))
    return out
