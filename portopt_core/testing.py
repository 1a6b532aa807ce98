"""The test harness's seams, inert unless a test enables them: hooks and fault injection.

Off by default: :func:`call_hooks` finds no hook and :func:`requested_faults` is empty, so
the product runs exactly as without this module. Testing is on after :func:`enable` or
with ``PORTOPT_TESTING=1`` in the environment (tests/conftest.py sets both for the test
session, so spawned workers and subprocesses inherit it). This module imports nothing of
the engine's at run time: every package may call it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .sim.simulate import PortRun, Simulator

#: The opt-in: testing seams work only while this is ``"1"`` (or after :func:`enable`).
TESTING_ENV = "PORTOPT_TESTING"

#: Fault injection: ``PORTOPT_FAULT="raise@0.05,100;exit@0,95"`` makes the search's workers
#: fail at those (z [m], α [deg]) ports, honoured only while testing is enabled. Kinds:
#: ``raise`` (the simulation raises), ``exit`` (the worker calls ``os._exit(86)``),
#: ``kill`` (it SIGKILLs itself), ``segv`` (it segfaults), ``qpfail`` (from control step
#: :data:`QPFAIL_STEP` on, the real QP backend is handed constraints no velocity
#: satisfies, so the QP levels really fail), ``hang`` (the simulation never returns: the
#: watchdog's test). Read in the worker at every batch, through its environment.
FAULT_ENV = "PORTOPT_FAULT"
FAULT_KINDS = ("raise", "exit", "kill", "segv", "qpfail", "hang")
#: Control step (counted from the first tracked step) from which ``qpfail`` starts.
QPFAIL_STEP = 40
#: Exit status of a worker killed by the ``exit`` fault.
FAULT_EXIT_CODE = 86

#: The hooks the product calls (:func:`call_hooks`), with their arguments.
HOOKS = {
    # In the app's search thread after each result its state took: (the SearchRunner,
    # the run's id, results so far, the run's cancel event). A hook may block the
    # search there (tests/browser_util.py: held_search, paced_search).
    "search.after_result",
}

_enabled = False
_hooks: dict[str, list[Callable[..., None]]] = {}


def enabled() -> bool:
    """Whether the testing seams work (:func:`enable` or ``PORTOPT_TESTING=1``)."""
    return _enabled or os.environ.get(TESTING_ENV) == "1"


def enable() -> None:
    """Turn the seams on, here and in every process started from now on (environment)."""
    global _enabled
    _enabled = True
    os.environ[TESTING_ENV] = "1"


def disable() -> None:
    """Turn the seams off again and drop every hook."""
    global _enabled
    _enabled = False
    os.environ.pop(TESTING_ENV, None)
    _hooks.clear()


# -- hooks -----------------------------------------------------------------------------


def add_hook(name: str, fn: Callable[..., None]) -> None:
    """Have the product call ``fn`` at hook ``name`` (one of :data:`HOOKS`)."""
    if name not in HOOKS:
        raise ValueError(f"unknown testing hook {name!r} (known: {sorted(HOOKS)})")
    if not enabled():
        raise RuntimeError(f"testing hooks are off: call testing.enable() or set {TESTING_ENV}=1")
    _hooks.setdefault(name, []).append(fn)


def remove_hook(name: str, fn: Callable[..., None]) -> None:
    """Undo :func:`add_hook` (a hook not registered is ignored)."""
    with contextlib.suppress(KeyError, ValueError):
        _hooks[name].remove(fn)


@contextlib.contextmanager
def hook(name: str, fn: Callable[..., None]) -> Iterator[None]:
    """``fn`` is hook ``name`` inside the block."""
    add_hook(name, fn)
    try:
        yield
    finally:
        remove_hook(name, fn)


def call_hooks(name: str, *args: Any) -> None:
    """Called by the product at hook ``name``: runs the hooks registered (none by default)."""
    fns = _hooks.get(name)
    if fns:
        for fn in tuple(fns):
            fn(*args)


# -- a shared worker pool ---------------------------------------------------------------

#: A warm search pool lent to every run_search that brings none (tests only: each search
#: would otherwise spawn and warm its own worker processes, ~5 s of CPU apiece).
_shared_pool: Any = None


def share_pool(pool: Any) -> None:
    """Lend ``pool`` (a :class:`~.search.pool.WorkerPool`; None: stop) to the searches that
    bring none, as the app lends its own to the searches it runs."""
    global _shared_pool
    if pool is not None and not enabled():
        raise RuntimeError(f"testing seams are off: call testing.enable() or set {TESTING_ENV}=1")
    _shared_pool = pool


def shared_pool() -> Any:
    """The pool lent by :func:`share_pool`, or None (always None unless testing is on)."""
    return _shared_pool if enabled() else None


# -- fault injection -------------------------------------------------------------------


def parse_faults(text: str | None) -> dict[tuple[float, float], str]:
    """``"kind@z,alpha;..."`` → {(z [m], α [deg]): kind} (see :data:`FAULT_ENV`)."""
    out: dict[tuple[float, float], str] = {}
    for item in (text or "").replace(" ", "").split(";"):
        if not item:
            continue
        kind, sep, where = item.partition("@")
        parts = where.split(",")
        if kind not in FAULT_KINDS or not sep or len(parts) != 2:
            raise ValueError(
                f"{FAULT_ENV}: expected 'kind@z,alpha' with kind in {FAULT_KINDS}, got {item!r}"
            )
        out[(float(parts[0]), float(parts[1]))] = kind
    return out


def requested_faults() -> dict[tuple[float, float], str]:
    """The faults :data:`FAULT_ENV` asks for; empty unless testing is enabled."""
    if not enabled():
        return {}
    return parse_faults(os.environ.get(FAULT_ENV))


def faulty_run(sim: Simulator, z_m: float, alpha_deg: float, kind: str) -> PortRun:
    """Run (or fail to run) one port with fault ``kind`` (:data:`FAULT_KINDS`): the worker
    really dies, hangs or raises, or ``qpfail`` returns the run the failing QP gave."""
    if not enabled():
        raise RuntimeError(f"fault injection is off ({TESTING_ENV} is not set)")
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
    elif kind == "qpfail":
        return _run_with_failing_qp(sim, z_m, alpha_deg)
    raise RuntimeError(f"injected fault ({FAULT_ENV}) at z={z_m:g} m, alpha={alpha_deg:g} deg")


class _EmptyBoxQP:
    """Stands in for ``daqp.solve`` (the QP backend both simulator paths call, directly or
    through qpsolvers) for one run: from call ``start`` on, every QP it is handed gets
    lower bounds above its upper bounds — constraints no q̇ satisfies — and goes to the
    real daqp, which reports it infeasible. The simulator's own failure path then marks
    the port (the ``qpfail`` fault)."""

    def __init__(self, real: Callable[..., Any], start: int) -> None:
        self._real = real
        self._start = start
        self.calls = 0
        self.failed = 0

    def __call__(self, H: Any, f: Any, A: Any, bupper: Any, blower: Any, *args: Any, **kw: Any):
        self.calls += 1
        if self.calls > self._start:
            import numpy as np

            blower = np.asarray(bupper, dtype=float) + 1.0
            self.failed += 1
        return self._real(H, f, A, bupper, blower, *args, **kw)


def _run_with_failing_qp(sim: Simulator, z_m: float, alpha_deg: float) -> PortRun:
    """``sim.run`` with :class:`_EmptyBoxQP` in place of ``daqp.solve`` (3 QPs a step),
    on the reference path: the compiled path calls daqp's C function from inside its
    compiled step (portopt_core/sim/daqp_c.py), where no Python hook can stand in for it,
    while the reference path reaches daqp through ``daqp.solve`` (via qpsolvers)."""
    import daqp

    real, config = daqp.solve, sim.config
    shim = _EmptyBoxQP(real, 3 * QPFAIL_STEP)
    daqp.solve = shim
    sim.config = dataclasses.replace(config, implementation="reference")
    try:
        run = sim.run(z_m, alpha_deg)
    finally:
        daqp.solve = real
        sim.config = config
    if shim.failed == 0:
        # Say so loudly rather than pass a clean run off as an injected failure.
        raise RuntimeError(
            f"{FAULT_ENV} qpfail did not reach the QP solver ({shim.calls} daqp calls): the "
            "simulator no longer calls daqp.solve; move the hook"
        )
    return run
