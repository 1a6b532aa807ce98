"""Run search / Cancel, the progress bar, and the background thread that runs the search.

The search runs in a warm :class:`~portopt_core.search.WorkerPool` that the runner
creates when the app starts (its workers import the engine and build the default case's
Simulator while the page loads) and keeps for every search, so ``Run search`` gets its
first port back after one simulation. This module's thread only waits for results and
records them in the :class:`~app.state.SearchState`; every finished port also goes to
the result store. Callbacks never block: they set flags and start or signal that thread.
"""

from __future__ import annotations

import functools
import html
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from portopt_core import testing
from portopt_core.case.scene import Scene
from portopt_core.errors import PortOptError
from portopt_core.search import WorkerPool, run_search
from portopt_core.search.ranking import document_no_resilient_reason
from portopt_core.sim.controller_cache import COMPILING, controller_compiled

from .messages import case_changes
from .state import SearchState, search_size

#: How long running simulations may take to finish when the app stops [s] (then killed).
WORKER_GRACE_S = 2.0
#: No time estimate before this many simulations of the search have finished.
ETA_MIN_RESULTS = 5
#: How often a running search's first wait re-checks whether the controller compiles [s].
COMPILE_CHECK_PERIOD_S = 1.0


class SearchRunner:
    """Starts, cancels and waits for searches; one at a time, on one warm worker pool.

    Args:
        workers: worker processes (default: all cores).
        on_event: called with "started", "result", "finished" (from the search thread).
        store_path: SQLite result store every finished port is written to and reused
            from (None: no store). The app passes its store (by default
            :func:`portopt_core.search.store.default_store_path`).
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
        #: The last case's Simulator builds in the workers (:meth:`prepare`).
        self.prepared: list = []

    def prepare(self, scene: Scene) -> list:
        """Build ``scene``'s Simulators in the workers now (:meth:`WorkerPool.prepare`):
        a case just opened is searched without the set-up wait. Returns the tasks'
        futures (benchmarks wait on them; the app does not)."""
        from portopt_core.sim.simulate import ControllerConfig

        pool = self.pool
        if pool is None:
            return []
        self.prepared = pool.prepare(scene.to_dict(), ControllerConfig().to_dict())
        return self.prepared

    @property
    def running(self) -> bool:
        t = self._thread
        return t is not None and t.is_alive()

    def start(
        self, scene: Scene, resilience: bool, refine: bool = False, avoidance: bool = False
    ) -> int:
        """Start a search of ``scene``'s region (cancelling one that runs); returns its id.
        ``refine``: also a 1 cm / 1° lattice round the best ports (``best_refined``);
        ``avoidance``: the controller steers the arm clear (``ControllerConfig.avoidance``)."""
        with self._lock:
            self._stop_locked(timeout=30.0)
            if self.pool is None:  # stopped before: bring the workers back
                self.pool = WorkerPool(self.workers, warm=self._warm)
            self._cancel = threading.Event()
            run_id = self.state.start(scene, resilience)
            cancel = self._cancel
            self._thread = threading.Thread(
                target=self._run,
                args=(run_id, scene, resilience, cancel, self.pool, refine, avoidance),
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
        refine: bool = False,
        avoidance: bool = False,
    ) -> None:
        from portopt_core.sim.simulate import ControllerConfig

        self._on_event("started")

        def on_result(summary, done, total):
            # Checked per result: a result that arrives after Cancel is dropped.
            if not cancel.is_set() and self.state.add(run_id, summary, done, total):
                self._on_event("result")
                testing.call_hooks("search.after_result", self, run_id, done, cancel)

        try:
            result = run_search(
                scene,
                resilience=resilience,
                pool=pool,
                store_path=self.store_path,
                on_result=on_result,
                should_stop=cancel.is_set,
                progress=False,
                refine=refine and resilience,
                config=ControllerConfig(avoidance=True) if avoidance else None,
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
        self.refine = gui.add_checkbox(
            "Refine (1 cm / 1°)",
            False,
            hint="After the grid, also score a 1 cm / 1° lattice round the best resilient "
            "ports (reusing every simulation) and report the refined optimum beside the "
            "grid's. Needs resilience.",
        )
        self.avoidance = gui.add_checkbox(
            "Avoidance (steer the arm clear)",
            False,
            hint="The controller keeps every arm capsule off the table and the body with a "
            "velocity damper per capsule nearer than the scene's influence distance, in "
            "every level of the task hierarchy. Off: the paper's controller, the arm only "
            "checked afterwards.",
        )
        self.base_move = gui.add_number(
            LABEL_BASE_MOVE, 0.0, min=0.0, max=BASE_MOVE_MAX_CM, step=1.0,
            hint="Also search candidate robot bases: the base moved along the floor's x and "
            "y by up to this much either way, in steps of 'base step'. 0: the case's base "
            "alone.",
        )  # fmt: skip
        self.base_step = gui.add_number(
            LABEL_BASE_STEP, 10.0, min=1.0, max=BASE_MOVE_MAX_CM, step=1.0,
            hint="Spacing of the candidate bases on the floor [cm].",
        )
        self.base_turn = gui.add_number(
            LABEL_BASE_TURN, 0.0, min=0.0, max=BASE_TURN_MAX_DEG, step=1.0,
            hint="Also turn each candidate base about the vertical by up to this much "
            "either way, in steps of 'yaw step'. 0: the case's yaw.",
        )
        self.base_yaw_step = gui.add_number(
            LABEL_YAW_STEP, 15.0, min=1.0, max=BASE_TURN_MAX_DEG, step=1.0,
            hint="Spacing of the candidate yaws [°].",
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
        #: (seconds since the start, results) when this search's first results were seen:
        #: its rate is measured from then, not over the workers' start-up.
        self._first: tuple[float, int] | None = None
        self._compiled: bool | None = None
        self._compiled_t = -1e9

    def show(
        self,
        snap: dict,
        scene_note: str = "",
        *,
        blocked: str = "",
        stale: str = "",
        plan: str = "",
        refined: str = "",
        no_resilient: str = "",
    ) -> None:
        """Reflect a :meth:`SearchState.snapshot` in the widgets.

        ``blocked``: why Run search must not start now (an input holds a refused value:
        it would search something other than what the page shows), "" when it may.
        ``stale``: what changed since the results on screen were computed, "" if nothing.
        ``plan``: what Run search will simulate ("2 ports, 26 simulations").
        ``no_resilient``: why the finished search has no port with an F*
        (:func:`no_resilient_text`), "" when it has one.
        """
        running = snap["running"]
        total, done = snap["total"], snap["done"]
        self.progress.value = 100.0 * done / total if total else 0.0
        self.progress.animated = running
        scored = f"{snap.get('scored', snap['ports'])} of {snap['grid']} ports scored"
        if running:
            el = time.monotonic() - self._t0
            if done and self._first is None:
                self._first = (el, done)
            compiling = not done and self._compiling()
            text = progress_text(done, total, el, first=self._first, compiling=compiling)
            text += f" · {scored}"
        elif snap["error"]:
            text = f"<span style='color:#c92a2a'>Search failed: {snap['error']}</span>"
        elif snap["finished"]:
            state = "cancelled" if snap["cancelled"] else "done"
            text = f"Simulations: <b>{done} / {total}</b> · search {state} · {scored}"
        else:
            text = "Ready. Set the region, then Run search."
        faults = int(snap.get("faults") or 0)
        if faults and snap["finished"] and not running:
            text += (
                f"<div style='color:#c92a2a'>⚠ {faults} port(s) could not be simulated "
                "(faults): their reasons say why; the cause is in the server's log.</div>"
            )
        skipped = snap.get("skipped", 0)
        if skipped and (running or snap["finished"]) and not snap["error"]:
            text += f"<div style='color:#555'>{skipped_text(skipped)}</div>"
        if no_resilient and snap["finished"] and not running and not snap["error"]:
            text += f"<div style='color:#b35c00'>{html.escape(sentence(no_resilient))}</div>"
        if refined and snap["finished"] and not running:
            text += f"<div style='color:#333'>{refined}</div>"
        if stale and not running:
            text += (
                "<div style='color:#b35c00'>⚠ <b>Stale results</b>: changed since this search: "
                f"{html.escape(stale)}. The colours and the best port are of the previous "
                "case or region; Run search to score the current one.</div>"
            )
        if blocked:
            text += f"<div style='color:#c92a2a'>Run search is off: {html.escape(blocked)}</div>"
        elif plan and not running:
            text += f"<div style='color:#555'>Run search will simulate {plan}.</div>"
        self.status.content = _status_html(text + scene_note)
        # The buttons last: whoever waits on them (a tab, a test) then finds the bar and
        # the status of the same state already sent.
        self.run.disabled = running or bool(blocked)
        self.cancel.disabled = not running

    def started(self) -> None:
        self._t0 = time.monotonic()
        self._first = None

    def _compiling(self) -> bool:
        """Whether the controller is still being compiled (numba's cache has no compiled
        step yet: the workers compile it), checked at most every COMPILE_CHECK_PERIOD_S;
        once compiled it stays so."""
        now = time.monotonic()
        if self._compiled is not True and now - self._compiled_t >= COMPILE_CHECK_PERIOD_S:
            self._compiled_t = now
            self._compiled = controller_compiled()
        return self._compiled is False


def _status_html(text: str) -> str:
    return f"<div style='font-size:0.82em;color:#333;padding:0 4px'>{text}</div>"


def sentence(text: str) -> str:
    """A one-line reason as a sentence of the page ("No resilient port: … .")."""
    text = text.strip()
    return (text[:1].upper() + text[1:] + ("" if text.endswith(".") else ".")) if text else ""


def eta_s(done: int, total: int, elapsed_s: float, first: tuple[float, int] | None) -> float | None:
    """Seconds left of a running search, or None when it cannot be told yet.

    None before :data:`ETA_MIN_RESULTS` simulations have finished. The rate is measured
    from ``first`` = (seconds since the start, results then), when the first results
    were seen, to now (not from the start: the workers' start-up, compiling the
    controller on a fresh install, is not a rate), over at least ETA_MIN_RESULTS - 1
    more results; the estimate is then bounded by the search's average rate since its
    start (never more than the remaining simulations at that rate).
    """
    left = max(0, total - done)
    if done < ETA_MIN_RESULTS or first is None or elapsed_s <= 0:
        return None
    t1, d1 = first
    n, span = done - d1, elapsed_s - t1
    if n < ETA_MIN_RESULTS - 1 or span <= 0:
        return None
    return min(left * span / n, left * elapsed_s / done)


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


def progress_text(
    done: int,
    total: int,
    elapsed_s: float,
    *,
    first: tuple[float, int] | None = None,
    compiling: bool = False,
) -> str:
    """The progress line of a running search: "Simulations: 12 / 175 · 9 s · ~40 s
    left", or, while its first result waits for the controller to compile (a fresh
    install), "Simulations: 0 / 175 · compiling the controller (first run only)… 23 s".
    The estimate is :func:`eta_s`'s."""
    head = f"Simulations: <b>{done} / {total}</b> · "
    if compiling and not done:
        return head + f"{COMPILING} {elapsed_s:.0f} s"
    eta = eta_s(done, total, elapsed_s, first)
    return head + f"{elapsed_s:.0f} s" + (f" · ~{_duration(eta)} left" if eta is not None else "")


def no_resilient_text(doc: dict | None) -> str:
    """Why a finished resilient search has no port with an F*, in one line with counts
    (:func:`~portopt_core.search.ranking.document_no_resilient_reason`: the document's
    ``stats.no_resilient_reason``), "" when it has one or is not resilient."""
    return document_no_resilient_reason(doc)


def colour_bar_note(snap: dict, measure_key: str, doc: dict | None) -> str | None:
    """What the colour bar says when no port has a value of the measure (None: the
    default "no values yet. Run a search."): while a search runs, that it runs; after a
    search, why (F*: :func:`no_resilient_text`; any measure: no feasible port)."""
    if snap.get("running"):
        return "no values yet (the search is running)."
    if snap.get("error"):
        return "no values (the search failed)."
    if doc is None:
        return None
    ports = doc.get("ports") or []
    if not ports:
        return "no values: no port finished before the search ended."
    if not any(p.get("feasible") for p in ports):
        return f"no values: none of the {len(ports)} ports simulated is feasible."
    if measure_key == "F_star":
        why = no_resilient_text(doc)
        if why:
            return f"no port has a value. {sentence(why)}"
        if not doc.get("resilience_enabled"):
            return "no values: the search ran without resilience (colour by F)."
    return "no port of this search has a value."


# ---------------------------------------------------------------------------------------
# What the page says about the search on screen (pure functions: the App calls them).


def run_blocker(region, case) -> str:
    """Why Run search must not start: an input shows a value that is not in effect.

    A search would run the last valid region and case, not what the page shows, so
    the button is disabled while ``region.invalid`` or ``case.invalid`` is set.
    """
    if region.invalid:
        return f"the permitted region holds a refused value: {region.invalid}"
    if case.invalid:
        return f"a Case box holds a refused value: {case.invalid}"
    return ""


def stale_reason(searched: Scene | None, current: Scene, has_results: bool) -> str:
    """What changed between the case/region searched and the one in effect ("": none)."""
    if searched is None or not has_results or searched is current:
        return ""
    return "; ".join(case_changes(searched, current))


def case_stale(searched: Scene | None, current: Scene) -> bool:
    """True when the case itself (not only the region) changed since the search: its
    ports' numbers are then those of another case."""
    if searched is None or searched is current:
        return False
    return any(c != "the permitted region" for c in case_changes(searched, current))


def refined_text(doc: dict | None) -> str:
    """The refined optimum beside the grid's, in the page's words ("" if not refined)."""
    if not doc or "best_refined" not in doc:
        return ""
    r, b = doc["best_refined"], doc.get("best")
    extra = doc["stats"].get("refine_simulations", 0)

    def where(p: dict) -> str:
        fs = (p.get("resilience") or {}).get("F_star")
        return f"z {p['z_m'] * 100:+.0f} cm, α {p['alpha_deg']:g}°, F* {fs:.3g}"

    if r is None:
        return "Refine (1 cm / 1°): no port with a full F* to refine round."
    same = b is not None and (r["z_m"], r["alpha_deg"]) == (b["z_m"], b["alpha_deg"])
    grid = "the grid's best itself" if same else f"grid's best: {where(b)}" if b else ""
    return f"<b>Refined optimum</b> (1 cm / 1°): {where(r)} ({grid}; {extra} more simulations)." + (
        "" if same else " <b>Select refined optimum</b> to see, replay and export it."
    )


def skipped_text(n: int) -> str:
    """What the search left out, and why, in the page's words."""
    what = "1 neighbour simulation" if n == 1 else f"{n} neighbour simulations"
    return (
        f"{what} skipped: they could not change any score (their port is infeasible, or "
        "already has an infeasible neighbour, so it has no F* whatever they give)."
    )


@functools.lru_cache(maxsize=64)
def _plan(region, resilience: bool) -> str:
    n, sims = search_size(region, resilience)
    if resilience:
        return (
            f"{n} candidate ports with their 12 neighbours each: at most {sims} simulations "
            "(a port's remaining neighbours are skipped once it has no F*; stored ones are "
            "reused)"
        )
    return f"{n} candidate ports: {sims} simulations (stored ones are reused)"


def plan_text(scene: Scene, resilience: bool) -> str:
    """What Run search will simulate for ``scene``'s region (cached per region), at each
    of its candidate bases."""
    text = _plan(scene.region, resilience)
    grid = scene.robot.base_grid
    n = len(grid.offsets()) if grid is not None else 1
    return text if n == 1 else f"at each of {n} robot bases, {text}"


#: Labels of the base grid's inputs (the page's contract: tests find them by these).
LABEL_BASE_MOVE = "base moves ± [cm]"
LABEL_BASE_STEP = "base step [cm]"
LABEL_BASE_TURN = "base turns ± [°]"
LABEL_YAW_STEP = "yaw step [°]"
BASE_MOVE_MAX_CM = 50.0
BASE_TURN_MAX_DEG = 90.0


def _symmetric(reach: float, step: float) -> tuple[float, float, float]:
    """[−n·step, n·step, step] with n·step ≤ reach: a grid through 0 (0, 0, 0 if n = 0)."""
    if not (reach > 0 and step > 0):
        return (0.0, 0.0, 0.0)
    n = int(np.floor(reach / step + 1e-9))
    if n == 0:
        return (0.0, 0.0, 0.0)
    return (round(-n * step, 9), round(n * step, 9), round(step, 9))


def base_grid_axes(panel: SearchPanel) -> dict[str, tuple[float, float, float]] | None:
    """The ``robot.base_grid`` axes the panel's base inputs ask for (metres, degrees), or
    None when they ask for the case's base alone."""
    move = _symmetric(float(panel.base_move.value) / 100.0, float(panel.base_step.value) / 100.0)
    turn = _symmetric(float(panel.base_turn.value), float(panel.base_yaw_step.value))
    axes: dict[str, tuple[float, float, float]] = {}
    if move[1] > 0:
        axes["dx_m"] = axes["dy_m"] = move
    if turn[1] > 0:
        axes["dyaw_deg"] = turn
    return axes or None


def best_note(snap: dict, completeness: dict) -> str:
    """ "" for a complete search; else what its best is: the best so far of N of M ports."""
    n, m = completeness["ports_scored"], completeness["ports_total"]
    if snap["running"]:
        return f"best so far (search running: {n} of {m} ports)"
    if snap["finished"] and snap["cancelled"]:
        return f"best so far (search cancelled: {n} of {m} ports)"
    if snap["finished"] and not completeness["complete"]:
        return f"best so far ({n} of {m} ports scored)"
    return ""


def port_notes(
    snap: dict, completeness: dict, stale: str, *, is_best: bool, is_plain: bool
) -> tuple[str, bool]:
    """(HTML notes above the Selected port panel, whether the optimum badges may show).

    The badges "resilient optimum" / "plain optimum" are shown only for a complete,
    current search; otherwise the note says "best so far (…)" and, for results of a
    case or region changed since, that they are stale.
    """
    parts = []
    note = best_note(snap, completeness)
    if note and (is_best or is_plain):
        mark = "★" if is_best else "◆"
        which = "" if is_best else " by F"
        parts.append(
            "<span class='portopt-best-note' style='background:#ffe8a8;color:#222;"
            f"border-radius:3px;padding:0 4px'>{mark} {note.replace('best', 'best' + which, 1)}"
            "</span>"
        )
    if stale:
        parts.append(
            "<div class='portopt-stale-note' style='color:#b35c00'>⚠ stale: this port's "
            f"results are from before a change ({html.escape(stale)}); Run search to "
            "score it again.</div>"
        )
    ok = not note and not stale
    if not parts:
        return "", ok
    return "<div style='font-size:0.8em;padding:0 4px 3px 4px'>" + "".join(parts) + "</div>", ok
