"""Grid search over the permitted region, with resilience (Algorithm 1), in parallel.

Every distinct location (grid ports, then their neighbours) is simulated once:
a neighbour that coincides with a grid port (±5 cm / ±5° on the default grid) or
with another port's neighbour reuses that run. Runs go to worker processes (one
:class:`~portopt_core.simulate.Simulator` each, created once per worker); results
stream back in completion order through ``on_result`` for live displays.
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import math
import multiprocessing as mp
import os
import shutil
import signal
import sqlite3
import sys
import tempfile
import threading
import time
import traceback
import weakref
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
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
    out: dict[str, Any] = {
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
    if run.clearance is not None:
        # The whole robot's clearance to the table and the body (issue 11): the binding
        # link's smallest signed distance, which link, and the per-link detail.
        if out["metrics"] is not None:
            out["metrics"]["clearance_m"] = _finite(run.clearance.min_m)
        out["errors"]["clearance_link"] = run.clearance.binding.label
        out["clearance"] = run.clearance.to_dict()
    if run.postures_tried > 1:
        out["postures_tried"] = run.postures_tried
    if g.on_skin:
        # A skin port: its outward normal (a /1 or cylinder port's is n(α), not written, so
        # old documents stay byte-identical).
        out["normal"] = [float(v) for v in g.normal]
    return out


# --------------------------------------------------------------------- workers
#: Test hook (off unless set): ``PORTOPT_FAULT="raise@0.05,100;exit@0,95"`` makes the
#: worker fail at those (z [m], α [deg]) ports. Kinds: ``raise`` (the simulation raises),
#: ``exit`` (the worker process calls ``os._exit(86)``), ``kill`` (it SIGKILLs itself),
#: ``segv`` (it segfaults), ``qpfail`` (from control step :data:`QPFAIL_STEP` on, the real
#: QP backend is handed constraints no velocity satisfies, so the QP levels really fail),
#: ``hang`` (the simulation never returns: the watchdog's test).
#: Read in the worker at every batch, so spawned workers see it through the environment.
FAULT_ENV = "PORTOPT_FAULT"
FAULT_KINDS = ("raise", "exit", "kill", "segv", "qpfail", "hang")
#: Watchdog: a port whose simulation has not returned after this long [s] is stopped
#: (its worker killed) and marked. Ports normally take 0.02–0.1 s (0.5–1 s with the
#: reference implementation), so this only ever catches a hang.
PORT_TIMEOUT_S = 120.0
#: How often the watchdog looks [s].
WATCH_PERIOD_S = 0.5
#: Control step (counted from the first tracked step) from which ``qpfail`` starts.
QPFAIL_STEP = 40
#: Exit status of a worker killed by the ``exit`` fault.
FAULT_EXIT_CODE = 86
#: Ports a worker tries, at most, to find one that warms the tracking code too.
WARM_TRIES = 12
#: Simulators a worker process keeps (one per case key, least recently used dropped).
SIMULATORS_PER_WORKER = 4
#: When a search that made its own pool ends, how long a batch still running may take
#: to finish [s] before its worker is terminated (its result is not used).
OWN_POOL_GRACE_S = 2.0


def parse_faults(text: str | None) -> dict[Key, str]:
    """``"kind@z,alpha;..."`` → {(z [m], α [deg]): kind} (see :data:`FAULT_ENV`)."""
    out: dict[Key, str] = {}
    for item in (text or "").replace(" ", "").split(";"):
        if not item:
            continue
        kind, sep, where = item.partition("@")
        parts = where.split(",")
        if kind not in FAULT_KINDS or not sep or len(parts) != 2:
            raise ValueError(
                f"{FAULT_ENV}: expected 'kind@z,alpha' with kind in {FAULT_KINDS}, got {item!r}"
            )
        out[key(float(parts[0]), float(parts[1]))] = kind
    return out


class _EmptyBoxQP:
    """Stands in for ``daqp.solve`` (the QP backend both simulator paths call, directly or
    through qpsolvers) for one run: from call ``start`` on, every QP it is handed gets
    lower bounds above its upper bounds — constraints no q̇ satisfies — and goes to the
    real daqp, which reports it infeasible. The simulator's own failure path then marks
    the port (the ``qpfail`` test hook)."""

    def __init__(self, real: Callable[..., Any], start: int) -> None:
        self._real = real
        self._start = start
        self.calls = 0
        self.failed = 0

    def __call__(self, H: Any, f: Any, A: Any, bupper: Any, blower: Any, *args: Any, **kw: Any):
        self.calls += 1
        if self.calls > self._start:
            blower = np.asarray(bupper, dtype=float) + 1.0
            self.failed += 1
        return self._real(H, f, A, bupper, blower, *args, **kw)


def _run_with_failing_qp(sim: Simulator, z_m: float, alpha_deg: float) -> PortRun:
    """``sim.run`` with :class:`_EmptyBoxQP` in place of ``daqp.solve`` (3 QPs a step)."""
    import daqp

    real = daqp.solve
    shim = _EmptyBoxQP(real, 3 * QPFAIL_STEP)
    daqp.solve = shim
    try:
        run = sim.run(z_m, alpha_deg)
    finally:
        daqp.solve = real
    if shim.failed == 0:
        # Say so loudly rather than pass a clean run off as an injected failure.
        raise RuntimeError(
            f"{FAULT_ENV} qpfail did not reach the QP solver ({shim.calls} daqp calls): the "
            "simulator no longer calls daqp.solve; move the hook"
        )
    return run


def fault_summary(scene: Scene, z_m: float, alpha_deg: float, reason: str, kind: str) -> dict:
    """The summary of a port whose simulation could not finish: infeasible, with its
    reason; ``fault`` names the kind (such summaries are never stored, so a rerun retries)."""
    try:
        from .task_plan import port_geometry

        g = port_geometry(scene, z_m, alpha_deg)
        pos: list[float] | None = [float(v) for v in g.position_m]
        direction: list[float] | None = [float(v) for v in g.direction]
    except Exception:  # the geometry itself may be what failed
        pos = direction = None
    return {
        "z_m": float(z_m),
        "alpha_deg": float(alpha_deg),
        "position_m": pos,
        "direction": direction,
        "feasible": False,
        "reason": reason,
        "metrics": None,
        "errors": {
            "rcm_max_m": None,
            "tip_max_m": None,
            "tip_cut_max_m": None,
            "rcm_reach_m": None,
            "clearance_link": None,
        },
        "steps": 0,
        "qp_fallbacks": 0,
        "fault": kind,
    }


def _run_port(sim: Simulator, z_m: float, alpha_deg: float, faults: dict[Key, str]) -> dict:
    """One port's summary; an exception inside the simulation marks only this port."""
    kind = faults.get(key(z_m, alpha_deg))
    try:
        if kind == "exit":
            os._exit(FAULT_EXIT_CODE)
        elif kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        elif kind == "segv":
            import ctypes

            ctypes.string_at(0)  # a real segmentation fault
        elif kind == "hang":
            while True:  # a simulation that never returns (the watchdog's test)
                time.sleep(1.0)
        elif kind == "raise":
            raise RuntimeError(
                f"injected fault ({FAULT_ENV}) at z={z_m:g} m, alpha={alpha_deg:g} deg"
            )
        if kind == "qpfail":
            run = _run_with_failing_qp(sim, z_m, alpha_deg)
        else:
            run = sim.run(z_m, alpha_deg)
        return summarise(run)
    except Exception as err:
        # The traceback goes to stderr once, here; the result keeps one line.
        sys.stderr.write(
            f"portopt worker {os.getpid()}: simulation of z={z_m:g} m, alpha={alpha_deg:g} deg "
            f"raised:\n{traceback.format_exc()}"
        )
        sys.stderr.flush()
        return fault_summary(
            sim.scene,
            z_m,
            alpha_deg,
            f"simulation error: {type(err).__name__}: {err}",
            "simulation_error",
        )


_SIMS: OrderedDict[str, Simulator] = OrderedDict()
_ANNOUNCE_DIR: str | None = None


def _new_simulator(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> Simulator:
    """A Simulator with its collision model built now (1.5-4 s once per worker), before
    any port's watchdog timer starts (it times the simulation, not the worker's set-up,
    as for the organs' distance grids, built in the Simulator's constructor)."""
    sim = Simulator(scene_from_dict(scene_doc), ControllerConfig(**config_doc))
    if sim.config.clearance:
        sim.collision  # noqa: B018 - built here on purpose
    return sim


def _simulator_for(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> Simulator:
    """This process's Simulator for the case (built once, kept for the next searches)."""
    k = case_key(scene_doc, config_doc)
    sim = _SIMS.get(k)
    if sim is None:
        sim = _new_simulator(scene_doc, config_doc)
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


def _exit_with_parent(parent: Any) -> None:
    parent.join()
    os._exit(0)


#: Signals a child process holds back while it starts (see :func:`spawn_context`).
_HELD_AT_START = {signal.SIGINT}


class _SpawnProcessHoldingSigint(mp.context.SpawnProcess):
    """A spawned process that starts with SIGINT blocked (the signal mask survives
    fork and exec), until its initializer (:func:`init_child`) ignores and unblocks it."""

    def start(self) -> None:
        # Blocked in this thread only, for the few ms of the fork: a Ctrl-C meanwhile
        # stays pending here and is handled as soon as the mask is back, never lost.
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_AT_START)
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _SpawnContextHoldingSigint(mp.context.SpawnContext):
    Process = _SpawnProcessHoldingSigint  # what ProcessPoolExecutor creates its workers with


def spawn_context() -> mp.context.SpawnContext:
    """The ``spawn`` multiprocessing context for portopt's worker pools.

    ``spawn`` because the parent has threads (the viser server, the search thread); and
    its children start with SIGINT blocked. A terminal's Ctrl-C goes to the whole
    process group: a child still importing the engine (a second or two, before its
    initializer can ignore SIGINT) would otherwise die of it with a traceback and break
    the pool while the app is still being built. The parent alone handles Ctrl-C (a
    clean stop that ends the children). multiprocessing's resource tracker is started
    the same way, for the same reason.
    """
    return _SpawnContextHoldingSigint()


#: Every executor made by :func:`process_executor` that may still have processes.
_EXECUTORS: weakref.WeakSet[ProcessPoolExecutor] = weakref.WeakSet()


def process_executor(
    workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()
) -> ProcessPoolExecutor:
    """A process pool for portopt's work: :func:`spawn_context`, ``initializer``
    (default :func:`init_child`; a custom one must call it first) and stopped, if still
    running, when the interpreter exits (see :func:`_stop_executors_at_exit`)."""
    ex = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=spawn_context(),
        initializer=initializer or init_child,
        initargs=initargs,
    )
    _EXECUTORS.add(ex)
    return ex


def _stop_executors_at_exit() -> None:
    """Terminate the processes of every executor still running when Python exits.

    concurrent.futures' own exit hook waits for every queued task of a live executor;
    a worker still warming up (tens of seconds on a busy machine) would hold the exit,
    e.g. when a stop signal ended the app while it was being built. At exit nobody can
    use their results. Runs first: registered after concurrent.futures' hook, and those
    hooks run last-registered first.
    """
    for ex in list(_EXECUTORS):
        with contextlib.suppress(Exception):  # exiting: nothing to report to
            stop_executor(ex, grace_s=0.0)


# threading's exit hooks run before non-daemon threads are joined (and before atexit),
# where concurrent.futures registers its own; atexit would be too late.
getattr(threading, "_register_atexit", atexit.register)(_stop_executors_at_exit)


def init_child() -> None:
    """First thing in every worker or helper process portopt starts (its initializer):
    ignore SIGINT (the parent's to handle) and unblock it (see :func:`spawn_context`; a
    Ctrl-C that arrived during the start-up is dropped with it), and leave when the
    parent is gone (:func:`exit_with_parent`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _HELD_AT_START)
    exit_with_parent()


def exit_with_parent() -> bool:
    """In a multiprocessing child: leave (``os._exit(0)``) as soon as the parent is gone.

    A daemon thread waits on the parent's sentinel (a pipe the parent holds open: it
    closes however the parent ends: a clean exit, SIGTERM before any handler exists,
    SIGKILL, the OOM killer). Without it a pool worker blocked on its task queue waits
    for ever: the child holds that queue's pipe open itself, so it never sees EOF, and it
    also keeps multiprocessing's resource tracker alive. Returns False (and does
    nothing) outside a multiprocessing child.

    Not ``prctl(PR_SET_PDEATHSIG)``: Linux sends that signal when the *thread* that
    created the child ends, and a ProcessPoolExecutor creates workers from whichever
    thread submits (a search thread that finishes, the executor's manager thread), so
    it would kill healthy workers; the sentinel follows the parent process itself.
    """
    parent = mp.parent_process()
    if parent is None:
        return False
    threading.Thread(
        target=_exit_with_parent, args=(parent,), name="portopt-exit-with-parent", daemon=True
    ).start()
    return True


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
        # Build the case's Simulator and run one port: the first run pays one-off costs
        # (lazy imports, caches) that would otherwise delay the first result.
        # A port the arm reaches, so that the tracking code runs too: from the region's
        # centre outwards (an unreachable port stops after the reach phase).
        sim = _simulator_for(*warm)
        ports = list(sim.scene.region.ports())
        zc = sum(z for z, _ in ports) / len(ports)
        ac = sum(a for _, a in ports) / len(ports)
        ports.sort(key=lambda p: (p[0] - zc) ** 2 / 0.01 + (p[1] - ac) ** 2 / 100.0)
        for z, a in ports[:WARM_TRIES]:
            if sim.run(z, a).steps > 0:
                break
    with open(os.path.join(announce_dir, f"ready-{os.getpid()}"), "w"):
        pass


def _simulate_task(
    scene_doc: dict[str, Any], config_doc: dict[str, Any], task_id: int, batch: list[Key]
) -> list[dict[str, Any]]:
    """Worker entry point: simulate a batch of ports of a case (faults per port caught)."""
    sim = _simulator_for(scene_doc, config_doc)
    faults = parse_faults(os.environ.get(FAULT_ENV))
    _announce(task_id, len(batch))
    out = [_run_port(sim, z, a, faults) for z, a in batch]
    _announce(None)
    return out


_DASK_SIMS: dict[str, Simulator] = {}


def _dask_batch(
    scene_doc: dict[str, Any], config_doc: dict[str, Any], batch: list[Key]
) -> list[dict[str, Any]]:
    """Task run on a dask worker: one Simulator per (case, worker process), reused."""
    k = case_key(scene_doc, config_doc)
    sim = _DASK_SIMS.get(k)
    if sim is None:
        sim = _DASK_SIMS[k] = _new_simulator(scene_doc, config_doc)
    faults = parse_faults(os.environ.get(FAULT_ENV))
    return [_run_port(sim, z, a, faults) for z, a in batch]


def _exit_text(code: int | None) -> str:
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"exit code {code}, {signal.Signals(-code).name}"
        except ValueError:
            return f"exit code {code}"
    return f"exit code {code}"


def stop_executor(ex: ProcessPoolExecutor, grace_s: float) -> None:
    """Shut a process pool down: pending work dropped, running work gets ``grace_s`` [s],
    then its processes are terminated (SIGTERM, SIGKILL if that fails 2 s later), so none
    outlives its owner."""
    procs = list((getattr(ex, "_processes", None) or {}).values())
    ex.shutdown(wait=False, cancel_futures=True)
    end = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, end - time.monotonic()))
        if p.is_alive():
            p.terminate()
            p.join(2.0)
        if p.is_alive():  # SIGTERM blocked or ignored (native code): no way out of this
            p.kill()
            p.join(2.0)


class WorkerPool:
    """A reusable pool of spawned worker processes for :func:`run_search`.

    Created once (the app makes one at start), it keeps one Simulator per case in each
    worker, so a search of a case seen before starts simulating at once. With ``warm``
    (default: the shipped default scene) every worker builds that case's Simulator and
    runs one port while the user is still looking at the page. A worker that dies (a
    crash in native code, SIGKILL, ``os._exit``) breaks the executor; :func:`run_search`
    then calls :meth:`restart` and resubmits what was lost.

    Args:
        workers: processes (default: all cores).
        warm: a scene to warm the workers with, ``None`` for none, or ``True`` for the
            default scene. config: its controller config.
        port_timeout_s: the watchdog's limit per port [s] (see :meth:`_watch`).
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
            from .scene import default_scene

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
                    summaries = [
                        fault_summary(
                            scene,
                            z,
                            a,
                            f"simulation error: {type(err).__name__}: {err}",
                            "simulation_error",
                        )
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

    dask retries a task whose worker died on another worker; when it gives up
    (``KilledWorker``) or a task fails, that batch's ports are marked with the reason.
    """
    from distributed import as_completed

    batches = [pending[i : i + batch_size] for i in range(0, len(pending), batch_size)]
    with client:
        workers = max(
            1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values())
        )
        futs = {
            client.submit(_dask_batch, scene_doc, config_doc, b, pure=False): b for b in batches
        }
        for f in as_completed(list(futs)):
            try:
                summaries = f.result()
            except Exception as err:
                died = type(err).__name__ == "KilledWorker"
                why = (
                    f"worker died while simulating this port (dask: {type(err).__name__})"
                    if died
                    else f"simulation error: {type(err).__name__}: {err}"
                )
                kind = "worker_died" if died else "simulation_error"
                summaries = [fault_summary(scene, z, a, why, kind) for z, a in futs[f]]
            for summary in summaries:
                deliver(summary)
            if should_stop is not None and should_stop():
                client.cancel(list(futs))
                return True, workers
    return False, workers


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
) -> SearchResult:
    """Simulate every grid port (and its 12 neighbours) and rank them.

    Work goes best-first: grid ports (plain scores) before neighbours, and the first
    batches hold one port each so that the first result arrives after one simulation.
    A port whose simulation raises, or whose worker process dies twice, is marked
    infeasible with the reason (``fault`` in its summary) and the search goes on.

    Args:
        store_path: SQLite store (:class:`~portopt_core.store.ResultStore`): the case is
            recorded at the start, every finished simulation is committed as it arrives,
            and stored runs of the same case and software version are reused
            (``stats.reused``). Fault-marked ports are not stored (a rerun retries them).
        on_result: called in this process as each simulation arrives with
            (summary, done, total); summaries of grid ports have ``"grid": True``.
        should_stop: polled between results; when it returns True the search is
            cancelled (pending work dropped) and what finished is returned.
        progress: show a tqdm bar on stderr.
        dask_address: run the simulations on this dask.distributed scheduler
            (its workers need portopt installed) instead of local processes.
        pool: a warm :class:`WorkerPool` to use (kept alive afterwards); by default a
            pool is created for this search and shut down at its end.
        compute: False to simulate nothing: only stored runs are used (reopen a case).
        port_timeout_s: local workers only: a simulation not finished after this long
            [s] is stopped and its port marked (``None``: wait for ever).
    """
    t0 = time.perf_counter()
    config = config or ControllerConfig()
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
    pending = [k for k in todo if k not in results] if compute else []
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

    steps = 0
    faults = 0
    store_broken = False

    def deliver(summary: dict[str, Any]) -> None:
        nonlocal done, steps, faults, store_broken
        k = key(summary["z_m"], summary["alpha_deg"])
        if k in results:  # a lost batch's partner already arrived (never twice)
            return
        summary = dict(summary, grid=k in grid_set)
        results[k] = summary
        steps += summary.get("steps") or 0
        if summary.get("fault"):
            faults += 1
        elif store is not None and not store_broken:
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
        if bar is not None:
            bar.update(1)
        if on_result is not None:
            on_result(summary, done, total)

    for k in list(results):
        if on_result is not None:
            on_result(dict(results[k], grid=k in grid_set), done, total)

    cancelled = False
    counts = {"worker_deaths": 0, "pool_restarts": 0, "timeouts": 0}
    try:
        if pending and client is not None:
            cancelled, workers = _run_dask(
                client, scene, scene_doc, config_doc, pending, batch_size, deliver, should_stop
            )
        elif pending:
            batches = _batches(pending, batch_size, first=workers)
            own = pool is None
            use = pool or WorkerPool(min(workers, len(batches)), warm=None)
            try:
                use.port_timeout_s = port_timeout_s
                cancelled, counts = _run_local(
                    use, scene, scene_doc, config_doc, batches, deliver, should_stop
                )
            finally:
                if own:
                    # Our own pool: no worker outlives the search. A search that ran to
                    # its end has no batch left running; after a cancel, an error or a
                    # second Ctrl-C the running batches' results are dropped anyway, so
                    # they get a short grace, not a wait that could outlast the 10 s a
                    # service manager gives a stopping process.
                    use.shutdown(grace_s=OWN_POOL_GRACE_S)
    finally:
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
    stats = {
        "simulations": done - reused,
        "requested_simulations": requested,
        "unique_locations": total,
        "shared_with_grid_or_other_neighbours": requested - total,
        "steps": steps,
        "wall_s": wall,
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
