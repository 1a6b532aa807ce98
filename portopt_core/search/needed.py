"""Which simulations can still change an answer (issue 13 §1): the search's shortcut.

A grid port's own run decides its F (and the plain ranking, Table I's rows); its F*
needs all 12 neighbours feasible. So a neighbour matters only while some grid port's
F* is still open:

* the port itself is simulated and feasible (scored), and
* none of its neighbours is known to be infeasible, and
* some neighbour is still unknown.

Once one neighbour of a port is infeasible its F* is null whatever the others give, and
an infeasible port has no F* at all: their remaining neighbours are skipped unless
another open port needs them. Every F, every F*, ``best``, ``best_plain``, the ranks
and Table I are then exactly what simulating everything gives (``exhaustive``; tested
in tests/test_search_skip.py); what cannot be known without the skipped runs, the
exact number of infeasible neighbours of a port without F*, is reported as known (a
lower bound) with the number of neighbours not simulated (docs/method.md).

The neighbours of open ports are simulated in rounds, so that the set simulated, and
hence every number in the output, does not depend on which worker finished first: in
round r each open port contributes its next 2^(r-1) unknown neighbours (1, 2, 4, 8: at
most 4 rounds for 12 neighbours). A witness (an infeasible neighbour) found in one
round spares the port's remaining neighbours in the next.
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
