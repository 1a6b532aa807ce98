"""Avoidance rows (issue 20 §1, the reference path): velocity dampers for the arm's
capsules against the table and the body, held at every HQP level beside the joint limits.

Real pinocchio, coal and daqp: the rows' Jacobian is the distance's derivative (finite
differences), the solver holds them at every level, a port the arm's body used to lose is
simulated clear of everything at every step, and a port where no capsule comes within the
influence distance keeps its results bit for bit.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.sim.hqp import HQPSolver, Level
from portopt_core.sim.simulate import ControllerConfig, Simulator

#: A default port lost today to the arm's body (arm link 6 in the orientation phase) and
#: feasible with the rows; and one where no arm capsule comes within d_i (7 cm).
SAVED = (0.15, 110.0)
CLEAR = (0.0, 120.0)
AVOID = ControllerConfig(implementation="reference", avoidance=True)


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def avoiding(scene):
    return Simulator(scene, AVOID)


def test_the_rows_hold_at_every_level_and_no_rows_change_nothing():
    rng = np.random.default_rng(3)
    n = 12
    solver = HQPSolver(np.full(n, 0.02))
    levels = [Level(rng.normal(size=(2, n)), rng.normal(size=2)),
              Level(rng.normal(size=(3, n)), rng.normal(size=3)),
              Level(rng.normal(size=(3, n)), rng.normal(size=3))]  # fmt: skip
    lb, ub = -np.ones(n), np.ones(n)
    free = solver.solve(levels, lb, ub)
    assert np.array_equal(solver.solve(levels, lb, ub, (np.zeros((0, n)), np.zeros(0))).qdot,
                          free.qdot)  # fmt: skip
    # Rows that the free solution violates: every level's solution holds them.
    A = rng.normal(size=(4, n))
    b = A @ free.qdot + 0.05
    res = solver.solve(levels, lb, ub, (A, b))
    assert not res.failed
    for q in res.per_level:
        assert np.all(A @ q >= b - 1e-9) and np.all(q >= lb - 1e-9) and np.all(q <= ub + 1e-9)
    # Rows no velocity in the box can meet: the level fails (the port would be infeasible).
    res = solver.solve(levels, lb, ub, (np.eye(n)[:1], np.array([2.0])))
    assert 1 in res.failed


def test_a_rows_gradient_is_the_distances_derivative(scene, avoiding):
    """nᵀ J_p q̇ = ḋ for the capsule of each row (central differences along random q̇)."""
    sim = avoiding
    z, a = SAVED
    run = sim.run(z, a, record=True)
    port = run.geometry.position_m
    cm = sim.collision
    rng = np.random.default_rng(0)
    checked = 0
    for x in run.trajectory.x[::25]:
        sim.robot.update(x)
        rows = sim.avoidance_rows(port)
        for A_i, cap in zip(rows.A, rows.capsules, strict=True):
            qdot = rng.normal(size=12)
            qdot[7:] = 0.0  # the arm (the motors move no capsule)
            # coal's distances are good to GJK_TOLERANCE (1e-8 m): at h = 1e-4 that is
            # 5e-5 of noise in the difference quotient; its truncation error is far less.
            h = 1e-4

            def d(s, cap=cap, qdot=qdot, x=x):
                return cm.per_link(sim.robot.joint_config(x + s * qdot), port)[cap]

            fd = (d(h) - d(-h)) / (2 * h)
            # The shaft's rows use coal's witness points on the torso cylinder (GJK: good to
            # about √tolerance, not to the distance's 1e-8 m): 0.13 % seen, 5e-3 allowed;
            # without the sliding end's term they were 30–100 % off.
            rel = 5e-3 if cm.links[cap] == "iges_shaft" else 1e-3
            assert A_i @ qdot == pytest.approx(fd, rel=rel, abs=2e-4), cm.links[cap]
            checked += 1
    assert checked >= 5  # rows were active on this port


def test_a_port_lost_to_the_arms_body_is_simulated_clear_at_every_step(scene, avoiding):
    z, a = SAVED
    plain = Simulator(scene, ControllerConfig(implementation="reference")).run(z, a)
    assert not plain.feasible and "patient's body" in plain.reason, plain.reason
    run = avoiding.run(z, a, record=True)
    assert run.feasible, run.reason
    # Independent of the post-check's sweep (which evaluates some steps and bounds the
    # rest): coal's exact distance of every capsule at every recorded step.
    cm = avoiding.collision
    shaft = cm.links.index("iges_shaft")
    traj = run.trajectory
    n_reach = next(stop - start for name, start, stop in traj.phases if name == "reach")
    worst_arm = worst_shaft = np.inf
    for i, x in enumerate(traj.x):
        d = cm.per_link(
            avoiding.robot.joint_config(x), None if i < n_reach else run.geometry.position_m
        )
        worst_arm = min(worst_arm, float(np.delete(d, shaft).min()))
        worst_shaft = min(worst_shaft, float(d[shaft]))
    assert worst_arm >= scene.safety.clearance_m, worst_arm
    assert worst_shaft >= 0.0, worst_shaft
    assert run.rcm_max_m <= AVOID.rcm_tol_m


def test_a_port_with_no_arm_capsule_near_keeps_its_results_bit_for_bit(scene, avoiding):
    """No arm capsule within d_i: the results are the same bits. The shaft meets the skin
    at the port by design (it ends PORT_EXCLUSION_M before it), so its rows are there at
    every tracked step, and never bind here: daqp's solution is the same."""
    z, a = CLEAR
    sim = Simulator(scene, ControllerConfig(implementation="reference"))
    plain = sim.run(z, a, record=True)
    run = avoiding.run(z, a, record=True)
    assert plain.feasible and run.feasible
    cm = sim.collision
    shaft = cm.links.index("iges_shaft")
    traj = plain.trajectory
    n_reach = next(stop - start for name, start, stop in traj.phases if name == "reach")
    D = np.array([cm.per_link(sim.robot.joint_config(x), plain.geometry.position_m)
                  for x in traj.x[n_reach:]])  # fmt: skip
    safety = scene.safety
    assert np.delete(D, shaft, axis=1).min() >= safety.influence_distance_m
    assert D[:, shaft].min() < safety.influence_distance_m - safety.clearance_m  # rows there
    assert run.metrics == plain.metrics
    assert np.array_equal(run.trajectory.x, plain.trajectory.x)


def test_avoidance_is_refused_on_the_compiled_path_and_not_written_while_off(scene):
    with pytest.raises(ValueError, match="reference path only"):
        Simulator(scene, ControllerConfig(avoidance=True))
    assert "avoidance" not in ControllerConfig().to_dict()
    assert ControllerConfig(avoidance=True).to_dict()["avoidance"] is True
    assert (
        dataclasses.replace(AVOID, avoidance=False).to_dict()
        == ControllerConfig(implementation="reference").to_dict()
    )
