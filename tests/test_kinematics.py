"""Every Jacobian the controller uses matches central finite differences (state = motor space)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from portopt_core.robot.model import N_ARM, Robot
from portopt_core.robot.motor_map import TendonCouplingMap
from portopt_core.sim.reach import _perp_basis
from portopt_core.sim.simulate import closest_on_polyline

SEED = 1234
H = 1e-6


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def random_states(robot: Robot, n: int, seed: int = SEED) -> list[np.ndarray]:
    print(f"seed {seed}")
    rng = np.random.default_rng(seed)
    lo, hi = robot.lower * 0.8, robot.upper * 0.8
    return [rng.uniform(lo, hi) for _ in range(n)]


def test_motor_map_jacobian_matches_finite_differences() -> None:
    f = TendonCouplingMap()
    rng = np.random.default_rng(SEED)
    for _ in range(20):
        th = rng.uniform(-1.2, 1.2, 5)
        L = f.jacobian(th)
        num = np.column_stack(
            [(f.joints(th + H * e) - f.joints(th - H * e)) / (2 * H) for e in np.eye(5)]
        )
        np.testing.assert_allclose(L, num, atol=1e-8)
        np.testing.assert_allclose(f.motors(f.joints(th)), th, atol=1e-10)


def test_motor_box_keeps_every_joint_in_range() -> None:
    f = TendonCouplingMap()
    ql = np.deg2rad([-180, -80, -80, -80, -10])
    qu = np.deg2rad([180, 80, 80, 80, 60])
    lo, hi = f.motor_box(ql, qu)
    rng = np.random.default_rng(SEED)
    for _ in range(2000):
        q = f.joints(rng.uniform(lo, hi))
        assert np.all(q >= ql - 1e-12) and np.all(q <= qu + 1e-12)


def test_tip_jacobian_matches_finite_differences(robot: Robot) -> None:
    for x in random_states(robot, 8):
        robot.update(x)
        J = robot.tip_jacobian()
        M0 = robot.tip_pose().copy()
        num = np.zeros((6, 12))
        for j in range(12):
            e = np.zeros(12)
            e[j] = H
            robot.update(x + e)
            Mp = robot.tip_pose().copy()
            robot.update(x - e)
            Mm = robot.tip_pose().copy()
            num[:3, j] = (Mp.translation - Mm.translation) / (2 * H)
            num[3:, j] = pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * H)
        np.testing.assert_allclose(J, num, atol=1e-6)
        assert M0 is not None


def test_tool_point_jacobians_match_finite_differences(robot: Robot) -> None:
    """All 34 tool points: 28 on the shaft and 6 on the articulated part."""
    assert len(robot.points) == 34
    for x in random_states(robot, 4, SEED + 1):
        robot.update(x)
        P = robot.point_positions()
        Js = [robot.point_jacobian(tp.joint_id, P[k]) for k, tp in enumerate(robot.points)]
        for j in range(12):
            e = np.zeros(12)
            e[j] = H
            robot.update(x + e)
            Pp = robot.point_positions()
            robot.update(x - e)
            Pm = robot.point_positions()
            num = (Pp - Pm) / (2 * H)
            for k in range(34):
                np.testing.assert_allclose(Js[k][:, j], num[k], atol=1e-6)
        robot.update(x)


def test_rcm_jacobian_matches_perpendicular_drift(robot: Robot) -> None:
    """J_RCM (2×12) predicts the sideways motion of the tool point at the port."""
    for x in random_states(robot, 6, SEED + 2):
        robot.update(x)
        verts, owners = robot.tool_polyline()
        # A port on the shaft, 8 cm from the flange, slightly off the axis.
        u0 = (verts[1] - verts[0]) / np.linalg.norm(verts[1] - verts[0])
        port = verts[0] + 0.08 * u0 + 1e-4 * _perp_basis(u0)[:, 0]
        seg, p_star, u = closest_on_polyline(verts, port)
        assert seg == 0
        N = _perp_basis(u)
        J = N.T @ robot.point_jacobian(owners[seg], p_star)
        # Finite differences of the material point's perpendicular displacement.
        local = robot.data.oMi[owners[seg]].actInv(p_star)
        for j in range(12):
            e = np.zeros(12)
            e[j] = H
            robot.update(x + e)
            pp = robot.data.oMi[owners[seg]].act(local)
            robot.update(x - e)
            pm = robot.data.oMi[owners[seg]].act(local)
            np.testing.assert_allclose(J[:, j], N.T @ (pp - pm) / (2 * H), atol=1e-6)
        robot.update(x)


def test_rcm_on_articulated_part_uses_its_own_link(robot: Robot) -> None:
    """At the start of insertion the port is at the tip: the RCM point is on the wrist link."""
    x = np.zeros(12)
    x[:N_ARM] = np.deg2rad([0, 40, 0, -80, 0, 60, 0])
    x[N_ARM + 1] = 0.4  # bend elbow 1 so the distal segments are not on the shaft's line
    robot.update(x)
    verts, owners = robot.tool_polyline()
    seg, p_star, _ = closest_on_polyline(verts, verts[-1])
    assert seg == len(owners) - 1
    assert owners[seg] == robot.joint_ids["iges_wrist"]
    np.testing.assert_allclose(p_star, verts[-1], atol=1e-12)
