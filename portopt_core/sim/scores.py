"""Per-step scores and their aggregates (pure functions).

Units: Jacobian linear rows in m/rad, angular rows dimensionless, velocities in
m/s and rad/s. Every score depends on these units and on Λ and dt; a search fixes
them and records them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: Singular values at or below this are treated as zero in pseudo-inverses and
#: determinants (the 1/n_j root would otherwise turn round-off into plausible numbers).
SINGULAR_TOL = 1e-9
#: Floor for divisions in the fitness: guards an exact 0 only (penalised products reach 1e-20).
DIV_FLOOR = 1e-300


def repulsive_velocity(d: np.ndarray, k1: float = 20.0, k2: float = 5.0, delta: float = 0.05):
    """The paper's Eq. (4): v_rep = k1·exp(−k2·dᵀd/δ²)·d/‖d‖ [m/s].

    Args:
        d: vector from the organ's centre to the tool point [m].
        k1: field strength [m/s]; k2: extension (dimensionless); delta: bounding radius δ [m].
    """
    dd = float(d @ d)
    norm = np.sqrt(dd)
    if norm < 1e-12:
        return np.zeros(3)
    return k1 * np.exp(-k2 * dd / delta**2) * d / norm


def step_cost(
    v_rcm: np.ndarray, J_rcm: np.ndarray, v_p: np.ndarray, J_tip: np.ndarray, qdot: np.ndarray
) -> float:
    """c_t = ½‖ṽ_RCM − J_RCM q̇*‖ + ½‖ṽ_P − J_tot q̇*‖ (norms, not squares)."""
    return 0.5 * float(np.linalg.norm(v_rcm - J_rcm @ qdot)) + 0.5 * float(
        np.linalg.norm(v_p - J_tip @ qdot)
    )


def pinv(J: np.ndarray, tol: float = SINGULAR_TOL) -> np.ndarray:
    """Moore–Penrose pseudo-inverse with an explicit singular-value threshold."""
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    inv = np.where(s > tol, 1.0 / np.where(s > tol, s, 1.0), 0.0)
    return (Vt.T * inv) @ U.T


def multitask_dexterity(
    J1: np.ndarray, J2: np.ndarray, penalty: np.ndarray, n_joints: int | None = None
) -> float:
    """Multitask manipulability δ_t of the prioritised pair (J1, J2).

    Columns are scaled by the joint-limit penalty s_j first. With the
    gradient-projection solution q̇ = A·[ṽ1; ṽ2], q̇ᵀq̇ = ṽᵀHṽ, H = AᵀA, we return
    the ellipsoid's volume δ = det(H)^(−1/n_j) computed as
    (det(J1 J1ᵀ)·det(J2 P1 J2ᵀ))^(1/n_j) (cheaper, same value), n_j = 12 by default.
    A single task gives back (det(J Jᵀ))^(1/n_j), the classic manipulability.
    """
    n = J1.shape[1] if n_joints is None else n_joints
    J1s = J1 * penalty
    J2s = J2 * penalty
    log_det = 0.0
    _, s1, Vt1 = np.linalg.svd(J1s, full_matrices=False)
    if np.any(s1 <= SINGULAR_TOL):
        return 0.0
    log_det += 2.0 * float(np.sum(np.log(s1)))
    if J2s.shape[0]:
        V1 = Vt1.T  # row space of J1s
        J2P1 = J2s - (J2s @ V1) @ V1.T
        s2 = np.linalg.svd(J2P1, compute_uv=False)
        if np.any(s2 <= SINGULAR_TOL):
            return 0.0
        log_det += 2.0 * float(np.sum(np.log(s2)))
    return float(np.exp(log_det / n))


def multitask_dexterity_from_A(
    J1: np.ndarray, J2: np.ndarray, penalty: np.ndarray, n_joints: int | None = None
) -> float:
    """Reference implementation through A and H = AᵀA (slow; for tests)."""
    n = J1.shape[1] if n_joints is None else n_joints
    J1s, J2s = J1 * penalty, J2 * penalty
    J1p = pinv(J1s)
    P1 = np.eye(J1s.shape[1]) - J1p @ J1s
    J2P1p = pinv(J2s @ P1)
    A = np.hstack([J1p - J2P1p @ J2s @ J1p, J2P1p])
    H = A.T @ A
    det = max(float(np.linalg.det(H)), 0.0)
    if det <= 0.0:
        return 0.0
    return float(det ** (-1.0 / n))


@dataclass(frozen=True)
class Aggregates:
    """The six aggregates of one run (the paper's c̄, c_M, δ̄, δ_m, s̄, s_M) and F."""

    c_mean: float
    c_max: float
    dex_mean: float
    dex_min: float
    s_mean: float
    s_max: float

    @property
    def F(self) -> float:
        """F = −f_c·f_d·f_s with f_c = 1/(c̄·c_M), f_d = δ̄·δ_m, f_s = 1/(s̄·s_M)."""
        return fitness(self.as_tuple())

    def as_tuple(self) -> tuple[float, float, float, float, float, float]:
        return (self.c_mean, self.c_max, self.dex_mean, self.dex_min, self.s_mean, self.s_max)

    def to_dict(self) -> dict[str, float]:
        d = asdict(self)
        d["F"] = self.F
        return d


def aggregate(c: np.ndarray, dex: np.ndarray, s: np.ndarray) -> Aggregates:
    """Aggregates of the per-step series (scored steps only)."""
    return Aggregates(
        float(np.mean(c)),
        float(np.max(c)),
        float(np.mean(dex)),
        float(np.min(dex)),
        float(np.mean(s)),
        float(np.max(s)),
    )


def fitness(a: tuple[float, float, float, float, float, float]) -> float:
    """F = −(1/(c̄ c_M))·(δ̄ δ_m)·(1/(s̄ s_M)); denominators floored at DIV_FLOOR."""
    c_mean, c_max, d_mean, d_min, s_mean, s_max = a
    f_c = 1.0 / max(c_mean * c_max, DIV_FLOOR)
    f_d = d_mean * d_min
    f_s = 1.0 / max(s_mean * s_max, DIV_FLOOR)
    return -f_c * f_d * f_s
