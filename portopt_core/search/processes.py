"""Process plumbing shared by the search and the app: the ``spawn`` context whose
children start with SIGINT held, executors stopped at exit, children that leave with
their parent."""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
import weakref
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any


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

    A daemon thread waits on the parent's sentinel, which closes however the parent ends
    (clean exit, SIGTERM, SIGKILL, the OOM killer); a pool worker blocked on its task queue
    would otherwise wait for ever and keep the resource tracker alive. Returns False (and
    does nothing) outside a multiprocessing child. Why not ``PR_SET_PDEATHSIG``:
    docs/method.md, ``search/processes.py``.
    """
    parent = mp.parent_process()
    if parent is None:
        return False
    threading.Thread(
        target=_exit_with_parent, args=(parent,), name="portopt-exit-with-parent", daemon=True
    ).start()
    return True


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
