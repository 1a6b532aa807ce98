"""What the page costs when nothing changes, and that a change is still drawn.

viser 1.1.1's client redraws the whole scene once a second even when nothing changes;
with software WebGL a frame of this scene costs ~0.3–0.8 s of CPU, so app/page.py's
``skip_idle_frames`` lets only frames that follow a change draw (docs/performance.md,
"The page's cost"). These tests check, on a real app in headless Chromium: an idle page
gets no message from the server and draws no frame (the heartbeat's frames are skipped);
a change sent to an idle page is drawn, whenever in the heartbeat's cycle it comes; and
during a search the ports' 3D state reaches the page as one batch at most every
PORTS_PERIOD_S, with the final colours at once. ~1.5 min on two cores.
"""

from __future__ import annotations

import threading
import time
from io import BytesIO

import numpy as np
import pytest
from browser_util import (
    HAVE_CHROMIUM,
    STATE_TIMEOUT_S,
    PageErrors,
    open_ready_tab,
    start_app,
    wait_canvas_settled,
    wait_for,
    wait_frames,
    wait_ui_passes,
)
from portopt_app.page import FRAMES_GLOBAL, SAFETY_FRAME_MS
from portopt_app.server import PORTS_PERIOD_S
from viser.infra import _infra

pytestmark = pytest.mark.skipif(not HAVE_CHROMIUM, reason="needs /usr/bin/chromium")

ERRORS = PageErrors()
#: A small region without resilience: a search of a few seconds.
REGION = dict(
    z_min_m=-0.05,
    z_max_m=0.05,
    z_step_m=0.05,
    alpha_min_deg=95.0,
    alpha_max_deg=135.0,
    alpha_step_deg=5.0,
)


class Sent:
    """Every message the app's server queues (to any tab), with the time and whether it
    was queued inside ``server.atomic()``."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.log: list[tuple[float, str, object, bool]] = []

    def record(self, handler, message) -> None:
        atomic = handler.get_message_buffer().atomic_counter > 0
        with self.lock:
            self.log.append((time.monotonic(), type(message).__name__, message, atomic))

    def since(self, t: float) -> list[tuple[float, str, object, bool]]:
        with self.lock:
            return [m for m in self.log if m[0] >= t]


@pytest.fixture(scope="module")
def sent():
    s = Sent()
    real = _infra.WebsockMessageHandler.queue_message

    def queue_message(self, message):
        s.record(self, message)
        return real(self, message)

    _infra.WebsockMessageHandler.queue_message = queue_message
    yield s
    _infra.WebsockMessageHandler.queue_message = real


@pytest.fixture(scope="module")
def app(tmp_path_factory, sent):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app, browser):
    pg = open_ready_tab(browser, app, ERRORS, clients=1)
    yield pg
    pg.context.close()


@pytest.fixture(autouse=True)
def no_page_errors():
    yield
    ERRORS.check()


def frames(page) -> dict[str, int]:
    return page.evaluate(f"() => ({{...window[{FRAMES_GLOBAL!r}]}})")


def wait_quiet(page, sent: Sent, quiet_s: float = 3.0, timeout: float = 90.0) -> None:
    """Wait until the server has sent nothing and the page drawn nothing for quiet_s."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        t0, f0 = time.monotonic(), frames(page)["drawn"]
        page.wait_for_timeout(quiet_s * 1000)
        if not sent.since(t0) and frames(page)["drawn"] == f0:
            return
    raise AssertionError(f"the page did not become idle within {timeout:g} s")


def canvas(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas[data-engine]").screenshot()
    return np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(int)


def test_an_idle_page_gets_no_message_and_draws_no_frame(app, page, sent):
    # The region's reach check (in the helper process) answers once, seconds after the
    # start on a loaded machine: the page is idle only after it has been drawn.
    wait_for(lambda: "candidate ports reachable" in app.case.reach.content, 120, "reach")
    wait_quiet(page, sent)
    t0, before = time.monotonic(), frames(page)
    page.wait_for_timeout(6000)  # playwright's wait: the page's events keep flowing
    after = frames(page)
    assert sent.since(t0) == [], [m[1] for m in sent.since(t0)][:10]
    assert after["drawn"] == before["drawn"], (before, after)
    # viser's heartbeat still runs its frames (about one a second): none of them drew.
    assert after["skipped"] - before["skipped"] >= 4, (before, after)
    assert after["suppressed"] > before["suppressed"]
    assert SAFETY_FRAME_MS > 6000  # (the slow safety frame cannot have come in the window)


def test_a_change_sent_to_an_idle_page_is_drawn(app, page, sent):
    n = len(app.markers.keys)
    rng = np.random.default_rng(7)
    print("seed 7")
    for i, rgb in enumerate([(255, 0, 0), (0, 200, 0), (0, 0, 255), (255, 0, 255)]):
        wait_quiet(page, sent, quiet_s=2.0)
        # Anywhere in the heartbeat's 1 s cycle, also while its frame is pending.
        page.wait_for_timeout(int(rng.uniform(0, 1000)))
        img0, drawn0 = canvas(page), frames(page)["drawn"]
        app.markers.set_colours(np.tile(np.array(rgb, np.uint8), (n, 1)), np.ones(n))
        wait_for(lambda d=drawn0: frames(page)["drawn"] > d, STATE_TIMEOUT_S, f"change {i} drawn")
        wait_canvas_settled(page)  # the frame drawn reaches the screen (and any after it)
        changed = np.abs(canvas(page) - img0).sum(axis=2) > 60
        assert changed.sum() > 50, f"change {i}: {changed.sum()} pixels changed"
    app._touch()  # back to the real colours
    wait_quiet(page, sent, quiet_s=2.0)


def test_a_search_sends_the_ports_as_one_batch_at_most_every_period(app, page, sent):
    assert app.region.set_region(*REGION.values())
    app.search_panel.resilience.value = False
    wait_quiet(page, sent, quiet_s=2.0)
    t0 = time.monotonic()
    app.run_search(resilience=False)
    wait_for(lambda: app.state.document is not None and not app.state.running, 180, "search")
    wait_for(lambda: app._ports_view is None, STATE_TIMEOUT_S, "the last ports drawn")
    # Anything the UI loop still had to send after the search is queued (and logged),
    # and the page has had it.
    wait_ui_passes(app, 2)
    wait_frames(page, 2, app)
    log = sent.since(t0)
    colours = [
        m
        for m in log
        if m[1] == "SceneNodeUpdateMessage" and "batched_colors" in getattr(m[2], "updates", {})
    ]
    assert colours, "no colour update reached the page"
    # Colours, sizes and rings in one batch (queued inside server.atomic()).
    assert all(m[3] for m in colours)
    ports = [m for m in log if str(getattr(m[2], "name", "")).startswith("/ports/")]
    assert all(m[3] for m in ports), [m[1] for m in ports if not m[3]]
    # While the search ran: at most one colour update per PORTS_PERIOD_S.
    t_end = max(m[0] for m in colours)
    running = [m[0] for m in colours if m[0] < t_end]
    gaps = np.diff(running) if len(running) > 1 else np.array([PORTS_PERIOD_S])
    assert gaps.min() >= PORTS_PERIOD_S - 0.3, gaps
    # The last colours are the finished search's: every port scored, none pending.
    from portopt_core.outputs.colours import BY_LABEL, port_colours

    measure = BY_LABEL[app.colour_by.value]
    keys = app.markers.keys
    unreach = [app.unreachable(k) for k in keys]
    want, _ = port_colours([app.state.port(k) for k in keys], measure, unreach)
    assert np.array_equal(app.markers.colours, want)
