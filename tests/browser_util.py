"""Shared pieces of the real-browser tests: Chromium's launch and a page-error watch.

Every browser test opens its tabs with :func:`open_page` and asserts
:meth:`PageErrors.check` (the ``page_errors`` fixtures do it after each test): an
uncaught exception on the page (``pageerror``), a console message of type ``error``
or a WebGL error (which Chromium logs as a console *warning*) fails the test, with
the messages in the failure text.
"""

from __future__ import annotations

import io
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


def open_page(browser, url: str, errors: PageErrors, width: int = 1024, height: int = 700):
    """A new tab (own context) on ``url`` with ``errors`` watching it; not yet waited on."""
    ctx = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    pg = ctx.new_page()
    errors.watch(pg)
    pg.set_default_timeout(30_000)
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
        wait_for(lambda: button(tab, "Cancel").is_enabled(), 15, "Cancel to be enabled")
        assert app.state.running, "the search must still run when Cancel is pressed"
        assert button(tab, "Run search").is_disabled(), "Run search is off while it runs"
        run_id = app.state.run_id
        button(tab, "Cancel").click()
        wait_for(lambda: app.state.document is not None and not app.state.running, 60, "the stop")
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
    pg.locator("canvas[data-engine]").wait_for(state="visible", timeout=60_000)
    button(pg, "Run search").wait_for(timeout=60_000)
    wait_for(lambda: len(app.server.get_clients()) == clients, 20, "the tab's connection")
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
        10,
        f"region {want}, have {r}",
    )


def zipped(entries: dict[str, bytes]) -> bytes:
    """A zip archive (deflated) of ``entries`` (name -> bytes), as a browser uploads one."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return buf.getvalue()
