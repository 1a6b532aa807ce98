"""Resilience to placement error: the paper's Algorithm 1 (pure functions).

For a port L0 = (z0, α0) the 12 neighbours are the four diagonal corners
(z0 ± l_z, α0 ± l_α) for (l_z, l_α) ∈ {(1 cm, 1°), (3 cm, 3°), (5 cm, 5°)}.
Δ1..Δ6 are the largest absolute deviations of the six aggregates from L0's and

    c̄* = c̄·Δ1, c_M* = c_M·Δ2, δ̄* = δ̄/Δ3, δ_m* = δ_m/Δ4, s̄* = s̄·Δ5, s_M* = s_M·Δ6,
    F* = −f_c*·f_d*·f_s*   ( = F / (Δ1·Δ2·Δ3·Δ4·Δ5·Δ6) ).

The paper's line δ_m* = δ̄_0/Δ4 is a typo (its own Table I confirms δ_m,0/Δ4).
Each Δ is floored at DELTA_FLOOR before use so that a port whose neighbours are
identical to it does not get an infinite score.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..sim.scores import Aggregates, fitness

#: (l_z [m], l_α [deg]) of the three neighbouring regions.
NEIGHBOUR_SIZES = ((0.01, 1.0), (0.03, 3.0), (0.05, 5.0))
#: Floor of each Δ (same units as its measure).
DELTA_FLOOR = 1e-12


def neighbours(
    z_m: float, alpha_deg: float, sizes: Sequence[tuple[float, float]] = NEIGHBOUR_SIZES
) -> list[tuple[float, float]]:
    """The 12 neighbours (z [m], α [deg]) of a port, in the paper's order L1..L4 per size."""
    out = []
    for lz, la in sizes:
        out += [
            (z_m + lz, alpha_deg + la),
            (z_m - lz, alpha_deg + la),
            (z_m - lz, alpha_deg - la),
            (z_m + lz, alpha_deg - la),
        ]
    return [(round(z, 9), round(a, 9)) for z, a in out]


def deltas(center: Aggregates, others: Sequence[Aggregates]) -> np.ndarray:
    """Δ1..Δ6: largest |measure(neighbour) − measure(center)| for each of the six aggregates."""
    c = np.array(center.as_tuple())
    o = np.array([a.as_tuple() for a in others])
    return np.max(np.abs(o - c), axis=0)


def penalised(center: Aggregates, d: Sequence[float]) -> tuple[float, ...]:
    """The penalised aggregates (c̄*, c_M*, δ̄*, δ_m*, s̄*, s_M*)."""
    dd = np.maximum(np.asarray(d, dtype=float), DELTA_FLOOR)
    c_mean, c_max, d_mean, d_min, s_mean, s_max = center.as_tuple()
    return (
        c_mean * dd[0],
        c_max * dd[1],
        d_mean / dd[2],
        d_min / dd[3],
        s_mean * dd[4],
        s_max * dd[5],
    )


def resilient_fitness(center: Aggregates, d: Sequence[float]) -> float:
    """F* of Algorithm 1."""
    return fitness(penalised(center, d))
