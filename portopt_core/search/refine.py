"""Finer answers without the full fine grid: ``run_search(refine=True)``.

After the grid, the search scores a 1 cm / 1° lattice (:data:`FINE_Z_STEP_M`,
:data:`FINE_ALPHA_STEP_DEG`, anchored at the region's lower corner, clipped to it) only near
the best resilient ports, reusing every simulation: windows of ±:data:`WINDOW` lattice steps
round the :data:`SEEDS` best grid ports by F*, then round the best fine port while it has
unexplored lattice ports within ±WINDOW (at most :data:`MAX_CLIMBS` times).
``best_refined`` is the best by F* of every port scored. When it can miss:
docs/method.md, ``search/refine.py`` (and "Finer answers: --refine").
"""

from __future__ import annotations

import math
from typing import Any

from ..case.scene import Region
from .ranking import rank_key_resilient
from .summary import Key, key

#: The fine lattice [m], [deg].
FINE_Z_STEP_M = 0.01
FINE_ALPHA_STEP_DEG = 1.0
#: Grid ports whose surroundings are refined (best F* first).
SEEDS = 3
#: Half-width of a window in fine steps: ±3 covers a 5 cm / 5° grid cell round its port.
WINDOW = 3
#: Windows added round the best port found, at most.
MAX_CLIMBS = 8


def lattice(region: Region) -> tuple[list[float], list[float]]:
    """The fine lattice's z [m] and α [deg] values inside the region (its lower corner
    first; the region's own grid lies on it when its steps are multiples)."""
    nz = int(math.floor((region.z_max_m - region.z_min_m) / FINE_Z_STEP_M + 1e-9)) + 1
    na = int(math.floor((region.alpha_max_deg - region.alpha_min_deg) / FINE_ALPHA_STEP_DEG + 1e-9))
    zs = [region.z_min_m + i * FINE_Z_STEP_M for i in range(nz)]
    als = [region.alpha_min_deg + j * FINE_ALPHA_STEP_DEG for j in range(na + 1)]
    return zs, als


def window(region: Region, centre: Key) -> list[Key]:
    """The fine ports within ±WINDOW lattice steps of ``centre`` (in the region)."""
    zs, als = lattice(region)
    i0 = round((centre[0] - region.z_min_m) / FINE_Z_STEP_M)
    j0 = round((centre[1] - region.alpha_min_deg) / FINE_ALPHA_STEP_DEG)
    return [
        key(zs[i], als[j])
        for i in range(max(0, i0 - WINDOW), min(len(zs), i0 + WINDOW + 1))
        for j in range(max(0, j0 - WINDOW), min(len(als), j0 + WINDOW + 1))
    ]


def seeds(ports: list[dict[str, Any]]) -> list[Key]:
    """The grid ports refined first: the SEEDS best with a full F*."""
    ok = [p for p in ports if rank_key_resilient(p)[0] == 0]
    ok.sort(key=rank_key_resilient)
    return [key(p["z_m"], p["alpha_deg"]) for p in ok[:SEEDS]]
