"""Which simulations can still change an answer: the search's shortcut.

A grid port's own run decides its F; its F* needs all 12 neighbours feasible. So a
neighbour is simulated only while some grid port's F* is open (the port simulated and
feasible, no neighbour known infeasible, some unknown), in rounds (each open port's next
2^(r−1) unknown neighbours: 1, 2, 4, 8) so that what is simulated does not depend on which
worker finished first. Every F, F*, rank, ``best``, ``best_plain`` and Table I equal the
``exhaustive`` search's; a port without F* reports its known infeasible neighbours (a lower
bound) and how many were not simulated. Why it is sound: docs/method.md, ``search/needed.py``.
"""

from __future__ import annotations

from typing import Any

from .ranking import scored
from .summary import Key


def open_ports(
    grid: list[Key], neigh_of: dict[Key, list[Key]], results: dict[Key, dict[str, Any]]
) -> list[Key]:
    """Grid ports (in grid order) whose F* is still undecided (see the module)."""
    out = []
    for g in grid:
        r = results.get(g)
        if r is None or not scored(r):
            continue
        ns = neigh_of[g]
        if any(n in results and not scored(results[n]) for n in ns):
            continue
        if any(n not in results for n in ns):
            out.append(g)
    return out


def next_round(
    grid: list[Key], neigh_of: dict[Key, list[Key]], results: dict[Key, dict[str, Any]], n: int
) -> list[Key]:
    """The next round's locations: each open port's first ``n`` unknown neighbours, in
    grid order then neighbour order, each location once."""
    out: dict[Key, None] = {}
    for g in open_ports(grid, neigh_of, results):
        unknown = [k for k in neigh_of[g] if k not in results]
        out.update(dict.fromkeys(unknown[:n]))
    return list(out)


def upper_bound(
    grid: list[Key], neigh_of: dict[Key, list[Key]], results: dict[Key, dict[str, Any]]
) -> int:
    """How many distinct locations the search may still end up with (known ones
    included): every grid port, and the neighbours of grid ports not yet known to be
    without F* (not simulated yet, or open). The progress bar's total; it only shrinks."""
    keep: set[Key] = set(grid) | set(results)
    for g in grid:
        r = results.get(g)
        if r is not None and not scored(r):
            continue
        ns = neigh_of[g]
        if any(n in results and not scored(results[n]) for n in ns):
            continue  # F* null already, whatever the port itself gives
        keep.update(ns)
    return len(keep)
