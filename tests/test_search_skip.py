"""The search's shortcut (issue 13 §1): only the simulations that can change an answer.

First the bookkeeping on made-up results (which ports are still open, what the next
round holds, the progress bound, a port's block with neighbours not simulated), then a
real search of a 4-port region on the default case, once with the shortcut and once
exhaustive: every F, F*, rank, ``best``, ``best_plain`` and Table I identical, the known
neighbour results identical, and each count of infeasible neighbours consistent with the
exhaustive one.
"""

from __future__ import annotations

import itertools
from typing import Any

import pytest

from portopt_core.case.io import default_scene
from portopt_core.search import assemble_port, key, run_search
from portopt_core.search.compare import shortcut_differences
from portopt_core.search.needed import next_round, open_ports, upper_bound
from portopt_core.search.resilience import neighbours

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

METRICS = {
    "c_mean": 0.2,
    "c_max": 0.5,
    "dex_mean": 0.3,
    "dex_min": 0.1,
    "s_mean": 0.01,
    "s_max": 0.02,
    "F": -1.0,
}


def _run(z: float, a: float, feasible: bool) -> dict[str, Any]:
    return {
        "z_m": z,
        "alpha_deg": a,
        "feasible": feasible,
        "reason": "" if feasible else "reach: the arm cannot bring the tool to the port",
        "metrics": dict(METRICS) if feasible else None,
    }


GRID = [key(0.0, 100.0), key(0.0, 105.0), key(0.0, 110.0)]
NEIGH = {g: [key(*n) for n in neighbours(*g)] for g in GRID}


def test_a_port_is_open_while_its_f_star_can_still_exist():
    results = {g: _run(*g, True) for g in GRID}
    results[GRID[2]] = _run(*GRID[2], False)
    # Nothing known of the neighbours: the two feasible ports are open, the infeasible not.
    assert open_ports(GRID, NEIGH, results) == GRID[:2]
    # One infeasible neighbour closes a port (its F* is null whatever the others give).
    first = NEIGH[GRID[0]][0]
    results[first] = _run(*first, False)
    assert open_ports(GRID, NEIGH, results) == [GRID[1]]
    # All 12 neighbours known and feasible: decided (F* exists), no longer open.
    for n in NEIGH[GRID[1]]:
        results.setdefault(n, _run(*n, True))
    assert open_ports(GRID, NEIGH, results) == []


def test_rounds_take_one_two_four_then_eight_unknown_neighbours_per_open_port():
    results = {g: _run(*g, True) for g in GRID[:1]}
    grid = GRID[:1]
    taken = []
    for r in range(1, 6):
        nxt = next_round(grid, NEIGH, results, 2 ** (r - 1))
        taken.append(len(nxt))
        for n in nxt:
            results[n] = _run(*n, True)
    assert taken == [1, 2, 4, 5, 0]  # 12 in four rounds, then nothing left
    # In neighbour order, each location once even when two open ports share it.
    shared = {g: _run(*g, True) for g in GRID[:2]}
    nxt = next_round(GRID[:2], NEIGH, shared, 12)
    assert len(nxt) == len(set(nxt)) == len(set(NEIGH[GRID[0]]) | set(NEIGH[GRID[1]]))
    assert nxt[:12] == NEIGH[GRID[0]]


def test_the_progress_bound_only_shrinks_and_ends_at_what_was_simulated():
    results: dict = {}
    everything = set(GRID) | {n for g in GRID for n in NEIGH[g]}
    assert upper_bound(GRID, NEIGH, results) == len(everything)
    results[GRID[2]] = _run(*GRID[2], False)  # its neighbours are no longer needed for it
    b1 = upper_bound(GRID, NEIGH, results)
    assert b1 < len(everything)
    for g in GRID[:2]:
        results[g] = _run(*g, True)
    bad = NEIGH[GRID[0]][3]
    results[bad] = _run(*bad, False)
    b2 = upper_bound(GRID, NEIGH, results)
    assert b2 <= b1
    while nxt := next_round(GRID, NEIGH, results, 12):
        for n in nxt:
            results[n] = _run(*n, True)
    assert upper_bound(GRID, NEIGH, results) == len(results) <= b2


def test_a_block_with_neighbours_not_simulated_says_what_is_known():
    c = _run(0.0, 100.0, True)
    ns = NEIGH[key(0.0, 100.0)]
    full = [_run(*n, True) for n in ns]
    # All known: the paper's block, with no key for unknowns (old documents unchanged).
    block = assemble_port(c, full)["resilience"]
    assert block["F_star"] is not None and "unknown_neighbours" not in block
    # An infeasible neighbour known, three not simulated: F* null, known count, unknowns.
    part: list = [_run(*ns[0], False), *full[1:9], None, None, None]
    block = assemble_port(c, part)["resilience"]
    assert block["F_star"] is None and block["deltas"] is None
    assert block["infeasible_neighbours"] == 1 and block["unknown_neighbours"] == 3
    listed = block["neighbours"]
    assert [(n["z_m"], n["alpha_deg"]) for n in listed] == ns
    assert [n.get("simulated", True) for n in listed] == [True] * 9 + [False] * 3
    assert all(n["feasible"] is None and n["metrics"] is None for n in listed[9:])
    # Feasible so far but some unknown: F* still open, no block (not scored yet).
    assert assemble_port(c, [*full[:11], None])["resilience"] is None
    # An infeasible centre: its block needs no neighbour at all.
    bad = assemble_port(_run(0.0, 100.0, False), [None] * 12)["resilience"]
    assert bad["F_star"] is None and bad["unknown_neighbours"] == 12
    assert bad["infeasible_neighbours"] == 0


@pytest.fixture(scope="module")
def both():
    # z 0, α 110..125° on the default case: three ports with a full F* and one (125°)
    # feasible without F* (an infeasible neighbour off the grid), so the shortcut has to
    # find a witness in a later round and skip the rest.
    scene = default_scene().with_region(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=110.0, alpha_max_deg=125.0
    )
    fast = run_search(scene, workers=2).to_dict()
    full = run_search(scene, workers=2, exhaustive=True).to_dict()
    return fast, full


def test_the_shortcut_gives_every_answer_of_the_exhaustive_search(both):
    fast, full = both
    assert shortcut_differences(fast, full) == []
    st, sf = fast["stats"], full["stats"]
    assert sf["exhaustive"] and not st["exhaustive"] and sf["skipped"] == 0
    assert st["unique_locations"] == sf["unique_locations"] == sf["simulations"]
    # What was skipped is counted, and it is what was not simulated.
    assert st["skipped"] > 0 and st["simulations"] + st["skipped"] == st["unique_locations"]
    assert st["rounds"] >= 2
    # The region exercises every case: full F*, F* null with neighbours left out.
    blocks = [p["resilience"] for p in fast["ports"]]
    assert sum(b["F_star"] is not None for b in blocks) >= 2
    assert any(b.get("unknown_neighbours") for b in blocks)
    assert fast["best"] is not None


def test_the_comparison_catches_a_changed_answer(both):
    fast, full = both
    import copy

    bad = copy.deepcopy(fast)
    port = next(p for p in bad["ports"] if p["resilience"]["F_star"] is not None)
    port["resilience"]["F_star"] *= 1.0 + 1e-12
    assert shortcut_differences(bad, full)
    worse = copy.deepcopy(fast)
    worse["best"] = worse["best_plain"]
    assert "best" in shortcut_differences(worse, full) or fast["best"] == fast["best_plain"]


def test_a_location_is_simulated_only_if_some_answer_needed_it(both):
    fast, _ = both
    ports = {key(p["z_m"], p["alpha_deg"]): p for p in fast["ports"]}
    simulated = {
        key(n["z_m"], n["alpha_deg"])
        for p in fast["ports"]
        for n in p["resilience"]["neighbours"]
        if n.get("simulated", True)
    } - set(ports)
    # Each simulated neighbour belongs to a feasible grid port: a port that is itself
    # infeasible never asks for its neighbours.
    owners = {
        n: [g for g, p in ports.items() if n in {key(*m) for m in neighbours(*g)}]
        for n in simulated
    }
    assert all(any(ports[g]["feasible"] for g in gs) for gs in owners.values())
    # A feasible port without F* names its witness: a known infeasible neighbour.
    for p in fast["ports"]:
        b = p["resilience"]
        if p["feasible"] and b["F_star"] is None:
            assert b["infeasible_neighbours"] >= 1


def test_stats_add_up(both):
    fast, full = both
    for d in (fast, full):
        st = d["stats"]
        assert st["simulations"] + st["reused"] + st["skipped"] == st["unique_locations"]
    assert fast["stats"]["steps"] < full["stats"]["steps"]


@pytest.mark.parametrize("exhaustive", [False, True])
def test_without_resilience_there_is_nothing_to_skip(exhaustive):
    scene = default_scene().with_region(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=110.0, alpha_max_deg=115.0
    )
    st = run_search(scene, workers=1, resilience=False, exhaustive=exhaustive).stats
    assert st["skipped"] == 0 and st["simulations"] == st["unique_locations"] == 2


def test_rounds_are_deterministic():
    # The order in which workers finish never changes which locations a round holds.
    results = {g: _run(*g, True) for g in GRID}
    order = list(itertools.chain.from_iterable(NEIGH[g] for g in GRID))
    a = next_round(GRID, NEIGH, dict(results), 2)
    b = next_round(GRID, NEIGH, dict(reversed(list(results.items()))), 2)
    assert a == b and set(a) <= set(order)
