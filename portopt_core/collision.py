"""Whole-robot clearance: how far each robot link is from the operating table and the patient.

:class:`CollisionModel` holds a pinocchio ``GeometryModel`` (coal geometry) of one capsule
per robot link (:mod:`.collision_geometry`: fitted to the link meshes, attached to the
links' joints) and of the obstacles of a scene (world frame = the scene's base frame, in
which the robot's pinocchio model also works): the operating table (a box), and the
patient's body — the skin's convex slabs when the scene has a skin, else the torso
cylinder and the convex hulls of the posed body's other parts. Every capsule is paired
with every obstacle; coal gives each pair's signed distance (GJK, and EPA's penetration
depth when they overlap).

* **The shaft passes through the port by design.** Its capsule runs from the IGES base
  end of the shaft (the flange) to :data:`PORT_EXCLUSION_M` before the port along the
  shaft, so the part inside the body and the last 3 cm outside are left out; its length
  is set at each evaluation from the port's position along the tool axis. Without a port
  (the reach: the tool has not entered), or when the port is more than
  :data:`PORT_AXIS_TOL_M` off the tool's axis, the whole shaft counts.
* **Skin penetration depth.** The skin's slabs are convex hulls, which hold the skin but
  stand up to a few mm outside it where it is concave, and a capsule deep inside the
  skin meets several slabs, each giving only its own depth. So when a capsule overlaps a
  slab, its signed distance to the skin is taken from the skin's signed-distance grid
  instead (:func:`portopt_core.anatomy.sdf.build_sdf_grid`): the smallest grid value
  along the capsule's axis (sampled every :data:`SKIN_AXIS_STEP_M`) minus the radius and
  minus half the sampling step (the distance is 1-Lipschitz: a sampled minimum exceeds
  the true one by at most half a step), i.e. how far the capsule reaches inside the skin.
* **Speed bound** for the swept check (:meth:`CollisionModel.speed_bound`): the speed of
  any point of any capsule is at most |v(c)| + |ω|·(half-length + radius) for its
  centre c and its link's angular velocity ω, plus, for the shaft, the speed at which its
  end slides along the axis as the tool goes in or out (at most the speed of the tool's
  point at the port). :meth:`CollisionModel.link_speed_bounds_any_q` is a bound valid at
  every configuration (Σ_j |q̇_j|·ρ_j, ρ_j the farthest the capsule can be from joint j's
  axis through the chain's fixed offsets), so it also bounds the speed between two
  checked steps.

One :class:`CollisionModel` holds its own pinocchio ``Data`` (the Robot's is left
untouched): not thread-safe; make one per worker.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import coal
import numpy as np
import pinocchio as pin
from numba import njit

from . import numba_cache  # noqa: F401  (first: a writable cache before any @njit(cache=True))
from .collision_geometry import (
    ROBOT_LINKS,
    ConvexPiece,
    body_pieces,
    link_capsules,
    skin_slabs,
    table_box,
)
from .robot import N_ARM, URDF_PATH, Robot, _load_model

if TYPE_CHECKING:
    from .anatomy.sdf import SdfGrid
    from .scene import Scene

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
#: the shaft touches the skin at the port by design, and the skin there is cut and held.
PORT_EXCLUSION_M = 0.03
#: The port is taken to be on the tool (and the shaft shortened) only when it lies within
#: this of the tool's axis line [m] (the RCM holds it within 5 mm during the task).
PORT_AXIS_TOL_M = 0.01
#: Sampling step [m] along a capsule's axis when its depth inside the skin is read from
#: the skin's distance grid.
SKIN_AXIS_STEP_M = 0.002
#: Margin [m] of the skin's distance grid beyond the skin's bounds (only depths inside,
#: and the slabs' gaps just outside, are read from it).
SKIN_GRID_MARGIN_M = 0.05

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


@dataclass(frozen=True)
class Contact:
    """The closest pair between the robot and an obstacle.

    Attributes:
        distance_m: signed distance [m]: > 0 clearance, < 0 penetration depth (how far
            the capsule is inside the obstacle).
        link: the robot part (``iiwa_link_4``, ``iges_motor_pack``, ``iges_shaft``, ...).
        label: its name for a surgeon ("arm link 4", "IGES motor pack", "tool shaft").
        obstacle: "operating table", "patient's body" or "skin".
        robot_point_m: (3,) closest (or deepest) point on the robot's capsule [m], world.
        obstacle_point_m: (3,) closest point on the obstacle [m], world.
        part: which piece of the obstacle ("torso cylinder", "right_upperarm_1",
            "skin slab 3 (...)", "table").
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
            [m]; at no other step is a link's distance below ``max(refine_below_m,
            min_m − tol)`` (tol of :meth:`CollisionModel.sweep`).
        step: (n_links,) the step at which each minimum was found.
        evaluated: (n_steps,) bool, the steps whose clearance was computed.
        lower_bound_m: (n_steps,) a lower bound [m] of the robot's clearance at every step
            (the exact value at evaluated steps, the swept bound in between).
    """

    min_m: np.ndarray
    step: np.ndarray
    evaluated: np.ndarray
    lower_bound_m: np.ndarray

    @property
    def n_evaluated(self) -> int:
        """Number of steps whose clearance was computed."""
        return int(np.count_nonzero(self.evaluated))


@dataclass
class _Obstacle:
    """An obstacle piece: its coal geometry and pose (world), and for the broad phase a
    bounding sphere (centre, radius [m]) and a point inside it (world)."""

    name: str  # for a surgeon
    part: str
    geometry: coal.CollisionGeometry
    pose: pin.SE3
    centre: np.ndarray
    radius: float
    inner: np.ndarray
    index: int = -1  # in the GeometryModel
    pairs: list[int] = field(default_factory=list)  # pair index per link


def _convex_obstacle(name: str, piece: ConvexPiece) -> _Obstacle:
    V = np.asarray(piece.vertices, dtype=float)
    centre = 0.5 * (V.min(axis=0) + V.max(axis=0))
    radius = float(np.max(np.linalg.norm(V - centre, axis=1)))
    # The vertices' mean lies inside their hull.
    return _Obstacle(
        name, piece.name, _convex(piece), pin.SE3.Identity(), centre, radius, V.mean(axis=0)
    )


def _swept_bound(D: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(n, n_links) lower bound [m] of each link's distance at every step.

    D (n, n_links): the distances evaluated (NaN where not; the first and last rows are
    full); C (n, n_links): C[t] = Σ_{s<t} V_s, V_s the most a link's distance can change
    from step s to s+1. From the last evaluated step a ≤ t and the next b ≥ t:
    d(t) ≥ max(d(a) − (C[t] − C[a]), d(b) − (C[b] − C[t])) − 2·DISTANCE_TOL_M (both
    evaluations' tolerance); equal to D where evaluated.
    """
    n = len(D)
    known = ~np.isnan(D)
    steps = np.arange(n)[:, None]
    a = np.maximum.accumulate(np.where(known, steps, 0), axis=0)
    b = np.minimum.accumulate(np.where(known, steps, n - 1)[::-1], axis=0)[::-1]
    Da, Db = np.take_along_axis(D, a, axis=0), np.take_along_axis(D, b, axis=0)
    Ca, Cb = np.take_along_axis(C, a, axis=0), np.take_along_axis(C, b, axis=0)
    lb = np.maximum(Da - (C - Ca), Db - (Cb - C)) - 2.0 * DISTANCE_TOL_M
    return np.where(known, D, lb)


@njit(cache=True)
def _segment_point(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    """Distance [m] of point p to the segment a–b (3-vectors)."""
    d0, d1, d2 = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    q0, q1, q2 = p[0] - a[0], p[1] - a[1], p[2] - a[2]
    L2 = d0 * d0 + d1 * d1 + d2 * d2
    t = 0.0 if L2 <= 0.0 else (q0 * d0 + q1 * d1 + q2 * d2) / L2
    t = min(1.0, max(0.0, t))
    e0, e1, e2 = q0 - t * d0, q1 - t * d1, q2 - t * d2
    return np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@njit(cache=True)
def _broad_phase(H, joint, ends, centre, radius, inner, keep):  # pragma: no cover - compiled
    """keep[n, o] = obstacle o can be capsule n's closest (see CollisionModel._candidates).

    H (n_joints, 4, 4) world poses of the joints; joint (n,) each capsule's joint; ends
    (n, 2, 3) segment ends in the joint's frame; centre, radius (m, 3), (m,) obstacles'
    bounding spheres; inner (m, 3) a point inside each obstacle [m].
    """
    a = np.empty(3)
    b = np.empty(3)
    for n in range(len(joint)):
        M = H[joint[n]]
        for k in range(3):
            a[k] = (
                M[k, 3]
                + M[k, 0] * ends[n, 0, 0]
                + M[k, 1] * ends[n, 0, 1]
                + M[k, 2] * ends[n, 0, 2]
            )
            b[k] = (
                M[k, 3]
                + M[k, 0] * ends[n, 1, 0]
                + M[k, 1] * ends[n, 1, 1]
                + M[k, 2] * ends[n, 1, 2]
            )
        ub = np.inf
        for o in range(len(radius)):
            ub = min(ub, _segment_point(a, b, inner[o]))
        for o in range(len(radius)):
            keep[n, o] = _segment_point(a, b, centre[o]) - radius[o] <= ub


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


def _z_to(u: np.ndarray) -> np.ndarray:
    """A rotation taking +z to the unit vector u (coal's capsules and cylinders run along z)."""
    from .collision_geometry import _rotation_z_to

    return _rotation_z_to(u)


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
        self.robot = robot
        model = robot.model
        self.model = model
        self.data = model.createData()
        if any(model.joints[j].shortname() != "JointModelRZ" for j in range(1, N_ARM + 1)):
            raise RuntimeError("CollisionModel's speed bounds assume arm joints turning about z")
        specs = ROBOT_LINKS
        caps = link_capsules()
        self.links: tuple[str, ...] = tuple(s.name for s in specs)
        self.labels: tuple[str, ...] = tuple(s.label for s in specs)
        self._caps_local = caps
        self.geom_model = gm = pin.GeometryModel()
        # The URDF model's root link frame is not moved by Robot's base transform (that is
        # put on joint 1's placement): the base link's capsule gets the same transform.
        urdf_j1 = _load_model(str(URDF_PATH)).jointPlacements[1]
        base = model.jointPlacements[1] * urdf_j1.inverse()
        self._joint: list[int] = []
        self._local: list[pin.SE3] = []  # capsule centre frame in its joint's frame
        self._geoms: list[coal.Capsule] = []
        for spec, cap in zip(specs, caps, strict=True):
            fid = model.getFrameId(spec.frame)
            frame = model.frames[fid]
            in_link = pin.SE3(_z_to(cap.axis), cap.center_m)
            placement = frame.placement * in_link
            if frame.parentJoint == 0:
                placement = base * placement
            geom = coal.Capsule(cap.radius_m, cap.length_m)
            gm.addGeometryObject(
                pin.GeometryObject(spec.name, frame.parentJoint, fid, placement, geom)
            )
            self._joint.append(frame.parentJoint)
            self._local.append(placement)
            self._geoms.append(geom)
        self._shaft = self.links.index("iges_shaft")
        shaft_cap = caps[self._shaft]
        self._shaft_len = shaft_cap.length_m
        self._shaft_r = shaft_cap.radius_m
        # Shaft start (the flange end) and axis in its joint's frame.
        sp = model.frames[model.getFrameId(specs[self._shaft].frame)].placement
        self._shaft_a = sp.act(shaft_cap.a_m)
        self._shaft_u = sp.rotation @ shaft_cap.axis
        self._shaft_rot = self._local[self._shaft].rotation.copy()

        # ---- obstacles
        self.scene = scene
        self._skin_grid: SdfGrid | None = None
        if not np.isfinite(table_raise_m):
            raise ValueError(f"table_raise_m must be finite, got {table_raise_m}")
        obstacles = [self._table(scene, float(table_raise_m))]
        if scene.skin is not None:
            obstacles += self._skin(scene)
        else:
            obstacles += self._body(scene)
        self.obstacles = obstacles
        for ob in obstacles:
            ob.index = gm.addGeometryObject(pin.GeometryObject(ob.name, 0, 0, ob.pose, ob.geometry))
        n_caps = len(self.links)
        for i in range(n_caps):
            for ob in obstacles:
                ob.pairs.append(len(gm.collisionPairs))
                gm.addCollisionPair(pin.CollisionPair(i, ob.index))
        self._table_pairs = [obstacles[0].pairs[i] for i in range(n_caps)]
        self._skin_pairs = (
            {p for ob in obstacles if ob.name == OBSTACLE_SKIN for p in ob.pairs}
            if scene.skin is not None
            else set()
        )
        self._pair_obstacle = {p: ob for ob in obstacles for p in ob.pairs}
        # One GeometryData per capsule, only that capsule's pairs active: coal's distances
        # and the per-capsule minimum are then computed in C++ (computeDistances returns
        # the closest active pair), which matters — reading a result costs more than coal's
        # distance of a far pair.
        self._gdata: list[pin.GeometryData] = []
        for i in range(n_caps):
            gd = pin.GeometryData(gm)
            for k, cp in enumerate(gm.collisionPairs):
                if cp.first != i:
                    gd.deactivateCollisionPair(k)
            for req in gd.distanceRequests:
                req.gjk_tolerance = GJK_TOLERANCE
            self._gdata.append(gd)
        self._draw = pin.GeometryData(gm)
        # Capsules fixed in the world whatever q: the base, and a capsule of joint 1 whose
        # segment lies on joint 1's axis (it turns about itself). Computed once.
        self._static = [i for i in range(n_caps) if self._joint[i] == 0 or self._on_own_axis(i, 1)]
        self._dynamic = [i for i in range(n_caps) if i not in self._static]
        self._dyn_set = set(self._dynamic)
        self._static_result: dict[int, tuple[float, int]] = {}
        q0 = pin.neutral(model)
        pin.forwardKinematics(model, self.data, q0)
        for i in self._static:
            self._static_result[i] = self._eval_link(i)
        self._rho = self._chain_radii()
        # Broad phase (see _candidates): each obstacle's bounding sphere and a point inside it.
        self._ob_centre = np.array([ob.centre for ob in obstacles])
        self._ob_radius = np.array([ob.radius for ob in obstacles])
        self._ob_inner = np.array([ob.inner for ob in obstacles])
        self._ob_index = np.array([ob.index for ob in obstacles])
        self._bp_joint = np.array([self._joint[i] for i in self._dynamic], dtype=np.int64)
        self._bp_joints = sorted(set(self._bp_joint.tolist()))
        self._bp_H = np.zeros((model.njoints, 4, 4))
        self._bp_ends = np.array(
            [[self._local[i].act(np.array([0.0, 0.0, s * 0.5 * caps[i].length_m])) for s in (-1, 1)]
             for i in self._dynamic]
        )  # fmt: skip
        self._bp_shaft = self._dynamic.index(self._shaft)
        self._bp_keep = np.zeros((len(self._dynamic), len(obstacles)), dtype=np.bool_)
        self._bp_last = np.ones_like(self._bp_keep)  # every pair active (as constructed)
        self._map = np.zeros((gm.ngeoms, gm.ngeoms), dtype=bool)

    # ------------------------------------------------------------------ obstacles
    def _table(self, scene: Scene, raise_m: float) -> _Obstacle:
        extents, T = table_box(scene)
        T[:3, 3] += raise_m * T[:3, 0]  # the box's x is the body's anterior (up)
        c = T[:3, 3].copy()
        half_diag = 0.5 * float(np.linalg.norm(extents))
        return _Obstacle(OBSTACLE_TABLE, "table", coal.Box(*extents), pin.SE3(T), c, half_diag, c)

    def _body(self, scene: Scene) -> list[_Obstacle]:
        t = scene.torso
        c = np.asarray(t.center_m, dtype=float)
        cyl = _Obstacle(
            OBSTACLE_BODY,
            "torso cylinder",
            coal.Cylinder(t.radius_m, t.length_m),
            pin.SE3(_z_to(t.axis), c),
            c,
            float(np.hypot(t.radius_m, t.half_length_m)),
            c,
        )
        self.body_pieces = body_pieces(scene)
        return [cyl, *(_convex_obstacle(OBSTACLE_BODY, p) for p in self.body_pieces)]

    def _skin(self, scene: Scene) -> list[_Obstacle]:
        from .anatomy.sdf import build_sdf_grid

        skin = scene.skin
        assert skin is not None  # for the type checker: called only with a skin
        V, F = skin.data.vertices, skin.data.faces
        grid = build_sdf_grid(V, F, margin_m=SKIN_GRID_MARGIN_M)
        self._skin_grid = grid
        self.skin_pieces = skin_slabs(V, F, scene.torso.axis, lambda p: grid.sample(p)[0])
        return [_convex_obstacle(OBSTACLE_SKIN, p) for p in self.skin_pieces]

    # ------------------------------------------------------------------- helpers
    def _on_own_axis(self, i: int, joint: int) -> bool:
        """Whether capsule i is on joint ``joint`` and its segment lies on that joint's axis."""
        if self._joint[i] != joint:
            return False
        jm = self.model.joints[joint]
        axis = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}.get(jm.shortname())
        if axis is None:
            return False
        M = self._local[i]
        cap = self._caps_local[i]
        ends = [M.act(np.array([0.0, 0.0, s * 0.5 * cap.length_m])) for s in (-1, 1)]
        off = [np.delete(e, axis) for e in ends]
        return all(float(np.linalg.norm(o)) < 1e-12 for o in off)

    def _set_shaft(self, port_m: np.ndarray | None) -> None:
        """Shorten the shaft's capsule to end PORT_EXCLUSION_M before the port (FK done)."""
        L = self._shaft_len
        s_end = L
        j = self._joint[self._shaft]
        if port_m is not None:
            M = self.data.oMi[j]
            a = M.act(self._shaft_a)
            u = M.rotation @ self._shaft_u
            d = np.asarray(port_m, dtype=float) - a
            s_port = float(d @ u)
            off_axis = float(np.linalg.norm(d - s_port * u))
            if off_axis <= PORT_AXIS_TOL_M:
                s_end = min(L, max(0.0, s_port - PORT_EXCLUSION_M))
        geom = self._geoms[self._shaft]
        if geom.halfLength != 0.5 * s_end:
            geom.halfLength = 0.5 * s_end
            geom.computeLocalAABB()
            centre = self._shaft_a + 0.5 * s_end * self._shaft_u
            self.geom_model.geometryObjects[self._shaft].placement = pin.SE3(
                self._shaft_rot, centre
            )
            if hasattr(self, "_bp_ends"):
                self._bp_ends[self._bp_shaft, 1] = self._shaft_a + s_end * self._shaft_u

    def _eval_link(self, i: int) -> tuple[float, int]:
        """(signed distance [m], pair index) of capsule i to the closest obstacle (FK done)."""
        gd = self._gdata[i]
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, gd)
        k = pin.computeDistances(self.geom_model, gd)
        d = gd.distanceResults[k].min_distance
        if d < 0.0 and k in self._skin_pairs:
            d = self._skin_depth(i, gd)
            t = self._table_pairs[i]
            # The table's pair may have been left out by the broad phase: compute it.
            dt = pin.computeDistance(self.geom_model, gd, t).min_distance
            if dt < d:
                return dt, t
            return d, -1 - i  # negative: the skin's grid (see _contact)
        return d, k

    def _axis_samples(self, i: int, gd: pin.GeometryData) -> np.ndarray:
        M = gd.oMg[i]
        h = self._geoms[i].halfLength
        n = max(2, int(np.ceil(2 * h / SKIN_AXIS_STEP_M)) + 1)
        s = np.linspace(-h, h, n)
        return M.translation + s[:, None] * M.rotation[:, 2]

    def _skin_depth(self, i: int, gd: pin.GeometryData) -> float:
        """Signed distance [m] of capsule i to the skin from the grid (conservative by ½ step)."""
        assert self._skin_grid is not None
        sd, _ = self._skin_grid.sample(self._axis_samples(i, gd))
        return float(sd.min()) - self._geoms[i].radius - 0.5 * SKIN_AXIS_STEP_M

    def _evaluate(
        self, q: np.ndarray, port_m: np.ndarray | None, which: list[int] | None = None
    ) -> list[tuple[float, int]]:
        """(distance [m], pair) of every capsule (or only those in ``which``: the others'
        entries are then (nan, 0))."""
        pin.forwardKinematics(self.model, self.data, q)
        self._set_shaft(port_m)
        self._candidates()
        out: list[tuple[float, int]] = [(float("nan"), 0)] * len(self.links)
        for i in self._static:
            out[i] = self._static_result[i]
        for i in self._dynamic if which is None else [i for i in which if i in self._dyn_set]:
            out[i] = self._eval_link(i)
        return out

    def _candidates(self) -> None:
        """Broad phase: activate, for each moving capsule, only the obstacles that can be
        its closest (FK and the shaft's length done).

        With s the capsule's segment, r its radius, and for an obstacle its bounding
        sphere (C, R) and an inner point x: d ≥ dist(s, C) − r − R (lower bound) and
        d ≤ dist(s, x) − r (x is in the obstacle, the ball of radius r round the closest
        point of s to x is in the capsule; for overlapping pieces −depth ≤ this too). An
        obstacle whose lower bound exceeds the capsule's smallest upper bound cannot be
        its closest. coal's distance of a far pair costs little, but there are ~200.
        """
        oMi = self.data.oMi
        for j in self._bp_joints:
            self._bp_H[j] = oMi[j].homogeneous
        keep = self._bp_keep
        _broad_phase(
            self._bp_H, self._bp_joint, self._bp_ends, self._ob_centre, self._ob_radius,
            self._ob_inner, keep,
        )  # fmt: skip
        if np.array_equal(keep, self._bp_last):
            return
        for n, i in enumerate(self._dynamic):
            row = keep[n]
            if not np.array_equal(row, self._bp_last[n]):
                self._map[:] = False
                self._map[i, self._ob_index[row]] = True
                self._gdata[i].setActiveCollisionPairs(self.geom_model, self._map, True)
        self._bp_last[:] = keep

    # ----------------------------------------------------------------------- API
    def per_link(self, q: np.ndarray, port_m: np.ndarray | None) -> np.ndarray:
        """(n_links,) signed distance [m] of each capsule to the closest obstacle.

        Args:
            q: pinocchio joint configuration (12,) [rad] (``Robot.joint_config(x)``).
            port_m: the port (3,) [m], world; None before the tool has entered (the reach):
                then the whole shaft counts.
        """
        return np.array([d for d, _ in self._evaluate(q, port_m)])

    def closest(self, q: np.ndarray, port_m: np.ndarray | None) -> Contact:
        """The closest (or deepest) robot–obstacle pair at configuration q [rad]."""
        res = self._evaluate(q, port_m)
        i = int(np.argmin([d for d, _ in res]))
        d, k = res[i]
        # A static capsule's GeometryData still holds its evaluation at construction.
        return self._contact(i, d, k)

    def contacts(self, q: np.ndarray, port_m: np.ndarray | None) -> list[Contact]:
        """The closest pair of every capsule (in :attr:`links` order) at q [rad]."""
        res = self._evaluate(q, port_m)
        return [self._contact(i, d, k) for i, (d, k) in enumerate(res)]

    def _contact(self, i: int, d: float, k: int) -> Contact:
        gd = self._gdata[i]
        if k < 0:  # depth from the skin's grid: deepest axis point, pushed out by the radius
            assert self._skin_grid is not None
            P = self._axis_samples(i, gd)
            sd, g = self._skin_grid.sample(P)
            j = int(np.argmin(sd))
            robot_pt = P[j] - self._geoms[i].radius * g[j]
            obstacle_pt = P[j] - sd[j] * g[j]
            piece = "skin (distance grid)"
            return Contact(
                float(d), self.links[i], self.labels[i], OBSTACLE_SKIN, robot_pt, obstacle_pt, piece
            )
        r = gd.distanceResults[k]
        ob = self._pair_obstacle[k]
        return Contact(
            float(d),
            self.links[i],
            self.labels[i],
            ob.name,
            np.array(r.getNearestPoint1()),
            np.array(r.getNearestPoint2()),
            ob.part,
        )

    def capsules_world(
        self, q: np.ndarray, port_m: np.ndarray | None
    ) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
        """(label, a (3,), b (3,), radius) [m] of every capsule in the world, for drawing."""
        pin.forwardKinematics(self.model, self.data, q)
        self._set_shaft(port_m)
        pin.updateGeometryPlacements(self.model, self.data, self.geom_model, self._draw)
        out = []
        for i in range(len(self.links)):
            M = self._draw.oMg[i]
            h = self._geoms[i].halfLength
            z = M.rotation[:, 2]
            out.append(
                (
                    self.labels[i],
                    M.translation - h * z,
                    M.translation + h * z,
                    float(self._geoms[i].radius),
                )
            )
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
            if i == self._shaft:
                c_loc = self._shaft_a + 0.5 * self._shaft_len * self._shaft_u
                ext = 0.5 * self._shaft_len + self._shaft_r
            else:
                c_loc = self._local[i].translation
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
            M = self._local[i]
            h, r = self._caps_local[i].length_m * 0.5, self._caps_local[i].radius_m
            ends = [M.act(np.array([0.0, 0.0, s * h])) for s in (-1.0, 1.0)]
            rho[:, i] = self._chain_radius(J, ends, r)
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
        dt_s: float,
        every: int = 10,
        refine_below_m: float = 0.0,
        tolerance_m: float = 0.005,
        rel_tolerance: float = 0.1,
    ) -> SweepResult:
        """Clearance of every link along a trajectory, checked every ``every`` steps.

        The clearance is evaluated at every ``every``-th step (and the last, and either side
        of the reach's end); between two evaluated steps t_c < t the swept bound
        d_i(t) ≥ d_i(t_c) − Σ_{s=t_c}^{t−1} V_i(s)·dt (V_i = :meth:`link_speed_bounds_any_q`
        of the step's joint velocity, valid at every configuration; likewise backwards from
        the next evaluated step) bounds each link's distance. Each link is then evaluated at
        every step where that bound is below ``max(refine_below_m, min_i − tol_i)`` (min_i
        its smallest evaluated distance, tol_i = ``tolerance_m + rel_tolerance·max(min_i,
        0)``: a far link's minimum matters less), until there is none: so no step's
        distance is below ``refine_below_m`` (the safety margin) unseen, and each link's
        minimum is that of evaluating every step, to tol_i.

        Args:
            qs: (n, 12) joint configurations [rad], one per step, dt_s apart.
            port_m: the port (3,) [m]; used from step ``n_free`` on (before it, the reach:
                the whole shaft counts).
            n_free: number of leading steps without the port (the reach).
        """
        qs = np.asarray(qs, dtype=float)
        n = len(qs)
        n_l = len(self.links)
        D = np.full((n, n_l), np.nan)

        def ev(t: int, which: list[int] | None = None) -> None:
            res = self._evaluate(qs[t], None if t < n_free else port_m, which)
            for i, (d, _) in enumerate(res):
                if not np.isnan(d):
                    D[t, i] = d

        # A window never spans the step the port comes in (the shaft's capsule changes there).
        edge = {n_free - 1, n_free} if 0 < n_free < n else set()
        checks = sorted(set(range(0, n, max(1, every))) | {n - 1} | edge)
        for t in checks:
            ev(t)
        # Each step's (t → t+1) bound on how much each link's distance can fall: V·dt;
        # C[t] = Σ_{s<t} V_s.
        qd = np.diff(qs[:, :N_ARM], axis=0) / dt_s
        V = self.link_speed_bounds_any_q(qd) * dt_s
        C = np.vstack([np.zeros((1, n_l)), np.cumsum(V, axis=0)])
        # Evaluate, per link, every step whose swept bound is below the threshold; the
        # bound only rises as steps are added, the threshold only falls: repeat until none.
        while True:
            lb = _swept_bound(D, C)
            mins = np.nanmin(D, axis=0)
            tol = tolerance_m + rel_tolerance * np.maximum(mins, 0.0)
            thr = np.maximum(refine_below_m, mins - tol)
            low = np.isnan(D) & (lb < thr)
            rows = np.flatnonzero(np.any(low, axis=1))
            if not len(rows):
                break
            for row in rows:
                ev(int(row), np.flatnonzero(low[row]).tolist())
        lower = np.min(_swept_bound(D, C), axis=1)
        evaluated = ~np.all(np.isnan(D), axis=1)
        step = np.nanargmin(D, axis=0)
        return SweepResult(np.nanmin(D, axis=0), step, evaluated, lower)
