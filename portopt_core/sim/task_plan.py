"""The surgical task plan of one candidate port: reference tip poses and twists.

Phases (the same number of steps for every port of a search): reach (arm only, IGES
straight, tip to the port with the shaft on the line port → tumour; :mod:`.reach`, not
tracked); insert (the tip on the straight line to the tumour centre, orientation held,
RCM on the port); orient (the smallest rotation to tool axis = −plane normal, the tip
moving 1.2 cm by default from the centre to the contour's start); cut (once round the
contour). Every segment is minimum-jerk, s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ (velocities start
and end at zero). The phases in full: docs/method.md, ``sim/task_plan.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from ..case.scene import along_polyline

if TYPE_CHECKING:
    from ..case.scene import Scene

PHASES = ("reach", "insert", "orient", "cut")


def min_jerk(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """s(τ) and ds/dτ of the minimum-jerk profile, τ ∈ [0, 1]."""
    t = np.clip(tau, 0.0, 1.0)
    s = t**3 * (10.0 - 15.0 * t + 6.0 * t**2)
    ds = 30.0 * t**2 * (1.0 - t) ** 2
    return s, ds


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation (3×3) taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Antiparallel: turn by π about any axis perpendicular to a.
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        return pin.exp3(np.pi * perp / np.linalg.norm(perp))
    return pin.exp3(axis / s * np.arctan2(s, c))


@dataclass(frozen=True)
class PortGeometry:
    """Where a port is and how the tool goes in.

    Attributes:
        z_m, alpha_deg: displacement along the torso axis [m], angle round it [deg].
        position_m: the port on the skin [m]; normal: outward skin normal (unit).
        direction: insertion direction, port → tumour centre (unit); depth_m: its length [m].
        off_skin: why there is no port at (z, α) (the ray misses the skin), else ""; then
            position and normal are the torso cylinder's, for display only.
        on_skin: the port is a skin point (position and normal from the skin mesh).
        extrapolated: on skin extrapolated beyond a short scan's end (``skin.scanned_z_m``):
            the body there is a guess, organs beyond are unknown.
    """

    z_m: float
    alpha_deg: float
    position_m: np.ndarray
    normal: np.ndarray
    direction: np.ndarray
    depth_m: float
    off_skin: str = ""
    on_skin: bool = False
    extrapolated: bool = False


#: Skin ports kept per scene (a search asks for each port and its 12 neighbours).
_SKIN_CACHE_PORTS = 20_000


def port_geometry(scene: Scene, z_m: float, alpha_deg: float) -> PortGeometry:
    """Position, normal and insertion direction of the port (z, α).

    Without a skin the port is the torso cylinder's point. With one it is where the ray
    from the torso axis at z, along n(α), leaves the skin (its outermost hit), and the
    normal is the skin's there; a ray that misses gives ``off_skin``.
    """
    p = scene.torso.port(z_m, alpha_deg)
    n = scene.torso.normal(alpha_deg)
    off = ""
    on_skin = False
    if scene.skin is not None:
        hit = skin_port(scene, z_m, alpha_deg)
        if hit is None:
            off = (
                f"skin: the ray from the torso axis at z {z_m * 100:+.1f} cm along "
                f"alpha {alpha_deg:g} deg does not leave the skin mesh (no skin there)"
            )
        else:
            (p, n), on_skin = hit, True
    d = scene.tumor.center_m - p
    depth = float(np.linalg.norm(d))
    extra = scene.skin is not None and scene.skin.extrapolated(float(z_m))
    return PortGeometry(
        float(z_m), float(alpha_deg), p, n, d / depth, depth, off, on_skin, extra
    )  # fmt: skip


def skin_port(scene: Scene, z_m: float, alpha_deg: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(point [m], outward unit normal) where the ray of port (z, α) leaves the skin, or
    None when it misses; cached per scene skin (the ray cast is the costly part)."""
    assert scene.skin is not None
    cache = scene.skin.__dict__.setdefault("_ports", {})
    key = (round(float(z_m), 9), round(float(alpha_deg), 9))
    if key not in cache:
        torso = scene.torso
        origin = torso.center_m + z_m * torso.axis
        hits = scene.skin.surface().cast(
            origin.reshape(1, 3), torso.normal(alpha_deg).reshape(1, 3)
        )
        if len(cache) >= _SKIN_CACHE_PORTS:
            cache.clear()
        cache[key] = (hits.points[0].copy(), hits.normals[0].copy()) if hits.hit[0] else None
    return cache[key]


@dataclass(frozen=True)
class TaskPlan:
    """Reference of the tracked phases, one row per control step (N = n_insert + n_orient + n_cut).

    Attributes:
        dt_s: sampling time [s].
        p_ref, v_ref: tip position [m] and velocity [m/s], (N, 3).
        R_ref: tip orientation (N, 3, 3); w_ref: angular velocity [rad/s] (N, 3), world frame.
        phase: phase index per step into PHASES (1 insert, 2 orient, 3 cut).
        rcm_m: the port (the RCM's reference) [m]; rcm_velocity: its velocity [m/s] (N, 3),
            zero for a fixed port (non-zero, e.g., for breathing).
    """

    dt_s: float
    p_ref: np.ndarray
    v_ref: np.ndarray
    R_ref: np.ndarray
    w_ref: np.ndarray
    phase: np.ndarray
    rcm_m: np.ndarray
    rcm_velocity: np.ndarray
    cutting_rotation: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.p_ref.shape[0])

    def phase_ranges(self, offset: int = 0) -> list[tuple[str, int, int]]:
        """(name, start, end) step ranges of the tracked phases (end exclusive)."""
        out = []
        for k in (1, 2, 3):
            idx = np.flatnonzero(self.phase == k)
            if idx.size:
                out.append((PHASES[k], int(idx[0]) + offset, int(idx[-1]) + 1 + offset))
        return out


def build_plan(scene: Scene, geom: PortGeometry, R_start: np.ndarray) -> TaskPlan:
    """Reference for insert → orient → cut, starting with the tip at the port at R_start."""
    task = scene.task
    dt = task.dt_s
    n_ins = int(round(task.insert_s / dt))
    n_ori = int(round(task.orient_s / dt))
    n_cut = int(round(task.cut_s / dt))
    N = n_ins + n_ori + n_cut
    p_ref = np.empty((N, 3))
    v_ref = np.empty((N, 3))
    R_ref = np.empty((N, 3, 3))
    w_ref = np.zeros((N, 3))
    phase = np.empty(N, dtype=np.int8)

    c = scene.tumor.center_m
    # Insertion: port → tumour centre on the line, orientation held.
    tau = np.arange(n_ins) / n_ins
    s, ds = min_jerk(tau)
    p_ref[:n_ins] = geom.position_m + np.outer(s, c - geom.position_m)
    v_ref[:n_ins] = np.outer(ds / task.insert_s, c - geom.position_m)
    R_ref[:n_ins] = R_start
    phase[:n_ins] = 1

    # Orientation: smallest rotation of the tool axis to −normal, tip to contour start.
    u, v = scene.tumor.plane_basis()
    r = scene.tumor.contour_radius_m or 0.0
    R_cut = rotation_between(R_start[:, 2], -scene.tumor.plane_normal) @ R_start
    phi = pin.log3(R_start.T @ R_cut)
    tau = np.arange(n_ori) / n_ori
    s, ds = min_jerk(tau)
    sl = slice(n_ins, n_ins + n_ori)
    # To the contour's start: c + r·u on a circle, the polyline's first point otherwise.
    start = r * u if scene.tumor.contour_m is None else scene.tumor.contour_m[0] - c
    p_ref[sl] = c + np.outer(s, start)
    v_ref[sl] = np.outer(ds / task.orient_s, start)
    R_ref[sl] = np.array([R_start @ pin.exp3(si * phi) for si in s])
    w_ref[sl] = np.outer(ds / task.orient_s, R_start @ phi)
    phase[sl] = 2

    # Cut: once round the contour, min-jerk on the angle.
    tau = np.arange(n_cut) / n_cut
    s, ds = min_jerk(tau)
    ang = 2.0 * np.pi * s
    dang = 2.0 * np.pi * ds / task.cut_s
    sl = slice(n_ins + n_ori, N)
    if scene.tumor.contour_m is None:
        p_ref[sl] = c + r * (np.outer(np.cos(ang), u) + np.outer(np.sin(ang), v))
        v_ref[sl] = r * (np.outer(-np.sin(ang) * dang, u) + np.outer(np.cos(ang) * dang, v))
    else:
        # Along the polyline at constant speed in its arc length, min-jerk in time:
        # p = contour(s), v = (side direction) · length · ds/dt.
        p_ref[sl], v_ref[sl] = along_polyline(scene.tumor.contour_m, s, ds / task.cut_s)
    R_ref[sl] = R_cut
    phase[sl] = 3

    return TaskPlan(
        dt, p_ref, v_ref, R_ref, w_ref, phase, geom.position_m.copy(), np.zeros((N, 3)), R_cut
    )
