"""Whole-task simulations on the default case: the controller's physical properties."""

from __future__ import annotations

import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.sim.simulate import Simulator


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator(default_scene())


@pytest.fixture(scope="module")
def top_run(sim: Simulator):
    """A port on top of the torso, above the tumour: a well-placed port."""
    return sim.run(0.0, 95.0, record=True)


def test_reach_puts_the_tool_on_the_port(top_run) -> None:
    assert top_run.feasible, top_run.reason
    assert top_run.rcm_reach_m <= 1e-3
    tr = top_run.trajectory
    start = next(a for n, a, b in tr.phases if n == "insert")
    # Tool axis along the insertion line at the start of insertion.
    assert tr.rcm_error[start] <= 1e-3


def test_rcm_holds_and_tip_tracks_the_cut(top_run) -> None:
    tr = top_run.trajectory
    scored = ~np.isnan(tr.rcm_error)
    assert np.nanmax(tr.rcm_error[scored]) <= 1e-3  # RCM within 1 mm throughout
    cut = next((a, b) for n, a, b in tr.phases if n == "cut")
    err = np.linalg.norm(tr.tip[cut[0] : cut[1]] - tr.tip_ref[cut[0] : cut[1]], axis=1)
    assert err.max() <= 2e-3  # tip within 2 mm of the contour


def test_joints_stay_within_limits(sim: Simulator, top_run) -> None:
    x = top_run.trajectory.x
    assert np.all(x >= sim.robot.lower - 1e-9) and np.all(x <= sim.robot.upper + 1e-9)


def test_iges_stays_nearly_straight_during_insertion(top_run) -> None:
    tr = top_run.trajectory
    a, b = next((a, b) for n, a, b in tr.phases if n == "insert")
    bends = np.rad2deg(np.abs(tr.q[a:b, 8:11]))
    assert bends.max() < 5.0, bends.max()


def test_unreachable_port_is_infeasible_with_a_reason(sim: Simulator) -> None:
    """The flank facing the robot at z = 0 folds joint 4 beyond its limit."""
    run = sim.run(0.0, 160.0)
    assert not run.feasible
    assert run.reason.startswith("reach:")
    assert run.metrics is None


def test_ports_near_a_kidney_have_a_stronger_field(sim: Simulator) -> None:
    """The field strength s̄ grows as the tool passes closer to the organs."""
    far = sim.run(0.0, 95.0)  # from the top, above the tumour
    near = sim.run(-0.05, 200.0)  # from below the flank, past the right kidney
    assert far.feasible and near.metrics is not None
    assert near.metrics.s_mean > 10 * far.metrics.s_mean


def test_obstacle_level_leaves_rcm_and_tip_residuals_unchanged(sim: Simulator, top_run) -> None:
    """On the real robot, mid-cut: adding level 3 does not change levels 1 and 2."""
    from portopt_core.sim.hqp import Level
    from portopt_core.sim.reach import _perp_basis
    from portopt_core.sim.scores import repulsive_velocity
    from portopt_core.sim.simulate import closest_on_polyline

    tr = top_run.trajectory
    a, b = next((a, b) for n, a, b in tr.phases if n == "cut")
    robot, port = sim.robot, top_run.geometry.position_m
    for t in range(a, b, 60):
        robot.update(tr.x[t])
        verts, owners = robot.tool_polyline()
        seg, p_star, u = closest_on_polyline(verts, port)
        N = _perp_basis(u)
        J1 = N.T @ robot.point_jacobian(owners[seg], p_star)
        v1 = -10.0 * N.T @ (p_star - port)
        J2 = robot.tip_jacobian()
        v2 = np.r_[0.02, -0.01, 0.0, 0.1, 0.0, -0.1]
        P = robot.point_positions()
        rows, vs = [], []
        for organ in sim.scene.organs:
            i = int(np.argmin(np.linalg.norm(P - organ.center_m, axis=1)))
            rows.append(robot.point_jacobian(robot.points[i].joint_id, P[i]))
            # An exaggerated field so that level 3 really pulls.
            vs.append(50 * repulsive_velocity(P[i] - organ.center_m, 20, 5, 0.05) + 0.05)
        J3, v3 = np.vstack(rows), np.concatenate(vs)
        lb, ub = robot.qp_box(0.01)
        two = sim.solver.solve([Level(J1, v1), Level(J2, v2)], lb, ub)
        three = sim.solver.solve([Level(J1, v1), Level(J2, v2), Level(J3, v3)], lb, ub)
        assert np.linalg.norm(J3 @ three.qdot - v3) <= np.linalg.norm(J3 @ two.qdot - v3) + 1e-12
        np.testing.assert_allclose(J1 @ three.qdot, J1 @ two.qdot, atol=1e-9)
        np.testing.assert_allclose(J2 @ three.qdot, J2 @ two.qdot, atol=1e-9)
