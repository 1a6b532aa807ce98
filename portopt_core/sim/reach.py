"""Reach phase: a bounded (QP) inverse kinematics of the arm alone, IGES straight.

The target is 5-dimensional: the tip on the port (3) and the tool axis along the
insertion direction (2); the roll about the axis is left to the arm's redundancy,
regularised towards the seed. Each Gauss–Newton step is a small QP with the joint
box (kept LIMIT_MARGIN_RAD inside the limits) and a step bound, solved by daqp —
clamped damped least squares sticks at joint limits, the QP slides along them.

Seeds are deterministic "ready" postures (never the upright home pose, which is
singular); the first seed that converges wins, so the IK branch is the same for
neighbouring ports whenever possible (the branch changes the scores).
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
import pinocchio as pin

from ..robot.model import LIMIT_MARGIN_RAD, N_ARM, Robot
from .step_kernel import reach_terms

#: Ready postures [rad] of the arm (tool pointing down over the patient, elbow up),
#: tried in order.
READY_POSTURES = (
    np.deg2rad([0.0, 40.0, 0.0, -80.0, 0.0, 60.0, 0.0]),
    np.deg2rad([0.0, 20.0, 0.0, -100.0, 0.0, -30.0, 0.0]),
    np.deg2rad([30.0, 50.0, 0.0, -60.0, 0.0, 70.0, 0.0]),
    np.deg2rad([-30.0, 50.0, 0.0, -60.0, 0.0, 70.0, 0.0]),
)

#: Further seeds [rad], tried only when the posture of the first converging seed brings an
#: arm link too close to the table or the body (:meth:`.Simulator.run`): the shoulder
#: turned either way, and the elbow swung to either side.
CLEARANCE_SEEDS = (
    np.deg2rad([60.0, 50.0, 0.0, -60.0, 0.0, 70.0, 0.0]),
    np.deg2rad([-60.0, 50.0, 0.0, -60.0, 0.0, 70.0, 0.0]),
    np.deg2rad([0.0, 80.0, 90.0, -60.0, 0.0, 30.0, 0.0]),
    np.deg2rad([0.0, 80.0, -90.0, -60.0, 0.0, 30.0, 0.0]),
)

_NO_ROWS = np.zeros((0, N_ARM))
_SENSE = np.zeros(N_ARM, dtype=np.int32)


@dataclass(frozen=True)
class ReachResult:
    """Outcome of the reach IK.

    Attributes:
        x: final state [rad] (IGES motors at 0); seed: the ready posture used [rad].
        position_error_m: ‖tip − port‖ [m]; axis_error_rad: angle tool axis ↔ direction [rad].
        iterations: Gauss–Newton iterations of the winning seed; converged: both errors tiny.
    """

    x: np.ndarray
    seed: np.ndarray
    position_error_m: float
    axis_error_rad: float
    iterations: int
    converged: bool


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross is ~10× slower on single vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _perp_basis(u: np.ndarray) -> np.ndarray:
    """Two unit vectors (3×2) perpendicular to unit u, chosen deterministically."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = _cross(u, a)
    e1 /= np.sqrt(e1 @ e1)
    e2 = _cross(u, e1)
    return np.column_stack([e1, e2])


def _errors(robot: Robot, port: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
    M = robot.tip_pose()
    pe = float(np.linalg.norm(port - M.translation))
    ae = float(np.arccos(np.clip(M.rotation[:, 2] @ direction, -1.0, 1.0)))
    return pe, ae


def solve_reach_from(
    robot: Robot,
    port: np.ndarray,
    direction: np.ndarray,
    seed: np.ndarray,
    max_iter: int = 200,
    tol: float = 1e-7,
    damping: float = 1e-3,
    posture_weight: float = 1e-2,
    max_step: float = 0.2,
) -> ReachResult:
    """Gauss–Newton with box QPs from one seed."""
    x = np.zeros(robot.model.nq)
    x[:N_ARM] = seed
    lo = robot.lower[:N_ARM] + LIMIT_MARGIN_RAD
    hi = robot.upper[:N_ARM] - LIMIT_MARGIN_RAD
    # The IGES stays at motor 0 throughout: its joint values are fixed.
    q = robot.joint_config(x)
    model, data = robot.model, robot.data
    tip = model.frames[robot.tip_frame]
    tip_off = np.ascontiguousarray(tip.placement.translation)
    tip_rot = np.ascontiguousarray(tip.placement.rotation)
    port = np.ascontiguousarray(port, dtype=float)
    direction = np.ascontiguousarray(direction, dtype=float)
    seed = np.ascontiguousarray(seed, dtype=float)
    P = np.empty((N_ARM, N_ARM))
    g, lb, ub = np.empty(N_ARM), np.empty(N_ARM), np.empty(N_ARM)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - the count is reported
        q[:N_ARM] = x[:N_ARM]
        pin.computeJointJacobians(model, data, q)
        # Tip on the port (3 rows) and tool axis along the direction (2 rows ⟂ the axis);
        # the pull towards the seed keeps the IK branch and is released near the target
        # so that it does not bias the converged solution (step_kernel.reach_terms).
        done = reach_terms(
            data.J, data.oMi[tip.parentJoint].homogeneous, tip_off, tip_rot, port, direction,
            x[:N_ARM], seed, lo, hi, damping, posture_weight, max_step, tol, P, g, lb, ub,
        )  # fmt: skip
        if done:
            break
        # daqp directly (simple bounds only): qpsolvers' generic wrapper cost as much as
        # the solve itself on this 7-variable problem.
        dq, _, flag, _ = daqp.solve(P, g, _NO_ROWS, ub, lb, _SENSE)
        if flag <= 0:
            break
        x[:N_ARM] += dq
    robot.update(x)
    pe, ae = _errors(robot, port, direction)
    return ReachResult(x.copy(), np.asarray(seed), pe, ae, it, pe < 1e-5 and ae < 1e-4)


def solve_reach(
    robot: Robot,
    port: np.ndarray,
    direction: np.ndarray,
    seeds: tuple[np.ndarray, ...] = READY_POSTURES,
) -> ReachResult:
    """Reach from the first ready posture that converges; else the best attempt."""
    best: ReachResult | None = None
    for seed in seeds:
        r = solve_reach_from(robot, port, direction, seed)
        if r.converged:
            return r
        if best is None or r.position_error_m + 0.05 * r.axis_error_rad < (
            best.position_error_m + 0.05 * best.axis_error_rad
        ):
            best = r
    if best is None:
        raise ValueError("solve_reach needs at least one seed")
    return best


@dataclass(frozen=True)
class ReachBound:
    """A proof that a port is out of the arm's reach, from the kinematic chain alone.

    The shoulder S (joint 2's origin, on joint 1's axis: fixed in the world whatever the
    joints) and the wrist W (joint 6's origin) are linked by links whose joint-to-joint
    lengths are fixed, so ‖W − S‖ ≤ ``chain_m`` (their sum) at every configuration. At the
    reach the tip is within ``tol_m`` of the port and the tool axis within ``tol_rad`` of
    the insertion direction; joint 7 and the tip are rigid to joint 6 up to joint 7's turn
    (the IGES straight), which puts W within ``slack_m`` of the point ``port − axial_m·d``.
    So when ‖port − axial_m·d − S‖ − slack_m − tol_m − axial_m·tol_rad > chain_m, no
    configuration reaches: :meth:`gap_m` > 0 proves it. All lengths [m], world frame.
    """

    shoulder_m: np.ndarray
    chain_m: float
    axial_m: float
    slack_m: float
    tol_m: float
    tol_rad: float

    @classmethod
    def of(cls, robot: Robot, tol_m: float, tol_deg: float) -> ReachBound:
        """The bound for ``robot`` (its base placed) and the reach tolerances."""
        model = robot.model
        placements = model.jointPlacements
        j = robot.joint_ids
        ids = [j[f"iiwa_joint_{i}"] for i in range(1, 8)]
        # Joint k's origin sits at placement k in joint (k-1)'s frame: a fixed length.
        chain = sum(float(np.linalg.norm(placements[ids[k]].translation)) for k in (2, 3, 4, 5))
        o7 = float(np.linalg.norm(placements[ids[6]].translation))
        # The tip in joint 7's frame with the IGES straight (its joints at 0).
        data = model.createData()
        pin.forwardKinematics(model, data, np.zeros(model.nq))
        pin.updateFramePlacements(model, data)
        tip7 = data.oMi[ids[6]].actInv(data.oMf[robot.tip_frame])
        t = tip7.translation
        u = tip7.rotation[:, 2]
        axial = float(t @ u)
        radial = float(np.linalg.norm(t - axial * u))
        # S: joint 2's origin is on joint 1's axis, so q1 does not move it.
        shoulder = (model.jointPlacements[ids[0]] * placements[ids[1]]).translation.copy()
        if model.jointPlacements[ids[1]].translation[:2].any() or robot.model.joints[
            ids[0]
        ].shortname() not in ("JointModelRZ",):
            raise ValueError("ReachBound assumes joint 2's origin on joint 1's z axis")
        return cls(shoulder, chain, axial, radial + o7, float(tol_m), float(np.deg2rad(tol_deg)))

    def gap_m(self, port: np.ndarray, direction: np.ndarray) -> float:
        """How far [m] the reach's wrist would have to be beyond the chain's length; > 0:
        provably out of reach (no configuration brings the tool to the port)."""
        w = np.asarray(port, float) - self.axial_m * np.asarray(direction, float)
        far = float(np.linalg.norm(w - self.shoulder_m))
        return far - self.slack_m - self.tol_m - abs(self.axial_m) * self.tol_rad - self.chain_m
