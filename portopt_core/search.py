"""Grid search over the permitted region, with resilience (Algorithm 1), in parallel.

Every distinct location (grid ports, then their neighbours) is simulated once:
a neighbour that coincides with a grid port (±5 cm / ±5° on the default grid) or
with another port's neighbour reuses that run. Runs go to worker processes (one
:class:`~portopt_core.simulate.Simulator` each, created once per worker); results
stream back in completion order through ``on_result`` for live displays.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import __version__
from .metrics import Aggregates
from .resilience import deltas, neighbours, resilient_fitness
from .scene import Scene, scene_from_dict
from .simulate import ControllerConfig, PortRun, Simulator
from .store import ResultStore, case_key

SCHEMA = "portopt.search/1"

Key = tuple[float, float]


def key(z_m: float, alpha_deg: float) -> Key:
    """Canonical (z [m], α [deg]) key, rounded so that float grids coincide."""
    return (round(float(z_m), 9), round(float(alpha_deg), 9))


def _finite(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def summarise(run: PortRun) -> dict[str, Any]:
    """The JSON-ready summary of one simulation (no trajectory)."""
    g = run.geometry
    return {
        "z_m": g.z_m,
        "alpha_deg": g.alpha_deg,
        "position_m": [float(v) for v in g.position_m],
        "direction": [float(v) for v in g.direction],
        "feasible": bool(run.feasible),
        "reason": run.reason,
        "metrics": None
        if run.metrics is None
        else {k: _finite(v) for k, v in run.metrics.to_dict().items()},
        "errors": {
            "rcm_max_m": _finite(run.rcm_max_m),
            "tip_max_m": _finite(run.tip_max_m),
            "tip_cut_max_m": _finite(run.tip_cut_max_m),
            "rcm_reach_m": _finite(run.rcm_reach_m),
        },
        "steps": run.steps,
        "qp_fallbacks": run.qp_fallbacks,
    }


# --------------------------------------------------------------------- workers
_SIM: Simulator | None = None


def _init_worker(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> None:
    global _SIM
    # Ctrl-C is the parent's to handle (it cancels cleanly and writes what finished).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # One BLAS thread per worker: the matrices are 12×12 and processes already use the cores.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _SIM = Simulator(scene_from_dict(scene_doc), ControllerConfig(**config_doc))


_DASK_SIMS: dict[str, Simulator] = {}


def _dask_batch(
    scene_doc: dict[str, Any], config_doc: dict[str, Any], batch: list[Key]
) -> list[dict[str, Any]]:
    """Task run on a dask worker: one Simulator per (case, worker process), reused."""
    k = case_key(scene_doc, config_doc)
    sim = _DASK_SIMS.get(k)
    if sim is None:
        sim = _DASK_SIMS[k] = Simulator(scene_from_dict(scene_doc), ControllerConfig(**config_doc))
    return [summarise(sim.run(z, a)) for z, a in batch]


def _simulate_batch(batch: list[Key]) -> list[dict[str, Any]]:
    assert _SIM is not None, "worker not initialised"
    return [summarise(_SIM.run(z, a)) for z, a in batch]


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class SearchResult:
    """Everything a search reports (see :meth:`to_dict` for the JSON contract)."""

    scene: Scene
    config: ControllerConfig
    ports: list[dict[str, Any]]
    best: dict[str, Any] | None
    best_plain: dict[str, Any] | None
    table: list[dict[str, Any]]
    stats: dict[str, Any]
    resilience: bool
    cancelled: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "software": __version__,
            "scene": self.scene.to_dict(),
            "scene_hash": self.scene.hash(),
            "controller": self.config.to_dict(),
            "resilience_enabled": self.resilience,
            "cancelled": self.cancelled,
            "ports": self.ports,
            "best": self.best,
            "best_plain": self.best_plain,
            "table": self.table,
            "stats": self.stats,
        }


def _agg(summary: dict[str, Any]) -> Aggregates | None:
    m = summary.get("metrics")
    if m is None or any(
        m.get(k) is None for k in ("c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max")
    ):
        return None
    return Aggregates(m["c_mean"], m["c_max"], m["dex_mean"], m["dex_min"], m["s_mean"], m["s_max"])


def assemble_port(center: dict[str, Any], neigh: list[dict[str, Any]] | None) -> dict[str, Any]:
    """A port's entry of the search JSON, with its resilience block from its 12 neighbours."""
    port = dict(center)
    if neigh is None:
        port["resilience"] = None
        return port
    infeasible = sum(1 for n in neigh if not n["feasible"] or _agg(n) is None)
    agg = _agg(center)
    block: dict[str, Any] = {
        "deltas": None,
        "F_star": None,
        "infeasible_neighbours": infeasible,
        "neighbours": [
            {
                "z_m": n["z_m"],
                "alpha_deg": n["alpha_deg"],
                "feasible": n["feasible"],
                "reason": n["reason"],
                "metrics": n["metrics"],
            }
            for n in neigh
        ],
    }
    if agg is not None and center["feasible"] and infeasible == 0:
        d = deltas(agg, [_agg(n) for n in neigh])  # type: ignore[misc]
        block["deltas"] = [float(v) for v in d]
        block["F_star"] = _finite(resilient_fitness(agg, d))
    port["resilience"] = block
    return port


def rank_key_plain(p: dict[str, Any]) -> tuple[int, float]:
    """Sort key of the plain ranking: min F; infeasible ports last."""
    F = (p.get("metrics") or {}).get("F")
    return (0, F) if p.get("feasible") and F is not None else (1, 0.0)


def rank_key_resilient(p: dict[str, Any]) -> tuple[int, float]:
    """Sort key of the resilient ranking: min F*; then ports without F* (an infeasible
    neighbour) by F; infeasible ports last."""
    r = p.get("resilience")
    if p.get("feasible") and r and r.get("F_star") is not None:
        return (0, r["F_star"])
    F = (p.get("metrics") or {}).get("F")
    if p.get("feasible") and F is not None:
        return (1, F)
    return (2, 0.0)


TABLE_ROWS = (
    ("Optimal Average Cost", "c_mean", min),
    ("Optimal Maximum Cost", "c_max", min),
    ("Optimal Average Dexterity", "dex_mean", max),
    ("Optimal Minimum Dexterity", "dex_min", max),
    ("Optimal Average Field Strength", "s_mean", min),
    ("Optimal Maximum Field Strength", "s_max", min),
)


def _row(name: str, p: dict[str, Any]) -> dict[str, Any]:
    r = p.get("resilience") or {}
    return {
        "name": name,
        "z_m": p["z_m"],
        "alpha_deg": p["alpha_deg"],
        "metrics": dict(p["metrics"], F_star=r.get("F_star")),
        "deltas": r.get("deltas"),
    }


def table_one(ports: list[dict[str, Any]], resilience: bool) -> list[dict[str, Any]]:
    """The paper's Table I for this case (feasible ports only)."""
    ok = [p for p in ports if p["feasible"] and p.get("metrics")]
    if not ok:
        return []
    rows = []
    for name, k, pick in TABLE_ROWS:
        vals = [p for p in ok if p["metrics"][k] is not None]
        if vals:
            rows.append(_row(name, pick(vals, key=lambda p, k=k: p["metrics"][k])))
    if resilience:
        best = min(ports, key=rank_key_resilient)
        if rank_key_resilient(best)[0] == 0:
            rows.append(_row("Optimal Location", best))
    rows.append(_row("Optimal Location Not Resilient", min(ok, key=rank_key_plain)))
    return rows


def run_search(
    scene: Scene,
    *,
    resilience: bool = True,
    workers: int | None = None,
    config: ControllerConfig | None = None,
    store_path: str | None = None,
    on_result: Callable[[dict[str, Any], int, int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: bool = False,
    batch_size: int = 2,
    dask_address: str | None = None,
) -> SearchResult:
    """Simulate every grid port (and its 12 neighbours) and rank them.

    Args:
        on_result: called in this process as each simulation arrives with
            (summary, done, total); summaries of grid ports have ``"grid": True``.
        should_stop: polled between results; when it returns True the search is
            cancelled (pending work dropped) and what finished is returned.
        progress: show a tqdm bar on stderr.
        dask_address: run the simulations on this dask.distributed scheduler
            (its workers need portopt installed) instead of local processes.
    """
    t0 = time.perf_counter()
    config = config or ControllerConfig()
    workers = workers or default_workers()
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
        for k in todo:
            hit = store.get(case, *k)
            if hit is not None:
                results[k] = hit
                reused += 1
    pending = [k for k in todo if k not in results]
    total = len(todo)
    done = len(results)

    client = None
    if dask_address is not None and pending:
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

    def deliver(summary: dict[str, Any]) -> None:
        nonlocal done
        k = key(summary["z_m"], summary["alpha_deg"])
        summary = dict(summary, grid=k in grid_set)
        results[k] = summary
        if store is not None:
            store.put(case, *k, {kk: vv for kk, vv in summary.items() if kk != "grid"})
        done += 1
        if bar is not None:
            bar.update(1)
        if on_result is not None:
            on_result(summary, done, total)

    for k in list(results):
        if on_result is not None:
            on_result(dict(results[k], grid=k in grid_set), done, total)

    cancelled = False
    steps = 0
    if pending and client is not None:
        from distributed import as_completed

        batches = [pending[i : i + batch_size] for i in range(0, len(pending), batch_size)]
        with client:
            workers = max(
                1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values())
            )
            futs = [
                client.submit(_dask_batch, scene_doc, config_doc, b, pure=False) for b in batches
            ]
            for f in as_completed(futs):
                for summary in f.result():
                    steps += summary["steps"]
                    deliver(summary)
                if should_stop is not None and should_stop():
                    cancelled = True
                    client.cancel(futs)
                    break
    elif pending:
        batches = [pending[i : i + batch_size] for i in range(0, len(pending), batch_size)]
        ctx = mp.get_context("spawn")  # safe from threaded parents (the viser server)
        with ProcessPoolExecutor(
            max_workers=min(workers, len(batches)),
            mp_context=ctx,
            initializer=_init_worker,
            initargs=(scene_doc, config_doc),
        ) as pool:
            futures: set[Future] = set()
            it: Iterable[list[Key]] = iter(batches)
            # Keep a bounded number of batches in flight so cancel is quick.
            for b in it:
                futures.add(pool.submit(_simulate_batch, b))
                if len(futures) >= 2 * workers:
                    break
            while futures:
                finished, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
                for f in finished:
                    for summary in f.result():
                        steps += summary["steps"]
                        deliver(summary)
                if should_stop is not None and should_stop():
                    cancelled = True
                    # Drop what has not started; wait for the (≤ workers) running
                    # batches so no worker outlives the search.
                    for f in futures:
                        f.cancel()
                    pool.shutdown(wait=True, cancel_futures=True)
                    break
                for b in it:
                    futures.add(pool.submit(_simulate_batch, b))
                    if len(futures) >= 2 * workers:
                        break
    if bar is not None:
        bar.close()
    if store is not None:
        store.close()

    ports = []
    for g in grid:
        if g not in results:
            continue
        ns = neigh_of.get(g) if resilience else None
        if ns is not None and not all(n in results for n in ns):
            ns_res = None
        else:
            ns_res = [results[n] for n in ns] if ns is not None else None
        c = {kk: vv for kk, vv in results[g].items() if kk != "grid"}
        ports.append(assemble_port(c, ns_res) if resilience else dict(c, resilience=None))
    rank_key = rank_key_resilient if resilience else rank_key_plain
    order = sorted(range(len(ports)), key=lambda i: rank_key(ports[i]))
    for r, i in enumerate(order, start=1):
        ports[i]["rank"] = r
    plain_ok = [p for p in ports if rank_key_plain(p)[0] == 0]
    best_plain = min(plain_ok, key=rank_key_plain) if plain_ok else None
    best = None
    if resilience:
        cand = [p for p in ports if rank_key_resilient(p)[0] == 0]
        best = min(cand, key=rank_key_resilient) if cand else None
    else:
        best = best_plain
    wall = time.perf_counter() - t0
    simulated = total - reused
    stats = {
        "simulations": simulated if not cancelled else done - reused,
        "requested_simulations": requested,
        "unique_locations": total,
        "shared_with_grid_or_other_neighbours": requested - total,
        "steps": steps,
        "wall_s": wall,
        "workers": workers,
        "backend": "dask" if dask_address is not None else "local",
        "reused": reused,
        "grid_ports": len(grid),
        "feasible_ports": sum(1 for p in ports if p["feasible"]),
        "dt_s": scene.task.dt_s,
        "damping": [config.damping_arm, config.damping_iges],
    }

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
            }
        )
        return out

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
    )


def simulate_many(
    scene: Scene, keys: list[Key], config: ControllerConfig | None = None
) -> list[dict[str, Any]]:
    """Simulate locations in this process (for tests and small jobs)."""
    sim = Simulator(scene, config)
    return [summarise(sim.run(z, a)) for z, a in keys]


def as_array(values: list[float | None]) -> np.ndarray:
    """Nones to NaN (for plotting)."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)
