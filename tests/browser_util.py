"""Shared pieces of the real-browser tests: Chromium's launch and a page-error watch.

Every browser test opens its tabs with :func:`open_page` and asserts
:meth:`PageErrors.check` (the ``page_errors`` fixtures do it after each test): an
uncaught exception on the page (``pageerror``), a console message of type ``error``
or a WebGL error (which Chromium logs as a console *warning*) fails the test, with
the messages in the failure text.
"""

from __future__ import annotations

import io
import itertools
import os
import re
import threading
import time
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from portopt_core import testing

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
]
HAVE_CHROMIUM = os.path.exists(CHROMIUM)
#: Bound of every wait for the page's or the app's state [s] (and [ms], playwright's
#: unit). It only detects a failure: a wait ends as soon as its state holds, so a long
#: bound costs nothing when the test passes, and a loaded machine (two cores, several
#: test runs, software WebGL at a few frames a second) must not run out of it (CI: a
#: 10 s wait for a second tab's change ran out). Bounds that are themselves properties
#: of the product ("stops within ...") are not these.
STATE_TIMEOUT_S = 120
STATE_TIMEOUT_MS = STATE_TIMEOUT_S * 1000
#: A WebGL / GL error in a console message of any type (Chromium reports them as
#: warnings, e.g. "[.WebGL-0x…]GL_INVALID_OPERATION: glDrawElementsInstanced: …" or
#: "WebGL: INVALID_VALUE: …"); its performance notes ("GPU stall due to ReadPixels")
#: are not errors.
WEBGL_ERROR = re.compile(r"\bGL_INVALID_[A-Z_]+|\bWebGL: INVALID_[A-Z_]+|GL_OUT_OF_MEMORY")


@dataclass
class PageErrors:
    """Uncaught page errors and console errors seen on the watched pages."""

    errors: list[str] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _checked: int = 0
    _pages: list = field(default_factory=list)

    def watch(self, page) -> None:
        page.on("pageerror", lambda exc: self._add(f"pageerror: {exc}"))
        page.on("console", self._on_console)
        self._pages.append(page)

    def _on_console(self, msg) -> None:
        if msg.type == "error":
            self._add(f"console.error: {msg.text}")
        elif WEBGL_ERROR.search(msg.text):  # Chromium logs GL errors as warnings
            self._add(f"console.{msg.type} (WebGL error): {msg.text}")

    def _add(self, text: str) -> None:
        with self._lock:
            self.errors.append(text)

    def new(self) -> list[str]:
        """Errors seen since the last :meth:`check`."""
        with self._lock:
            return self.errors[self._checked :]

    def check(self, settle_s: float = 0.3) -> None:
        """Fail if any error arrived since the last check (after ``settle_s`` [s])."""
        # Playwright's sync API delivers events only inside its own calls (never during
        # time.sleep): wait on an open page so that the last messages come in.
        open_pages = [p for p in self._pages if not p.is_closed()]
        if open_pages:
            open_pages[-1].wait_for_timeout(settle_s * 1000)
        else:
            time.sleep(settle_s)
        with self._lock:
            fresh = self.errors[self._checked :]
            self._checked = len(self.errors)
        assert not fresh, "the page reported errors:\n" + "\n".join(fresh[:20])


def launch(playwright):
    """Headless Debian Chromium with the flags this machine needs."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=LAUNCH_ARGS)


#: The tab's count of the 3D view's WebGL draw calls (see :data:`PROBES_JS`).
DRAWS_GLOBAL = "__portoptTestDraws"
#: The browser's own ``requestAnimationFrame`` (see :data:`PROBES_JS`).
RAF_GLOBAL = "__portoptTestRaf"
#: Run in every tab before the page's own scripts; it only observes, every call goes on
#: to the browser unchanged:
#: - counts the WebGL calls that draw into the 3D view (three.js marks its canvas
#:   ``data-engine``) in ``window[DRAWS_GLOBAL]``, so that a test can tell when the view
#:   has stopped drawing (app/page.py's idle-frame guard wraps these calls too, on top of
#:   this counter: a draw it skips is not counted);
#: - keeps the browser's ``requestAnimationFrame`` as ``window[RAF_GLOBAL]`` for the
#:   tests' frame waits: app/page.py wraps the page's, and counts a frame loop as a sign
#:   of change that keeps the view drawing; the tests' waits must not be one.
PROBES_JS = """
(() => {
  const key = @KEY@, rafKey = @RAF@;
  if (window[key] !== undefined) return;
  window[key] = 0;
  window[rafKey] = window.requestAnimationFrame.bind(window);
  const isView = (gl) => !gl.canvas || (gl.canvas.hasAttribute &&
                                        gl.canvas.hasAttribute("data-engine"));
  const count = (proto, names) => {
    for (const name of names) {
      const real = proto && proto[name];
      if (typeof real !== "function") continue;
      proto[name] = function (...args) {
        if (isView(this)) window[key]++;
        return real.apply(this, args);
      };
    }
  };
  const draws = ["clear", "drawArrays", "drawElements", "drawArraysInstanced",
                 "drawElementsInstanced", "drawRangeElements", "blitFramebuffer"];
  count(window.WebGL2RenderingContext && WebGL2RenderingContext.prototype, draws);
  count(window.WebGLRenderingContext && WebGLRenderingContext.prototype, draws);
  count(window.WEBGL_multi_draw && WEBGL_multi_draw.prototype,
        ["multiDrawArraysWEBGL", "multiDrawElementsWEBGL",
         "multiDrawArraysInstancedWEBGL", "multiDrawElementsInstancedWEBGL"]);
})();
""".replace("@KEY@", repr(DRAWS_GLOBAL)).replace("@RAF@", repr(RAF_GLOBAL))


def open_page(browser, url: str, errors: PageErrors, width: int = 1024, height: int = 700):
    """A new tab (own context) on ``url`` with ``errors`` watching it and its 3D view's
    draws counted (:data:`PROBES_JS`); not yet waited on."""
    ctx = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    ctx.add_init_script(PROBES_JS)
    pg = ctx.new_page()
    errors.watch(pg)
    pg.set_default_timeout(STATE_TIMEOUT_MS)
    pg.goto(url)
    return pg


def wait_for(predicate, timeout: float, what: str, period: float = 0.1) -> None:
    """Poll ``predicate`` every ``period`` [s] until it holds; fail after ``timeout`` [s]."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(period)
    assert predicate(), f"timed out after {timeout:g} s waiting for {what}"


def button(page, name: str):
    """The page's button labelled exactly ``name``."""
    return page.get_by_role("button", name=name, exact=True)


# ----------------------------------------------------------- the page's own state
# What a fixed sleep used to stand for ("a frame or two of software WebGL"), as waits on
# the page: its animation frames, the messages it has applied, a picture that has stopped
# changing, and the app's UI loop.

#: ``n`` animation frames of the page (a bounded Promise: a page that draws no frame fails
#: with this message instead of hanging the test), counted with the browser's own
#: ``requestAnimationFrame`` where :data:`PROBES_JS` kept it.
_FRAMES_JS = """([n, ms, rafKey]) => new Promise((resolve, reject) => {
  const raf = window[rafKey] || window.requestAnimationFrame.bind(window);
  const timer = setTimeout(
    () => reject(new Error(`no ${n} animation frames in ${ms} ms`)), ms);
  const step = () => {
    if (--n > 0) { raf(step); return; }
    clearTimeout(timer);
    resolve();
  };
  raf(step);
})"""


def _server(app):
    """The viser server of ``app`` (an App) or ``app`` itself (a bare viser server)."""
    return getattr(app, "server", app)


def flush(app) -> None:
    """Send ``app``'s queued viser messages now (to every tab and to each tab's own
    queue) instead of at the end of viser's message window."""
    server = _server(app)
    server.flush()
    for client in list(server.get_clients().values()):
        client.flush()


def wait_frames(page, n: int = 2, app=None, timeout_ms: int = STATE_TIMEOUT_MS) -> None:
    """Wait for ``n`` real animation frames of ``page`` (``requestAnimationFrame``
    callbacks); first, with ``app``, send its queued messages (:func:`flush`).

    The 3D view draws in its animation frames: after two of them, a change the page
    had already applied has been drawn.
    """
    if app is not None:
        flush(app)
    page.evaluate(_FRAMES_JS, [max(int(n), 1), int(timeout_ms), RAF_GLOBAL])


#: The page's record of the barriers :func:`sync_page` sent (``b``: on the broadcast
#: queue, ``c``: on the tab's own queue).
SYNC_GLOBAL = "__portoptTestSync"
_sync_ids = itertools.count(1)


def sync_page(page, app, timeout_ms: int = STATE_TIMEOUT_MS) -> None:
    """Wait until ``page`` has applied every message ``app``'s server had queued for it
    before this call: a scene node hidden, a camera moved, a notification rewritten.

    viser sends two queues to every tab (the broadcast one: scene and shared GUI; the
    tab's own one: its camera, notifications, its own GUI), each in order, and the
    page applies its messages in the order they came. A barrier (a script that records
    its number in the page) is queued at the end of both, and the page is waited on
    until it has run both. (The broadcast barrier, like every script, is replayed to
    tabs opened later, where it only records its number.)
    """
    from portopt_app.page import run_on_every_page, run_on_page

    server = _server(app)
    n = next(_sync_ids)
    record = (
        f"(() => {{ const s = (window[{SYNC_GLOBAL!r}] = window[{SYNC_GLOBAL!r}] || "
        f"{{b: 0, c: 0}}); s.%s = Math.max(s.%s, {n}); }})();"
    )
    run_on_every_page(server, record % ("b", "b"))
    for client in list(server.get_clients().values()):
        run_on_page(client, record % ("c", "c"))
    flush(server)
    page.wait_for_function(
        "([key, n]) => { const s = window[key]; return !!s && s.b >= n && s.c >= n; }",
        arg=[SYNC_GLOBAL, n],
        timeout=timeout_ms,
    )


def canvas_png(page) -> bytes:
    """The 3D view's picture as the page shows it (PNG; CSS animations of the panels
    over it stopped, so that only a change of the scene changes it)."""
    return page.locator("canvas[data-engine]").screenshot(animations="disabled")


#: Resolves once the 3D view has drawn nothing (no WebGL call counted by
#: :data:`PROBES_JS`) for ``k`` animation frames in a row; bounded like _FRAMES_JS.
_VIEW_IDLE_JS = """([key, k, ms, rafKey]) => new Promise((resolve, reject) => {
  const raf = window[rafKey] || window.requestAnimationFrame.bind(window);
  const timer = setTimeout(
    () => reject(new Error(`the 3D view kept drawing for ${ms} ms`)), ms);
  let last = window[key], still = 0;
  const step = () => {
    const now = window[key];
    still = now === last ? still + 1 : 0;
    last = now;
    if (still >= k) { clearTimeout(timer); resolve(now === undefined ? null : now); return; }
    raf(step);
  };
  raf(step);
})"""


def wait_canvas_settled(
    page, app=None, frames: int = 2, timeout_s: float = STATE_TIMEOUT_S
) -> bytes:
    """Wait until the 3D view's picture has settled, and return it (PNG).

    With ``app``, first until the page has applied every message queued so far
    (:func:`sync_page`: the camera moved, a node hidden, new colours). Then until the view
    has stopped drawing (no WebGL draw for 3 animation frames in a row: viser's client
    draws a change within a short window of frames after it) and its image stays the
    same across a wait of ``frames`` animation frames (the same picture taken again, or
    no draw at all in the view meanwhile). Fails after ``timeout_s`` [s] saying how
    many pictures were taken.
    """
    if app is not None:
        sync_page(page, app)
    end = time.monotonic() + timeout_s
    shots = 0
    while True:
        left_ms = max(int((end - time.monotonic()) * 1000), 1)
        draws = page.evaluate(_VIEW_IDLE_JS, [DRAWS_GLOBAL, 3, left_ms, RAF_GLOBAL])
        first = canvas_png(page)
        wait_frames(page, frames)
        shots += 1
        if draws is not None and page.evaluate("(key) => window[key]", DRAWS_GLOBAL) == draws:
            return first  # the view drew nothing since it went still: the picture stands
        last = canvas_png(page)
        shots += 1
        if last == first:
            return last
        if time.monotonic() > end:
            raise AssertionError(
                f"the 3D view's picture kept changing for {timeout_s:g} s "
                f"({shots} pictures, {frames} frames apart)"
            )


#: The page's record of the notifications it showed (see :func:`record_toasts`).
TOASTS_GLOBAL = "__portoptTestToasts"
_RECORD_TOASTS_JS = """(key) => {
  if (window[key]) return;
  const seen = (window[key] = []);
  const records = new Map();  // a notification's element -> its record
  const text = (root, cls) => {
    const el = root.querySelector(cls);
    return el ? el.textContent : "";
  };
  const look = () => {
    for (const el of document.querySelectorAll(".mantine-Notification-root")) {
      if (!records.has(el)) { records.set(el, {}); seen.push(records.get(el)); }
      Object.assign(records.get(el), {
        title: text(el, ".mantine-Notification-title"),
        description: text(el, ".mantine-Notification-description"),
        text: el.textContent,
      });
    }
  };
  new MutationObserver(look).observe(document.body,
                                     {childList: true, subtree: true, characterData: true});
  look();
}"""


def record_toasts(page) -> None:
    """From now on, ``page`` records every notification it shows (its title, description
    and whole text, as they were while it was shown). A notification closes itself after
    a few seconds: on a loaded machine one can be shown and gone while the test waits for
    something else, and a look for it afterwards would never see it."""
    page.evaluate(_RECORD_TOASTS_JS, TOASTS_GLOBAL)


def toasts_shown(page) -> list[dict]:
    """The notifications ``page`` has shown since :func:`record_toasts`."""
    return page.evaluate("(key) => window[key] || []", TOASTS_GLOBAL)


def wait_toast(page, pattern: re.Pattern, what: str, timeout_s: float = STATE_TIMEOUT_S) -> None:
    """Wait until ``page`` has shown (since :func:`record_toasts`) a notification whose
    title, description or whole text matches ``pattern`` (``re.search``, as playwright's
    ``get_by_text`` with a pattern); fail with what it showed."""

    def shown() -> bool:
        return any(
            pattern.search(t.get(part, "") or "")
            for t in toasts_shown(page)
            for part in ("title", "description", "text")
        )

    try:
        wait_for(shown, timeout_s, what)
    except AssertionError as err:
        titles = [t.get("title") for t in toasts_shown(page)]
        raise AssertionError(f"{err}; the page showed the notifications {titles}") from None


def wait_ui_passes(app, n: int = 2, timeout_s: float = STATE_TIMEOUT_S) -> None:
    """Wait until ``app``'s UI loop has run ``n`` whole redraw passes that began after
    this call: every change of its state made before it is then drawn and queued to
    the pages (the loop redraws what changed every UI_PERIOD_S)."""
    done = threading.Event()
    count = [0]
    real = app._redraw

    def counted() -> None:
        try:
            real()
        finally:
            count[0] += 1
            if count[0] >= n:
                done.set()

    app._redraw = counted
    try:
        assert done.wait(timeout_s), f"the app's UI loop ran {count[0]} of {n} redraws"
    finally:
        if app.__dict__.get("_redraw") is counted:
            del app._redraw


def start_app(store_path, workers: int = 2, scene=None):
    """A real app on the default case (or ``scene``) on a free loopback port, in test mode
    (no environment map), with its own result store; the caller stops it."""
    from portopt_app.server import serve

    from portopt_core.case.io import default_scene

    return serve(
        scene if scene is not None else default_scene(),
        host="127.0.0.1",
        port=0,
        workers=workers,
        block=False,
        test_mode=True,
        store_path=store_path,
    )


@contextmanager
def held_search(app, after: int) -> Iterator[None]:
    """Inside the block, the next search ``app`` runs stops in its search thread once it
    has ``after`` results, and stays running there until it is cancelled (Cancel, or a
    Run search that replaces it) or the block ends. Later searches are not held.

    A real search, held at a known point: tests that must act while a search runs no
    longer race one that may end first on a loaded machine (four CI runs failed so).
    """
    release = threading.Event()
    held: list[int] = []  # the run held (the first that reached the hook)

    def hold(runner, run_id: int, done: int, cancel: threading.Event) -> None:
        if runner is not app.runner:
            return
        if not held:
            held.append(run_id)
        if run_id != held[0] or done < after:
            return
        while not (cancel.is_set() or release.is_set()):
            cancel.wait(0.05)

    testing.add_hook("search.after_result", hold)
    try:
        yield
    finally:
        release.set()
        testing.remove_hook("search.after_result", hold)


def run_then_cancel(page, app, after: int, cancel_in=None) -> int:
    """Press Run search in ``page``, hold the search (:func:`held_search`) once it has
    ``after`` results, press Cancel in ``cancel_in`` (default: the same page) once that tab
    shows the search running (Run search off, Cancel on), and wait until it has stopped.
    Returns the cancelled run's id."""
    tab = page if cancel_in is None else cancel_in
    with held_search(app, after=after):
        button(page, "Run search").click()
        wait_for(lambda: app.state.snapshot()["done"] >= after, 120, "the first results")
        # The page learns of the running search through the redraw loop (4 Hz, slow
        # software WebGL frames): wait for the button rather than racing it.
        wait_for(
            lambda: button(tab, "Cancel").is_enabled(), STATE_TIMEOUT_S, "Cancel to be enabled"
        )
        assert app.state.running, "the search must still run when Cancel is pressed"
        assert button(tab, "Run search").is_disabled(), "Run search is off while it runs"
        run_id = app.state.run_id
        button(tab, "Cancel").click()
        wait_for(
            lambda: app.state.document is not None and not app.state.running,
            STATE_TIMEOUT_S,
            "the stop",
        )
    return run_id


@contextmanager
def paced_search(app, per_result_s: float) -> Iterator[None]:
    """Inside the block, each result of ``app``'s searches reaches the page no sooner than
    ``per_result_s`` [s] after the one before (the search thread waits after it): a real
    search that lasts at least (results × per_result_s), however fast the machine, for
    tests that watch the page while results arrive. A Cancel ends the wait at once."""

    def pace(runner, run_id: int, done: int, cancel: threading.Event) -> None:
        if runner is app.runner:
            cancel.wait(per_result_s)

    with testing.hook("search.after_result", pace):
        yield


def open_ready_tab(browser, app, errors: PageErrors, clients: int, width=1024, height=700):
    """A new tab on ``app``'s page, watched by ``errors``, once its 3D view and controls
    are shown and the server counts ``clients`` connected tabs."""
    pg = open_page(browser, app.url, errors, width, height)
    pg.locator("canvas[data-engine]").wait_for(state="visible", timeout=STATE_TIMEOUT_MS)
    button(pg, "Run search").wait_for(timeout=STATE_TIMEOUT_MS)
    wait_for(
        lambda: len(app.server.get_clients()) == clients
        and set(app.server.get_clients()) <= app.ready_clients,
        STATE_TIMEOUT_S,
        "the tab's connection (and the app's set-up of it)",
    )
    return pg


def set_region_in_page(page, app, region: dict) -> None:
    """Steps typed into the page; the two ranges set on their slider handles."""
    for label, value in (
        ("z step [cm]", region["z_step_m"] * 100),
        ("α step [°]", region["alpha_step_deg"]),
    ):
        box = page.get_by_label(label, exact=True)
        box.fill(f"{value:g}")
        box.press("Tab")
    app.region.z_range.value = (region["z_min_m"] * 100, region["z_max_m"] * 100)
    app.region.a_range.value = (region["alpha_min_deg"], region["alpha_max_deg"])
    r = app.scene.region
    want = (
        region["z_min_m"],
        region["z_max_m"],
        region["z_step_m"],
        region["alpha_min_deg"],
        region["alpha_max_deg"],
        region["alpha_step_deg"],
    )
    wait_for(
        lambda: np.allclose(
            (
                app.scene.region.z_min_m,
                app.scene.region.z_max_m,
                app.scene.region.z_step_m,
                app.scene.region.alpha_min_deg,
                app.scene.region.alpha_max_deg,
                app.scene.region.alpha_step_deg,
            ),
            want,
        ),
        STATE_TIMEOUT_S,
        f"region {want}, have {r}",
    )


def zipped(entries: dict[str, bytes]) -> bytes:
    """A zip archive (deflated) of ``entries`` (name -> bytes), as a browser uploads one."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()
