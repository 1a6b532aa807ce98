"""Avoidance rows: velocity dampers for the arm's capsules against the table and the
body, held at every HQP level beside the joint limits, in the reference path (coal's
distances) and the compiled one (:mod:`portopt_core.sim.avoidance_kernel`).

Real pinocchio, coal and daqp: the rows' Jacobian is the distance's derivative (finite
differences of coal's exact distance), the solver holds them at every level, a port the
arm's body used to lose is simulated clear of everything at every step, and a port where
no capsule comes within the influence distance keeps its results bit for bit.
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
PATHS = ("reference", "fast")


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def avoiding(scene):
    return Simulator(scene, AVOID)


@pytest.fixture(scope="module", params=PATHS)
def both(request, scene) -> tuple[Simulator, Simulator]:
    """(with rows, without) on one path."""
    impl = request.param
    return (
        Simulator(scene, ControllerConfig(implementation=impl, avoidance=True)),
        Simulator(scene, ControllerConfig(implementation=impl)),
    )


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


def test_the_compiled_rows_are_coals_distance_rates(scene) -> None:
    """The compiled rows (grid and box distances) against coal's exact distance: each
    row's n·J_p q̇ is the central difference of coal's distance along random q̇ within
    10 % of the capsule point's speed (the grid's unit gradient within ~6° of the true
    normal; 4 % seen), and its d is coal's within the grid's error (1 mm allowed)."""
    import pinocchio as pin

    sim = Simulator(scene, ControllerConfig(avoidance=True))
    z, a = SAVED
    run = sim.run(z, a, record=True)
    port = run.geometry.position_m
    cm, ak, robot = sim.collision, sim.avoidance_kernel, sim.robot
    rng = np.random.default_rng(1)
    checked = 0
    for x in run.trajectory.x[::25]:
        q = robot.joint_config(x)
        pin.computeJointJacobians(robot.model, robot.data, q)
        Lu = robot.motor_map.jacobian(x[7:])
        m = ak(q, robot.data.J, Lu, port)
        rows, info = ak.A[:m].copy(), ak.info[:m].copy()
        out = ak.distances.out.copy()
        for A_i, (n, o, d) in zip(rows, info, strict=True):
            n, o = int(n), int(o)
            qdot = rng.normal(size=12)
            qdot[7:] = 0.0
            h = 1e-4

            def dist(s, n=n, qdot=qdot, x=x):
                return cm.per_link(robot.joint_config(x + s * qdot), port)[n]

            fd = (dist(h) - dist(-h)) / (2 * h)
            J_p = robot.point_jacobian(int(ak.distances.joint[n]), out[n, o, 1:4])
            speed = float(np.linalg.norm(J_p @ qdot))
            assert abs(A_i @ qdot - fd) <= 0.1 * speed + 2e-4, cm.links[n]
            assert d == pytest.approx(dist(0.0), abs=1e-3), cm.links[n]
            checked += 1
    assert checked >= 20  # rows were active on this port
    assert run.avoidance_steps > 0


def test_a_port_lost_to_the_arms_body_is_simulated_clear_at_every_step(scene, both):
    avoiding, without = both
    z, a = SAVED
    plain = without.run(z, a)
    assert not plain.feasible and "patient's body" in plain.reason, plain.reason
    run = avoiding.run(z, a, record=True)
    assert run.feasible, run.reason
    # The rows steered the arm on some steps, and the replay says on which.
    steered = run.trajectory.avoidance_rows
    assert run.avoidance_steps == np.count_nonzero(steered) > 0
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


def test_a_port_with_no_arm_capsule_near_keeps_its_results_bit_for_bit(scene, both):
    """No arm capsule within d_i: the results are the same bits. The shaft meets the skin
    at the port by design (it ends PORT_EXCLUSION_M before it), so its rows are there at
    every tracked step, and never bind here: daqp's solution is the same."""
    avoiding, sim = both
    z, a = CLEAR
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
    assert run.avoidance_steps == 0 and not run.trajectory.avoidance_rows.any()


def test_avoidance_is_not_written_while_off():
    assert "avoidance" not in ControllerConfig().to_dict()
    assert ControllerConfig(avoidance=True).to_dict()["avoidance"] is True
    assert (
        dataclasses.replace(AVOID, avoidance=False).to_dict()
        == ControllerConfig(implementation="reference").to_dict()
    )
