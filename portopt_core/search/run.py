"""``run_search``: the grid search over the permitted region with resilience
(Algorithm 1), and its result."""

from __future__ import annotations

import os
import sqlite3
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .. import __version__, testing
from ..case.scene import Scene
from ..sim.controller_cache import COMPILING, controller_compiled
from ..sim.simulate import ControllerConfig, Simulator
from .backends import _batches, _run_dask, _run_local
from .needed import next_round, upper_bound
from .pool import PORT_TIMEOUT_S, WorkerPool, default_workers
from .ranking import (
    assemble_port,
    best_by,
    no_resilient_reason,
    rank_key_plain,
    rank_key_resilient,
    table_one,
)
from .refine import FINE_ALPHA_STEP_DEG, FINE_Z_STEP_M, MAX_CLIMBS
from .refine import seeds as refine_seeds
from .refine import window as refine_window
from .resilience import neighbours
from .result import OWN_POOL_GRACE_S, SearchResult
from .store import ResultStore, case_key
from .summary import Key, key, summarise


def run_search(
    scene: Scene,
    *,
    resilience: bool = True,
    workers: int | None = None,
    config: ControllerConfig | None = None,
    store_path: str | os.PathLike[str] | None = None,
    on_result: Callable[[dict[str, Any], int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: bool = False,
    batch_size: int = 2,
    dask_address: str | None = None,
    pool: WorkerPool | None = None,
    compute: bool = True,
    port_timeout_s: float | None = PORT_TIMEOUT_S,
    exhaustive: bool = False,
    refine: bool = False,
    prove: Callable[[Key], dict[str, Any] | None] | None = None,
) -> SearchResult:
    """Simulate every grid port (and its 12 neighbours) and rank them.

    Best-first (grid ports before neighbours, one-port first batches). A port whose simulation
    raises, runs past ``port_timeout_s`` [s] (local workers; None: no limit) or whose worker
    dies twice is marked infeasible (``fault``) and the search goes on. ``store_path``: SQLite
    store, reused and written as results arrive (fault-marked ports never); ``on_result(summary,
    done, total)`` in this process; ``should_stop()`` polled between results (cancels);
    ``pool``: a warm :class:`WorkerPool` (default: one for this search); ``dask_address``: a
    dask scheduler instead; ``compute=False``: stored runs only; ``exhaustive``: every
    neighbour (same answers); ``refine``: also the fine lattice (needs resilience);
    ``prove(key)``: a location's summary known without simulating it (a port proven out
    of reach), or None; not used with ``exhaustive``, counted in ``stats.proved``.
    Every argument in full: docs/method.md, ``search/run.py``.
    """
    if scene.robot.base_grid is not None:
        # Candidate bases: each searched as its own case by this function (module .bases).
        from .bases import search_bases

        return search_bases(
            scene, run=run_search, resilience=resilience, workers=workers, config=config,
            store_path=store_path, on_result=on_result, should_stop=should_stop,
            progress=progress, batch_size=batch_size, dask_address=dask_address, pool=pool,
            compute=compute, port_timeout_s=port_timeout_s, exhaustive=exhaustive,
            refine=refine,
        )  # fmt: skip
    t0 = time.perf_counter()
    config = config or ControllerConfig()
    if pool is None and dask_address is None:
        pool = testing.shared_pool()  # None outside the test harness
    workers = pool.workers if pool is not None else (workers or default_workers())
    grid = [key(z, a) for z, a in scene.region.ports()]
    grid_set = set(grid)
    neigh_of: dict[Key, list[Key]] = {}
    todo: list[Key] = list(dict.fromkeys(grid))
    if resilience:
        seen = set(todo)
        for g in grid:
            ns = [key(z, a) for z, a in neighbours(*g)]
            neigh_of[g] = ns
            for n in ns:
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
    requested = len(grid) + sum(len(v) for v in neigh_of.values())

    scene_doc = scene.to_dict()
    config_doc = config.to_dict()
    results: dict[Key, dict[str, Any]] = {}
    store = ResultStore(store_path) if store_path else None
    case = case_key(scene_doc, config_doc)
    reused = 0
    if store is not None:
        store.put_case(case, scene_doc, config_doc, resilience=resilience)
        stored = store.runs(case, software_version=__version__)
        for k in todo:
            hit = stored.get(k)
            if hit is not None:
                results[k] = hit
                reused += 1
    # The shortcut (module .needed): grid ports first, then only the neighbours whose
    # result can still change an F*, in rounds. Without resilience there is nothing to
    # skip; exhaustive simulates every location.
    shortcut = resilience and not exhaustive
    done = len(results)
    # Every port scored like a grid port: the grid, then (refine) the fine windows.
    scored_ports: list[Key] = list(grid)
    everything: dict[Key, None] = dict.fromkeys(todo)

    def total_now() -> int:
        return upper_bound(scored_ports, neigh_of, results) if shortcut else len(everything)

    total = total_now()

    client = None
    if dask_address is not None and compute and len(results) < len(todo):
        from distributed import Client

        # Connect before any progress output, so a bad address is one clean error.
        client = Client(dask_address, timeout="10s")

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=total,
            initial=done,
            unit="sim",
            desc="simulations",
            leave=True,
            dynamic_ncols=True,
        )

    steps = 0
    faults = 0
    store_broken = False
    # Seconds from the start to the first port result (a stored one counts: it is what
    # the caller sees first); None until there is one.
    first_result_s: float | None = None
    compiling = (
        _CompileNote.start(bar, t0)
        if bar is not None and compute and client is None and pool is None
        else None
    )

    def first_result() -> None:
        nonlocal first_result_s
        if first_result_s is None:
            first_result_s = time.perf_counter() - t0
            if compiling is not None:
                compiling.stop()

    def deliver(summary: dict[str, Any]) -> None:
        nonlocal done, steps, faults, store_broken, total
        k = key(summary["z_m"], summary["alpha_deg"])
        if k in results:  # a lost batch's partner already arrived (never twice)
            return
        summary = dict(summary, grid=k in grid_set)
        results[k] = summary
        first_result()
        steps += summary.get("steps") or 0
        if summary.get("fault"):
            faults += 1
        elif store is not None and not store_broken and not summary.get("proved"):
            # (A proven result is not a simulation's: an exhaustive search must not reuse it.)
            try:
                store.put(case, *k, {kk: vv for kk, vv in summary.items() if kk != "grid"})
            except sqlite3.Error as err:
                # Disk full, file locked for longer than the busy timeout...: the search
                # is worth more than its cache. Say so once and go on without storing.
                store_broken = True
                sys.stderr.write(
                    f"warning: result store {store_path}: cannot write ({err}); the search "
                    "goes on without storing its results\n"
                )
        done += 1
        if shortcut:
            total = total_now()
        if bar is not None:
            if bar.total != total:
                bar.total = total
                bar.refresh()
            bar.update(1)
        if on_result is not None:
            on_result(summary, done, total)

    for k in list(results):
        first_result()
        if on_result is not None:
            on_result(dict(results[k], grid=k in grid_set), done, total)

    cancelled = False
    counts = {"worker_deaths": 0, "pool_restarts": 0, "timeouts": 0}
    own = pool is None
    use: WorkerPool | None = pool
    rounds = 0

    def simulate(keys: list[Key]) -> None:
        """One round: these locations, on the chosen back-end (sets ``cancelled``)."""
        nonlocal cancelled, workers, use, rounds
        keys = [k for k in dict.fromkeys(keys) if k not in results]
        if not keys or not compute or cancelled:
            return
        if prove is not None and not exhaustive:
            keys = [k for k in keys if not _proved(k)]
            if not keys:
                return
        rounds += 1
        if client is not None:
            cancelled, workers = _run_dask(
                client, scene, scene_doc, config_doc, keys, batch_size, deliver, should_stop
            )
            return
        batches = _batches(keys, batch_size, first=workers if rounds == 1 else 0)
        if use is None:
            use = WorkerPool(min(workers, len(batches)), warm=None)
        use.port_timeout_s = port_timeout_s
        cancelled, c = _run_local(use, scene, scene_doc, config_doc, batches, deliver, should_stop)
        for name, v in c.items():
            counts[name] += v

    proved = 0

    def _proved(k: Key) -> bool:
        """Deliver location k's result if ``prove`` knows it without a simulation."""
        nonlocal proved
        known = prove(k) if prove is not None else None
        if known is None:
            return False
        proved += 1
        deliver(known)
        return True

    def score(new_ports: list[Key]) -> None:
        """Score ports like grid ports: the ports, then (shortcut) rounds of the neighbours
        that can still change an F*: each open port's next 1, 2, 4, 8 (module .needed);
        exhaustive: every neighbour at once."""
        for g in new_ports:
            if resilience and g not in neigh_of:
                neigh_of[g] = [key(z, a) for z, a in neighbours(*g)]
        have = set(scored_ports)
        scored_ports.extend(k for k in dict.fromkeys(new_ports) if k not in have)
        if not shortcut:
            extra = [n for g in new_ports for n in neigh_of.get(g, [])]
            everything.update(dict.fromkeys([*new_ports, *extra]))
            simulate([*new_ports, *extra])
            return
        simulate(new_ports)
        for r in range(4):
            if cancelled:
                return
            simulate(next_round(scored_ports, neigh_of, results, 2**r))

    def assemble_at(k: Key) -> dict[str, Any] | None:
        """Port k's entry as the search JSON has it (None: not simulated)."""
        if k not in results:
            return None
        c = {kk: vv for kk, vv in results[k].items() if kk != "grid"}
        if not resilience:
            return dict(c, resilience=None)
        return assemble_port(c, [results.get(n) for n in neigh_of[k]])

    refined: dict[str, Any] | None = None
    grid_skipped = grid_done = grid_proved = 0
    try:
        score(grid)
        # The grid's own problem ends here: what it skipped, what it simulated.
        grid_skipped, grid_done, grid_proved = len(todo) - total_now(), done, proved
        if refine and resilience and compute and not cancelled:
            refined = _refine(scene, grid, assemble_at, score, lambda: cancelled)
    finally:
        if own and use is not None:
            # Our own pool: no worker outlives the search. A search that ran to its end
            # has no batch left running; after a cancel, an error or a second Ctrl-C the
            # running batches' results are dropped anyway, so they get a short grace, not
            # a wait that could outlast the 10 s a service manager gives a stopping
            # process.
            use.shutdown(grace_s=OWN_POOL_GRACE_S)
        if client is not None:
            client.close()
        if compiling is not None:
            compiling.stop()
        if bar is not None:
            bar.close()
        if store is not None:
            store.close()

    # A neighbour not simulated is None in assemble_at: skipped (no answer depends on
    # it) or not reached before a cancel; assemble_port says what is known then.
    ports = [p for p in (assemble_at(g) for g in grid) if p is not None]
    rank_key = rank_key_resilient if resilience else rank_key_plain
    order = sorted(range(len(ports)), key=lambda i: rank_key(ports[i]))
    for r, i in enumerate(order, start=1):
        ports[i]["rank"] = r
    best_plain = best_by(ports, rank_key_plain)
    best = best_by(ports, rank_key_resilient) if resilience else best_plain
    wall = time.perf_counter() - t0
    stats = {
        "simulations": grid_done - reused - grid_proved,
        "requested_simulations": requested,
        "unique_locations": len(todo),
        "shared_with_grid_or_other_neighbours": requested - len(todo),
        # Locations not simulated because no F, F* or ranking depends on them (module
        # .needed); 0 with exhaustive or without resilience. After a cancel, locations
        # still needed and not reached are not counted here.
        "skipped": grid_skipped,
        "exhaustive": not shortcut,
        "rounds": rounds,
        "steps": steps,
        "wall_s": wall,
        "first_result_s": first_result_s,
        "workers": workers,
        "backend": "dask" if dask_address is not None else "local",
        "reused": reused,
        "faults": faults,
        "worker_deaths": counts["worker_deaths"],
        "pool_restarts": counts["pool_restarts"],
        "timeouts": counts["timeouts"],
        "grid_ports": len(grid),
        "feasible_ports": sum(1 for p in ports if p["feasible"]),
        "dt_s": scene.task.dt_s,
        "damping": [config.damping_arm, config.damping_iges],
        # Why no port has an F*, in one line with counts (ranking.no_resilient_reason);
        # None when there is a resilient optimum or resilience is off.
        "no_resilient_reason": no_resilient_reason(ports) if resilience and best is None else None,
    }
    if prove is not None:
        # Only when asked (a search over robot bases): locations known without simulating.
        stats["proved"] = proved

    def slim(p: dict[str, Any] | None) -> dict[str, Any] | None:
        if p is None:
            return None
        out = {k: v for k, v in p.items() if k != "resilience"}
        r = p.get("resilience")
        out["resilience"] = (
            None
            if r is None
            else {
                "deltas": r["deltas"],
                "F_star": r["F_star"],
                "infeasible_neighbours": r["infeasible_neighbours"],
                # The count is then of the known ones (a lower bound): say so here too.
                **{k: r[k] for k in ("unknown_neighbours",) if k in r},
            }
        )
        return out

    extra: dict[str, Any] = {}
    if refine:
        stats["refine_simulations"] = done - grid_done - (proved - grid_proved)
        extra = {"best_refined": None, "refined": None}
        if refined is not None:
            fine = [p for p in (assemble_at(k) for k in refined["explored"]) if p is not None]
            # Whole (its neighbours included), not slim like `best`: it is usually a
            # lattice port, in no other list of the document, and `portopt export` and
            # `portopt report` take it from here.
            extra["best_refined"] = best_by([*ports, *fine], rank_key_resilient)
            extra["refined"] = {
                "z_step_m": FINE_Z_STEP_M,
                "alpha_step_deg": FINE_ALPHA_STEP_DEG,
                "seeds": [list(k) for k in refined["seeds"]],
                "windows": [list(k) for k in refined["windows"]],
                "ports": [
                    {
                        "z_m": p["z_m"],
                        "alpha_deg": p["alpha_deg"],
                        "feasible": p["feasible"],
                        "F": (p.get("metrics") or {}).get("F"),
                        "F_star": (p.get("resilience") or {}).get("F_star"),
                    }
                    for p in fine
                ],
            }

    return SearchResult(
        scene,
        config,
        ports,
        slim(best),
        slim(best_plain),
        table_one(ports, resilience),
        stats,
        resilience,
        cancelled,
        extra,
    )


class _CompileNote:
    """While the controller compiles in the workers (numba's cache was cold at the start),
    the progress bar's description says so with the elapsed time, once a second, until
    the first result (then it is "simulations" again)."""

    PERIOD_S = 1.0

    def __init__(self, bar: Any, t0: float) -> None:
        self._bar, self._t0 = bar, t0
        self._desc = bar.desc
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._tick, name="portopt-compiling", daemon=True)
        self._thread.start()

    @classmethod
    def start(cls, bar: Any, t0: float) -> _CompileNote | None:
        """A note on ``bar`` when the controller is not compiled yet, else None."""
        return cls(bar, t0) if controller_compiled() is False else None

    def _tick(self) -> None:
        while True:
            self._bar.set_description_str(
                f"{COMPILING} {time.perf_counter() - self._t0:.0f} s", refresh=True
            )
            if self._stop.wait(self.PERIOD_S):
                return

    def stop(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(5.0)
        self._bar.set_description_str(self._desc, refresh=True)


def _refine(
    scene: Scene,
    grid: list[Key],
    assemble: Callable[[Key], dict[str, Any] | None],
    score: Callable[[list[Key]], None],
    cancelled: Callable[[], bool],
) -> dict[str, Any]:
    """The windows of module .refine: seeds, then climbs towards the best port found.
    Returns {"seeds", "windows", "explored"} (keys in the order scored)."""
    region = scene.region

    def best_of(keys) -> Key | None:
        b = best_by([p for p in (assemble(k) for k in keys) if p is not None], rank_key_resilient)
        return None if b is None else key(b["z_m"], b["alpha_deg"])

    explored: dict[Key, None] = {}
    windows: list[Key] = []

    def explore(centre: Key) -> bool:
        new = [k for k in refine_window(region, centre) if k not in explored]
        if not new:
            return False
        windows.append(centre)
        explored.update(dict.fromkeys(new))
        score(new)
        return True

    starts = refine_seeds([p for p in (assemble(g) for g in grid) if p is not None])
    for s in starts:
        if cancelled():
            break
        explore(s)
    for _ in range(MAX_CLIMBS):
        b = best_of([*grid, *explored])
        if b is None or cancelled() or not explore(b):
            break
    return {"seeds": starts, "windows": windows, "explored": list(explored)}


def simulate_many(
    scene: Scene, keys: list[Key], config: ControllerConfig | None = None
) -> list[dict[str, Any]]:
    """Simulate locations in this process (for tests and small jobs)."""
    sim = Simulator(scene, config)
    return [summarise(sim.run(z, a)) for z, a in keys]


def as_array(values: list[float | None]) -> np.ndarray:
    """Nones to NaN (for plotting)."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)
