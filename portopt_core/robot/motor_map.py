"""Motor-to-joint maps of the Micro-IGES: q_u = f(θ_u) and L = ∂q_u/∂θ_u.

The paper's map (its reference [8]) is not available, so the map is pluggable
(:class:`MotorMap`); the controller only sees motor values θ_u and J_u = J_q·L. The
default, :class:`TendonCouplingMap`, is a smooth invertible tendon model: g(θ) = θ +
ε·sin θ (|ε| < 1) per bending motor, Elbow 2's tendon over Elbow 1 (q_e2 = g(θ_e2) −
κ·g(θ_e1)), Roll and Jaws direct; L is lower triangular with a positive diagonal, so f is
invertible everywhere. The model in full: docs/method.md, ``robot/motor_map.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

N_MOTORS = 5
MOTOR_NAMES = ("roll", "elbow1", "elbow2", "wrist", "jaws")


class MotorMap(ABC):
    """Maps the 5 IGES motor values θ_u [rad] to the 5 joint values q_u [rad]."""

    @abstractmethod
    def joints(self, theta: np.ndarray) -> np.ndarray:
        """q_u = f(θ_u) [rad]."""

    @abstractmethod
    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """L = ∂q_u/∂θ_u (5×5, dimensionless)."""

    def motors(self, q: np.ndarray, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
        """θ_u = f⁻¹(q_u) [rad] by Newton's method (the default maps are monotone)."""
        q = np.asarray(q, dtype=float)
        theta = q.copy()
        for _ in range(max_iter):
            r = self.joints(theta) - q
            if np.max(np.abs(r)) < tol:
                break
            theta = theta - np.linalg.solve(self.jacobian(theta), r)
        return theta

    def motor_box(self, q_lower: np.ndarray, q_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motor limits [rad] that keep every joint inside [q_lower, q_upper].

        Valid as is for decoupled, monotone maps; coupled maps override it.
        """
        return self.motors(q_lower), self.motors(q_upper)


class IdentityMap(MotorMap):
    """Direct drive: θ_u = q_u, L = I."""

    def joints(self, theta: np.ndarray) -> np.ndarray:
        return np.asarray(theta, dtype=float).copy()

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        return np.eye(N_MOTORS)


@dataclass(frozen=True)
class TendonCouplingMap(MotorMap):
    """Default smooth tendon-coupling model (see module docstring).

    Attributes:
        epsilon: capstan nonlinearity ε, |ε| < 1 (dimensionless).
        kappa: Elbow 1 → Elbow 2 coupling κ (dimensionless).
    """

    epsilon: float = 0.1
    kappa: float = 0.15

    def __post_init__(self) -> None:
        if not abs(self.epsilon) < 1.0:
            raise ValueError(f"epsilon must satisfy |epsilon| < 1, got {self.epsilon}")

    def _g(self, t: np.ndarray) -> np.ndarray:
        return t + self.epsilon * np.sin(t)

    def _dg(self, t: np.ndarray) -> np.ndarray:
        return 1.0 + self.epsilon * np.cos(t)

    def joints(self, theta: np.ndarray) -> np.ndarray:
        th = np.asarray(theta, dtype=float)
        g = self._g(th)
        return np.array([th[0], g[1], g[2] - self.kappa * g[1], g[3], th[4]])

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        th = np.asarray(theta, dtype=float)
        dg = self._dg(th)
        L = np.zeros((N_MOTORS, N_MOTORS))
        L[0, 0] = 1.0
        L[1, 1] = dg[1]
        L[2, 1] = -self.kappa * dg[1]
        L[2, 2] = dg[2]
        L[3, 3] = dg[3]
        L[4, 4] = 1.0
        return L

    def motor_box(self, q_lower: np.ndarray, q_upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Motor box that keeps every joint in its range for every motor value in the box.

        Elbow 2 sees g(θ_e2) − κ·g(θ_e1), so its own motor range is shrunk by the
        largest |κ·g(θ_e1)| the Elbow 1 box allows (symmetric ranges assumed).
        """
        lo = np.asarray(q_lower, dtype=float)
        hi = np.asarray(q_upper, dtype=float)
        inv = np.vectorize(self._g_inverse)
        t_lo, t_hi = inv(lo), inv(hi)
        for direct in (0, 4):  # roll and jaws are direct drives
            t_lo[direct], t_hi[direct] = lo[direct], hi[direct]
        couple = self.kappa * max(abs(lo[1]), abs(hi[1]))
        t_lo[2] = self._g_inverse(lo[2] + couple)
        t_hi[2] = self._g_inverse(hi[2] - couple)
        return t_lo, t_hi

    def _g_inverse(self, q: float) -> float:
        t = float(q)
        for _ in range(50):
            r = t + self.epsilon * np.sin(t) - q
            if abs(r) < 1e-14:
                break
            t -= r / (1.0 + self.epsilon * np.cos(t))
        return t


def default_motor_map() -> MotorMap:
    """The documented default map (tendon coupling, ε = 0.1, κ = 0.15)."""
    return TendonCouplingMap()
