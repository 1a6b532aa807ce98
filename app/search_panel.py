"""Run search / Cancel, the progress bar, and the background thread that runs the search.

The search runs in a warm :class:`~portopt_core.search.WorkerPool` that the runner
creates when the app starts (its workers import the engine and build the default case's
Simulator while the page loads) and keeps for every search, so ``Run search`` gets its
first port back after one simulation. This module's thread only waits for results and
records them in the :class:`~app.state.SearchState`; every finished port also goes to
the result store. Callbacks never block: they set flags and start or signal that thread.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import viser

from portopt_core.errors import PortOptError
from portopt_core.scene import Scene
from portopt_core.search import WorkerPool, run_search

from .state import SearchState

#: How long running simulations may take to finish when the app stops [s] (then killed).
WORKER_GRACE_S = 2.0


class SearchRunner:
    """Starts, cancels and waits for searches; one at a time, on one warm worker pool.

    Args:
        workers: worker processes (default: all cores).
        on_event: called with "started", "result", "finished" (from the search thread).
        store_path: SQLite result store every finished port is written to and reused
            from (None: no store). The app passes its store (by default
            :func:`portopt_core.store.default_store_path`).
        warm: the scene the workers warm up with (True: the default scene).
    """

    def __init__(
        self,
        state: SearchState,
        workers: int | None,
        on_event: Callable[[str], None],
        *,
        store_path: str | Path | None = None,
        warm: Scene | bool = True,
    ) -> None:
        self.state = state
        self.workers = workers
        self.store_path = Path(store_path) if store_path is not None else None
        self._on_event = on_event
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._cancel = threading.Event()
        self._warm = warm
        self.pool: WorkerPool | None = WorkerPool(workers, warm=warm)

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(self, scene: Scene, resilience: bool) -> int:
        """Start a search of ``scene``'s region (cancelling one that runs); returns its id."""
        with self._lock:
            self._stop_locked(timeout=30.0)
            if self.pool is None:  # stopped before: bring the workers back
                self.pool = WorkerPool(self.workers, warm=self._warm)
            self._cancel = threading.Event()
            run_id = self.state.start(scene, resilience)
            cancel = self._cancel
            self._thread = threading.Thread(
                target=self._run,
                args=(run_id, scene, resilience, cancel, self.pool),
                name=f"portopt-search-{run_id}",
                daemon=True,
            )
            self._thread.start()
            return run_id

    def cancel(self) -> None:
        """Ask the running search to stop (returns at once; no result arrives after it)."""
        self._cancel.set()

    def wait_warm(self, timeout: float = 60.0) -> bool:
        """Block until every worker process is started and warm (True) or ``timeout`` [s]."""
        pool = self.pool
        return pool is not None and pool.wait_ready(timeout)

    def stop(self, timeout: float = 30.0) -> None:
        """Cancel, wait for the search thread, and stop the worker processes (none is left).

        A later :meth:`start` starts a new pool.
        """
        with self._lock:
            self._stop_locked(timeout)
            pool, self.pool = self.pool, None
        if pool is not None:
            pool.shutdown(grace_s=WORKER_GRACE_S)

    def _stop_locked(self, timeout: float) -> None:
        t = self._thread
        if t is not None and t.is_alive():
            self._cancel.set()
            t.join(timeout)

    def _run(
        self,
        run_id: int,
        scene: Scene,
        resilience: bool,
        cancel: threading.Event,
        pool: WorkerPool,
    ) -> None:
        self._on_event("started")

        def on_result(summary, done, total):
            # Checked per result: a result that arrives after Cancel is dropped.
            if not cancel.is_set() and self.state.add(run_id, summary, done, total):
                self._on_event("result")

        try:
            result = run_search(
                scene,
                resilience=resilience,
                pool=pool,
                store_path=self.store_path,
                on_result=on_result,
                should_stop=cancel.is_set,
                progress=False,
            )
        except PortOptError as err:
            self.state.finish(run_id, None, str(err))
        except Exception as err:  # an internal failure: say so in the page, keep serving
            traceback.print_exc()
            self.state.finish(run_id, None, f"internal error: {type(err).__name__}: {err}")
        else:
            self.state.finish(run_id, result)
        self._on_event("finished")


class SearchPanel:
    """The ``Search`` folder's widgets."""

    def __init__(self, server: viser.ViserServer) -> None:
        gui = server.gui
        self.resilience = gui.add_checkbox(
            "Resilience (12 neighbours)",
            True,
            hint="Also simulate each port's 12 neighbours (±1, ±3, ±5 cm / °) and rank by F*. "
            "Off: a quick look ranked by F (about 10× faster).",
        )
        self.run = gui.add_button(
            "Run search",
            color="green",
            icon=viser.Icon.PLAYER_PLAY,
            hint="Simulate the surgical task from every candidate port.",
        )
        self.cancel = gui.add_button(
            "Cancel",
            color="red",
            icon=viser.Icon.PLAYER_STOP,
            disabled=True,
            hint="Stop the search; keep what finished.",
        )
        self.progress = gui.add_progress_bar(0.0, animated=False, color="teal")
        self.status = gui.add_html(_status_html("Ready. Set the region, then Run search."))
        self._t0 = 0.0

    def show(self, snap: dict, scene_note: str = "") -> None:
        """Reflect a :meth:`SearchState.snapshot` in the widgets."""
        running = snap["running"]
        self.run.disabled = running
        self.cancel.disabled = not running
        total, done = snap["total"], snap["done"]
        self.progress.value = 100.0 * done / total if total else 0.0
        self.progress.animated = running
        if running:
            el = time.monotonic() - self._t0
            rate = done / el if el > 0 and done else 0.0
            eta = f" · ~{(total - done) / rate:.0f} s left" if rate > 0 else ""
            text = f"Simulations: <b>{done} / {total}</b> · {el:.0f} s{eta}"
        elif snap["error"]:
            text = f"<span style='color:#c92a2a'>Search failed: {snap['error']}</span>"
        elif snap["finished"]:
            state = "cancelled" if snap["cancelled"] else "done"
            text = (
                f"Simulations: <b>{done} / {total}</b> · search {state} · "
                f"{snap['ports']} of {snap['grid']} ports scored"
            )
        else:
            text = "Ready. Set the region, then Run search."
        self.status.content = _status_html(text + scene_note)

    def started(self) -> None:
        self._t0 = time.monotonic()


def _status_html(text: str) -> str:
    return f"<div style='font-size:0.82em;color:#333;padding:0 4px'>{text}</div>"
