"""The hierarchical QP: closed form, strict priorities, bounds."""

from __future__ import annotations

import numpy as np
import pytest

from portopt_core.sim.hqp import HQPSolver, Level, null_space
from portopt_core.sim.scores import pinv

SEED = 7


def gpm(J1, v1, J2, v2):
    """Gradient-projection closed form q̇ = J1⁺v1 + (J2P1)⁺(v2 − J2J1⁺v1)."""
    P1 = np.eye(J1.shape[1]) - pinv(J1) @ J1
    return pinv(J1) @ v1 + pinv(J2 @ P1) @ (v2 - J2 @ pinv(J1) @ v1)


@pytest.mark.parametrize("backend", ["daqp", "proxsuite"])
def test_two_levels_equal_gradient_projection_closed_form(backend: str) -> None:
    """Limits far away, no obstacle level, Λ = 0: HQP = GPM (conflicting tasks, unique answer)."""
    rng = np.random.default_rng(SEED)
    print(f"seed {SEED}")
    big = 1e3 * np.ones(6)
    # 2 + 6 rows on 6 unknowns: level 2 cannot be met, so the solution is unique.
    solver = HQPSolver(np.zeros(6), backend=backend)
    for _ in range(10):
        J1, J2 = rng.normal(size=(2, 6)), rng.normal(size=(6, 6))
        v1, v2 = rng.normal(size=2), rng.normal(size=6)
        res = solver.solve([Level(J1, v1), Level(J2, v2)], -big, big)
        np.testing.assert_allclose(res.qdot, gpm(J1, v1, J2, v2), atol=1e-6)
        np.testing.assert_allclose(J1 @ res.qdot, v1, atol=1e-7)


def test_redundant_case_matches_closed_form_in_task_space() -> None:
    """12 unknowns, 2 + 6 rows: both tasks met exactly, as by the closed form."""
    rng = np.random.default_rng(SEED + 1)
    J1, J2 = rng.normal(size=(2, 12)), rng.normal(size=(6, 12))
    v1, v2 = rng.normal(size=2), rng.normal(size=6)
    res = HQPSolver(np.full(12, 1e-4)).solve(
        [Level(J1, v1), Level(J2, v2)], -1e3 * np.ones(12), 1e3 * np.ones(12)
    )
    q = gpm(J1, v1, J2, v2)
    np.testing.assert_allclose(J1 @ res.qdot, J1 @ q, atol=1e-6)
    np.testing.assert_allclose(J2 @ res.qdot, J2 @ q, atol=1e-6)
    np.testing.assert_allclose(res.qdot, q, atol=1e-3)  # min-norm up to the small damping


def test_lower_level_never_degrades_higher_levels() -> None:
    """Adding a demanding level 3 leaves the level 1 and 2 residuals unchanged."""
    rng = np.random.default_rng(SEED + 2)
    lb, ub = -2.0 * np.ones(12), 2.0 * np.ones(12)
    solver = HQPSolver(np.full(12, 0.02))
    for _ in range(10):
        J1, J2, J3 = rng.normal(size=(2, 12)), rng.normal(size=(6, 12)), rng.normal(size=(6, 12))
        v1, v2, v3 = rng.normal(size=2), rng.normal(size=6), 50 * rng.normal(size=6)
        two = solver.solve([Level(J1, v1), Level(J2, v2)], lb, ub)
        three = solver.solve([Level(J1, v1), Level(J2, v2), Level(J3, v3)], lb, ub)
        np.testing.assert_allclose(J1 @ three.qdot, J1 @ two.qdot, atol=1e-8)
        np.testing.assert_allclose(J2 @ three.qdot, J2 @ two.qdot, atol=1e-8)
        assert np.linalg.norm(v3 - J3 @ three.qdot) < np.linalg.norm(v3 - J3 @ two.qdot)
        assert np.all(three.qdot >= lb - 1e-7) and np.all(three.qdot <= ub + 1e-7)


def test_bounds_hold_when_tasks_ask_for_more() -> None:
    rng = np.random.default_rng(SEED + 3)
    J1, J2 = rng.normal(size=(2, 12)), rng.normal(size=(6, 12))
    lb, ub = -0.1 * np.ones(12), 0.05 * np.ones(12)
    res = HQPSolver(np.full(12, 0.02)).solve(
        [Level(J1, 100 * rng.normal(size=2)), Level(J2, 100 * rng.normal(size=6))], lb, ub
    )
    assert np.all(res.qdot >= lb - 1e-7) and np.all(res.qdot <= ub + 1e-7)
    assert not res.failed


def test_null_space_is_orthonormal_and_annihilated() -> None:
    rng = np.random.default_rng(SEED + 4)
    A = rng.normal(size=(8, 12))
    Z = null_space(A)
    assert Z.shape == (12, 4)
    np.testing.assert_allclose(A @ Z, 0, atol=1e-12)
    np.testing.assert_allclose(Z.T @ Z, np.eye(4), atol=1e-12)
