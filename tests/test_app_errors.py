"""No uncaught JavaScript error and no console error through a whole session in the page.

Real headless Chromium against a real viser server: load the page, run a search whose
map redraws several times while results arrive, select the best port, play its replay,
change ``Colour by``, export the port. Every step is checked with
:class:`browser_util.PageErrors` (``pageerror`` and console messages of type
``error``). Also: the browser tab is named "portopt". At 1280×720, a size the other
browser module does not use.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    open_page,
    paced_search,
    set_region_in_page,
    start_app,
    sync_page,
    wait_canvas_settled,
    wait_for,
    wait_frames,
)

if not HAVE_CHROMIUM:
    pytest.skip(
        f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api")

from portopt_app.server import App  # noqa: E402

#: 20 ports (178 simulations with resilience, 6.5 s here), paced so that the map (redrawn
#: at most every 1.5 s) is replaced several times while it runs (paced_search).
REGION = dict(  # on top of the torso: ports whose robot clears the table and body
    z_min_m=-0.05,
    z_max_m=0.10,
    z_step_m=0.05,
    alpha_min_deg=95.0,
    alpha_max_deg=135.0,
    alpha_step_deg=10.0,
)

ERRORS = PageErrors()
#: How much of the replay plays (its time [s], at its speed) before it is paused.
PLAY_S = 3.0


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


@pytest.fixture(autouse=True)
def no_page_errors():
    yield
    ERRORS.check()


def plots_drawn(page) -> int:
    """How many plotly figures the page shows, drawn (their SVG is there)."""
    return page.locator(".js-plotly-plot .main-svg").count()


def test_a_whole_session_raises_no_page_error_and_no_console_error(app: App, browser, tmp_path):
    page = open_page(browser, f"http://127.0.0.1:{app.server.get_port()}", ERRORS, 1280, 720)
    try:
        # ---- load: the page, its two plots drawn, the 3D view's picture settled.
        page.locator("canvas[data-engine]").wait_for(state="visible", timeout=60_000)
        button(page, "Run search").wait_for(timeout=60_000)
        wait_for(lambda: plots_drawn(page) >= 2, STATE_TIMEOUT_S, "both plots drawn")
        wait_canvas_settled(page, app)
        ERRORS.check()
        assert page.title() == "portopt"

        # ---- a search: the map is replaced several times while results arrive.
        set_region_in_page(page, app, REGION)
        box = page.get_by_label("Resilience (12 neighbours)", exact=True)
        if not box.is_checked():
            box.click()
        assert len(app.markers.keys) == 20
        maps = set()  # figures the map showed while the search ran
        # 178 results (the set simulated does not depend on timing) 0.05 s apart: ≥ 8.9 s,
        # five map periods, however fast the machine.
        with paced_search(app, per_result_s=0.05):
            button(page, "Run search").click()
            wait_for(lambda: app.state.running, STATE_TIMEOUT_S, "the search to start")
            end = time.monotonic() + 300
            while time.monotonic() < end and not (app.state.document and not app.state.running):
                if app.state.running:
                    maps.add(id(app.map.figure))
                time.sleep(0.05)
        doc = app.state.document
        assert doc is not None and not doc["cancelled"]
        assert len(maps) >= 3, f"the map was redrawn only {len(maps)} times during the search"
        # The finished bar counts what the search had to do: the locations it skipped
        # (no answer depended on them, portopt_core.search.needed) are not work left.
        st = doc["stats"]
        total = st["unique_locations"] - st["skipped"]
        assert st["simulations"] + st["reused"] == total
        page.get_by_text(f"{total} / {total}").first.wait_for(timeout=STATE_TIMEOUT_MS)
        wait_canvas_settled(page, app)  # the finished search's last redraw applied and drawn
        ERRORS.check()

        # ---- select the best port: its step curves are drawn.
        button(page, "Select best").click()
        target = doc["best"] or doc["best_plain"]
        assert target is not None
        wait_for(lambda: app.replay.traj is not None, 120, "the selected port's replay")
        page.get_by_text("Per step at z").first.wait_for(timeout=STATE_TIMEOUT_MS)
        ERRORS.check()

        # ---- replay: play a few seconds (of the replay's own time, or to its end), pause.
        button(page, "Play").click()
        wait_for(lambda: app.replay.playing, STATE_TIMEOUT_S, "the replay to play")
        tr = app.replay.traj
        last = min(int(round(PLAY_S / tr["dt_s"])), len(tr["q"]) - 1)
        wait_for(lambda: app.replay._frame >= last, STATE_TIMEOUT_S, f"{PLAY_S:g} s replayed")
        wait_frames(page, 2, app)  # the page has drawn its poses
        assert app.replay._frame > 0
        button(page, "Pause").click()
        wait_for(lambda: not app.replay.playing, STATE_TIMEOUT_S, "the replay to pause")
        ERRORS.check()

        # ---- Colour by another measure: markers, colour bar and map follow.
        page.get_by_label("Colour by", exact=True).click()
        option = page.get_by_role("option").filter(has_text="mean cost").first
        label = option.inner_text().strip()
        option.click()
        wait_for(lambda: app.colour_by.value == label, STATE_TIMEOUT_S, "Colour by to change")
        page.locator(".js-plotly-plot").get_by_text(f"Map of {label}").first.wait_for(
            timeout=STATE_TIMEOUT_MS
        )
        ERRORS.check()

        # ---- export the selected port.
        exp = button(page, "Export port")
        wait_for(exp.is_enabled, STATE_TIMEOUT_S, "Export port enabled")
        with page.expect_download(timeout=STATE_TIMEOUT_MS) as dl:
            exp.click()
        path = tmp_path / "port.json"
        dl.value.save_as(path)
        got = json.loads(path.read_text())
        assert got["schema"] == "portopt.port/1"
        sync_page(page, app)  # what the export sent the page is applied, then a frame drawn
        wait_frames(page, 2)
    finally:
        page.screenshot(path=str(Path("/tmp") / "portopt_session_end.png"))
        page.context.close()
