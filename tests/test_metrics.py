"""Scores, fitness and resilience against independent computations and the paper's numbers."""

from __future__ import annotations

import numpy as np
import pytest

from portopt_core.robot.model import Robot
from portopt_core.search.resilience import deltas, neighbours, resilient_fitness
from portopt_core.sim.scores import (
    Aggregates,
    fitness,
    multitask_dexterity,
    multitask_dexterity_from_A,
    repulsive_velocity,
    step_cost,
)

SEED = 11


def test_single_task_dexterity_is_classic_manipulability() -> None:
    rng = np.random.default_rng(SEED)
    for _ in range(10):
        J = rng.normal(size=(6, 12))
        d = multitask_dexterity(J, np.zeros((0, 12)), np.ones(12))
        assert d == pytest.approx(np.linalg.det(J @ J.T) ** (1 / 12), rel=1e-10)


def test_dexterity_fast_form_equals_A_matrix_form_on_the_robot() -> None:
    robot = Robot()
    rng = np.random.default_rng(SEED + 1)
    print(f"seed {SEED + 1}")
    for _ in range(10):
        robot.update(rng.uniform(0.7 * robot.lower, 0.7 * robot.upper))
        J2 = robot.tip_jacobian()
        J1 = robot.point_jacobian(robot.joint_ids["iiwa_joint_7"], robot.point_positions()[10])[:2]
        s = robot.limit_penalty()
        fast = multitask_dexterity(J1, J2, s)
        slow = multitask_dexterity_from_A(J1, J2, s)
        assert fast > 0
        assert fast == pytest.approx(slow, rel=1e-8)


def test_joint_limit_penalty_is_one_mid_range_and_zero_at_limits() -> None:
    robot = Robot()
    robot.update(0.5 * (robot.lower + robot.upper))
    np.testing.assert_allclose(robot.limit_penalty(), 1.0, atol=1e-12)
    robot.update(robot.upper.copy())
    np.testing.assert_allclose(robot.limit_penalty(), 0.0, atol=1e-12)


def test_repulsive_field_formula() -> None:
    d = np.array([0.03, 0.0, 0.04])  # |d| = 5 cm = δ
    v = repulsive_velocity(d, 20.0, 5.0, 0.05)
    np.testing.assert_allclose(v, 20 * np.exp(-5) * d / 0.05, rtol=1e-12)


def test_step_cost_uses_norms_not_squares() -> None:
    J1, J2 = np.eye(2, 12), np.eye(6, 12)
    c = step_cost(np.array([3.0, 4.0]), J1, np.zeros(6), J2, np.zeros(12))
    assert c == pytest.approx(2.5)


def test_paper_table_one_resilient_fitness() -> None:
    """Table I's |F| column is |F*|: the fixed Algorithm 1 reproduces it.

    The table's inputs are rounded to 3–4 significant figures; propagated through
    the 12 factors that allows ~1 % on F*. The first row gives 13.40e9 against the
    printed 13.3e9 (0.75 %), the second 3.469e9 against 3.47e9. With the paper's
    typo (δ̄₀/Δ4 instead of δ_m,0/Δ4) the first would be ~6700 times larger.
    """
    best = Aggregates(0.0970, 0.7749, 0.0946, 1.41e-5, 0.0051, 0.0185)
    best_d = [0.0266, 1.41e-5, 0.0889, 1.2583, 0.0086, 0.0389]
    plain = Aggregates(1.6734, 10.846, 0.0535, 0.0016, 0.0012, 0.0029)
    plain_d = [0.0290, 0.0014, 0.4243, 2.3701, 0.0011, 0.0087]
    assert abs(resilient_fitness(best, best_d)) == pytest.approx(13.3e9, rel=0.01)
    assert abs(resilient_fitness(plain, plain_d)) == pytest.approx(3.47e9, rel=0.01)
    typo = fitness(
        (
            0.0970 * 0.0266,
            0.7749 * 1.41e-5,
            0.0946 / 0.0889,
            0.0946 / 1.2583,
            0.0051 * 0.0086,
            0.0185 * 0.0389,
        )
    )
    assert abs(typo) / abs(resilient_fitness(best, best_d)) > 1e3


def test_F_star_is_F_over_product_of_deltas() -> None:
    rng = np.random.default_rng(SEED + 2)
    a = Aggregates(*rng.uniform(0.01, 1.0, 6))
    d = rng.uniform(0.01, 1.0, 6)
    assert resilient_fitness(a, d) == pytest.approx(a.F / np.prod(d), rel=1e-12)


def test_deltas_are_max_abs_deviations() -> None:
    rng = np.random.default_rng(SEED + 3)
    c = Aggregates(*rng.uniform(0, 1, 6))
    others = [Aggregates(*rng.uniform(0, 1, 6)) for _ in range(12)]
    d = deltas(c, others)
    for i in range(6):
        assert d[i] == max(abs(o.as_tuple()[i] - c.as_tuple()[i]) for o in others)


def test_twelve_neighbours_are_the_diagonal_corners() -> None:
    n = neighbours(0.0, 150.0)
    assert len(n) == 12 and len(set(n)) == 12
    assert (0.05, 155.0) in n and (-0.05, 145.0) in n and (0.01, 149.0) in n
    assert all(abs(z) in (0.01, 0.03, 0.05) and abs(a - 150) == abs(z) * 100 for z, a in n)
