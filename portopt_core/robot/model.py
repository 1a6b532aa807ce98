"""The KUKA LBR iiwa 14 + Micro-IGES model (12 DOF) in motor space.

The pinocchio model is built from ``assets/robot/kuka_iiwa14_iges.urdf``. Its 12
configuration variables are joint angles q = [q_k (7), q_u (5)] [rad]; the
controller's state is x = [q_k (7), θ_u (5)] (arm joints and IGES *motor* values)
and every Jacobian returned here is taken with respect to x, i.e. J_x = J_q·L̂ with
L̂ = blockdiag(I₇, L(θ_u)).

One :class:`Robot` holds one pinocchio ``Data``: it is not thread-safe; make one
per worker.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from .. import assets
from .motor_map import MotorMap, default_motor_map

#: The robot's folder (the URDF names its meshes relative to itself, so it is located as a
#: whole): package data of portopt_core.assets, i.e. assets/robot/ in the checkout.
ROBOT_DIR = assets.path("robot")
URDF_PATH = ROBOT_DIR / "kuka_iiwa14_iges.urdf"

N_ARM = 7
N_DOF = 12
ARM_JOINTS = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
IGES_JOINTS = ("iges_roll", "iges_elbow1", "iges_elbow2", "iges_wrist", "iges_jaws")
TIP_FRAME = "iges_tip"
FLANGE_FRAME = "iges_base"

# Tool discretisation for obstacle avoidance (the paper's 34 points): 28 points
# evenly along the 0.25 m shaft, then one per articulated joint and the tip.
N_SHAFT_POINTS = 28
SHAFT_LENGTH_M = 0.25
#: Margin kept between the QP box and the hard limits [rad]. With the box equal
#: to the limits the joint-limit penalty hits exactly 0 (δ = 0, F = 0, ties).
LIMIT_MARGIN_RAD = np.deg2rad(1.0)


@lru_cache(maxsize=4)
def load_model(urdf: str) -> pin.Model:
    return pin.buildModelFromUrdf(urdf)


@dataclass(frozen=True)
class ToolPoint:
    """A tool point rigidly attached to a pinocchio joint (offset in the joint's frame [m])."""

    name: str
    joint_id: int
    offset: np.ndarray


class Robot:
    """Kinematics of the 12-DOF system, evaluated at one state at a time.

    Call :meth:`update` with a state x [rad], then query poses and Jacobians.
    """

    def __init__(
        self,
        motor_map: MotorMap | None = None,
        base_transform: np.ndarray | None = None,
        urdf: Path = URDF_PATH,
    ) -> None:
        model = load_model(str(urdf)).copy()
        if base_transform is not None:
            base = pin.SE3(np.asarray(base_transform, dtype=float))
            model.jointPlacements[1] = base * model.jointPlacements[1]
        self.model = model
        self.data = model.createData()
        self.motor_map = motor_map or default_motor_map()
        names = [model.names[i] for i in range(1, model.njoints)]
        if tuple(names) != ARM_JOINTS + IGES_JOINTS or model.nq != N_DOF:
            raise RuntimeError(f"unexpected joints in {urdf}: {names}")
        self.tip_frame = model.getFrameId(TIP_FRAME)
        self.joint_ids = {n: model.getJointId(n) for n in ARM_JOINTS + IGES_JOINTS}
        # Limits in state (motor) space.
        ql, qu = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        tl, tu = self.motor_map.motor_box(ql[N_ARM:], qu[N_ARM:])
        self.lower = np.concatenate([ql[:N_ARM], tl])
        self.upper = np.concatenate([qu[:N_ARM], tu])
        self.velocity_limit = model.velocityLimit.copy()
        self.points = self._tool_points()
        # Points grouped by owning joint so positions are one matrix product per joint.
        owners = sorted({tp.joint_id for tp in self.points})
        self._groups = [
            (
                j,
                np.array([k for k, tp in enumerate(self.points) if tp.joint_id == j]),
                np.array([tp.offset for tp in self.points if tp.joint_id == j]),
            )
            for j in owners
        ]
        self._P: np.ndarray | None = None
        self._Lhat = np.eye(N_DOF)
        self.x = np.zeros(N_DOF)
        self.q = np.zeros(N_DOF)
        self.update(self.x)

    # ----------------------------------------------------------------- set-up
    def _tool_points(self) -> list[ToolPoint]:
        """The 34 tool points: 28 on the shaft, roll, elbow 1, elbow 2, wrist, jaws, tip."""
        flange = self.model.frames[self.model.getFrameId(FLANGE_FRAME)]
        j7 = self.joint_ids["iiwa_joint_7"]
        pts = []
        for i in range(N_SHAFT_POINTS):
            local = flange.placement.act(np.array([0.0, 0.0, SHAFT_LENGTH_M * i / N_SHAFT_POINTS]))
            pts.append(ToolPoint(f"shaft_{i}", j7, local))
        for name in IGES_JOINTS:
            pts.append(ToolPoint(name.removeprefix("iges_"), self.joint_ids[name], np.zeros(3)))
        tip = self.model.frames[self.tip_frame]
        pts.append(ToolPoint("tip", tip.parentJoint, tip.placement.translation.copy()))
        return pts

    # ------------------------------------------------------------------ state
    def joint_config(self, x: np.ndarray) -> np.ndarray:
        """Joint angles q [rad] of state x = [q_k, θ_u] [rad]."""
        return np.concatenate([x[:N_ARM], self.motor_map.joints(x[N_ARM:])])

    def state_of(self, q: np.ndarray) -> np.ndarray:
        """State x = [q_k, θ_u] of joint angles q [rad]."""
        return np.concatenate([q[:N_ARM], self.motor_map.motors(q[N_ARM:])])

    def update(self, x: np.ndarray) -> None:
        """Evaluate kinematics (placements + joint Jacobians) at state x [rad]."""
        self.x = np.array(x, dtype=float)
        self.q = self.joint_config(self.x)
        self._Lhat[N_ARM:, N_ARM:] = self.motor_map.jacobian(self.x[N_ARM:])
        pin.computeJointJacobians(self.model, self.data, self.q)
        pin.updateFramePlacements(self.model, self.data)
        self._P = None

    # ------------------------------------------------------------ kinematics
    def tip_pose(self) -> pin.SE3:
        """World pose of the tool tip (z axis = tool axis at the tip)."""
        return self.data.oMf[self.tip_frame]

    def tip_jacobian(self) -> np.ndarray:
        """6×12 tip twist Jacobian [linear; angular], world-aligned, w.r.t. the state x."""
        J = pin.getFrameJacobian(
            self.model, self.data, self.tip_frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return J @ self._Lhat

    def point_jacobian(self, joint_id: int, p: np.ndarray) -> np.ndarray:
        """3×12 linear-velocity Jacobian of the world point p [m] rigidly attached to joint_id."""
        J = pin.getJointJacobian(
            self.model, self.data, joint_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        o = self.data.oMi[joint_id].translation
        r = np.asarray(p) - o
        # v(p) = v(o) + ω × r = v(o) − [r]× ω
        Jv = J[:3] - pin.skew(r) @ J[3:]
        return Jv @ self._Lhat

    def point_positions(self) -> np.ndarray:
        """(34, 3) world positions of the tool points [m] (cached until the next update)."""
        if self._P is None:
            out = np.empty((len(self.points), 3))
            for j, idx, off in self._groups:
                M = self.data.oMi[j]
                out[idx] = off @ M.rotation.T + M.translation
            self._P = out
        return self._P.copy()

    def tool_polyline(self) -> tuple[np.ndarray, list[int]]:
        """Vertices (6, 3) [m] of the tool's centre line and the joint owning each segment.

        Segments: shaft (flange → roll), roll → elbow 1, elbow 1 → elbow 2,
        elbow 2 → wrist, wrist → tip.
        """
        P = self.point_positions()
        verts = np.vstack([P[0], P[N_SHAFT_POINTS : N_SHAFT_POINTS + 4], P[-1]])
        owners = [
            self.joint_ids["iiwa_joint_7"],
            self.joint_ids["iges_roll"],
            self.joint_ids["iges_elbow1"],
            self.joint_ids["iges_elbow2"],
            self.joint_ids["iges_wrist"],
        ]
        return verts, owners

    def limit_penalty(self, K: float = 10.0) -> np.ndarray:
        """Joint-limit penalty s_j ∈ [0, 1] per state variable (the paper's, K = 10)."""
        lo, hi, x = self.lower, self.upper, self.x
        r = (hi - x) * (x - lo) / (hi - lo) ** 2
        return (1.0 - np.exp(-4.0 * K * r)) / (1.0 - np.exp(-K))

    def qp_box(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """QP velocity box [rad/s]: limits kept LIMIT_MARGIN_RAD inside, and joint speed limits."""
        lb = (self.lower + LIMIT_MARGIN_RAD - self.x) / dt
        ub = (self.upper - LIMIT_MARGIN_RAD - self.x) / dt
        lb = np.maximum(lb, -self.velocity_limit)
        ub = np.minimum(ub, self.velocity_limit)
        # Outside the inner box (only by round-off) the bounds may cross: move back in.
        lb = np.minimum(lb, ub)
        return lb, ub
