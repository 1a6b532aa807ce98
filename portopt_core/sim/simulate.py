"""Simulate the surgical task from one port with the 3-level HQP, and score it.

Levels (highest first), every control step: (1) RCM, two rows perpendicular to the current
local tool axis, ṽ = Nᵀ(v_port − k_rcm·e⊥); (2) the tip's 6-D twist, ṽ_P = [v_ref +
k_pos·(p_ref − p); ω_ref + k_ori·log(R_ref Rᵀ)]; (3) obstacles, per organ the nearest of the
34 tool points and v_rep of Eq. (4), with the IGES posture term during insertion.
``ControllerConfig.implementation``: "fast" (default; pinocchio, then one compiled
:func:`.step_kernel.step` a step, ~28 µs) or "reference" (numpy over :mod:`.hqp`, ~500 µs);
a full search agrees to 1.6e-10 (docs/performance.md). The levels in full:
docs/method.md, ``sim/simulate.py`` (and "Controller").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pinocchio as pin

from ..clearance.check import Clearance, check_clearance, link_margins
from ..clearance.collision import CollisionModel
from ..errors import SolverError
from ..robot.model import LIMIT_MARGIN_RAD, N_ARM, N_DOF, Robot
from ..robot.motor_map import TendonCouplingMap
from . import daqp_c
from . import step_kernel as sk
from .avoidance_kernel import AvoidanceKernel
from .hqp import HQPSolver, Level
from .organ_check import OrganCheck, check_organs, mesh_boxes
from .organ_fields import nearest_and_field, organ_fields
from .reach import (
    CLEARANCE_SEEDS,
    READY_POSTURES,
    ReachResult,
    _perp_basis,
    solve_reach,
    solve_reach_from,
)
from .reach_replay import reach_replay
from .scores import Aggregates, aggregate, multitask_dexterity, step_cost
from .task_plan import PortGeometry, TaskPlan, build_plan, port_geometry

if TYPE_CHECKING:
    from ..case.scene import Scene

#: Rotation axis (0 x, 1 y, 2 z) of pinocchio's single-axis revolute joints.
_AXIS = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}

#: Other arm postures simulated, at most, for a port whose arm comes too close
#: (:meth:`Simulator.run`): each is a whole simulation.
MAX_POSTURE_RETRIES = 3

#: IGES state indices pulled to straight during insertion: elbow 1, elbow 2, wrist.
POSTURE_INDICES = np.array([N_ARM + 1, N_ARM + 2, N_ARM + 3])


#: The dampers aim this far beyond the margin [m]: one control step's linearisation
#: error (the capsule turns as it moves) must not take a link across the margin itself.
AVOIDANCE_BUFFER_M = 0.002
#: Fastest escape [m/s] a damper asks of a capsule already inside its margin (a deeper
#: one would ask k_pos × its depth, and tear the tool out of the port).
AVOIDANCE_ESCAPE_MPS = 0.05


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and tolerances of a simulation (fixed for a whole search, recorded in its output).

    Each field's meaning and unit is in its comment; ``implementation`` "fast" and
    "reference" compute the same controller (tests compare them).
    """

    #: Λ's diagonal for arm joints / IGES motors (dimensionless).
    damping_arm: float = 0.02
    damping_iges: float = 0.02
    #: RCM drift feedback [1/s].
    k_rcm: float = 10.0
    #: Tip pose feedback, position and orientation [1/s].
    k_pos: float = 10.0
    k_ori: float = 10.0
    #: IGES straightening gain [1/s] and its weight in the last level.
    k_posture: float = 5.0
    w_posture: float = 1.0
    #: Repulsive field constants, k1 [m/s] and k2 [-] (paper: 20, 5); δ is each organ's radius.
    k1: float = 20.0
    k2: float = 5.0
    #: RCM error beyond which the port is infeasible [m].
    rcm_tol_m: float = 0.005
    #: Reach accuracy required [m], [deg].
    reach_tol_m: float = 0.001
    reach_axis_tol_deg: float = 1.0
    #: Durations of the replayed home → ready → port motion [s] (not scored).
    home_s: float = 1.0
    ready_s: float = 1.5
    #: QP solver of the reference path: "daqp" or "proxsuite" (persistent, warm-started)
    #: through :mod:`.hqp`, or "qpsolvers-proxqp" (every level through
    #: ``qpsolvers.solve_qp(..., solver="proxqp")``: the naive baseline of the benchmarks).
    qp_backend: str = "daqp"
    #: "fast" (compiled step arithmetic in :mod:`.step_kernel`, daqp called directly) or
    #: "reference" (readable numpy, solver chosen by ``qp_backend``).
    implementation: str = "fast"
    #: Check the whole robot against the table and the body over the replayed reach and
    #: every tracked phase (:mod:`portopt_core.clearance.check`); a robot closer than the
    #: scene's ``safety.clearance_m`` makes the port infeasible.
    clearance: bool = True
    #: The sweep checks every this-many steps, with the swept-capsule bound in between
    #: (:meth:`.CollisionModel.sweep`).
    clearance_every: int = 20
    #: The replayed reach's approach round the torso, standoff [m] and step [deg]
    #: (:func:`.reach_replay.reach_replay`).
    approach_standoff_m: float = 0.15
    approach_step_deg: float = 30.0
    #: Moves the operating table along the body's anterior direction [m] (what-if and test
    #: cases: a table raised into the arm's path); 0 in use.
    table_raise_m: float = 0.0
    #: Check the tool inside the body against every organ but the tumour's host over the
    #: tracked phases (:mod:`.organ_check`); crossing one deeper than the scene's
    #: ``safety.organ_tolerance_m`` makes the port infeasible (a displaceable organ: a warning).
    organ_check: bool = True
    #: Avoidance rows (issue 20): a velocity damper per moving arm capsule closer than the
    #: scene's influence distance d_i to the table or the body, at every level beside the
    #: joint limits: ṅ·v ≥ −k_pos (d − d_s) (ξ = k_pos (d_i − d_s)); d_s the clearance
    #: margin (the shaft: contact). Built in the reference path only so far (coal's
    #: distances); not written to outputs while off.
    avoidance: bool = False

    def damping(self) -> np.ndarray:
        return np.concatenate(
            [np.full(N_ARM, self.damping_arm), np.full(N_DOF - N_ARM, self.damping_iges)]
        )

    def to_dict(self) -> dict[str, float]:
        """The fields as recorded in outputs (``avoidance`` only when on: the documents
        and case keys of runs without it stay what they were)."""
        doc = asdict(self)
        if not self.avoidance:
            del doc["avoidance"]
        return doc


class AvoidanceRows(NamedTuple):
    """The avoidance dampers of one control step: A q̇ ≥ b (A (m×12) [m/rad or m/s per
    unit of x's rate], b (m,) [m/s]); ``capsules`` the CollisionModel link index of each
    row; ``binding`` the closest capsule and its obstacle in words ("" with no row)."""

    A: np.ndarray
    b: np.ndarray
    capsules: tuple[int, ...]
    binding: str


@dataclass
class Trajectory:
    """Per-step record of a run (reach steps first; their scores are NaN: not scored).

    Arrays have one row per step: x (state [rad]), q (joint angles [rad]), tip, tip_ref,
    rcm_point [m], rcm_error [m], c, dex, s, nearest (n_org, 3) tool points [m] and
    v_rep (n_org, 3) [m/s]. With the clearance check: clearance (n,) the robot's signed
    distance to the table and body at every step [m] (exact, every link), closest
    (n, 2, 3) its closest pair [robot point, obstacle point] [m] and closest_link (n,)
    the link's label. With avoidance: avoidance_rows (n,) the rows binding at each step (0
    over the replayed reach, which the controller does not drive).
    """

    dt_s: float
    phases: list[tuple[str, int, int]]
    x: np.ndarray
    q: np.ndarray
    tip: np.ndarray
    tip_ref: np.ndarray
    rcm_point: np.ndarray
    rcm_error: np.ndarray
    c: np.ndarray
    dex: np.ndarray
    s: np.ndarray
    nearest: np.ndarray
    v_rep: np.ndarray
    clearance: np.ndarray | None = None
    closest: np.ndarray | None = None
    closest_link: list[str] | None = None
    avoidance_rows: np.ndarray | None = None


@dataclass
class PortRun:
    """Result of simulating one port.

    Attributes:
        geometry: where the port is; feasible / reason: whether the task succeeded and why not.
        metrics: the six aggregates (None when the arm could not reach the port).
        rcm_max_m, tip_max_m, tip_cut_max_m: worst RCM / tip errors, tracked phases [m];
            rcm_reach_m: RCM error right after the reach (tip-to-port distance) [m].
        steps: control steps simulated; qp_fallbacks / qp_failures: levels that fell back / failed.
        clearance, organs: the robot's clearance, the tool's approach to each organ (None: not
            checked or not tracked); warnings: what the surgeon must know of a feasible port.
        postures_tried: arm postures simulated (> 1: the first one's arm came too close).
        avoidance_steps: tracked steps at which an avoidance row bound (steered the arm;
            0 without avoidance).
    """

    geometry: PortGeometry
    feasible: bool
    reason: str
    metrics: Aggregates | None
    rcm_max_m: float
    tip_max_m: float
    tip_cut_max_m: float
    rcm_reach_m: float
    steps: int
    qp_fallbacks: int = 0
    qp_failures: int = 0
    reach: ReachResult | None = None
    trajectory: Trajectory | None = field(default=None, repr=False)
    clearance: Clearance | None = None
    postures_tried: int = 1
    organs: OrganCheck | None = None
    warnings: list[str] = field(default_factory=list)
    avoidance_steps: int = 0


@dataclass
class _Series:
    """Per-step arrays of one tracked run (N steps; the state arrays have N + 1 rows);
    tool (N, 6, 3) the tool's centre line [m] and seg (N,) its segment at the port; rows
    (N,) the avoidance rows binding at each step."""

    c: np.ndarray
    dex: np.ndarray
    s: np.ndarray
    rcm_err: np.ndarray
    on_shaft: np.ndarray
    tip_err: np.ndarray
    xs: np.ndarray
    tips: np.ndarray
    rcm_pts: np.ndarray
    nearest: np.ndarray
    vreps: np.ndarray
    fallbacks: int
    failures: int
    first_fail: str
    tool: np.ndarray
    seg: np.ndarray
    #: Avoidance rows binding at each step (0 without avoidance).
    rows: np.ndarray | None = None


def obstacle_level(
    J_obs: np.ndarray, v_full: np.ndarray, extra: tuple | None
) -> Callable[[np.ndarray], Level]:
    """The obstacle level as a function of the level-2 solution q̇₂.

    Each organ's v_rep (rows of v_full [m/s]) keeps only its part perpendicular to its
    nearest point's motion J_obs q̇₂ (when that point moves faster than 1e-9 m/s).
    """
    n_org = len(v_full)

    def build(qdot2: np.ndarray) -> Level:
        v3 = np.empty(3 * n_org)
        for k in range(n_org):
            vel = J_obs[3 * k : 3 * k + 3] @ qdot2
            nv = np.linalg.norm(vel)
            vk = v_full[k]
            if nv > 1e-9:  # keep only the part perpendicular to the motion
                d = vel / nv
                vk = vk - (vk @ d) * d
            v3[3 * k : 3 * k + 3] = vk
        return Level(J_obs, v3, extra)

    return build


def closest_on_polyline(verts: np.ndarray, p: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(segment index, closest point, segment unit direction) of polyline verts to point p."""
    a = verts[:-1]
    ab = verts[1:] - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(L2, 1e-18), 0.0, 1.0)
    c = a + ab * t[:, None]
    d = np.einsum("ij,ij->i", c - p, c - p)
    k = int(np.argmin(d))
    return k, c[k], ab[k] / np.sqrt(max(L2[k], 1e-18))


class Simulator:
    """Runs ports of one scene; keeps its Robot and warm-started solver between runs.

    Not thread-safe (one pinocchio Data): one per worker process.
    """

    def __init__(self, scene: Scene, config: ControllerConfig | None = None) -> None:
        self.scene = scene
        self.config = config or ControllerConfig()
        self.robot = Robot(base_transform=scene.robot.base_transform())
        self.solver = HQPSolver(self.config.damping(), backend=self.config.qp_backend)
        # Per organ: a sphere's centre and radius, or a mesh's distance grid (built once per
        # case, from the disk cache when another process built it already).
        self.fields = organ_fields(scene)
        self._organ_c = self.fields.center
        self._organ_r = self.fields.delta
        self._kconst: dict[str, np.ndarray] | None = None
        self._organ_boxes = mesh_boxes(scene)
        self._cm: CollisionModel | None = None
        if self.config.implementation not in ("fast", "reference"):
            raise ValueError(
                f"implementation must be 'fast' or 'reference', got {self.config.implementation!r}"
            )
        self._avoid: AvoidanceKernel | None = None

    # ------------------------------------------------------------------ run
    def run(self, z_m: float, alpha_deg: float, record: bool = False) -> PortRun:
        """Simulate the whole task from port (z [m], α [deg]) and score it."""
        cfg = self.config
        robot = self.robot
        geom = port_geometry(self.scene, z_m, alpha_deg)
        if geom.off_skin:
            nan = float("nan")
            return PortRun(geom, False, geom.off_skin, None, nan, nan, nan, nan, 0)
        reach = solve_reach(robot, geom.position_m, geom.direction)
        reach_ok = (
            reach.position_error_m <= cfg.reach_tol_m
            and np.rad2deg(reach.axis_error_rad) <= cfg.reach_axis_tol_deg
        )
        if not reach_ok:
            reason = (
                f"reach: the arm cannot bring the tool to the port (tip "
                f"{reach.position_error_m * 1e3:.1f} mm from it, axis "
                f"{np.rad2deg(reach.axis_error_rad):.1f} deg off; limits "
                f"{cfg.reach_tol_m * 1e3:g} mm, {cfg.reach_axis_tol_deg:g} deg)"
            )
            traj = self._reach_only_trajectory(reach, geom) if record else None
            return PortRun(
                geom,
                False,
                reason,
                None,
                float("nan"),
                float("nan"),
                float("nan"),
                reach.position_error_m,
                0,
                reach=reach,
                trajectory=traj,
            )

        first = self._tracked(geom, reach, record)
        clr = first.clearance
        if clr is None or not clr.violated or not clr.arm_bound:
            return first
        # The arm (not the tool, whose pose the port fixes) comes too close: the other IK
        # seeds' distinct postures (the clearance seeds first) that clear the table and
        # body at the port itself (one evaluation each) are simulated, at most
        # MAX_POSTURE_RETRIES of them; the first clear run is the port's.
        cm = self.collision
        margins = link_margins(cm, self.scene.safety.clearance_m)
        picked: list[ReachResult] = []
        for seed in self._retry_seeds(reach.seed):
            if len(picked) == MAX_POSTURE_RETRIES:
                break  # the later seeds would not be simulated: not solved either
            alt = solve_reach_from(robot, geom.position_m, geom.direction, seed)
            if not alt.converged or any(
                np.allclose(alt.x, x, atol=1e-3) for x in (reach.x, *(p.x for p in picked))
            ):
                continue
            if np.min(cm.per_link(alt.x, geom.position_m) - margins) >= 0.0:
                picked.append(alt)
        tried = [reach.x]
        other: list[str] = []  # why a posture that clears was still not feasible
        for alt in picked:
            tried.append(alt.x)
            run = self._tracked(geom, alt, record)
            if run.feasible:
                run.postures_tried = len(tried)
                return run
            if run.clearance is None or not run.clearance.violated:
                other.append(run.reason)
        first.postures_tried = len(tried)
        if len(tried) > 1 and not other:
            first.reason += f"; {len(tried) - 1} other arm postures tried, none clears"
        elif other:
            first.reason += (
                f"; {len(tried) - 1} other arm postures tried, none is feasible "
                f"({len(other)} clear{'s' if len(other) == 1 else ''} but: {other[0]})"
            )
        return first

    def _tracked(self, geom: PortGeometry, reach: ReachResult, record: bool) -> PortRun:
        self.robot.update(reach.x)
        plan = build_plan(self.scene, geom, self.robot.tip_pose().rotation.copy())
        return self._track(geom, plan, reach, record)

    @staticmethod
    def _retry_seeds(used: np.ndarray) -> list[np.ndarray]:
        return [s for s in (*CLEARANCE_SEEDS, *READY_POSTURES) if not np.array_equal(s, used)]

    @property
    def collision(self) -> CollisionModel:
        """The robot's and the scene's collision model (built on first use, ~0.5–3 s)."""
        if self._cm is None:
            self._cm = CollisionModel(self.robot, self.scene, self.config.table_raise_m)
        return self._cm

    @property
    def avoidance_kernel(self) -> AvoidanceKernel:
        """The fast path's compiled avoidance rows (built on first use with the collision
        model and its body or skin grid)."""
        if self._avoid is None:
            safety = self.scene.safety
            self._avoid = AvoidanceKernel(
                self.collision, safety.clearance_m, safety.influence_distance_m,
                self.config.k_pos, AVOIDANCE_BUFFER_M, AVOIDANCE_ESCAPE_MPS,
            )  # fmt: skip
        return self._avoid

    # ------------------------------------------------------------- helpers
    def _reach_path(self, reach: ReachResult, geom: PortGeometry) -> np.ndarray:
        """Replay of the (unscored) reach, reach.x excluded: home → the safe ready posture
        → round the torso → in along the axis
        (:func:`.reach_replay.reach_replay`)."""
        cfg, dt = self.config, self.scene.task.dt_s
        return reach_replay(
            self.robot, self.scene, geom, reach.x,
            max(1, int(round(cfg.home_s / dt))), max(1, int(round(cfg.ready_s / dt))),
            cfg.approach_standoff_m, cfg.approach_step_deg, dt,
        )  # fmt: skip

    def _reach_only_trajectory(self, reach: ReachResult, geom: PortGeometry) -> Trajectory:
        xs = np.vstack([self._reach_path(reach, geom), reach.x])
        traj = self._kinematic_trajectory(xs, [("reach", 0, len(xs))])
        if self.config.clearance:
            self._record_clearance(traj, None, len(xs))
        return traj

    def _record_clearance(self, traj: Trajectory, port: np.ndarray | None, n_free: int) -> None:
        """Exact clearance and closest pair at every step of a recorded trajectory."""
        cm = self.collision
        n = len(traj.x)
        traj.clearance = np.empty(n)
        traj.closest = np.empty((n, 2, 3))
        traj.closest_link = []
        for i, x in enumerate(traj.x):
            c = cm.closest(x, None if i < n_free else port)
            traj.clearance[i] = c.distance_m
            traj.closest[i, 0], traj.closest[i, 1] = c.robot_point_m, c.obstacle_point_m
            traj.closest_link.append(c.label)

    def _kinematic_trajectory(self, xs: np.ndarray, phases) -> Trajectory:
        robot = self.robot
        n = len(xs)
        n_org = len(self._organ_c)
        q = np.empty((n, N_DOF))
        tip = np.empty((n, 3))
        for i, x in enumerate(xs):
            robot.update(x)
            q[i] = robot.q
            tip[i] = robot.tip_pose().translation
        nan = np.full(n, np.nan)
        return Trajectory(
            self.scene.task.dt_s,
            phases,
            xs.copy(),
            q,
            tip,
            tip.copy(),
            np.full((n, 3), np.nan),
            nan.copy(),
            nan.copy(),
            nan.copy(),
            nan.copy(),
            np.full((n, n_org, 3), np.nan),
            np.full((n, n_org, 3), np.nan),
        )

    def _track_reference(self, plan: TaskPlan, reach: ReachResult) -> _Series:
        """The readable numpy/hqp.py path (solver from ``qp_backend``)."""
        cfg = self.config
        robot = self.robot
        solver = self.solver
        dt = plan.dt_s
        N = plan.n_steps
        n_org = len(self._organ_c)
        port = plan.rcm_m
        c = np.empty(N)
        dex = np.empty(N)
        s = np.empty(N)
        rcm_err = np.empty(N)
        on_shaft = np.zeros(N, dtype=bool)
        tip_err = np.empty(N)
        xs = np.empty((N + 1, N_DOF))
        tips = np.empty((N + 1, 3))
        rcm_pts = np.empty((N + 1, 3))
        nearest = np.empty((N + 1, n_org, 3))
        vreps = np.empty((N + 1, n_org, 3))
        tool = np.empty((N, 6, 3))
        segs = np.empty(N, dtype=np.int64)
        fallbacks = failures = 0
        first_fail = ""
        x = reach.x.copy()
        n_rows = np.zeros(N, dtype=np.int64)
        J_post = np.zeros((len(POSTURE_INDICES), N_DOF))
        J_post[np.arange(len(POSTURE_INDICES)), POSTURE_INDICES] = 1.0

        for t in range(N):
            robot.update(x)
            M = robot.tip_pose()
            p, R = M.translation, M.rotation
            J_tip = robot.tip_jacobian()
            v_p = np.concatenate(
                [
                    plan.v_ref[t] + cfg.k_pos * (plan.p_ref[t] - p),
                    plan.w_ref[t] + cfg.k_ori * pin.log3(plan.R_ref[t] @ R.T),
                ]
            )
            # Level 1: RCM rows perpendicular to the local tool axis at the port.
            verts, owners = robot.tool_polyline()
            seg, p_star, u = closest_on_polyline(verts, port)
            tool[t], segs[t] = verts, seg
            e = p_star - port
            e_perp = e - (e @ u) * u
            Nb = _perp_basis(u)
            J_rcm = Nb.T @ robot.point_jacobian(owners[seg], p_star)
            v_rcm = Nb.T @ (plan.rcm_velocity[t] - cfg.k_rcm * e_perp)
            # Level 3 ingredients: per organ, the nearest tool point and its field.
            P = robot.point_positions()
            J_obs = np.empty((3 * n_org, N_DOF))
            v_full = np.empty((n_org, 3))
            idx = np.empty(n_org, dtype=int)
            for k in range(n_org):
                i, v_full[k] = nearest_and_field(self.fields, k, P, cfg.k1, cfg.k2)
                idx[k] = i
                J_obs[3 * k : 3 * k + 3] = robot.point_jacobian(robot.points[i].joint_id, P[i])
            extra = None
            if plan.phase[t] == 1:
                extra = (J_post, -cfg.k_posture * x[POSTURE_INDICES], cfg.w_posture)

            lb, ub = robot.qp_box(dt)
            av = self.avoidance_rows(port) if cfg.avoidance else None
            binding = av.binding if av is not None else ""
            res = solver.solve(
                [Level(J_rcm, v_rcm), Level(J_tip, v_p), obstacle_level(J_obs, v_full, extra)],
                lb,
                ub,
                None if av is None else (av.A, av.b),
            )
            if res.fallbacks:
                fallbacks += len(res.fallbacks)
            if res.failed:
                failures += len(res.failed)
                if not first_fail and min(res.failed) <= 2:
                    first_fail = f"QP level {min(res.failed)} failed at step {t}"
                    if binding:
                        first_fail += f" (avoidance rows active: {binding})"
            qdot = res.qdot
            if av is not None and len(av.b):
                n_rows[t] = int(sk.binding_rows(av.A, av.b, len(av.b), qdot))
            c[t] = step_cost(v_rcm, J_rcm, v_p, J_tip, qdot)
            dex[t] = multitask_dexterity(J_rcm, J_tip, robot.limit_penalty())
            s[t] = float(np.sum(np.linalg.norm(v_full, axis=1)))
            rcm_err[t] = float(np.linalg.norm(e))
            on_shaft[t] = seg == 0
            tip_err[t] = float(np.linalg.norm(plan.p_ref[t] - p))
            xs[t] = x
            tips[t] = p
            rcm_pts[t] = p_star
            nearest[t] = P[idx]
            vreps[t] = v_full
            x = x + qdot * dt

        robot.update(x)
        xs[N] = x
        return _Series(
            c, dex, s, rcm_err, on_shaft, tip_err, xs, tips, rcm_pts, nearest, vreps,
            fallbacks, failures, first_fail, tool, segs, n_rows,
        )  # fmt: skip

    def avoidance_rows(self, port: np.ndarray) -> AvoidanceRows:
        """The velocity dampers at the robot's current state (``robot.update`` done): one
        row of A q̇ ≥ b per moving capsule closer than d_i (:class:`AvoidanceRows`).

        Row: nᵀ J_p q̇ ≥ −k_pos (d − d_s), n the unit normal from the obstacle's closest
        point to the capsule's (the escape direction when they overlap), J_p the capsule
        point's Jacobian (so ḋ = nᵀ J_p q̇); d_s = ``safety.clearance_m`` for the arm
        and the motor pack, 0 for the shaft (by contact); d_i − d_s the same band for both.
        """
        cfg, robot, cm = self.config, self.robot, self.collision
        safety = self.scene.safety
        band = safety.influence_distance_m - safety.clearance_m
        A, b, caps = [], [], []
        closest, words = np.inf, ""
        for i, c in enumerate(cm.contacts(robot.q, port)):
            if not cm.moving[i]:
                continue
            d_s = 0.0 if c.link == "iges_shaft" else safety.clearance_m
            d = c.distance_m
            if d >= d_s + band:
                continue
            d_s += AVOIDANCE_BUFFER_M
            v = c.robot_point_m - c.obstacle_point_m
            norm = float(np.linalg.norm(v))
            if norm < 1e-12:
                continue  # touching exactly: no direction (the next step's has one)
            n = v / norm if d > 0.0 else -v / norm
            row = n @ robot.point_jacobian(cm.joints[i], c.robot_point_m)
            if c.link == "iges_shaft":
                row = row + self._shaft_end_term(cm, i, c, n, port)
            A.append(row)
            b.append(min(-cfg.k_pos * (d - d_s), AVOIDANCE_ESCAPE_MPS))
            caps.append(i)
            if d - d_s < closest:
                closest = d - d_s
                words = f"{c.label} {d * 100:.1f} cm from the {c.obstacle}"
        if not A:
            return AvoidanceRows(np.zeros((0, N_DOF)), np.zeros(0), (), "")
        return AvoidanceRows(np.array(A), np.array(b), tuple(caps), words)

    def _shaft_end_term(self, cm: CollisionModel, i: int, c, n: np.ndarray, port) -> np.ndarray:
        """The shaft's capsule ends PORT_EXCLUSION_M before the port along the axis u, not
        at a point of the tool: when the closest point is that end, it also slides along
        u at ṡ_end = d/dt((port − a)·u) = (port − a)ᵀ(J_{a+u} − J_a) q̇ − uᵀJ_a q̇ (a the
        flange end, u̇ = ω × u from two rigid points); ḋ gains (n·u) ṡ_end. 0 elsewhere."""
        robot = self.robot
        _, a, b, r = cm.capsules_world(robot.q, port)[i]
        L = float(np.linalg.norm(b - a))
        if L < 1e-9 or cm.shaft_length_m - 1e-9 < L:  # no shaft left, or its whole length
            return np.zeros(N_DOF)
        u = (b - a) / L
        axis_pt = c.robot_point_m + r * n
        if (axis_pt - a) @ u < L - 1e-6:
            return np.zeros(N_DOF)
        J_a = robot.point_jacobian(cm.joints[i], a)
        J_au = robot.point_jacobian(cm.joints[i], a + u)
        s_end = (port - a) @ (J_au - J_a) - u @ J_a
        return (n @ u) * s_end

    def _track_fast(self, plan: TaskPlan, reach: ReachResult) -> _Series:
        """The compiled path: pinocchio kinematics, then one compiled call per step
        (:func:`.step_kernel.step`: the arithmetic and daqp's C solver)."""
        k = self._kernel_constants()
        robot = self.robot
        model, data = robot.model, robot.data
        mm = robot.motor_map
        dt = plan.dt_s
        N = plan.n_steps
        n_org = len(self._organ_c)
        lay = sk.record_layout(n_org)
        rec = np.zeros((N, int(lay["width"])))
        fld = self.fields
        tendon = type(mm) is TendonCouplingMap
        gains = k["gains"].copy()
        gains[7] = dt
        K = sk.pack_constants(
            k["shaft_off"], k["tip_off"], k["tip_rot"], k["lim"], gains, k["damp2"],
            k["placements"], plan.rcm_m, [mm.epsilon, mm.kappa] if tendon else [],
            fld.fade_params, self._organ_c, self._organ_r, fld.fade,
        )  # fmt: skip
        KI = sk.pack_ints(n_org, tendon, k["axes"], fld.kind)
        steps = sk.pack_plan(
            plan.p_ref, plan.R_ref, plan.v_ref, plan.w_ref, plan.rcm_velocity, plan.phase == 1
        )
        F, v = sk.step_workspace(n_org)
        x, q, Lu = v["x"], v["q"], v["Lu"]
        x[:] = reach.x
        if tendon:
            sk.tendon_map(x, mm.epsilon, mm.kappa, q, Lu)
        # pinocchio's own arrays, read in place by the kernel: computeJointJacobians writes
        # into them (fetching data.J and the placement each step cost ~2.5 µs).
        J, R7, p7 = data.J, data.oMi[7].rotation, data.oMi[7].translation
        grid_meta, grid_data = fld.grid_meta, fld.grid_data
        jacobians, kernel = pin.computeJointJacobians, sk.step
        fallbacks = failures = 0
        first_fail = ""
        port = plan.rcm_m
        avoid = self.avoidance_kernel if self.config.avoidance else None
        A_av, b_av = (np.zeros((0, N_DOF)), np.zeros(0)) if avoid is None else (avoid.A, avoid.b)
        S = sk.rows_scratch(len(b_av))
        m_av = 0
        n_rows = np.zeros(N, dtype=np.int64)
        for t in range(N):
            if not tendon:
                q[:] = robot.joint_config(x)
                Lu[:] = mm.jacobian(x[N_ARM:])
            jacobians(model, data, q)
            if avoid is not None:
                m_av = avoid(q, J, Lu, port)
            status = kernel(
                F, K, KI, steps, rec, J, R7, p7, grid_meta, grid_data, A_av, b_av, m_av, S
            )
            if m_av:
                n_rows[t] = S[-1]  # the rows q̇* binds (the kernel counts them)
            if status:
                if status & sk.NOT_FINITE:
                    raise SolverError("HQP produced a non-finite velocity")
                # A level every solver failed: counted; levels 1–2 make the port infeasible.
                for level, bit in ((1, sk.FAIL_L1), (2, sk.FAIL_L2), (3, sk.FAIL_L3)):
                    if status & bit:
                        fallbacks += 1
                        failures += 1
                        if level <= 2 and not first_fail:
                            first_fail = f"QP level {level} failed at step {t}"
                            if m_av and avoid is not None:
                                first_fail += f" (avoidance rows active: {avoid.binding(m_av)})"
        xs = np.empty((N + 1, N_DOF))
        xs[:N] = rec[:, lay["x"]]
        xs[N] = x
        return _Series(
            rec[:, lay["c"]].copy(),
            rec[:, lay["dex"]].copy(),
            rec[:, lay["s"]].copy(),
            rec[:, lay["rcm_error"]].copy(),
            rec[:, lay["on_shaft"]] > 0.5,
            rec[:, lay["tip_error"]].copy(),
            xs,
            np.vstack([rec[:, lay["tip"]], np.zeros((1, 3))]),
            np.vstack([rec[:, lay["rcm_point"]], np.zeros((1, 3))]),
            np.concatenate([rec[:, lay["nearest"]].reshape(N, n_org, 3), np.zeros((1, n_org, 3))]),
            np.concatenate([rec[:, lay["v_rep"]].reshape(N, n_org, 3), np.zeros((1, n_org, 3))]),
            fallbacks,
            failures,
            first_fail,
            rec[:, lay["tool"]].reshape(N, 6, 3).copy(),
            rec[:, lay["rcm_segment"]].astype(np.int64),
            n_rows,
        )

    def _kernel_constants(self) -> dict[str, np.ndarray]:
        """Arrays the compiled stages need, fixed for this Simulator (cached)."""
        if self._kconst is None:
            cfg, robot = self.config, self.robot
            tip_frame = robot.model.frames[robot.tip_frame]
            if tip_frame.parentJoint != 11 or any(
                tp.joint_id != j for tp, j in zip(robot.points, sk.POINT_JOINT, strict=True)
            ):
                raise RuntimeError("robot layout differs from the one step_kernel assumes")
            daqp_c.self_check()  # the direct C call equals daqp.solve (its struct layout)
            self._kconst = {
                "shaft_off": np.array([tp.offset for tp in robot.points[: sk.N_SHAFT]]),
                "tip_off": robot.points[-1].offset.copy(),
                "tip_rot": tip_frame.placement.rotation.copy(),
                "lim": np.vstack(
                    [
                        robot.lower + LIMIT_MARGIN_RAD,
                        robot.upper - LIMIT_MARGIN_RAD,
                        robot.velocity_limit,
                        robot.lower,
                        robot.upper,
                    ]
                ),
                "gains": np.array(
                    [
                        cfg.k_rcm,
                        cfg.k_pos,
                        cfg.k_ori,
                        cfg.k_posture,
                        cfg.w_posture,
                        cfg.k1,
                        cfg.k2,
                        0.0,
                    ]
                ),  # fmt: skip
                "damp2": cfg.damping() ** 2,
                "placements": np.array(
                    [robot.model.jointPlacements[j].homogeneous for j in range(8, 13)]
                ),
                "axes": np.array([_AXIS[robot.model.joints[j].shortname()] for j in range(8, 13)]),
            }
        return self._kconst

    def _track(
        self, geom: PortGeometry, plan: TaskPlan, reach: ReachResult, record: bool
    ) -> PortRun:
        if self.config.implementation == "fast":
            ser = self._track_fast(plan, reach)
        else:
            ser = self._track_reference(plan, reach)
        return self._score(geom, plan, reach, ser, record)

    def _score(
        self, geom: PortGeometry, plan: TaskPlan, reach: ReachResult, ser: _Series, record: bool
    ) -> PortRun:
        """Aggregates, feasibility and (optionally) the recorded trajectory of a tracked run."""
        cfg = self.config
        robot = self.robot
        dt = plan.dt_s
        N = plan.n_steps
        n_org = len(self._organ_c)
        port = plan.rcm_m
        c, dex, s, rcm_err, on_shaft, tip_err = (
            ser.c, ser.dex, ser.s, ser.rcm_err, ser.on_shaft, ser.tip_err,
        )  # fmt: skip
        xs, tips, rcm_pts, nearest, vreps = ser.xs, ser.tips, ser.rcm_pts, ser.nearest, ser.vreps
        fallbacks, failures, first_fail = ser.fallbacks, ser.failures, ser.first_fail
        robot.update(xs[N])
        tips[N] = robot.tip_pose().translation
        verts, _ = robot.tool_polyline()
        _, rcm_pts[N], _ = closest_on_polyline(verts, port)
        nearest[N] = nearest[N - 1]
        vreps[N] = vreps[N - 1]

        # δ is scored once the port lies on the rigid shaft: while the articulated part
        # passes the port (first ~5 cm of insertion) the RCM point starts exactly at the
        # tip, where the tip cannot move sideways at all (δ = 0 for every port alike).
        agg = aggregate(c, dex[on_shaft] if np.any(on_shaft) else dex, s)
        cut = plan.phase == 3
        rcm_max = float(np.max(rcm_err))
        feasible, reason = True, ""
        if first_fail:
            feasible, reason = False, first_fail
        elif not np.all(np.isfinite(agg.as_tuple())):
            feasible, reason = False, "non-finite scores"
        elif rcm_max > cfg.rcm_tol_m:
            t_bad = int(np.argmax(rcm_err > cfg.rcm_tol_m))
            ph = plan.phase_ranges()
            name = next(n for n, a, b in ph if a <= t_bad < b)
            feasible, reason = (
                False,
                (
                    f"RCM broken: {rcm_max * 1e3:.1f} mm off the port (limit "
                    f"{cfg.rcm_tol_m * 1e3:g} mm), first at step {t_bad} ({name})"
                ),
            )
        clearance = None
        pre: np.ndarray | None = None
        if cfg.clearance:
            pre = self._reach_path(reach, geom)
            n_pre = len(pre)
            cm = self.collision
            margin = self.scene.safety.clearance_m
            clearance = check_clearance(
                cm, np.vstack([pre, xs]), port, n_pre,
                [("reach", 0, n_pre)] + plan.phase_ranges(offset=n_pre), dt,
                link_margins(cm, margin), cfg.clearance_every,
            )  # fmt: skip
            if feasible and clearance.violated:
                feasible, reason = False, clearance.reason()
        organs = None
        if cfg.organ_check:
            organs = check_organs(
                self.scene, self.fields, ser.tool, rcm_pts[:N], ser.seg, plan.phase_ranges(),
                dt, len(pre) if pre is not None else 0, self._organ_boxes,
            )  # fmt: skip
            if pre is None and (organs.crossed(False) or organs.crossed(True)):
                # Times as the replay shows them, which starts with the reach (only
                # replayed here when something is to be said).
                organs = replace(organs, step_offset=len(self._reach_path(reach, geom)))
            if feasible and organs.violated:
                feasible, reason = False, organs.reason()
        run = PortRun(
            geom,
            feasible,
            reason,
            agg,
            rcm_max,
            float(np.max(tip_err)),
            float(np.max(tip_err[cut])) if np.any(cut) else float("nan"),
            reach.position_error_m,
            N,
            fallbacks,
            failures,
            reach,
            clearance=clearance,
            organs=organs,
            warnings=organs.warnings() if organs is not None else [],
            avoidance_steps=0 if ser.rows is None else int(np.count_nonzero(ser.rows)),
        )
        if record:
            if pre is None:
                pre = self._reach_path(reach, geom)
            n_pre = len(pre)
            pre_tr = self._kinematic_trajectory(pre, [])
            nan = np.full(n_pre, np.nan)
            tip_ref = np.vstack([pre_tr.tip, plan.p_ref, plan.p_ref[-1:]])
            run.trajectory = Trajectory(
                dt,
                [("reach", 0, n_pre)] + plan.phase_ranges(offset=n_pre),
                np.vstack([pre, xs]),
                np.vstack([pre_tr.q, np.array([robot.joint_config(xi) for xi in xs])]),
                np.vstack([pre_tr.tip, tips]),
                tip_ref,
                np.vstack([np.full((n_pre, 3), np.nan), rcm_pts]),
                np.concatenate([nan, rcm_err, [rcm_err[-1]]]),
                np.concatenate([nan, c, [np.nan]]),
                np.concatenate([nan, dex, [np.nan]]),
                np.concatenate([nan, s, [np.nan]]),
                np.vstack([np.full((n_pre, n_org, 3), np.nan), nearest]),
                np.vstack([np.full((n_pre, n_org, 3), np.nan), vreps]),
            )
            if cfg.clearance:
                self._record_clearance(run.trajectory, port, n_pre)
            if cfg.avoidance and ser.rows is not None:
                run.trajectory.avoidance_rows = np.concatenate(
                    [np.zeros(n_pre, dtype=np.int64), ser.rows, [0]]
                )
        return run
