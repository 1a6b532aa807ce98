"""Running batches of locations: on the local :class:`~.pool.WorkerPool` (surviving
dying workers and hung simulations) or on a dask.distributed cluster."""

from __future__ import annotations

import itertools
import signal
import sys
import traceback
import weakref
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any

from ..case.scene import Scene
from ..sim.simulate import Simulator
from .faults import _run_port, fault_summary, injected_faults
from .pool import WorkerPool, _new_simulator
from .store import case_key
from .summary import Key

_DASK_SIMS: dict[str, Simulator] = {}


def _dask_batch(
    scene_doc: dict[str, Any], config_doc: dict[str, Any], batch: list[Key]
) -> list[dict[str, Any]]:
    """Task run on a dask worker: one Simulator per (case, worker process), reused."""
    k = case_key(scene_doc, config_doc)
    sim = _DASK_SIMS.get(k)
    if sim is None:
        sim = _DASK_SIMS[k] = _new_simulator(scene_doc, config_doc)
    faults = injected_faults()
    return [_run_port(sim, z, a, faults) for z, a in batch]


#: The causes already logged, per search (keyed by the search's ``deliver`` callback,
#: which every round of one search shares): a batch that fails outside any one port (its
#: worker could not build the case's Simulator) is logged once with its cause, however
#: many batches fail the same way.
_LOGGED: weakref.WeakKeyDictionary[Callable[..., Any], set[str]] = weakref.WeakKeyDictionary()


def _first_line(err: BaseException) -> str:
    text = f"{type(err).__name__}: {err}"
    return " ".join(text.split()) if "\n" in text else text


def _error_reason(err: BaseException) -> str:
    """The port's reason for an exception outside its own simulation (one line)."""
    return f"simulation error: {_first_line(err)}"


def _log_batch_error(deliver: Callable[..., Any], err: BaseException, keys: list[Key]) -> None:
    """Write to stderr, once per search and cause, that a batch failed outside any one
    port's simulation, with the worker's traceback (a process pool keeps it as the
    exception's cause; dask's as its traceback)."""
    cause = _first_line(err)
    seen = _LOGGED.setdefault(deliver, set())
    if cause in seen:
        return
    seen.add(cause)
    where = ", ".join(f"z={z:g} m alpha={a:g} deg" for z, a in keys[:3])
    more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
    remote = err.__cause__
    tb = (
        str(remote).strip().strip('"').strip()  # a process pool's _RemoteTraceback
        if remote is not None and "Traceback" in str(remote)
        else "".join(traceback.format_exception(type(err), err, err.__traceback__)).strip()
    )
    sys.stderr.write(
        f"portopt: a batch of {len(keys)} port(s) ({where}{more}) failed before its "
        f"simulations could run; each is a fault (stats.faults), and later batches that "
        f"fail the same way are not logged again:\n{tb}\n"
    )
    sys.stderr.flush()


def _exit_text(code: int | None) -> str:
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"exit code {code}, {signal.Signals(-code).name}"
        except ValueError:
            return f"exit code {code}"
    return f"exit code {code}"


@dataclass
class _Task:
    """A batch of locations sent to one worker; ``deaths`` counts workers it killed."""

    id: int
    keys: list[Key]
    deaths: int = 0


#: Task ids, unique in this process: workers announce them, so a batch still running
#: from a cancelled search on a warm pool is never taken for one of the next search's.
_TASK_IDS = itertools.count()
#: A batch whose worker died this many times is split; a port alone is then marked.
MAX_DEATHS = 2
#: Pool breaks that no running task explains (workers dying at start-up) before giving up.
MAX_UNEXPLAINED_BREAKS = 3


def _batches(pending: list[Key], batch_size: int, first: int) -> list[list[Key]]:
    """Best-first work: the first ``first`` batches hold one location (the first results
    come back after one simulation), the rest ``batch_size`` (less overhead)."""
    head = [[k] for k in pending[:first]]
    rest = pending[first:]
    return head + [rest[i : i + batch_size] for i in range(0, len(rest), batch_size)]


def _run_local(
    pool: WorkerPool,
    scene: Scene,
    scene_doc: dict[str, Any],
    config_doc: dict[str, Any],
    batches: list[list[Key]],
    deliver: Callable[[dict[str, Any]], None],
    should_stop: Callable[[], bool] | None,
) -> tuple[bool, dict[str, int]]:
    """Run the batches on ``pool``, surviving dying workers. Returns (cancelled, counts).

    A batch the pool's watchdog stopped (running longer than ``pool.port_timeout_s`` ×
    its ports) is split and its ports retried alone; a port that times out alone is
    marked ``"simulation timed out"``.
    """
    ids = _TASK_IDS  # unique across searches: a warm pool may still run an old one's batch
    queue: deque[_Task] = deque(_Task(next(ids), b) for b in batches)
    inflight: dict[Future, _Task] = {}
    # One queued batch beyond the running ones keeps every worker busy, and bounds what
    # a cancel has to wait for or drop.
    limit = pool.workers + 1
    counts = {"worker_deaths": 0, "pool_restarts": 0, "timeouts": 0}
    unexplained = 0

    def fill() -> bool:
        while queue and len(inflight) < limit:
            t = queue.popleft()
            try:
                inflight[pool.submit(scene_doc, config_doc, t.id, t.keys)] = t
            except BrokenProcessPool:
                queue.appendleft(t)
                return False
        return True

    while queue or inflight:
        broken = not fill()
        if not broken:
            finished, _ = wait(inflight, timeout=0.2, return_when=FIRST_COMPLETED)
            for f in finished:
                t = inflight.pop(f)
                try:
                    summaries = f.result()
                except BrokenProcessPool:
                    inflight[f] = t  # handled with the others below
                    broken = True
                    continue
                except Exception as err:  # the batch failed outside any one port
                    _log_batch_error(deliver, err, t.keys)
                    summaries = [
                        fault_summary(scene, z, a, _error_reason(err), "simulation_error")
                        for z, a in t.keys
                    ]
                for summary in summaries:
                    deliver(summary)
        if broken:
            # Every future of a broken executor fails at once; keep what did finish.
            wait(inflight, timeout=30)
            lost: list[_Task] = []
            for f, t in inflight.items():
                if f.done() and not f.cancelled() and f.exception() is None:
                    for summary in f.result():
                        deliver(summary)
                else:
                    lost.append(t)
            inflight.clear()
            culprits = pool.restart()
            counts["pool_restarts"] += 1
            counts["worker_deaths"] += max(1, len(culprits))
            blamed = [t for t in lost if t.id in culprits]
            if not blamed and not (culprits and set(culprits) <= pool.stopped):
                unexplained += 1
                if unexplained > MAX_UNEXPLAINED_BREAKS:
                    raise RuntimeError(
                        "worker processes keep dying outside any simulation "
                        f"({unexplained} times); see their messages above"
                    )
            retry: list[_Task] = []
            for t in lost:
                if t.id in pool.stopped:
                    counts["timeouts"] += 1
                    if len(t.keys) > 1:  # which port hangs? each alone
                        retry.extend(_Task(next(ids), [k]) for k in t.keys)
                        continue
                    z, a = t.keys[0]
                    deliver(
                        fault_summary(
                            scene,
                            z,
                            a,
                            f"simulation timed out: no result after {pool.port_timeout_s:g} s "
                            "(its worker was stopped)",
                            "timeout",
                        )
                    )
                    continue
                if t.id not in culprits:
                    retry.append(t)  # innocent: resubmit as it was
                    continue
                t.deaths += 1
                if t.deaths < MAX_DEATHS:
                    retry.append(t)
                elif len(t.keys) > 1:
                    retry.extend(_Task(next(ids), [k]) for k in t.keys)
                else:
                    z, a = t.keys[0]
                    deliver(
                        fault_summary(
                            scene,
                            z,
                            a,
                            "worker died while simulating this port "
                            f"({_exit_text(culprits[t.id])})",
                            "worker_died",
                        )
                    )
            queue.extendleft(reversed(retry))  # lost work first, in its order
        if should_stop is not None and should_stop():
            # Drop what has not started; the running batches finish in the pool and
            # their results are discarded (no result after a cancel).
            for f in inflight:
                f.cancel()
            return True, counts
    return False, counts


def _run_dask(
    client: Any,
    scene: Scene,
    scene_doc: dict[str, Any],
    config_doc: dict[str, Any],
    pending: list[Key],
    batch_size: int,
    deliver: Callable[[dict[str, Any]], None],
    should_stop: Callable[[], bool] | None,
) -> tuple[bool, int]:
    """Run the batches on a dask.distributed cluster. Returns (cancelled, worker threads).
    The client stays open (the search's rounds share it; the search closes it).

    dask retries a task whose worker died on another worker; when it gives up
    (``KilledWorker``) or a task fails, that batch's ports are marked with the reason.
    """
    from distributed import as_completed

    batches = [pending[i : i + batch_size] for i in range(0, len(pending), batch_size)]
    workers = max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))
    futs = {client.submit(_dask_batch, scene_doc, config_doc, b, pure=False): b for b in batches}
    for f in as_completed(list(futs)):
        try:
            summaries = f.result()
        except Exception as err:
            died = type(err).__name__ == "KilledWorker"
            why = (
                f"worker died while simulating this port (dask: {type(err).__name__})"
                if died
                else _error_reason(err)
            )
            kind = "worker_died" if died else "simulation_error"
            if not died:
                _log_batch_error(deliver, err, futs[f])
            summaries = [fault_summary(scene, z, a, why, kind) for z, a in futs[f]]
        for summary in summaries:
            deliver(summary)
        if should_stop is not None and should_stop():
            client.cancel(list(futs))
            return True, workers
    return False, workers
