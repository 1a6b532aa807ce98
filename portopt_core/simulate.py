"""Simulate the surgical task from one port with the 3-level HQP, and score it.

Levels (highest first), solved every control step by :class:`~portopt_core.hqp.HQPSolver`:

1. RCM — the tool point nearest the port may not move sideways. Two rows
   perpendicular to the *current* local tool axis (the shaft, or the articulated
   segment that is at the port at the start of insertion); ṽ = Nᵀ(v_port − k_rcm·e⊥).
2. Tip — full 6-D twist: feed-forward plus proportional correction of the pose error,
   ṽ_P = [v_ref + k_pos·(p_ref − p); ω_ref + k_ori·log(R_ref Rᵀ)].
3. Obstacles — per organ, the nearest of the 34 tool points; v_rep of Eq. (4),
   keeping the component perpendicular to that point's velocity under the level-2
   solution. During insertion a weighted posture term (IGES elbows and wrist to
   straight) is added to this last level: with 2 organs the obstacle rows already
   use the 4 DOF left by levels 1–2, so a separate 4th level would have no freedom.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .hqp import HQPSolver, Level
from .metrics import Aggregates, aggregate, multitask_dexterity, repulsive_velocity, step_cost
from .reach import ReachResult, _perp_basis, solve_reach
from .robot import N_ARM, N_DOF, Robot
from .task_plan import PortGeometry, TaskPlan, build_plan, min_jerk, port_geometry

if TYPE_CHECKING:
    from .scene import Scene

#: IGES state indices pulled to straight during insertion: elbow 1, elbow 2, wrist.
POSTURE_INDICES = np.array([N_ARM + 1, N_ARM + 2, N_ARM + 3])


@dataclass(frozen=True)
class ControllerConfig:
    """Gains and tolerances of a simulation (fixed for a whole search, recorded in its output).

    Attributes:
        damping_arm, damping_iges: Λ's diagonal for arm joints / IGES motors (dimensionless).
        k_rcm: RCM drift feedback [1/s]. k_pos, k_ori: tip pose feedback [1/s].
        k_posture: IGES straightening gain [1/s]; w_posture: its weight in the last level.
        k1 [m/s], k2 [-]: repulsive field constants (paper: 20, 5); δ is each organ's radius.
        rcm_tol_m: RCM error beyond which the port is infeasible [m].
        reach_tol_m, reach_axis_tol_deg: reach accuracy required [m], [deg].
        home_s, ready_s: durations of the replayed home → ready → port motion [s] (not scored).
    """

    damping_arm: float = 0.02
    damping_iges: float = 0.02
    k_rcm: float = 10.0
    k_pos: float = 10.0
    k_ori: float = 10.0
    k_posture: float = 5.0
    w_posture: float = 1.0
    k1: float = 20.0
    k2: float = 5.0
    rcm_tol_m: float = 0.005
    reach_tol_m: float = 0.001
    reach_axis_tol_deg: float = 1.0
    home_s: float = 1.0
    ready_s: float = 1.5
    qp_backend: str = "daqp"

    def damping(self) -> np.ndarray:
        return np.concatenate(
            [np.full(N_ARM, self.damping_arm), np.full(N_DOF - N_ARM, self.damping_iges)]
        )

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class Trajectory:
    """Per-step record of a run (reach steps first; their scores are NaN: not scored).

    Arrays have one row per step: x (state [rad]), q (joint angles [rad]), tip, tip_ref,
    rcm_point [m], rcm_error [m], c, dex, s, nearest (n_org, 3) tool points [m] and
    v_rep (n_org, 3) [m/s].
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


@dataclass
class PortRun:
    """Result of simulating one port.

    Attributes:
        geometry: where the port is; feasible / reason: whether the task succeeded and why not.
        metrics: the six aggregates (None when the arm could not reach the port).
        rcm_max_m, tip_max_m, tip_cut_max_m: worst RCM / tip errors over the tracked phases [m].
        rcm_reach_m: RCM error right after the reach phase [m] (tip-to-port distance).
        steps: control steps simulated; qp_fallbacks / qp_failures: levels that fell back / failed.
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
        self._organ_c = np.array([o.center_m for o in scene.organs])
        self._organ_r = np.array([o.radius_m for o in scene.organs])

    # ------------------------------------------------------------------ run
    def run(self, z_m: float, alpha_deg: float, record: bool = False) -> PortRun:
        """Simulate the whole task from port (z [m], α [deg]) and score it."""
        cfg = self.config
        robot = self.robot
        geom = port_geometry(self.scene, z_m, alpha_deg)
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
            traj = self._reach_only_trajectory(reach) if record else None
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

        robot.update(reach.x)
        plan = build_plan(self.scene, geom, robot.tip_pose().rotation.copy())
        return self._track(geom, plan, reach, record)

    # ------------------------------------------------------------- helpers
    def _reach_path(self, reach: ReachResult) -> np.ndarray:
        """Replay of the (unscored) reach: home → ready → port in joint space, min-jerk."""
        dt = self.scene.task.dt_s
        n1 = max(1, int(round(self.config.home_s / dt)))
        n2 = max(1, int(round(self.config.ready_s / dt)))
        ready = np.zeros(N_DOF)
        ready[:N_ARM] = reach.seed
        s1, _ = min_jerk(np.arange(n1) / n1)
        s2, _ = min_jerk(np.arange(n2) / n2)
        seg1 = np.outer(s1, ready)
        seg2 = ready + np.outer(s2, reach.x - ready)
        return np.vstack([seg1, seg2])

    def _reach_only_trajectory(self, reach: ReachResult) -> Trajectory:
        xs = np.vstack([self._reach_path(reach), reach.x])
        return self._kinematic_trajectory(xs, [("reach", 0, len(xs))])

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

    def _track(
        self, geom: PortGeometry, plan: TaskPlan, reach: ReachResult, record: bool
    ) -> PortRun:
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
        fallbacks = failures = 0
        first_fail = ""
        x = reach.x.copy()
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
                dvec = P - self._organ_c[k]
                i = int(np.argmin(np.einsum("ij,ij->i", dvec, dvec)))
                idx[k] = i
                v_full[k] = repulsive_velocity(dvec[i], cfg.k1, cfg.k2, self._organ_r[k])
                J_obs[3 * k : 3 * k + 3] = robot.point_jacobian(robot.points[i].joint_id, P[i])
            extra = None
            if plan.phase[t] == 1:
                extra = (J_post, -cfg.k_posture * x[POSTURE_INDICES], cfg.w_posture)

            def obstacle_level(qdot2: np.ndarray, J_obs=J_obs, v_full=v_full, extra=extra) -> Level:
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

            lb, ub = robot.qp_box(dt)
            res = solver.solve([Level(J_rcm, v_rcm), Level(J_tip, v_p), obstacle_level], lb, ub)
            if res.fallbacks:
                fallbacks += len(res.fallbacks)
            if res.failed:
                failures += len(res.failed)
                if not first_fail and min(res.failed) <= 2:
                    first_fail = f"QP level {min(res.failed)} failed at step {t}"
            qdot = res.qdot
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
        )
        if record:
            pre = self._reach_path(reach)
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
        return run
