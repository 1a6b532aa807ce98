"""Run search / Cancel, the progress bar, and the background thread that runs the search.

The search itself runs in the engine's worker processes (``run_search`` spawns them);
this module's thread only waits for their results and records them in the
:class:`~app.state.SearchState`. Callbacks never block: they set flags and start or
signal that thread.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import traceback
from collections.abc import Callable

import viser

from portopt_core.errors import PortOptError
from portopt_core.scene import Scene
from portopt_core.search import run_search

from .state import SearchState

#: How long a finished search's worker processes may take to exit before termination [s].
WORKER_GRACE_S = 20.0


class SearchRunner:
    """Starts, cancels and waits for searches; one at a time."""

    def __init__(
        self, state: SearchState, workers: int | None, on_event: Callable[[str], None]
    ) -> None:
        self.state = state
        self.workers = workers
        self._on_event = on_event
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._cancel = threading.Event()

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(self, scene: Scene, resilience: bool) -> int:
        """Start a search of ``scene``'s region (cancelling one that runs); returns its id."""
        with self._lock:
            self._stop_locked(timeout=30.0)
            self._cancel = threading.Event()
            run_id = self.state.start(scene, resilience)
            cancel = self._cancel
            self._thread = threading.Thread(
                target=self._run,
                args=(run_id, scene, resilience, cancel),
                name=f"portopt-search-{run_id}",
                daemon=True,
            )
            self._thread.start()
            return run_id

    def cancel(self) -> None:
        """Ask the running search to stop (returns at once)."""
        self._cancel.set()

    def stop(self, timeout: float = 30.0) -> None:
        """Cancel and wait for the search thread (and so its worker processes) to end."""
        with self._lock:
            self._stop_locked(timeout)

    def _stop_locked(self, timeout: float) -> None:
        t = self._thread
        if t is not None and t.is_alive():
            self._cancel.set()
            t.join(timeout)

    def _run(self, run_id: int, scene: Scene, resilience: bool, cancel: threading.Event) -> None:
        self._on_event("started")
        before = {p.pid for p in mp.active_children()}

        def on_result(summary, done, total):
            if self.state.add(run_id, summary, done, total):
                self._on_event("result")

        try:
            result = run_search(
                scene,
                resilience=resilience,
                workers=self.workers,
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
        _join_new_children(before, WORKER_GRACE_S)


def _join_new_children(before: set[int], grace_s: float) -> None:
    """Wait for the search's worker processes to exit; terminate stragglers.

    A cancelled ``run_search`` returns while its workers may still be finishing their
    last batch (about a second); this thread stays until they are gone, so that
    ``SearchRunner.stop`` really means "no worker process left".
    """
    end = time.monotonic() + grace_s
    for p in mp.active_children():
        if p.pid in before:
            continue
        p.join(max(0.0, end - time.monotonic()))
        if p.is_alive():
            p.terminate()
            p.join(2.0)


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
