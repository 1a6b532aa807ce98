"""The robot's base chosen with the port, in the page (issue 21 §3), in real headless
Chromium against a real viser server: the Search panel's base inputs make a search over
(base, port) pairs; the bases are drawn on the floor coloured by their best score; a
click on a base in the canvas moves the robot there and shows that base's map; Select
best selects the best pair (its base and its port); the export carries that base.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    open_ready_tab,
    set_region_in_page,
    start_app,
    wait_canvas_settled,
    wait_for,
)

if not HAVE_CHROMIUM:
    pytest.skip(
        f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api")

from portopt_app.search_panel import LABEL_BASE_MOVE  # noqa: E402

from portopt_core.outputs.colours import PENDING_RGB  # noqa: E402
from portopt_core.search import key  # noqa: E402

#: Three ports round the default case's optimum, (10 cm, 100°).
REGION = dict(
    z_min_m=0.1, z_max_m=0.1, z_step_m=0.05, alpha_min_deg=90.0, alpha_max_deg=100.0,
    alpha_step_deg=5.0,
)  # fmt: skip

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


def _base_xyz(app, offset) -> np.ndarray:
    return np.asarray(app.scene.robot.at_offset(*offset).base_xyz_m, dtype=float)


def test_bases_are_searched_drawn_chosen_by_a_click_and_the_best_pair_selected(app, browser):
    from portopt_app.markers import project
    from test_app_mesh import look_at

    page = open_ready_tab(browser, app, ERRORS, clients=1, width=1280, height=800)
    try:
        set_region_in_page(page, app, REGION)
        box = page.get_by_label("Resilience (12 neighbours)", exact=True)
        if box.is_checked():
            box.click()
        wait_for(lambda: not app.search_panel.resilience.value, STATE_TIMEOUT_S, "no resilience")
        move = page.get_by_label(LABEL_BASE_MOVE, exact=True).first
        move.fill("10")
        move.press("Enter")
        wait_for(lambda: app.search_panel.base_move.value == 10.0, STATE_TIMEOUT_S, "±10 cm")
        page.get_by_text("at each of 9 robot bases").first.wait_for(timeout=60_000)
        button(page, "Run search").click()
        wait_for(lambda: app.state.running, STATE_TIMEOUT_S, "the search to start")
        wait_for(
            lambda: app.state.document is not None and not app.state.running,
            600,
            "the search over 9 bases to end",
        )
        doc = app.state.document
        assert len(doc["bases"]) == 9 and len(doc["ports"]) == 27
        # The bases on the floor, coloured by their best F (some feasible: not all white).
        offsets = app.base_markers.offsets
        assert len(offsets) == 9
        np.testing.assert_allclose(
            app.base_markers.positions, [_base_xyz(app, o) for o in offsets], atol=1e-12
        )
        colours = app.base_markers.colours()
        assert any(tuple(c) != tuple(PENDING_RGB) for c in colours)
        # The finished search shows its best pair's base: the robot stands there.
        best = doc["best_plain"]
        o = best["base"]["offset"]
        best_off = (o["dx_m"], o["dy_m"], o["dyaw_deg"])
        wait_for(lambda: app.state.base == best_off, STATE_TIMEOUT_S, "the best pair's base")
        wait_for(
            lambda: np.allclose(app.robot_view.base.translation, _base_xyz(app, best_off)),
            STATE_TIMEOUT_S,
            "the robot at the best base",
        )
        # A click on another base's disc in the canvas (seen from above) moves the robot.
        with_port = {
            (b["offset"]["dx_m"], b["offset"]["dy_m"], b["offset"]["dyaw_deg"])
            for b in doc["bases"] if b["best_plain"] is not None
        }  # fmt: skip
        other = next(o for o in offsets if o != best_off and o in with_port)
        target = _base_xyz(app, other)
        look_at(app, target, target + np.array([0.0, -0.05, 1.2]))
        wait_canvas_settled(page, app)
        cam = next(iter(app.server.get_clients().values())).camera
        u, v = project(target, cam)
        canvas = page.locator("canvas[data-engine]").bounding_box()
        page.mouse.click(canvas["x"] + u * canvas["width"], canvas["y"] + v * canvas["height"])
        wait_for(lambda: app.state.base == other, STATE_TIMEOUT_S, "the clicked base in view")
        wait_for(
            lambda: np.allclose(app.robot_view.base.translation, target),
            STATE_TIMEOUT_S,
            "the robot at the clicked base",
        )
        # That base's map: every port in view is that base's.
        assert all(
            tuple(p["base"]["offset"].values()) == other for p in app.state.ports.values()
        )
        assert len(app.state.ports) == 3
        page.screenshot(path="/tmp/portopt_bases_clicked.png")
        # The report of a port at the base in view is that pair's (the app's Download
        # report renders it so in its helper: app/worker.render_report).
        import html

        from portopt_app import worker

        from portopt_core.outputs.docking import docking, docking_words

        with_result = [k for k, p in app.state.ports.items() if p.get("metrics")]
        assert with_result, "a port of the clicked base with a result"
        text = worker.render_report(doc, with_result[0], other)
        words = docking_words(docking(app.scene, target, [0.0, 0.0, 0.0]))
        assert html.escape(words) in text
        # Select best: the best pair (its base back in view, its port selected).
        button(page, "Select best").click()
        wait_for(lambda: app.state.base == best_off, STATE_TIMEOUT_S, "Select best's base")
        wait_for(
            lambda: app.selected == key(best["z_m"], best["alpha_deg"]),
            STATE_TIMEOUT_S,
            "Select best's port",
        )
        # The panel gives the port in bedside terms and the pair's base (issue 22 §2).
        wait_for(lambda: "At the bedside:" in app.port_info.content, STATE_TIMEOUT_S, "bedside")
        assert "Robot base: moved" in app.port_info.content
        # The export of the selected pair carries its base and where to dock it.
        port_doc = app.export_document()
        assert port_doc["robot"]["base_pose"]["xyz_m"] == best["base"]["xyz_m"]
        assert port_doc["robot"]["docking"]["side"] in ("patient's left", "patient's right")
        # The bases beside the robot, seen from the foot end and above (for the eye).
        look_at(app, np.array([0.05, 0.0, 0.0]), np.array([-0.55, -0.75, 0.85]))
        wait_canvas_settled(page, app)
        page.screenshot(path="/tmp/portopt_bases_best.png")
    finally:
        page.context.close()
