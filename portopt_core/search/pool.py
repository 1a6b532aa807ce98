"""The local worker pool: worker processes with one warm Simulator per case, the
watchdog that stops a hung simulation, and the workers' entry point."""

from __future__ import annotations

import atexit
import contextlib
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

from ..case.scene import Scene, scene_from_dict
from ..sim.simulate import ControllerConfig, Simulator
from .faults import _run_port, injected_faults
from .processes import (
    init_child,
    process_executor,
    stop_executor,
)
from .store import case_key
from .summary import Key

#: Watchdog: a port whose simulation has not returned after this long [s] is stopped
#: (its worker killed) and marked. Ports normally take 0.02–0.1 s (0.5–1 s with the
#: reference implementation), so this only ever catches a hang.
PORT_TIMEOUT_S = 120.0
#: How often the watchdog looks [s].
WATCH_PERIOD_S = 0.5


#: Ports a worker tries, at most, to find one that warms the tracking code too.
WARM_TRIES = 12
#: Simulators a worker process keeps (one per case key, least recently used dropped).
SIMULATORS_PER_WORKER = 4


_SIMS: OrderedDict[str, Simulator] = OrderedDict()
#: Cases whose Simulator this process could not build: (when, the error, its traceback).
_FAILED: OrderedDict[str, tuple[float, Exception, Any]] = OrderedDict()
#: How long a failed build is not retried [s] (:func:`_simulator_for`).
FAILED_BUILD_TTL_S = 60.0
_ANNOUNCE_DIR: str | None = None
#: Whether this process has run a port into the tracked phases (:func:`_warm`).
_TRACKED = False


def _new_simulator(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> Simulator:
    """A Simulator with its collision model built now (1.5-4 s once per worker), before
    any port's watchdog timer starts (it times the simulation, not the worker's set-up,
    as for the organs' distance grids, built in the Simulator's constructor). The
    process's first one also runs a port (:func:`_warm`)."""
    sim = Simulator(scene_from_dict(scene_doc), ControllerConfig(**config_doc))
    if sim.config.clearance:
        sim.collision  # noqa: B018 - built here on purpose
    if not _TRACKED and sim.config.implementation == "fast":
        _warm(sim)
    return sim


def _warm(sim: Simulator) -> None:
    """Run ports of the case until one reaches the tracked phases, so that numba's
    compiled control step is loaded (~1 s from its on-disk cache) or, on a fresh install,
    compiled (~50 s of CPU) here, before any port's watchdog timer starts: inside the
    first port's 120 s a loaded machine lost that port to the watchdog. A port the arm
    reaches, from the region's centre outwards (an unreachable port stops after the
    reach phase). The runs' results are not kept; a run depends on its port alone, so
    the ports simulated later are the same."""
    global _TRACKED
    ports = list(sim.scene.region.ports())
    zc = sum(z for z, _ in ports) / len(ports)
    ac = sum(a for _, a in ports) / len(ports)
    ports.sort(key=lambda p: (p[0] - zc) ** 2 / 0.01 + (p[1] - ac) ** 2 / 100.0)
    for z, a in ports[:WARM_TRIES]:
        if sim.run(z, a).steps > 0:
            _TRACKED = True
            return


def _simulator_for(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> Simulator:
    """This process's Simulator for the case (built once, kept for the next searches).

    A case whose Simulator cannot be built raises that error again at once for
    :data:`FAILED_BUILD_TTL_S` (each batch of its search fails the same way, and
    rebuilding costs seconds a batch) instead of trying again."""
    k = case_key(scene_doc, config_doc)
    sim = _SIMS.get(k)
    if sim is None:
        failed = _FAILED.get(k)
        if failed is not None and time.monotonic() - failed[0] < FAILED_BUILD_TTL_S:
            raise failed[1].with_traceback(failed[2])
        try:
            sim = _new_simulator(scene_doc, config_doc)
        except Exception as err:
            _FAILED[k] = (time.monotonic(), err, err.__traceback__)
            while len(_FAILED) > SIMULATORS_PER_WORKER:
                _FAILED.popitem(last=False)
            raise
        _FAILED.pop(k, None)
        _SIMS[k] = sim
        while len(_SIMS) > SIMULATORS_PER_WORKER:
            _SIMS.popitem(last=False)
    _SIMS.move_to_end(k)
    return sim


def _announce(task_id: int | None, n_ports: int = 1) -> None:
    """Tell the parent which task this process runs and its size (a file per pid,
    replaced atomically: its time is when the task started), so that when a worker dies
    the parent knows which batch killed it, and the watchdog how long it has run."""
    if _ANNOUNCE_DIR is None:
        return
    path = os.path.join(_ANNOUNCE_DIR, str(os.getpid()))
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write("" if task_id is None else f"{task_id} {n_ports}")
    os.replace(tmp, path)


def _quick_exit() -> None:
    """Leave a finished worker at once (registered with atexit in :func:`_init_worker`)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def _init_worker(announce_dir: str, warm: tuple[dict, dict] | None) -> None:
    global _ANNOUNCE_DIR
    # Ctrl-C is the parent's to handle (it cancels cleanly and writes what finished).
    # First, before the warm-up: a parent that dies while this worker still starts
    # (stopped in its first seconds, killed outright) cannot shut the pool down.
    init_child()
    _ANNOUNCE_DIR = announce_dir
    # A worker holds nothing to save (results go back through the pool's pipe, the store
    # is the parent's): at a normal exit skip the interpreter's teardown of numba, LLVM
    # and pinocchio (~0.15 s, paid at the end of every search). multiprocessing has run
    # its own clean-up by then (the process bootstrap does it before sys.exit); exits by
    # a signal or os._exit (the faults the pool tells apart) never reach atexit.
    atexit.register(_quick_exit)
    if warm is not None:
        # Build the case's Simulator while the user is still looking at the page: its
        # first one-off costs (lazy imports, caches, the compiled step: _warm) would
        # otherwise delay the first result.
        _simulator_for(*warm)
    with open(os.path.join(announce_dir, f"ready-{os.getpid()}"), "w"):
        pass


def _simulate_task(
    scene_doc: dict[str, Any], config_doc: dict[str, Any], task_id: int, batch: list[Key]
) -> list[dict[str, Any]]:
    """Worker entry point: simulate a batch of ports of a case (faults per port caught)."""
    sim = _simulator_for(scene_doc, config_doc)
    faults = injected_faults()
    _announce(task_id, len(batch))
    out = [_run_port(sim, z, a, faults) for z, a in batch]
    _announce(None)
    return out


def _prepare_task(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> bool:
    """Worker entry point: build (or find) this worker's Simulator of a case now, so that
    its first search does not (:meth:`WorkerPool.prepare`). Returns whether it could."""
    try:
        _simulator_for(scene_doc, config_doc)
    except Exception:  # noqa: BLE001 - the search itself reports a case that cannot run
        return False
    return True


class WorkerPool:
    """A reusable pool of spawned worker processes for :func:`run_search`.

    Created once (the app makes one at start), it keeps one Simulator per case in each worker
    (a case seen before starts at once). ``workers``: processes (default: all cores); ``warm``:
    a scene every worker builds and runs one port of at start (``True``: the default scene,
    ``None``: none), ``config`` its controller config; ``port_timeout_s``: the watchdog's
    limit per port [s] (:meth:`_watch`). A worker that dies (a native crash, SIGKILL,
    ``os._exit``) breaks the executor; :func:`run_search` then calls :meth:`restart` and
    resubmits what was lost.
    """

    def __init__(
        self,
        workers: int | None = None,
        *,
        warm: Scene | bool | None = True,
        config: ControllerConfig | None = None,
        port_timeout_s: float | None = PORT_TIMEOUT_S,
    ) -> None:
        self.workers = max(1, workers or default_workers())
        #: Watchdog limit per port [s] (None: off); :func:`run_search` sets it per search.
        self.port_timeout_s = port_timeout_s
        #: Tasks the watchdog stopped.
        self.stopped: set[int] = set()
        self._closing = threading.Event()
        # One BLAS thread per worker: the matrices are 12×12 and processes already use
        # the cores. Set in the parent because spawned children load numpy before any
        # initializer runs (the parent's own BLAS is already loaded, so it is unaffected).
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self._dir = tempfile.mkdtemp(prefix="portopt-pool-")
        if warm is True:
            from ..case.io import default_scene

            warm = default_scene()
        self._warm = (
            None if not warm else (warm.to_dict(), (config or ControllerConfig()).to_dict())  # type: ignore[union-attr]
        )
        self._lock = threading.Lock()
        self._executor: ProcessPoolExecutor | None = None
        self.restarts = 0
        self._start()
        threading.Thread(target=self._watch, name="portopt-pool-watchdog", daemon=True).start()

    def _start(self) -> None:
        for name in os.listdir(self._dir):
            os.unlink(os.path.join(self._dir, name))
        self._executor = process_executor(
            self.workers, initializer=_init_worker, initargs=(self._dir, self._warm)
        )
        # The executor spawns processes on demand: one no-op per worker starts them all
        # now, so they import the engine and warm up in parallel.
        for _ in range(self.workers):
            self._executor.submit(os.getpid)

    @property
    def alive(self) -> bool:
        return self._executor is not None

    def ready(self) -> int:
        """How many workers have finished starting (and warming)."""
        try:
            return sum(1 for n in os.listdir(self._dir) if n.startswith("ready-"))
        except FileNotFoundError:
            return 0

    def wait_ready(self, timeout: float = 60.0) -> bool:
        """Block until every worker is warm (True) or ``timeout`` [s] passes (False)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.ready() >= self.workers:
                return True
            time.sleep(0.02)
        return self.ready() >= self.workers

    def submit(
        self, scene_doc: dict[str, Any], config_doc: dict[str, Any], task_id: int, batch: list[Key]
    ) -> Future:
        with self._lock:
            if self._executor is None:
                raise RuntimeError("the worker pool is shut down")
            return self._executor.submit(_simulate_task, scene_doc, config_doc, task_id, batch)

    def prepare(self, scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> list[Future]:
        """Have the workers build a case's Simulator now (its distance grids, from the disk
        cache when another process built them, and its collision model: 2–20 s for an
        imported case), while the surgeon looks at it: one task per worker, so that the
        first Run search of a case just opened starts simulating at once."""
        with self._lock:
            if self._executor is None:
                return []
            return [
                self._executor.submit(_prepare_task, scene_doc, config_doc)
                for _ in range(self.workers)
            ]

    def restart(self) -> dict[int, int | None]:
        """Replace a broken executor by a fresh one.

        Returns {task id: exit code} for each task that a worker was running when it
        died abnormally (the culprits; workers the executor terminated itself because
        the pool broke are not counted).
        """
        with self._lock:
            ex = self._executor
            procs = dict(getattr(ex, "_processes", None) or {})
            if ex is not None:
                ex.shutdown(wait=True, cancel_futures=True)
            culprits: dict[int, int | None] = {}
            running: dict[int, int | None] = {}
            for pid, proc in procs.items():
                proc.join(5.0)
                try:
                    with open(os.path.join(self._dir, str(pid))) as f:
                        text = f.read().strip()
                except FileNotFoundError:
                    text = ""
                if not text:
                    continue
                tid = int(text.split()[0])
                running[tid] = proc.exitcode
                # The executor SIGTERMs the survivors of a broken pool: those are innocent.
                if proc.exitcode not in (None, 0, -signal.SIGTERM):
                    culprits[tid] = proc.exitcode
            self.restarts += 1
            self._start()
            # A worker killed by SIGTERM from outside looks like the innocent ones:
            # then every task that was running is a suspect.
            return culprits or running

    def running_since(self) -> dict[int, tuple[int, float, int]]:
        """{task id: (worker pid, wall-clock time [s] it started, ports)} right now."""
        out: dict[int, tuple[int, float, int]] = {}
        for name in os.listdir(self._dir):
            if not name.isdigit():
                continue
            path = os.path.join(self._dir, name)
            try:
                with open(path) as f:
                    text = f.read().split()
                started = os.stat(path).st_mtime
            except OSError:  # replaced or removed between listing and reading
                continue
            if len(text) == 2:
                out[int(text[0])] = (int(name), started, int(text[1]))
        return out

    def _watch(self) -> None:
        """The watchdog: a task running longer than port_timeout_s × its ports has its
        worker killed (SIGKILL) and its id put in ``stopped``; the dying-worker path of
        :func:`run_search` then splits or marks it. Runs between searches too, so a hung
        batch left by a cancelled search does not hold a worker for ever."""
        while not self._closing.wait(WATCH_PERIOD_S):
            timeout = self.port_timeout_s
            if timeout is None:
                continue
            with self._lock:
                if self._executor is None:
                    continue
                now = time.time()
                for tid, (pid, started, n_ports) in self.running_since().items():
                    if tid not in self.stopped and now - started > timeout * n_ports:
                        self.stopped.add(tid)
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(pid, signal.SIGKILL)

    def shutdown(self, grace_s: float = 2.0) -> None:
        """Stop the workers: running batches get ``grace_s`` [s], then are terminated.

        With no batch running (workers idle, or still starting and warming up, which
        takes seconds) they are terminated at once: nothing would be lost, and a stop
        signal during the start-up must not wait for a warm-up.
        """
        self._closing.set()
        with self._lock:
            ex, self._executor = self._executor, None
            busy = bool(self.running_since()) if ex is not None else False
        if ex is None:
            return
        stop_executor(ex, grace_s if busy else 0.0)
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)
