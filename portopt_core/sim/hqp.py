"""Hierarchical quadratic programming (HQP) over joint/motor velocities: the reference path.

For levels n = 1..N (highest first): min ½‖ṽ_n − J_n q̇‖² + ½‖Λ q̇‖² (+ a weighted extra
term) s.t. J_k q̇ = J_k q̇_k for every k < n and lb ≤ q̇ ≤ ub, the equalities imposed
exactly by q̇ = q̇_{n−1} + Z w (Z an orthonormal null-space basis, SVD). :func:`build_level`
builds a level, :meth:`HQPSolver.solve` solves it. Backends (``BACKENDS``): "daqp" through
qpsolvers (default), "proxsuite" (persistent, warm-started), "qpsolvers-proxqp" (the
benchmarks' baseline); a failed level (for proxsuite also the box violated by > 1e-7)
falls back to daqp, then keeps the higher level's solution (counted). The compiled path
(:mod:`.step_kernel`) solves the same problems. Why: docs/method.md, ``sim/hqp.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import proxsuite

from ..errors import SolverError

_RANK_TOL = 1e-10
#: "daqp" and "qpsolvers-proxqp" go through qpsolvers' generic solve_qp (a fresh problem
#: every call; the latter is the naive baseline the benchmarks compare with); "proxsuite"
#: keeps one warm-started dense QP per level and size.
BACKENDS = ("daqp", "proxsuite", "qpsolvers-proxqp")
_BOX_TOL = 1e-7


class Level(NamedTuple):
    """One priority level: rows J (m×n) should produce the velocity v (m,).

    ``extra`` optionally adds a weighted secondary term (J_e, v_e, w) to this
    level's objective (used for the IGES posture term on the last level).
    """

    J: np.ndarray
    v: np.ndarray
    extra: tuple[np.ndarray, np.ndarray, float] | None = None


class Objective(NamedTuple):
    """A QP objective ½ xᵀ H x + gᵀ x."""

    H: np.ndarray
    g: np.ndarray


def build_level(level: Level, damping: np.ndarray) -> Objective:
    """Objective of a level in q̇ (before the null-space reduction)."""
    J, v = level.J, level.v
    H = J.T @ J + np.diag(damping**2)
    g = -J.T @ v
    if level.extra is not None:
        Je, ve, w = level.extra
        H = H + w * Je.T @ Je
        g = g - w * Je.T @ ve
    return Objective(H, g)


def null_space(A: np.ndarray, tol: float = _RANK_TOL) -> np.ndarray:
    """Orthonormal basis (n×m) of the null space of A; rank from singular values > tol."""
    n = A.shape[1]
    if A.shape[0] == 0:
        return np.eye(n)
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(s > tol))
    return Vt[rank:].T.copy()


@dataclass
class HQPResult:
    """Solution of one HQP call.

    Attributes:
        qdot: final velocity q̇* [rad/s] (the last level's solution).
        per_level: q̇_n after each level n.
        fallbacks: levels (1-based) where proxsuite failed and a fallback was used.
        failed: levels where every solver failed (the higher level's solution was kept).
    """

    qdot: np.ndarray
    per_level: list[np.ndarray]
    fallbacks: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)


class HQPSolver:
    """Solves a stack of levels with persistent, warm-started proxsuite QPs.

    Args:
        damping: Λ's diagonal (n,) [dimensionless weights on q̇].
    """

    def __init__(self, damping: np.ndarray, eps_abs: float = 1e-9, backend: str = "daqp") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.backend = backend
        self.damping = np.asarray(damping, dtype=float)
        self.n = self.damping.size
        self.eps_abs = eps_abs
        self._qps: dict[tuple[int, int, bool], proxsuite.proxqp.dense.QP] = {}
        self.calls = 0

    def _qp(self, level: int, m: int, boxed: bool) -> tuple[proxsuite.proxqp.dense.QP, bool]:
        key = (level, m, boxed)
        qp = self._qps.get(key)
        fresh = qp is None
        if fresh:
            if boxed:
                qp = proxsuite.proxqp.dense.QP(m, 0, 0, box_constraints=True)
            else:
                qp = proxsuite.proxqp.dense.QP(m, 0, self.n)
            qp.settings.eps_abs = self.eps_abs
            qp.settings.eps_rel = 0.0
            # Bounded effort: proxsuite has been seen to spin without end on degenerate
            # levels (many active bounds); a capped solve falls back to daqp instead.
            qp.settings.max_iter = 300
            qp.settings.max_iter_in = 300
            qp.settings.verbose = False
            self._qps[key] = qp
        return qp, fresh

    def _solve_reduced(
        self,
        level: int,
        H: np.ndarray,
        g: np.ndarray,
        Z: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        rows: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray | None, bool]:
        """Solve min ½wᵀHw + gᵀw s.t. l ≤ Z w ≤ u (and A w ≥ b for ``rows`` = (A, b), in
        w already). Returns (w or None, used_fallback)."""
        if rows is not None:
            # Inequality rows (the avoidance dampers) go to daqp, whatever the backend.
            return self._qpsolvers(H, g, Z, l, u, "daqp", rows), False
        m = H.shape[0]
        identity = m == self.n and np.array_equal(Z, np.eye(self.n))
        if self.backend == "qpsolvers-proxqp":
            w = self._qpsolvers(H, g, Z, l, u, "proxqp")
            if w is not None:
                return w, False
            return self._daqp(H, g, Z, l, u), True
        if self.backend == "daqp":
            w = self._daqp(H, g, Z, l, u)
            if w is not None:
                return w, False
            return None, True
        qp, fresh = self._qp(level, m, identity)
        try:
            if identity:
                if fresh:
                    qp.init(H, g, None, None, None, None, None, l, u)
                else:
                    qp.settings.initial_guess = (
                        proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                    )
                    qp.update(H, g, None, None, None, None, None, l, u)
            else:
                if fresh:
                    qp.init(H, g, None, None, Z, l, u)
                else:
                    qp.settings.initial_guess = (
                        proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                    )
                    qp.update(H, g, None, None, Z, l, u)
            qp.solve()
            w = np.array(qp.results.x)
            ok = qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
        except Exception:  # proxsuite raises on malformed updates; treat as a failed level
            ok, w = False, None
        if ok and w is not None and np.all(np.isfinite(w)):
            zw = Z @ w
            if np.all(zw >= l - _BOX_TOL) and np.all(zw <= u + _BOX_TOL):
                return w, False
        # Fallback: daqp (dual active set), which handles many active bounds well.
        return self._daqp(H, g, Z, l, u), True

    @classmethod
    def _daqp(
        cls, H: np.ndarray, g: np.ndarray, Z: np.ndarray, l: np.ndarray, u: np.ndarray
    ) -> np.ndarray | None:
        return cls._qpsolvers(H, g, Z, l, u, "daqp")

    @staticmethod
    def _qpsolvers(
        H: np.ndarray,
        g: np.ndarray,
        Z: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        solver: str,
        rows: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> np.ndarray | None:
        import qpsolvers  # here: it pulls in scipy.sparse (~0.1 s) for the reference paths only

        try:
            G = np.vstack([Z, -Z])
            h = np.concatenate([u, -l])
            if rows is not None:  # A w ≥ b as −A w ≤ −b
                G = np.vstack([G, -rows[0]])
                h = np.concatenate([h, -rows[1]])
            w = qpsolvers.solve_qp(H, g, G, h, solver=solver)
        except Exception:
            return None
        if w is None or not np.all(np.isfinite(w)):
            return None
        return np.asarray(w)

    def solve(
        self,
        levels: list[Level | Callable[[np.ndarray], Level]],
        lb: np.ndarray,
        ub: np.ndarray,
        rows: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> HQPResult:
        """Solve the stack; lb ≤ q̇ ≤ ub [rad/s] must be a non-empty box.

        A level may be a callable that builds the Level from the higher levels'
        solution q̇_{n−1} (the obstacle level needs it for the direction of motion).
        ``rows`` = (A (m×n), b (m,)): inequalities A q̇ ≥ b held at every level beside the
        box, like it (the avoidance dampers); a level they leave empty fails.
        """
        self.calls += 1
        n = self.n
        if rows is not None and not len(rows[1]):
            rows = None  # no row: the problems without any (the same bits)
        qdot = np.clip(np.zeros(n), lb, ub)
        per_level: list[np.ndarray] = []
        fallbacks: list[int] = []
        failed: list[int] = []
        higher: list[np.ndarray] = []
        for k, spec in enumerate(levels, start=1):
            level = spec(qdot) if callable(spec) else spec
            obj = build_level(level, self.damping)
            Z = null_space(np.vstack(higher)) if higher else np.eye(n)
            if Z.shape[1] == 0:
                per_level.append(qdot.copy())
                higher.append(level.J)
                continue
            Hr = Z.T @ obj.H @ Z
            gr = Z.T @ (obj.H @ qdot + obj.g)
            reduced = None if rows is None else (rows[0] @ Z, rows[1] - rows[0] @ qdot)
            w, fb = self._solve_reduced(k, Hr, gr, Z, lb - qdot, ub - qdot, reduced)
            if fb:
                fallbacks.append(k)
            if w is None:
                failed.append(k)
            else:
                qdot = qdot + Z @ w
            per_level.append(qdot.copy())
            higher.append(level.J)
        if not np.all(np.isfinite(qdot)):
            raise SolverError("HQP produced a non-finite velocity")
        return HQPResult(qdot, per_level, fallbacks, failed)
