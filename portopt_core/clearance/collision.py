"""Whole-robot clearance: how far each robot link is from the operating table and the patient.

:class:`CollisionModel` holds a pinocchio ``GeometryModel`` (coal geometry): one capsule per
robot link (:mod:`.geometry`) and the scene's obstacles — the table, and the skin's convex
slabs or (no skin) the torso cylinder and the posed body's hulls. World frame = the scene's
base frame (the robot's joint 1 carries the base transform); signed distances [m] (< 0: the
penetration depth). The shaft's last :data:`PORT_EXCLUSION_M` before the port, and all of it
inside the body, are left out. Not thread-safe (its own pinocchio ``Data``): one per worker.
Method, bounds and why: docs/method.md, ``clearance/collision.py``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import coal
import numpy as np
import pinocchio as pin
from numba import njit

from .. import numba_cache  # first: a writable cache before any @njit(cache=True)
from ..case import sdf as sdf_module
from ..case.sdf import sample_packed
from ..robot.model import N_ARM, URDF_PATH, Robot, load_model
from .geometry import (
    ROBOT_LINKS,
    ConvexPiece,
    body_pieces,
    bounding_capsule,
    link_capsules,
    rotation_z_to,
    skin_slabs,
    table_box,
)

if TYPE_CHECKING:
    from ..case.scene import Scene
    from ..case.sdf import SdfGrid

# _axis_min_sdf inlines sdf.py's sample_packed (numba_cache.drop_stale_cache).
numba_cache.drop_stale_cache(Path(__file__), [Path(sdf_module.__file__)])

__all__ = [
    "DISTANCE_TOL_M",
    "GJK_TOLERANCE",
    "OBSTACLE_BODY",
    "OBSTACLE_SKIN",
    "OBSTACLE_TABLE",
    "PORT_AXIS_TOL_M",
    "PORT_EXCLUSION_M",
    "SKIN_AXIS_STEP_M",
    "SKIN_GRID_MARGIN_M",
    "CollisionModel",
    "Contact",
    "SweepResult",
]

#: Length of shaft [m] left out just outside the port (with everything inside the body):
#: the shaft meets the skin at the port by design (the skin there is cut, the trocar
#: holds it). The shaft's capsule ends this far before the port along the shaft.
PORT_EXCLUSION_M = 0.03
#: The port is taken to be on the tool (and the shaft shortened) only when it lies within
#: this of the tool's axis line [m] (the RCM holds it within 5 mm during the task).
PORT_AXIS_TOL_M = 0.01
#: Sampling step [m] along a capsule's axis when its depth inside the skin is read from
#: the skin's distance grid.
SKIN_AXIS_STEP_M = 0.002
#: Margin [m] of the skin's distance grid beyond the skin's bounds (only depths inside the
#: skin are read from it).
SKIN_GRID_MARGIN_M = 0.03
#: coal's GJK convergence tolerance for every pair (coal's default is 1e-6). At 1e-6 two
#: evaluations of the same configuration differed by up to 0.65 µm (the solver keeps state
#: between calls); at 1e-8 by < 1e-8 m, for no measurable cost. EPA (penetration) keeps
#: coal's 1e-6: at 1e-8 it failed on deep penetrations (returned −1.8e308).
GJK_TOLERANCE = 1e-8
#: How far apart two evaluations of the same distance may be [m] (100× the spread
#: measured with GJK_TOLERANCE); the swept bound allows it at each end.
DISTANCE_TOL_M = 1e-6

OBSTACLE_TABLE = "operating table"
OBSTACLE_BODY = "patient's body"
OBSTACLE_SKIN = "skin"

# Bounding volumes of the broad phase.
_BOX, _CAPSULE = 0, 1


@dataclass(frozen=True)
class Contact:
    """The closest pair between the robot and an obstacle.

    Attributes:
        distance_m: signed distance [m]: > 0 clearance, < 0 penetration depth.
        link: the robot part (``iiwa_link_4``, ``iges_motor_pack``, ``iges_shaft``, ...).
        label: its name for a surgeon ("arm link 4", "IGES motor pack", "tool shaft").
        obstacle: "operating table", "patient's body" or "skin".
        robot_point_m, obstacle_point_m: (3,) the closest (or deepest) points [m], world.
        part: the obstacle's piece ("table", "torso cylinder", "right_upperarm_1",
            "skin slab 3", "skin (distance grid)").
    """

    distance_m: float
    link: str
    label: str
    obstacle: str
    robot_point_m: np.ndarray
    obstacle_point_m: np.ndarray
    part: str = ""


@dataclass(frozen=True)
class SweepResult:
    """Clearance along a trajectory (:meth:`CollisionModel.sweep`).

    Attributes:
        min_m: (n_links,) smallest signed distance of each link over the evaluated steps
            [m]; at no other step is a link's distance below ``min_m − tol``, nor, if
            ``min_m`` is at least the link's margin, below the margin (margin and tol of
            :meth:`CollisionModel.sweep`).
        step: (n_links,) the step at which each minimum was found.
        evaluated: (n_steps,) bool, the steps at which some link's clearance was computed.
        lower_bound_m: (n_steps,) a lower bound [m] of the robot's clearance at every step
            (the evaluated value where every link was evaluated, the swept bound elsewhere).
    """

    min_m: np.ndarray
    step: np.ndarray
    evaluated: np.ndarray
    lower_bound_m: np.ndarray

    @property
    def n_evaluated(self) -> int:
        """Number of steps at which some link's clearance was computed."""
        return int(np.count_nonzero(self.evaluated))


@dataclass
class _Obstacle:
    """An obstacle piece: its coal geometry and pose (world); for the broad phase a bounding
    volume (a box: centre, axes, half extents; or a capsule: segment, radius) and a segment
    inside it (world)."""

    name: str  # for a surgeon
    part: str
    geometry: coal.CollisionGeometry
    pose: pin.SE3
    kind: int
    bound_seg: np.ndarray  # (2, 3): capsule segment, or the box's centre twice
    bound_radius: float
    box_axes: np.ndarray  # (3, 3) columns, box only
    box_half: np.ndarray  # (3,), box only
    inner: np.ndarray  # (2, 3) a segment inside the obstacle
    index: int = -1  # in the GeometryModel
    pairs: list[int] = field(default_factory=list)  # pair index per capsule


def _convex_obstacle(name: str, piece: ConvexPiece) -> _Obstacle:
    """A convex piece; bounded by the capsule fitted to its vertices, its vertices' mean
    (inside their hull) as the inner segment."""
    V = np.asarray(piece.vertices, dtype=float)
    cap = bounding_capsule(V)
    m = V.mean(axis=0)
    return _Obstacle(
        name, piece.name, _convex(piece), pin.SE3.Identity(), _CAPSULE,
        np.array([cap.a_m, cap.b_m]), cap.radius_m, np.eye(3), np.zeros(3), np.array([m, m]),
    )  # fmt: skip


@njit(cache=True)
def _swept_bound(D: np.ndarray, C: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(n, n_links) lower bound [m] of each link's distance at every step.

    D (n, n_links): the distances evaluated (NaN where not; the first and last rows are
    full); C (n, n_links): C[t] = Σ_{s<t} V_s, V_s the most a link's distance can change
    from step s to s+1. From the last evaluated step a ≤ t and the next b ≥ t:
    d(t) ≥ max(d(a) − (C[t] − C[a]), d(b) − (C[b] − C[t])) − 2·DISTANCE_TOL_M (both
    evaluations' tolerance); equal to D where evaluated.
    """
    n, m = D.shape
    out = np.empty((n, m))
    tol = 2.0 * DISTANCE_TOL_M
    for i in range(m):
        a = 0
        for t in range(n):  # forwards: from the last evaluated step
            if not np.isnan(D[t, i]):
                a = t
                out[t, i] = D[t, i]
            else:
                out[t, i] = D[a, i] - (C[t, i] - C[a, i]) - tol
        b = n - 1
        for t in range(n - 1, -1, -1):  # backwards: from the next one
            if not np.isnan(D[t, i]):
                b = t
            else:
                out[t, i] = max(out[t, i], D[b, i] - (C[b, i] - C[t, i]) - tol)
    return out


# ------------------------------------------------------------------ compiled kernels
@njit(cache=True)
def _segment_segment(p1, q1, p2, q2) -> float:  # pragma: no cover - compiled
    """Distance [m] between the segments p1–q1 and p2–q2 (Ericson, Real-Time Collision
    Detection, 5.1.9: the closest parameters clamped in turn); scalars only (no arrays
    allocated: this runs ~500 times an evaluation)."""
    d1x, d1y, d1z = q1[0] - p1[0], q1[1] - p1[1], q1[2] - p1[2]
    d2x, d2y, d2z = q2[0] - p2[0], q2[1] - p2[1], q2[2] - p2[2]
    rx, ry, rz = p1[0] - p2[0], p1[1] - p2[1], p1[2] - p2[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    eps = 1e-18
    if a <= eps and e <= eps:
        s, t = 0.0, 0.0
    elif a <= eps:
        s, t = 0.0, min(1.0, max(0.0, f / e))
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= eps:
            t, s = 0.0, min(1.0, max(0.0, -c / a))
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            den = a * e - b * b
            s = min(1.0, max(0.0, (b * f - c * e) / den)) if den > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, min(1.0, max(0.0, -c / a))
            elif t > 1.0:
                t, s = 1.0, min(1.0, max(0.0, (b - c) / a))
    wx = rx + s * d1x - t * d2x
    wy = ry + s * d1y - t * d2y
    wz = rz + s * d1z - t * d2z
    return np.sqrt(wx * wx + wy * wy + wz * wz)


@njit(cache=True)
def _shaft_length(M, shaft_a, shaft_u, shaft_len, port, exclusion, axis_tol) -> float:
    """Length [m] of the shaft's capsule: it ends ``exclusion`` before the port along the
    tool's axis, if the port is within ``axis_tol`` of that axis (M: world ← the shaft's
    joint; shaft_a, shaft_u: its flange end and axis in that joint's frame)."""
    ax = M[0, 3] + M[0, 0] * shaft_a[0] + M[0, 1] * shaft_a[1] + M[0, 2] * shaft_a[2]
    ay = M[1, 3] + M[1, 0] * shaft_a[0] + M[1, 1] * shaft_a[1] + M[1, 2] * shaft_a[2]
    az = M[2, 3] + M[2, 0] * shaft_a[0] + M[2, 1] * shaft_a[1] + M[2, 2] * shaft_a[2]
    ux = M[0, 0] * shaft_u[0] + M[0, 1] * shaft_u[1] + M[0, 2] * shaft_u[2]
    uy = M[1, 0] * shaft_u[0] + M[1, 1] * shaft_u[1] + M[1, 2] * shaft_u[2]
    uz = M[2, 0] * shaft_u[0] + M[2, 1] * shaft_u[1] + M[2, 2] * shaft_u[2]
    dx, dy, dz = port[0] - ax, port[1] - ay, port[2] - az
    s_port = dx * ux + dy * uy + dz * uz
    ox, oy, oz = dx - s_port * ux, dy - s_port * uy, dz - s_port * uz
    if ox * ox + oy * oy + oz * oz > axis_tol * axis_tol:
        return shaft_len
    return min(shaft_len, max(0.0, s_port - exclusion))


@njit(cache=True)
def _forward(q, placements, H) -> None:  # pragma: no cover - compiled
    """World poses H[j] (4×4) of joints 1..7 for arm angles q [rad] (H[0] = identity):
    H_j = H_{j−1} · placement_j · Rz(q_j), as pinocchio (every arm joint turns about z)."""
    for k in range(4):
        for m in range(4):
            H[0, k, m] = 1.0 if k == m else 0.0
    for j in range(1, 8):
        c, s = np.cos(q[j - 1]), np.sin(q[j - 1])
        for k in range(4):
            for m in range(4):
                acc = 0.0
                for l in range(4):
                    acc += H[j - 1, k, l] * placements[j, l, m]
                H[j, k, m] = acc
        # Right-multiply by the rotation about z: only the first two columns change.
        for k in range(4):
            x, y = H[j, k, 0], H[j, k, 1]
            H[j, k, 0] = c * x + s * y
            H[j, k, 1] = -s * x + c * y


@njit(cache=True)
def _segment_point(ax, ay, az, bx, by, bz, p) -> float:  # pragma: no cover - compiled
    """Distance [m] of point p to the segment a–b."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    qx, qy, qz = p[0] - ax, p[1] - ay, p[2] - az
    L2 = dx * dx + dy * dy + dz * dz
    t = 0.0 if L2 <= 0.0 else min(1.0, max(0.0, (qx * dx + qy * dy + qz * dz) / L2))
    ex, ey, ez = qx - t * dx, qy - t * dy, qz - t * dz
    return np.sqrt(ex * ex + ey * ey + ez * ez)


@njit(cache=True)
def _broad_phase(
    q, placements, H, rows, joint, ends, radius, kind, sphere_c, sphere_r, bseg, brad,
    baxes, bhalf, inner, lbs, order, shaft_row, shaft_a, shaft_u, shaft_len, port,
    has_port, exclusion, axis_tol,
):  # pragma: no cover - compiled  # fmt: skip
    """For the moving capsules ``rows``: lbs[n, o] = a lower bound [m] of capsule n's
    distance to obstacle o (−inf where their volumes overlap), +inf where o cannot be its
    closest (CollisionModel._candidates); order[n] = the obstacles by lbs[n], smallest
    first. Returns the shaft's capsule length [m] (its end is set in ``ends``: see
    _shaft_length).

    q (7,) arm angles [rad] → H (8, 4, 4) joint poses (_forward); joint (n,), ends
    (n, 2, 3) in the joint's frame, radius (n,): the capsules; per obstacle a bounding
    sphere (sphere_c, sphere_r), a tighter bounding volume (kind, bseg, brad, baxes,
    bhalf) and a point inside it (inner).
    """
    _forward(q, placements, H)
    s_end = shaft_len
    if has_port:
        s_end = _shaft_length(
            H[joint[shaft_row]], shaft_a, shaft_u, shaft_len, port, exclusion, axis_tol
        )
    for k in range(3):
        ends[shaft_row, 1, k] = shaft_a[k] + s_end * shaft_u[k]
    m_ob = len(kind)
    for n in rows:
        M = H[joint[n]]
        e = ends[n]
        ax = M[0, 3] + M[0, 0] * e[0, 0] + M[0, 1] * e[0, 1] + M[0, 2] * e[0, 2]
        ay = M[1, 3] + M[1, 0] * e[0, 0] + M[1, 1] * e[0, 1] + M[1, 2] * e[0, 2]
        az = M[2, 3] + M[2, 0] * e[0, 0] + M[2, 1] * e[0, 1] + M[2, 2] * e[0, 2]
        bx = M[0, 3] + M[0, 0] * e[1, 0] + M[0, 1] * e[1, 1] + M[0, 2] * e[1, 2]
        by = M[1, 3] + M[1, 0] * e[1, 0] + M[1, 1] * e[1, 1] + M[1, 2] * e[1, 2]
        bz = M[2, 3] + M[2, 0] * e[1, 0] + M[2, 1] * e[1, 1] + M[2, 2] * e[1, 2]
        r = radius[n]
        ub = np.inf
        for o in range(m_ob):
            ub = min(ub, _segment_point(ax, ay, az, bx, by, bz, inner[o]) - r)
        for o in range(m_ob):
            # The bounding sphere first (cheap); if it cannot rule the obstacle out, the
            # tighter volume. Overlapping volumes bound nothing (a deep penetration can
            # exceed r + R): the obstacle is kept.
            lb = _segment_point(ax, ay, az, bx, by, bz, sphere_c[o]) - sphere_r[o] - r
            if lb <= ub:
                if kind[o] == _BOX:
                    # Outside a face's plane by δ at both ends: the capsule is ≥ δ − r away.
                    best = -np.inf
                    for k in range(3):
                        c0, c1, c2 = baxes[o, 0, k], baxes[o, 1, k], baxes[o, 2, k]
                        sa = (ax - bseg[o, 0, 0]) * c0 + (ay - bseg[o, 0, 1]) * c1
                        sa += (az - bseg[o, 0, 2]) * c2
                        sb = (bx - bseg[o, 0, 0]) * c0 + (by - bseg[o, 0, 1]) * c1
                        sb += (bz - bseg[o, 0, 2]) * c2
                        best = max(best, min(sa, sb) - bhalf[o, k], -max(sa, sb) - bhalf[o, k])
                    lb = best - r
                else:
                    seg_a = np.array([ax, ay, az])
                    seg_b = np.array([bx, by, bz])
                    lb = _segment_segment(seg_a, seg_b, bseg[o, 0], bseg[o, 1]) - brad[o] - r
                if lb <= 0.0:
                    lb = -np.inf
            lbs[n, o] = lb if lb <= ub else np.inf
        order[n] = np.argsort(lbs[n], kind="mergesort")  # stable: ties in pair order
    return s_end


@njit(cache=True)
def _capsule_path(
    qs, placements, joint, ends, shaft, shaft_a, shaft_u, shaft_len, port, with_port,
    exclusion, axis_tol, out,
):  # pragma: no cover - compiled  # fmt: skip
    """Every capsule's segment ends (world) at every step: out (n, n_caps, 2, 3).

    qs (n, ≥7) arm joint angles [rad]; placements (8, 4, 4) joints 1..7's fixed
    placements (index 0 unused); every arm joint turns about its z. Capsule i is on joint
    joint[i] (0: fixed), its ends ends[i] in that joint's frame; the shaft's end is set as
    by _shaft_length where with_port[t].
    """
    H = np.empty((8, 4, 4))
    for t in range(qs.shape[0]):
        _forward(qs[t], placements, H)
        for i in range(len(joint)):
            M = H[joint[i]]
            for e in range(2):
                for k in range(3):
                    out[t, i, e, k] = (
                        M[k, 3] + M[k, 0] * ends[i, e, 0] + M[k, 1] * ends[i, e, 1]
                        + M[k, 2] * ends[i, e, 2]
                    )  # fmt: skip
        if with_port[t]:
            M = H[joint[shaft]]
            s_end = _shaft_length(M, shaft_a, shaft_u, shaft_len, port, exclusion, axis_tol)
            for k in range(3):
                out[t, shaft, 1, k] = M[k, 3] + (
                    M[k, 0] * (shaft_a[0] + s_end * shaft_u[0])
                    + M[k, 1] * (shaft_a[1] + s_end * shaft_u[1])
                    + M[k, 2] * (shaft_a[2] + s_end * shaft_u[2])
                )


@njit(cache=True)
def _axis_min_sdf(meta, data, c, z, h, step) -> float:  # pragma: no cover - compiled
    """Smallest signed distance [m] of the packed grid 0 at points ``step`` [m] apart on
    the segment c ± h·z (sdf.sample_packed: the same values as SdfGrid.sample)."""
    n = max(2, int(np.ceil(2.0 * h / step)) + 1)
    out = np.empty(4)
    best = np.inf
    for k in range(n):
        s = -h + 2.0 * h * k / (n - 1)
        sample_packed(meta, data, 0, c[0] + s * z[0], c[1] + s * z[1], c[2] + s * z[2], out)
        best = min(best, out[0])
    return best


@njit(cache=True)
def _cumulative_displacement(ends: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """C (n, n_caps): C[t] = Σ_{s<t} max over the two ends of |end(s+1) − end(s)| [m]."""
    n, m = ends.shape[0], ends.shape[1]
    C = np.zeros((n, m))
    for t in range(1, n):
        for i in range(m):
            best = 0.0
            for e in range(2):
                dx = ends[t, i, e, 0] - ends[t - 1, i, e, 0]
                dy = ends[t, i, e, 1] - ends[t - 1, i, e, 1]
                dz = ends[t, i, e, 2] - ends[t - 1, i, e, 2]
                best = max(best, np.sqrt(dx * dx + dy * dy + dz * dz))
            C[t, i] = C[t - 1, i] + best
    return C


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs ~10 µs on single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _vec3s(points: np.ndarray) -> coal.StdVec_Vec3s:
    v = coal.StdVec_Vec3s()
    v.extend([np.asarray(p, dtype=float) for p in points])
    return v


def _convex(piece: ConvexPiece) -> coal.Convex:
    """A coal convex of a hull (its triangles give the neighbours GJK climbs along)."""
    tris = coal.StdVec_Triangle()
    tris.extend([coal.Triangle(int(a), int(b), int(c)) for a, b, c in piece.faces])
    return coal.Convex(_vec3s(piece.vertices), tris)


class CollisionModel:
    """Signed clearance between the robot's link capsules and a scene's obstacles.

    Args:
        robot: the robot (its model carries the scene's base transform; its ``Data`` is
            not used).
        scene: the scene: table, torso cylinder + posed body, or skin.
        table_raise_m: moves the table up (along the body's anterior direction) [m], for
            synthetic cases (a table raised into the arm's path); 0 in use.
    """

    def __init__(self, robot: Robot, scene: Scene, table_raise_m: float = 0.0) -> None:
        if not np.isfinite(table_raise_m):
            raise ValueError(f"table_raise_m must be finite, got {table_raise_m}")
        self.robot = robot
        model = robot.model
        self.model = model
        self.data = model.createData()
        if any(model.joints[j].shortname() != "JointModelRZ" for j in range(1, N_ARM + 1)):
            raise RuntimeError("CollisionModel's kinematics assume arm joints turning about z")
        specs = ROBOT_LINKS
        caps = link_capsules()
        self.links: tuple[str, ...] = tuple(s.name for s in specs)
        self.labels: tuple[str, ...] = tuple(s.label for s in specs)
        self._caps_local = caps
        self.geom_model = gm = pin.GeometryModel()
        # The URDF's root link frame is not moved by Robot's base transform (that is put on
        # joint 1's placement): the base link's capsule gets the same transform.
        urdf_j1 = load_model(str(URDF_PATH)).jointPlacements[1]
        base = model.jointPlacements[1] * urdf_j1.inverse()
        self._joint: list[int] = []
        self._local: list[pin.SE3] = []  # capsule centre frame (z = axis) in its joint's frame
        self._geoms: list[coal.Capsule] = []
        for spec, cap in zip(specs, caps, strict=True):
            fid = model.getFrameId(spec.frame)
            frame = model.frames[fid]
            if frame.parentJoint > N_ARM:
                raise RuntimeError(f"{spec.name}'s frame is not on the arm")
            placement = frame.placement * pin.SE3(rotation_z_to(cap.axis), cap.center_m)
            if frame.parentJoint == 0:
                placement = base * placement
            geom = coal.Capsule(cap.radius_m, cap.length_m)
            gm.addGeometryObject(
                pin.GeometryObject(spec.name, frame.parentJoint, fid, placement, geom)
            )
            self._joint.append(frame.parentJoint)
            self._local.append(placement)
            self._geoms.append(geom)
        # Each capsule's segment ends in its joint's frame (the shaft's: the whole shaft).
        self._ends = np.array(
            [[M.act(np.array([0.0, 0.0, s * 0.5 * c.length_m])) for s in (-1.0, 1.0)]
             for M, c in zip(self._local, caps, strict=True)]
        )  # fmt: skip
        self._shaft = self.links.index("iges_shaft")
        self._shaft_len = caps[self._shaft].length_m
        self._shaft_r = caps[self._shaft].radius_m
        self._shaft_a = self._ends[self._shaft, 0].copy()  # the flange end
        self._shaft_u = self._local[self._shaft].rotation[:, 2].copy()
        self._shaft_rot = self._local[self._shaft].rotation.copy()
        self._shaft_half = 0.5 * self._shaft_len
        # The shaft's length the last broad phase found [m]; put on its capsule only when
        # the shaft is evaluated or drawn (setting it costs ~10 µs; a check of other links
        # skips it).
        self._shaft_end = self._shaft_len

        # ---- obstacles
        self.scene = scene
        self._skin_grid: SdfGrid | None = None
        self._skin_packed: tuple[np.ndarray, np.ndarray] | None = None
        self.skin_pieces: list[ConvexPiece] = []
        self.body_pieces: list[ConvexPiece] = []
        obstacles = [self._table(scene, float(table_raise_m))]
        obstacles += self._skin(scene) if scene.skin is not None else self._body(scene)
        self.obstacles = obstacles
        for ob in obstacles:
            ob.index = gm.addGeometryObject(pin.GeometryObject(ob.name, 0, 0, ob.pose, ob.geometry))
        n_caps = len(self.links)
        for i in range(n_caps):
            for ob in obstacles:
                ob.pairs.append(len(gm.collisionPairs))
                gm.addCollisionPair(pin.CollisionPair(i, ob.index))
        self._table_pairs = [obstacles[0].pairs[i] for i in range(n_caps)]
        self._skin_pairs = {p for ob in obstacles if ob.name == OBSTACLE_SKIN for p in ob.pairs}
        self._pair_obstacle = {p: ob for ob in obstacles for p in ob.pairs}
        # One GeometryData per capsule, only that capsule's pairs active: a fixed capsule's
        # minimum is computed in C++ once (computeDistances returns the closest active
        # pair); a moving capsule's pairs one by one, nearest bound first (_eval_moving).
        self._gdata: list[pin.GeometryData] = []
        for i in range(n_caps):
            gd = pin.GeometryData(gm)
            for k, cp in enumerate(gm.collisionPairs):
                if cp.first != i:
                    gd.deactivateCollisionPair(k)
            for req in gd.distanceRequests:
                req.gjk_tolerance = GJK_TOLERANCE
                # No warm start from the pair's previous result (pinocchio enables it):
                # a distance must depend on the configuration only, not on which ones
                # this process evaluated before (else two back-ends differ at 1e-11 m).
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    req.enable_cached_gjk_guess = False
                req.gjk_initial_guess = coal.GJKInitialGuess.DefaultGuess
            self._gdata.append(gd)
        self._draw = pin.GeometryData(gm)
        # Capsules fixed in the world whatever q: the base, and one on joint 1 whose
        # segment lies on joint 1's axis (it turns about itself). Computed once.
        self._static = [
            i
            for i in range(n_caps)
            if self._joint[i] == 0
            or (self._joint[i] == 1 and np.all(np.abs(self._ends[i, :, :2]) < 1e-12))
        ]
        self._dynamic = [i for i in range(n_caps) if i not in self._static]
        #: Per capsule (in :attr:`links` order): its joint (0: the base), and whether it
        #: moves with q (the avoidance rows are built for those).
        self.joints: tuple[int, ...] = tuple(self._joint)
        self.moving: tuple[bool, ...] = tuple(i in self._dynamic for i in range(n_caps))
        self._dyn_set = set(self._dynamic)
        self._static_result: dict[int, tuple[float, int]] = {}
        pin.forwardKinematics(model, self.data, pin.neutral(model))
        for i in self._static:
            self._static_result[i] = self._eval_link(i)
        self._d_static = np.full(n_caps, np.nan)
        self._k_static = [0] * n_caps
        for i, (d, k) in self._static_result.items():
            self._d_static[i], self._k_static[i] = d, k
        self._rho = self._chain_radii()
        # Broad phase arrays (per moving capsule; per obstacle).
        dyn = self._dynamic
        self._bp_joint = np.array([self._joint[i] for i in dyn], dtype=np.int64)
        self._bp_H = np.zeros((model.njoints, 4, 4))
        self._bp_ends = self._ends[dyn].copy()
        self._bp_radius = np.array([caps[i].radius_m for i in dyn])
        self._bp_shaft = dyn.index(self._shaft)
        self._ob_kind = np.array([ob.kind for ob in obstacles], dtype=np.int64)
        self._ob_seg = np.array([ob.bound_seg for ob in obstacles])
        self._ob_rad = np.array([ob.bound_radius for ob in obstacles])
        self._ob_axes = np.array([ob.box_axes for ob in obstacles])
        self._ob_half = np.array([ob.box_half for ob in obstacles])
        self._ob_inner = np.array([0.5 * (ob.inner[0] + ob.inner[1]) for ob in obstacles])
        self._ob_sphere_c, self._ob_sphere_r = self._bounding_spheres(obstacles)
        self._bp_all = np.arange(len(dyn), dtype=np.int64)
        self._no_port = np.zeros(3)
        # The broad phase's lower bound of each moving capsule's distance to each obstacle
        # (+inf: cannot be its closest), and the obstacles in the order of that bound.
        self._bp_lb = np.full((len(dyn), len(obstacles)), np.inf)
        self._bp_order = np.zeros((len(dyn), len(obstacles)), dtype=np.int64)
        self._bp_row = {i: n for n, i in enumerate(dyn)}
        # Per obstacle (in obstacle order) the pair index of each capsule with it.
        self._ob_pairs = [[ob.pairs[i] for ob in obstacles] for i in range(n_caps)]
        self._q7 = np.zeros(N_ARM)
        # Joints 1..7's fixed placements for the compiled forward kinematics.
        self._placements = np.array(
            [np.eye(4)] + [model.jointPlacements[j].homogeneous for j in range(1, N_ARM + 1)]
        )

    @property
    def shaft_length_m(self) -> float:
        """The shaft capsule's whole length [m] (it is shorter once the port is on its axis)."""
        return float(self._shaft_len)

    # ------------------------------------------------------------------ obstacles
    @staticmethod
    def _bounding_spheres(obstacles: list[_Obstacle]) -> tuple[np.ndarray, np.ndarray]:
        """Each obstacle's bounding sphere (centres (m, 3), radii (m,)) [m]: the box's
        circumscribed sphere; the bounding capsule's segment midpoint, half-length + R."""
        centres, radii = [], []
        for ob in obstacles:
            c = 0.5 * (ob.bound_seg[0] + ob.bound_seg[1])
            if ob.kind == _BOX:
                radii.append(float(np.linalg.norm(ob.box_half)))
            else:
                half = 0.5 * float(np.linalg.norm(ob.bound_seg[1] - ob.bound_seg[0]))
                radii.append(half + ob.bound_radius)
            centres.append(c)
        return np.array(centres), np.array(radii)

    def _table(self, scene: Scene, raise_m: float) -> _Obstacle:
        extents, T = table_box(scene)
        T[:3, 3] += raise_m * T[:3, 0]  # the box's x is the body's anterior (up)
        c, R = T[:3, 3].copy(), T[:3, :3].copy()
        k = int(np.argmax(extents))  # the inner segment: the box's long axis
        half = 0.5 * extents[k] * R[:, k]
        return _Obstacle(
            OBSTACLE_TABLE, "table", coal.Box(*extents), pin.SE3(T), _BOX, np.array([c, c]),
            0.0, R, 0.5 * np.asarray(extents), np.array([c - half, c + half]),
        )  # fmt: skip

    def _body(self, scene: Scene) -> list[_Obstacle]:
        t = scene.torso
        c = np.asarray(t.center_m, dtype=float)
        axis = np.array([c - t.half_length_m * t.axis, c + t.half_length_m * t.axis])
        cyl = _Obstacle(
            OBSTACLE_BODY, "torso cylinder", coal.Cylinder(t.radius_m, t.length_m),
            pin.SE3(rotation_z_to(t.axis), c), _CAPSULE, axis, t.radius_m, np.eye(3),
            np.zeros(3), axis,
        )  # fmt: skip
        self.body_pieces = body_pieces(scene)
        return [cyl, *(_convex_obstacle(OBSTACLE_BODY, p) for p in self.body_pieces)]

    def _skin(self, scene: Scene) -> list[_Obstacle]:
        from ..case.sdf import build_sdf_grid, pack_grids

        skin = scene.skin
        if skin is None:
            raise ValueError("the scene has no skin")
        V, F = skin.data.vertices, skin.data.faces
        self._skin_grid = build_sdf_grid(V, F, margin_m=SKIN_GRID_MARGIN_M)
        self._skin_packed = pack_grids([self._skin_grid])
        self.skin_pieces = skin_slabs(V, F, scene.torso.axis)
        return [_convex_obstacle(OBSTACLE_SKIN, p) for p in self.skin_pieces]

    # ------------------------------------------------------------------- helpers
    def _set_shaft_length(self, s_end: float) -> None:
        """Set the shaft's capsule to run s_end [m] from its flange end."""
        if 0.5 * s_end != self._shaft_half:
            self._shaft_half = 0.5 * s_end
            geom = self._geoms[self._shaft]
            geom.halfLength = 0.5 * s_end
            geom.computeLocalAABB()
            centre = self._shaft_a + 0.5 * s_end * self._shaft_u
            self.geom_model.geometryObjects[self._shaft].placement = pin.SE3(
                self._shaft_rot, centre
            )

    def _eval_link(self, i: int) -> tuple[float, int]:
        """(signed distance [m], pair) of capsule i to its closest obstacle (FK done; the
        pair is −1 − i when the distance is the skin grid's)."""
        gd = self._gdata[i]
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, gd)
        k = pin.computeDistances(self.geom_model, gd)
        return self._inside_skin(i, gd, gd.distanceResults[k].min_distance, k)

    def _inside_skin(self, i: int, gd: pin.GeometryData, d: float, k: int) -> tuple[float, int]:
        """(d, k) of capsule i's closest pair, unless that is the skin's and they overlap:
        then the skin grid's depth (pair −1 − i) or the table's pair if it is deeper."""
        if d < 0.0 and k in self._skin_pairs:
            d = min(0.0, self._skin_depth(i, gd))
            t = self._table_pairs[i]
            # The table's pair may not have been computed (the broad phase or its bound
            # left it out): compute it.
            dt = pin.computeDistance(self.geom_model, gd, t).min_distance
            if dt < d:
                return dt, t
            return d, -1 - i
        return d, k

    def _axis_samples(self, i: int, gd: pin.GeometryData) -> np.ndarray:
        M = gd.oMg[i]
        h = self._geoms[i].halfLength
        n = max(2, int(np.ceil(2 * h / SKIN_AXIS_STEP_M)) + 1)
        s = np.linspace(-h, h, n)
        return M.translation + s[:, None] * M.rotation[:, 2]

    def _skin_depth(self, i: int, gd: pin.GeometryData) -> float:
        """Signed distance [m] of capsule i to the skin from the grid (conservative by ½ step)."""
        if self._skin_packed is None:
            raise RuntimeError("no skin grid")
        M = gd.oMg[i]
        h = self._geoms[i].halfLength
        z = np.ascontiguousarray(M.rotation[:, 2])
        c = np.ascontiguousarray(M.translation)
        sd = _axis_min_sdf(*self._skin_packed, c, z, h, SKIN_AXIS_STEP_M)
        return float(sd) - self._geoms[i].radius - 0.5 * SKIN_AXIS_STEP_M

    def _evaluate(
        self, q: np.ndarray, port_m: np.ndarray | None, which: list[int] | None = None
    ) -> tuple[np.ndarray, list[int]]:
        """Distances [m] (n_links,) and pairs of every capsule (or of those in ``which``:
        the others' are NaN and 0; the fixed capsules' are always given)."""
        pin.forwardKinematics(self.model, self.data, q)
        self._q7[:] = q[:N_ARM]
        todo = self._dynamic if which is None else [i for i in which if i in self._dyn_set]
        self._candidates(port_m, todo)
        d = self._d_static.copy()
        k = list(self._k_static)
        for i in todo:
            d[i], k[i] = self._eval_moving(i)
        return d, k

    def _eval_moving(self, i: int) -> tuple[float, int]:
        """:meth:`_eval_link` for a moving capsule after the broad phase: its obstacles are
        computed in the order of their lower bounds, until the next bound exceeds the
        closest distance found (no obstacle left can be closer). The same distance and
        pair as coal's over every candidate (``pin.computeDistances``: the first pair of
        the smallest distance), at one or two pairs instead of 4–11."""
        n = self._bp_row[i]
        gd = self._gdata[i]
        if i == self._shaft:
            self._set_shaft_length(self._shaft_end)
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, gd)
        lb = self._bp_lb[n]
        pairs = self._ob_pairs[i]
        gm = self.geom_model
        best, k = np.inf, -1
        for o in self._bp_order[n].tolist():
            if lb[o] > best:
                break
            p = pairs[o]
            dist = pin.computeDistance(gm, gd, p).min_distance
            if dist < best or (dist == best and p < k):
                best, k = dist, p
        return self._inside_skin(i, gd, best, k)

    def _candidates(self, port_m: np.ndarray | None, todo: list[int]) -> None:
        """Broad phase: find the shaft's length from the port, and bound, for each moving
        capsule in ``todo``, its distance to each obstacle that can be its closest (FK
        done; :meth:`_eval_moving` computes those in the order of their bounds).

        With s the capsule's segment and r its radius: an obstacle holding the point x is
        at most dist(s, x) − r away (also as −depth when they overlap), and one inside a
        sphere (c, R) or a capsule (segment c, R) at least dist(s, c) − r − R, inside a
        box at least the largest over its faces of the ends' distance outside the face's
        plane, minus r (when these are positive). An obstacle whose lower bound exceeds
        the capsule's smallest upper bound cannot be its closest. The kernel does its own
        forward kinematics (reading pinocchio's joint poses from Python cost more).
        """
        rows = self._bp_all if len(todo) == len(self._dynamic) else self._bp_rows(todo)
        s_end = _broad_phase(
            self._q7, self._placements, self._bp_H, rows, self._bp_joint, self._bp_ends,
            self._bp_radius, self._ob_kind, self._ob_sphere_c, self._ob_sphere_r, self._ob_seg,
            self._ob_rad, self._ob_axes, self._ob_half, self._ob_inner, self._bp_lb,
            self._bp_order, self._bp_shaft, self._shaft_a, self._shaft_u, self._shaft_len,
            self._no_port if port_m is None else np.asarray(port_m, dtype=float),
            port_m is not None, PORT_EXCLUSION_M, PORT_AXIS_TOL_M,
        )  # fmt: skip
        self._shaft_end = s_end

    def _bp_rows(self, todo: list[int]) -> np.ndarray:
        return np.array([self._bp_row[i] for i in todo], dtype=np.int64)

    # ----------------------------------------------------------------------- API
    def per_link(self, q: np.ndarray, port_m: np.ndarray | None) -> np.ndarray:
        """(n_links,) signed distance [m] of each capsule to the closest obstacle.

        Args:
            q: pinocchio joint configuration (12,) [rad] (``Robot.joint_config(x)``).
            port_m: the port (3,) [m], world; None before the tool has entered (the reach):
                then the whole shaft counts.
        """
        return self._evaluate(q, port_m)[0]

    def closest(self, q: np.ndarray, port_m: np.ndarray | None) -> Contact:
        """The closest (or deepest) robot–obstacle pair at configuration q [rad]."""
        d, k = self._evaluate(q, port_m)
        i = int(np.argmin(d))
        # A fixed capsule's GeometryData still holds its evaluation at construction.
        return self._contact(i, float(d[i]), k[i])

    def link_contact(self, q: np.ndarray, port_m: np.ndarray | None, i: int) -> Contact:
        """The closest pair of capsule i (in :attr:`links` order) at q [rad], only it
        evaluated."""
        d, k = self._evaluate(q, port_m, [i])
        return self._contact(i, float(d[i]), k[i])

    def contacts(self, q: np.ndarray, port_m: np.ndarray | None) -> list[Contact]:
        """The closest pair of every capsule (in :attr:`links` order) at q [rad]."""
        d, k = self._evaluate(q, port_m)
        return [self._contact(i, float(d[i]), k[i]) for i in range(len(self.links))]

    def _contact(self, i: int, d: float, k: int) -> Contact:
        gd = self._gdata[i]
        if k < 0:  # from the skin's grid: the deepest axis point, pushed out by the radius
            if self._skin_grid is None:
                raise RuntimeError("no skin grid")
            P = self._axis_samples(i, gd)
            sd, g = self._skin_grid.sample(P)
            j = int(np.argmin(sd))
            robot_pt = P[j] - self._geoms[i].radius * g[j]
            obstacle_pt = P[j] - sd[j] * g[j]
            return Contact(
                float(d), self.links[i], self.labels[i], OBSTACLE_SKIN, robot_pt, obstacle_pt,
                "skin (distance grid)",
            )  # fmt: skip
        r = gd.distanceResults[k]
        ob = self._pair_obstacle[k]
        return Contact(
            float(d), self.links[i], self.labels[i], ob.name, np.array(r.getNearestPoint1()),
            np.array(r.getNearestPoint2()), ob.part,
        )  # fmt: skip

    def capsules_world(
        self, q: np.ndarray, port_m: np.ndarray | None
    ) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
        """(label, a (3,), b (3,), radius) [m] of every capsule in the world, for drawing
        (the shaft's a is its flange end, b its end before the port)."""
        pin.forwardKinematics(self.model, self.data, q)
        self._q7[:] = q[:N_ARM]
        self._candidates(port_m, [self._shaft])
        self._set_shaft_length(self._shaft_end)
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, self._draw)
        out = []
        for i in range(len(self.links)):
            M = self._draw.oMg[i]
            h = self._geoms[i].halfLength
            z = M.rotation[:, 2]
            a, b = M.translation - h * z, M.translation + h * z
            out.append((self.labels[i], a, b, float(self._geoms[i].radius)))
        return out

    def capsule_path(
        self, qs: np.ndarray, port_m: np.ndarray | None, n_free: int = 0
    ) -> np.ndarray:
        """(n, n_links, 2, 3) every capsule's segment ends [m], world, at every step.

        Args:
            qs: (n, ≥7) joint configurations [rad] (the arm's first 7 are used).
            port_m: the port [m]; used from step ``n_free`` on (None: never).
            n_free: number of leading steps without the port (the reach).
        """
        qs = np.ascontiguousarray(np.asarray(qs, dtype=float)[:, :N_ARM])
        n = len(qs)
        out = np.empty((n, len(self.links), 2, 3))
        with_port = np.zeros(n, dtype=np.bool_)
        port = np.zeros(3)
        if port_m is not None:
            with_port[n_free:] = True
            port = np.asarray(port_m, dtype=float)
        _capsule_path(
            qs, self._placements, np.array(self._joint, dtype=np.int64), self._ends,
            self._shaft, self._shaft_a, self._shaft_u, self._shaft_len, port, with_port,
            PORT_EXCLUSION_M, PORT_AXIS_TOL_M, out,
        )  # fmt: skip
        return out

    # ------------------------------------------------------------------ speed
    def link_speed_bounds(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """(n_links,) upper bound [m/s] on the speed of any point of each capsule at q.

        |v(p)| ≤ |v(c)| + |ω|·(h + r) for a capsule point p (|p − c| ≤ h + r); the shaft
        (taken whole) adds the speed its end can slide along the axis as the port's
        position along it changes (at most the speed of the tool's axis point at the
        port, which lies within PORT_EXCLUSION_M beyond the shaft when the end moves).

        Args:
            q: joint configuration (12,) [rad]; qdot: joint velocity (12,) [rad/s]
                (only the arm's 7 matter: every capsule is on the arm or the flange).
        """
        model, data = self.model, self.data
        pin.computeJointJacobians(model, data, q)
        qdot = np.asarray(qdot, dtype=float)
        twist: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        out = np.zeros(len(self.links))
        for i in range(len(self.links)):
            j = self._joint[i]
            if j == 0:
                continue  # fixed in the world
            if j not in twist:
                J = pin.getJointJacobian(model, data, j, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
                v = J @ qdot
                twist[j] = (v[:3], v[3:], data.oMi[j].homogeneous)
            vo, w, H = twist[j]
            nw = float(np.sqrt(w @ w))
            c_loc = 0.5 * (self._ends[i, 0] + self._ends[i, 1])  # the whole shaft's centre
            ext = 0.5 * self._caps_local[i].length_m + self._caps_local[i].radius_m
            vc = vo + _cross(w, H[:3, :3] @ c_loc)  # v(c) = v(o) + ω × (c − o)
            nvc = float(np.sqrt(vc @ vc))
            out[i] = nvc + nw * ext
            if i == self._shaft:
                # The sliding end moves at most as fast as the tool's point at the port:
                # ≤ L/2 + PORT_EXCLUSION_M from c along the axis, ≤ PORT_AXIS_TOL_M off it.
                out[i] += nvc + nw * (0.5 * self._shaft_len + PORT_EXCLUSION_M + PORT_AXIS_TOL_M)
        return out

    def speed_bound(self, q: np.ndarray, qdot: np.ndarray) -> float:
        """Upper bound [m/s] on the speed of any point of any capsule at q for joint
        velocity qdot [rad/s] (the largest of :meth:`link_speed_bounds`)."""
        return float(np.max(self.link_speed_bounds(q, qdot)))

    def _chain_radii(self) -> np.ndarray:
        """ρ (n_arm, n_links) [m]: the farthest any point of capsule i can be from joint
        j's axis, at any configuration (the shaft's includes its sliding end).

        Through the chain's fixed offsets: dist(p, axis_j) ≤ |p − o_m| for a joint origin
        o_m that stays on axis j (o_j, and the next ones while their offsets run along the
        axis), and |p − o_m| ≤ Σ_{k=m+1..J} |t_k| + max |p − o_J| over the capsule (J its
        joint, t_k joint k's fixed offset); for j = J the distance in J's own frame.
        """
        rho = np.zeros((N_ARM, len(self.links)))
        for i in range(len(self.links)):
            J = self._joint[i]
            if J == 0:
                continue
            r = self._caps_local[i].radius_m
            rho[:, i] = self._chain_radius(J, list(self._ends[i]), r)
            if i == self._shaft:
                # The sliding end moves at most as fast as the tool's point at the port: on
                # the axis up to PORT_EXCLUSION_M beyond the shaft, ≤ PORT_AXIS_TOL_M off it.
                far = self._shaft_a + (self._shaft_len + PORT_EXCLUSION_M) * self._shaft_u
                rho[:, i] += self._chain_radius(J, [self._shaft_a, far], PORT_AXIS_TOL_M)
        return rho

    def _chain_radius(self, J: int, ends: list[np.ndarray], r: float) -> np.ndarray:
        """(n_arm,) farthest distance [m] from each arm joint's axis, at any configuration,
        of the points within r of the segment ``ends`` (in joint J's frame)."""
        model = self.model
        offs = [
            float(np.linalg.norm(model.jointPlacements[k].translation))
            for k in range(model.njoints)
        ]
        out = np.zeros(N_ARM)
        ext_o = max(float(np.linalg.norm(e)) for e in ends) + r  # from joint J's origin
        for j in range(1, J + 1):
            if j == J:
                # From the joint's own axis, in its own frame (every arm joint turns about z).
                out[j - 1] = max(float(np.linalg.norm(e[:2])) for e in ends) + r
                continue
            m = j
            while m < J:
                t = model.jointPlacements[m + 1].translation
                # o_{m+1} stays on axis j if its offset runs along joint j's z (m = j), or
                # (m > j) if it is zero, whatever the joints in between do.
                along = float(np.linalg.norm(t[:2])) < 1e-12 if m == j else offs[m + 1] < 1e-12
                if not along:
                    break
                m += 1
            out[j - 1] = sum(offs[k] for k in range(m + 1, J + 1)) + ext_o
        return out

    def link_speed_bounds_any_q(self, qdot: np.ndarray) -> np.ndarray:
        """(..., n_links) speed bound [m/s] of each capsule valid at every configuration.

        Σ_j |q̇_j|·ρ_ji (:meth:`_chain_radii`): a point's velocity is Σ_j q̇_j z_j × (p − o_j)
        and |z_j × (p − o_j)| = dist(p, axis_j) ≤ ρ_ji. ``qdot`` (..., ≥7) [rad/s]: one
        row per step, so a whole trajectory's bounds are one product.
        """
        qd = np.abs(np.asarray(qdot, dtype=float)[..., :N_ARM])
        return qd @ self._rho

    # ------------------------------------------------------------ trajectories
    def sweep(
        self,
        qs: np.ndarray,
        port_m: np.ndarray | None,
        n_free: int,
        every: int = 10,
        refine_below_m: float | np.ndarray = 0.0,
        tolerance_m: float = 0.005,
        rel_tolerance: float = 0.1,
    ) -> SweepResult:
        """Clearance of every link along a trajectory ``qs`` ((n, 12) [rad], one per step).

        ``port_m`` (3,) [m] is used from step ``n_free`` on (before it, the reach: the whole shaft
        counts); ``refine_below_m`` is the margin m_i [m], one for all links or (n_links,).
        Evaluated at the first and last steps, every ``every``-th step for links whose swept bound
        fell below the threshold, then wherever the bound is below ``max(m_i, min_i − tol_i)``,
        tol_i = ``tolerance_m + rel_tolerance·max(min_i − m_i, 0)`` [m]: a link closer than its
        margin anywhere is found so, and each link's minimum is that of every step, to tol_i.
        The bound and the refinement rule: docs/method.md, ``clearance/collision.py``.
        """
        qs = np.asarray(qs, dtype=float)
        n = len(qs)
        n_l = len(self.links)
        margin = np.broadcast_to(np.asarray(refine_below_m, dtype=float), (n_l,))
        D = np.full((n, n_l), np.nan)
        mins = np.full(n_l, np.inf)

        memo: list[np.ndarray] = []  # threshold() of the current mins (it depends on no more)

        def ev(t: int, which: list[int] | None = None) -> None:
            d, _ = self._evaluate(qs[t], None if t < n_free else port_m, which)
            got = ~np.isnan(d)
            D[t, got] = d[got]
            np.fmin(mins, d, out=mins)
            memo.clear()

        def threshold() -> np.ndarray:
            if not memo:
                tol = tolerance_m + rel_tolerance * np.maximum(mins - margin, 0.0)
                # A link found below its margin needs only its minimum, not every step below.
                memo.append(np.where(mins < margin, mins - tol, np.maximum(margin, mins - tol)))
            return memo[0]

        C = _cumulative_displacement(self.capsule_path(qs, port_m, n_free))
        # Checks, in time order: a link is evaluated at a check only if its bound from its
        # last evaluation has fallen below the threshold (a far link is seldom evaluated);
        # the first and last steps are evaluated whole.
        ev(0)
        last = np.zeros(n_l, dtype=np.int64)
        cols = np.arange(n_l)
        for t in range(max(1, every), n - 1, max(1, every)):
            bound = D[last, cols] - (C[t] - C[last, cols])
            need = np.flatnonzero(bound < threshold())
            if len(need):
                ev(t, need.tolist())
                last[need] = t
        ev(n - 1)
        # Evaluate, per link, every step whose swept bound is below the threshold; the
        # bound only rises as steps are added, the threshold only falls: repeat until none.
        while True:
            lb = _swept_bound(D, C)
            thr = threshold()
            low = np.isnan(D) & (lb < thr)
            rows = np.flatnonzero(np.any(low, axis=1))
            if not len(rows):
                break
            for row in rows:
                ev(int(row), np.flatnonzero(low[row]).tolist())
        lower = np.min(_swept_bound(D, C), axis=1)
        evaluated = ~np.all(np.isnan(D), axis=1)
        return SweepResult(np.nanmin(D, axis=0), np.nanargmin(D, axis=0), evaluated, lower)
