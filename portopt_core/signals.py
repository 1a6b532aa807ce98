"""Stop signals: SIGINT, SIGTERM and SIGHUP all ask a long-running command to stop cleanly.

A terminal's Ctrl-C (SIGINT), a service manager or ``docker stop`` (SIGTERM) and a
closed terminal or an SSH session that drops (SIGHUP) mean the same thing to
``portopt serve`` and ``portopt search``: stop what runs, stop every worker process,
keep what is stored. :class:`StopRequest` turns each of them into one flag that the
command polls; the handler itself only records the request (it raises nothing), so a
signal that arrives while the app is still being built, or while it is being stopped,
never leaves half of it running.

Worker processes do not rely on this: each also leaves on its own when its parent
process has gone, however it went (see :func:`portopt_core.search.exit_with_parent`).
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable
from types import FrameType
from typing import Any

#: The signals that ask a command to stop.
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class StopRequest:
    """A flag set by the first SIGINT, SIGTERM or SIGHUP (while installed).

    ``on_first(signum)`` runs in the main thread, inside the handler, at the first stop signal
    (keep it short: a message); ``on_again(signum)`` at every later one (default: nothing, the
    stop under way goes on); ``before_start(signum)`` instead of ``on_first`` until
    :meth:`started` is called (e.g. :func:`leave_now`: a command still importing has started
    nothing to wait for). Use as a context manager, or :meth:`install` / :meth:`restore`; only
    the main thread can set handlers (elsewhere :meth:`install` does nothing and
    :attr:`installed` stays False). Why ``before_start``: docs/method.md, ``signals.py``.
    """

    def __init__(
        self,
        on_first: Callable[[int], None] | None = None,
        on_again: Callable[[int], None] | None = None,
        before_start: Callable[[int], None] | None = None,
    ) -> None:
        self.event = threading.Event()
        #: The first stop signal received (None: none yet).
        self.signum: int | None = None
        self.installed = False
        self._on_first = on_first
        self._on_again = on_again
        self._before_start = before_start
        self._started = before_start is None
        self._old: dict[int, Any] = {}

    def started(self) -> None:
        """From now on the first stop signal is a request to stop (``on_first``), no
        longer ``before_start``."""
        self._started = True

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a stop is requested (True) or ``timeout`` [s] passes (False)."""
        return self.event.wait(timeout)

    def _handle(self, signum: int, frame: FrameType | None) -> None:  # noqa: ARG002
        if self.event.is_set():
            if self._on_again is not None:
                self._on_again(signum)
            return
        if not self._started and self._before_start is not None:
            self._before_start(signum)  # normally leaves the process
        self.signum = signum
        self.event.set()
        if self._on_first is not None:
            self._on_first(signum)

    def install(self) -> StopRequest:
        """Route the stop signals to this request (main thread only; else a no-op)."""
        if self.installed or threading.current_thread() is not threading.main_thread():
            return self
        for s in STOP_SIGNALS:
            if s == signal.SIGHUP and signal.getsignal(s) == signal.SIG_IGN:
                # Started under nohup (or told so by its parent): the user asked for it to
                # outlive the terminal; a hang-up must not stop it.
                continue
            # SIGINT and SIGTERM are taken even when inherited as ignored (a shell's
            # background job ignores SIGINT): a request to stop must not be lost.
            self._old[s] = signal.signal(s, self._handle)
        self.installed = True
        return self

    def restore(self) -> None:
        """Put back the handlers that were there before :meth:`install`."""
        if not self.installed:
            return
        for s, old in self._old.items():
            signal.signal(s, old if old is not None else signal.SIG_DFL)
        self._old.clear()
        self.installed = False

    def __enter__(self) -> StopRequest:
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()


def exit_now(signum: int) -> None:
    """``on_again`` for a command whose clean stop is under way: a second stop signal
    (Ctrl-C twice) ends the process at once with status 128 + the signal's number.

    Safe for what portopt keeps: the result store commits each run in its own SQLite
    transaction (an interrupted one is rolled back at the next open), and every worker
    process leaves by itself when its parent is gone.
    """
    # os.write, not print: this runs inside a signal handler, possibly in the middle of
    # another write to the same stream.
    os.write(2, f"portopt: {signal_name(signum)} again: exiting now\n".encode())
    os._exit(128 + signum)


def leave_now(status: int, fd: int, text: str) -> Callable[[int], None]:
    """A ``before_start`` callback: write ``text`` (``{signal}`` replaced by the signal's
    name) to file descriptor ``fd`` and end the process at once with ``status``."""

    def leave(signum: int) -> None:
        os.write(fd, text.format(signal=signal_name(signum)).encode())
        os._exit(status)

    return leave


def signal_name(signum: int | None) -> str:
    """``SIGTERM`` for 15 (``signal N`` for a number Python does not name)."""
    if signum is None:
        return "no signal"
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"
