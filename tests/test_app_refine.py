"""The app's Refine (issue 13 §3) in real headless Chromium against a real viser server:
tick "Refine (1 cm / 1°)", run the search, read the refined optimum beside the grid's,
select it (a lattice port between the grid's markers), see its badge and numbers, and
export it: the file is what ``portopt export`` writes for that port from the same search.
"""

from __future__ import annotations

import json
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
    set_region_in_page,
    start_app,
    wait_for,
)

if not HAVE_CHROMIUM:
    pytest.skip(
        f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api")

from portopt_app.server import App  # noqa: E402

from portopt_core.search import key  # noqa: E402

#: 6 grid ports whose best, (0, 100°), refines to a lattice port between the grid's
#: (tests/test_search_refine.py::refined_off_grid, the same region).
REGION = dict(
    z_min_m=0.0,
    z_max_m=0.05,
    z_step_m=0.05,
    alpha_min_deg=100.0,
    alpha_max_deg=110.0,
    alpha_step_deg=5.0,
)

ERRORS = PageErrors()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


@pytest.fixture(autouse=True)
def no_page_errors():
    yield
    ERRORS.check()


def test_the_refined_optimum_is_shown_selected_and_exported(app: App, browser, tmp_path):
    page = open_page(browser, f"http://127.0.0.1:{app.server.get_port()}", ERRORS)
    try:
        page.locator("canvas[data-engine]").wait_for(state="visible", timeout=60_000)
        button(page, "Run search").wait_for(timeout=60_000)
        select = button(page, "Select refined optimum")
        assert select.is_disabled()  # nothing refined yet
        set_region_in_page(page, app, REGION)
        for label in ("Resilience (12 neighbours)", "Refine (1 cm / 1°)"):
            box = page.get_by_label(label, exact=True)
            if not box.is_checked():
                box.click()
        wait_for(lambda: app.search_panel.refine.value, STATE_TIMEOUT_S, "Refine ticked")
        button(page, "Run search").click()
        wait_for(lambda: app.state.running, STATE_TIMEOUT_S, "the search to start")
        wait_for(
            lambda: app.state.document is not None and not app.state.running,
            300,
            "the refined search to end",
        )
        doc = app.state.document
        r = doc["best_refined"]
        assert r is not None and not doc["cancelled"]
        k = key(r["z_m"], r["alpha_deg"])
        grid = {key(p["z_m"], p["alpha_deg"]) for p in doc["ports"]}
        assert k not in grid, "expected the refined optimum between the grid's ports"
        # Beside the grid's, in the status: where it is and how to use it.
        page.get_by_text("Refined optimum").first.wait_for(timeout=STATE_TIMEOUT_MS)
        page.get_by_text("Select refined optimum to see").first.wait_for(timeout=STATE_TIMEOUT_MS)

        wait_for(select.is_enabled, STATE_TIMEOUT_S, "Select refined optimum enabled")
        select.click()
        wait_for(lambda: app.selected == k, STATE_TIMEOUT_S, "the refined optimum selected")
        badge = page.get_by_text("✦ refined optimum").first
        badge.wait_for(timeout=STATE_TIMEOUT_MS)
        badge.scroll_into_view_if_needed()
        page.screenshot(path=str(Path("/tmp") / "portopt_refine_selected.png"))
        panel = app.port_info.content
        assert (
            f"data-z-m='{r['z_m']:.9g}'" in panel
            and f"data-alpha-deg='{r['alpha_deg']:.9g}'" in panel
        )
        assert "not simulated yet" not in panel and "F*" in panel  # the search's numbers
        # Its selection ring is round its place on the skin, not a grid marker's.
        ring = app.markers._rings["selected"]
        assert ring.visible
        wait_for(lambda: app.replay.traj is not None, 120, "the refined optimum's replay")
        page.get_by_text("Per step at z").first.wait_for(timeout=STATE_TIMEOUT_MS)

        exp = button(page, "Export port")
        wait_for(exp.is_enabled, STATE_TIMEOUT_S, "Export port enabled")
        with page.expect_download(timeout=STATE_TIMEOUT_MS) as dl:
            exp.click()
        got_path = tmp_path / "page_port.json"
        dl.value.save_as(got_path)
        got = json.loads(got_path.read_text())
        assert (got["z_m"], got["alpha_deg"]) == (r["z_m"], r["alpha_deg"])
        assert got["resilient"] is True
        assert got["metrics"]["F_star"] == r["resilience"]["F_star"]

        # What the command line writes for that port from the same search (but `created`).
        run = tmp_path / "search.json"
        run.write_text(json.dumps(doc))
        out = tmp_path / "cli_port.json"
        from portopt_core.cli import main as cli_main

        rc = cli_main(
            ["export", "--run", str(run), "--z", repr(r["z_m"]), "--alpha",
             repr(r["alpha_deg"]), "--out", str(out)]
        )  # fmt: skip
        assert rc == 0
        cli = json.loads(out.read_text())
        assert got.pop("created") and cli.pop("created")
        assert got == cli
    finally:
        page.screenshot(path=str(Path("/tmp") / "portopt_refine.png"))
        page.context.close()
