"""Shared pieces of the real-browser tests: Chromium's launch and a page-error watch.

Every browser test opens its tabs with :func:`open_page` and asserts
:meth:`PageErrors.check` (the ``page_errors`` fixtures do it after each test): an
uncaught exception on the page (``pageerror``), a console message of type ``error``
or a WebGL error (which Chromium logs as a console *warning*) fails the test, with
the messages in the failure text.
"""

from __future__ import annotations

import os
import re
import threading
import time
from dataclasses import dataclass, field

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
