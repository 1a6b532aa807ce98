"""The compiled step (step_kernel + Simulator's fast path) against the readable reference."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from portopt_core.case.io import default_scene
from portopt_core.robot.motor_map import TendonCouplingMap
from portopt_core.sim import step_kernel as sk
from portopt_core.sim.scores import multitask_dexterity
from portopt_core.sim.simulate import ControllerConfig, Simulator

RNG = np.random.default_rng(7)


def test_log3_matches_pinocchio_everywhere():
    angles = np.concatenate([[0.0, 1e-9, 1e-5, 1e-3], RNG.uniform(0, np.pi, 300)])
    angles = np.concatenate([angles, np.pi - np.array([1e-2, 2e-3, 1e-3, 5e-4, 1e-6, 0.0])])
    for th in angles:
        axis = RNG.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.exp3(th * axis)
        got, want = sk.log3(R), pin.log3(R)
        if th > np.pi - 1e-9:  # ±π·axis are the same rotation; compare the rotations
            np.testing.assert_allclose(pin.exp3(got), R, atol=1e-9)
        else:
            np.testing.assert_allclose(got, want, atol=1e-9, rtol=1e-9)


@pytest.mark.parametrize("m", [1, 2, 6, 8, 11])
def test_null_space_is_orthonormal_and_annihilates(m):
    for _ in range(20):
        A = RNG.normal(size=(m, 12))
        Z = sk._null_space(A)
        assert Z.shape == (12, 12 - m)
        np.testing.assert_allclose(A @ Z, 0.0, atol=1e-12)
        np.testing.assert_allclose(Z.T @ Z, np.eye(12 - m), atol=1e-12)
        # Same subspace as the SVD's (the reference's) basis: equal projectors.
        Zs = sk._null_space_svd(A)
        np.testing.assert_allclose(Z @ Z.T, Zs @ Zs.T, atol=1e-12)


def test_null_space_of_rank_deficient_rows_falls_back_to_the_svd_rank():
    B = RNG.normal(size=(6, 12))
    A = np.vstack([B[:2] * 0.5 + B[2:4], B])  # 8 rows of rank 6 (RCM on the tip's link)
    Z = sk._null_space(A)
    assert Z.shape == (12, 6)
    np.testing.assert_allclose(A @ Z, 0.0, atol=1e-12)


def test_dexterity_equals_the_svd_form():
    for _ in range(50):
        J1, J2 = RNG.normal(size=(2, 12)), RNG.normal(size=(6, 12))
        pen = RNG.uniform(0.05, 1.0, 12)
        want = multitask_dexterity(J1, J2, pen)
        assert sk._dexterity(J1, J2, pen) == pytest.approx(want, rel=1e-10)
    J1 = RNG.normal(size=(2, 12))
    J2 = np.vstack([J1, RNG.normal(size=(4, 12))])  # J2 P1 singular: δ = 0 in both
    assert multitask_dexterity(J1, J2, np.ones(12)) == 0.0
    assert sk._dexterity(J1, J2, np.ones(12)) == 0.0


def test_tendon_map_kernel_equals_the_motor_map():
    mm = TendonCouplingMap()
    for _ in range(20):
        x = RNG.uniform(-1.5, 1.5, 12)
        q, L = np.empty(12), np.empty((5, 5))
        sk.tendon_map(x, mm.epsilon, mm.kappa, q, L)
        np.testing.assert_allclose(q[7:], mm.joints(x[7:]), atol=1e-15)
        np.testing.assert_allclose(q[:7], x[:7])
        np.testing.assert_allclose(L, mm.jacobian(x[7:]), atol=1e-15)


def test_workspace_views_agree_with_the_compiled_layout():
    F, views = sk.workspace()
    compiled = sk._views(F)
    for (name, _, shape), arr in zip(sk.WS_LAYOUT, compiled, strict=True):
        assert arr.shape == tuple(shape), name
        assert np.shares_memory(arr, views[name]), name
        assert arr.__array_interface__["data"][0] == views[name].__array_interface__["data"][0]
    assert sk.WS_LAYOUT[-1][1] + int(np.prod(sk.WS_LAYOUT[-1][2])) == sk.WS_SIZE


# Ports of every kind: the resilient optimum, the top, the far flank (large tip errors at
# joint limits), an oblique one, the z-border, and one the arm cannot reach.
PORTS = [(0.10, 100.0), (0.0, 95.0), (-0.15, 165.0), (-0.05, 155.0), (0.15, 155.0), (0.0, 180.0)]


@pytest.fixture(scope="module")
def sims():
    scene = default_scene()
    return Simulator(scene), Simulator(scene, ControllerConfig(implementation="reference"))


@pytest.mark.parametrize("port", PORTS)
def test_fast_path_equals_reference_path(sims, port):
    fast, ref = sims
    a = fast.run(*port, record=True)
    b = ref.run(*port, record=True)
    assert a.feasible == b.feasible and a.reason == b.reason
    assert a.qp_fallbacks == b.qp_fallbacks and a.qp_failures == b.qp_failures
    if b.metrics is None:
        assert a.metrics is None
        return
    np.testing.assert_allclose(a.metrics.as_tuple(), b.metrics.as_tuple(), rtol=1e-8)
    assert a.rcm_max_m == pytest.approx(b.rcm_max_m, rel=1e-6, abs=1e-12)
    assert a.tip_cut_max_m == pytest.approx(b.tip_cut_max_m, rel=1e-6, abs=1e-12)
    ta, tb = a.trajectory, b.trajectory
    np.testing.assert_allclose(ta.x, tb.x, atol=1e-9)
    np.testing.assert_allclose(ta.tip, tb.tip, atol=1e-9)
    np.testing.assert_allclose(ta.nearest, tb.nearest, atol=1e-9, equal_nan=True)
    for name in ("c", "dex", "s", "rcm_error"):
        np.testing.assert_allclose(
            getattr(ta, name), getattr(tb, name), rtol=1e-7, atol=1e-12, equal_nan=True
        )


def test_fast_path_keeps_the_accuracy_bounds(sims):
    """The core bounds at the resilient optimum, from the compiled path."""
    run = sims[0].run(0.10, 100.0)
    assert run.feasible
    assert run.rcm_reach_m <= 1e-3
    assert run.rcm_max_m <= 1e-3
    assert run.tip_cut_max_m <= 2e-3


def test_iges_chain_equals_pinocchio_forward_kinematics(sims):
    robot = sims[0].robot
    k = sims[0]._kernel_constants()
    for _ in range(30):
        q = RNG.uniform(robot.model.lowerPositionLimit, robot.model.upperPositionLimit)
        pin.forwardKinematics(robot.model, robot.data, q)
        out = np.empty((5, 4, 4))
        sk.iges_chain(robot.data.oMi[7].homogeneous, q, k["placements"], k["axes"], out)
        for i, j in enumerate(range(8, 13)):
            np.testing.assert_allclose(out[i], robot.data.oMi[j].homogeneous, atol=1e-13)
