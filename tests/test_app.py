"""The browser app, driven in real headless Chromium against a real viser server.

One server and one page serve the whole module (loading the page costs ~10 s in
software WebGL); the tests run in file order and each sets up what it needs. The
searches use tiny regions (2–9 ports) so that the module takes about two minutes.
Needs Debian's Chromium at /usr/bin/chromium (``apt-get install chromium``); the
tests are skipped, saying so, when it is missing.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

#: A 2-port region with a full feasible neighbourhood on the default case (26 simulations;
#: on top of the torso, where the whole robot clears the table and body: issue 11).
SMALL = dict(
    z_min_m=0.0,
    z_max_m=0.0,
    z_step_m=0.05,
    alpha_min_deg=100.0,
    alpha_max_deg=105.0,
    alpha_step_deg=5.0,
)
#: A 63-port region for the cancel test (~600 simulations with resilience: it does not
#: finish before the cancel, even under CI load; a 15-port region took about 10 s, and
#: the same race in test_app_session failed a CI run).
MEDIUM = dict(
    z_min_m=-0.10,
    z_max_m=0.0,
    z_step_m=0.05,
    alpha_min_deg=110.0,
    alpha_max_deg=190.0,
    alpha_step_deg=4.0,
)

#: A 21-port region for the two-tab test: on top of the torso, where 13 ports have a full
#: F*, so the search needs ~200 simulations even with its shortcut (issue 13: the
#: neighbours of infeasible ports are skipped) and tab A's search still runs when tab B
#: presses Run search.
TWO_TABS = dict(
    z_min_m=-0.05,
    z_max_m=0.05,
    z_step_m=0.05,
    alpha_min_deg=95.0,
    alpha_max_deg=125.0,
    alpha_step_deg=5.0,
)

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    launch,
    open_ready_tab,
    paced_search,
    run_then_cancel,
    set_region_in_page,
    sync_page,
    wait_canvas_settled,
    wait_for,
    wait_ui_passes,
)

if not HAVE_CHROMIUM:
    pytest.skip(
        f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api")

from portopt_app.server import App, serve  # noqa: E402

from portopt_core.case.io import default_scene  # noqa: E402
from portopt_core.case.scene import scene_from_dict  # noqa: E402
from portopt_core.outputs.export import find_port, port_document, search_summary  # noqa: E402
from portopt_core.search import key  # noqa: E402


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    """The module's result store (a fresh file: never the user's own store)."""
    return tmp_path_factory.mktemp("store") / "runs.db"


@pytest.fixture(scope="module")
def app(store_path):
    a = serve(
        default_scene(),
        host="127.0.0.1",
        port=0,
        workers=2,
        block=False,
        test_mode=True,
        store_path=store_path,
    )
    yield a
    t0 = time.monotonic()
    a.stop()
    assert time.monotonic() - t0 < 40, "clean shutdown took too long"


#: Page errors and console errors of every tab this module opens (checked after each test).
ERRORS = PageErrors()


def open_tab(browser, app: App, clients: int):
    """A new browser tab (own context) on ``app``'s page, loaded; ``clients`` then connected."""
    return open_ready_tab(browser, app, ERRORS, clients)


@pytest.fixture(scope="module")
def page(app: App):
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        yield open_tab(browser, app, clients=1)
        browser.close()


def client_of(app: App):
    return next(iter(app.server.get_clients().values()))


def progress_now(page) -> float:
    return float(page.locator("[role=progressbar]").first.get_attribute("aria-valuenow"))


def selected_in_panel(page) -> tuple[float, float] | None:
    """(z [m], α [deg]) that the Selected port panel shows, or None."""
    loc = page.locator(".portopt-selected [data-z-m]")
    if loc.count() == 0:
        return None
    z = float(loc.first.get_attribute("data-z-m"))
    a = float(
        page.locator(".portopt-selected [data-alpha-deg]").first.get_attribute("data-alpha-deg")
    )
    return z, a


def set_resilience(page, on: bool) -> None:
    box = page.get_by_label("Resilience (12 neighbours)", exact=True)
    if box.is_checked() != on:
        box.click()
    assert box.is_checked() == on


@pytest.fixture(scope="module")
def small_search(app: App, page):
    """The SMALL region searched with resilience from the page; returns the search document."""
    set_region_in_page(page, app, SMALL)
    set_resilience(page, True)
    n_ports = len(app.scene.region.ports())
    assert len(app.markers.keys) == n_ports == 2
    # Paced (each result reaches the page >= 0.25 s after the one before): the sampler
    # below must see the search while it runs, and a fast or loaded machine once ended
    # the whole search between two of its looks (a fresh-clone CI run: no partial state).
    from portopt_core.outputs.colours import PENDING_RGB

    seen_partial = []  # (done, coloured markers) seen while the search was still running

    def done() -> bool:
        snap = app.state.snapshot()
        if 0 < snap["done"] < snap["total"] and app.markers.handle is not None:
            colours = app.markers.colours
            seen_partial.append((snap["done"], int(np.sum(np.any(colours != PENDING_RGB, axis=1)))))
        return app.state.document is not None and not app.state.running

    with paced_search(app, 0.25):
        button(page, "Run search").click()
        wait_for(
            lambda: app.state.running or app.state.document is not None,
            STATE_TIMEOUT_S,
            "the search start",
        )
        wait_for(done, 120, "the search to finish")
    doc = app.state.document
    assert not doc["cancelled"]
    return {"doc": doc, "partial": seen_partial}


@pytest.fixture(autouse=True)
def no_page_errors():
    """Every test fails on an uncaught page error or a console error, during it."""
    yield
    ERRORS.check()


# ------------------------------------------------------------------------- tests
def test_page_loads_renders_the_case_and_shows_the_controls(app: App, page):
    canvas = page.locator("canvas[data-engine]")
    box = canvas.bounding_box()
    assert box["width"] > 300 and box["height"] > 300
    for name in ("Run search", "Cancel", "Select best", "Export port"):
        assert button(page, name).count() == 1, name
    assert button(page, "Run search").is_enabled()
    assert button(page, "Cancel").is_disabled()
    assert page.get_by_label("Colour by", exact=True).count() == 1
    assert page.get_by_text("Selected port", exact=True).count() >= 1
    # The canvas really draws the case: many distinct colours, not a blank clear colour.
    from io import BytesIO

    from PIL import Image

    img = np.asarray(Image.open(BytesIO(canvas.screenshot())).convert("RGB"))
    colours = len(np.unique(img.reshape(-1, 3) // 8, axis=0))
    assert colours > 50, f"canvas looks blank ({colours} colour bins)"
    # The initial region's candidate ports are markers already (175 on the default case).
    assert len(app.markers.keys) == default_scene().region.size


def test_search_colours_ports_as_they_arrive_and_select_best(app: App, page, small_search):
    doc = small_search["doc"]
    total = app.state.total
    assert total == doc["stats"]["unique_locations"] > 2
    # Ports were coloured while the search still ran (results arrive live, not at the end).
    assert any(n > 0 for _, n in small_search["partial"]), small_search["partial"][-5:]
    # The progress bar reached the total; the page says so in numbers.
    wait_for(
        lambda: progress_now(page) == pytest.approx(100.0), STATE_TIMEOUT_S, "a full progress bar"
    )
    page.get_by_text(f"{total} / {total}").first.wait_for(timeout=STATE_TIMEOUT_MS)
    # Every grid port got a colour that is not the pending white.
    from portopt_core.outputs.colours import PENDING_RGB

    wait_for(
        lambda: (
            app.markers.handle is not None
            and not np.any(
                np.all(app.markers.colours == PENDING_RGB, axis=1)
            )
        ),
        STATE_TIMEOUT_S,
        "every marker coloured",
    )
    # Select best selects the search's resilient optimum (its plain one if none is resilient).
    button(page, "Select best").click()
    target = doc["best"] or doc["best_plain"]
    assert target is not None, "the test region must have a feasible port"
    want = (target["z_m"], target["alpha_deg"])
    wait_for(
        lambda: selected_in_panel(page) is not None and np.allclose(selected_in_panel(page), want),
        STATE_TIMEOUT_S,
        f"Selected port {want}",
    )
    assert app.selected == key(*want)
    panel = page.locator(".portopt-selected").inner_text()
    assert ("resilient optimum" in panel) == (doc["best"] is not None)
    assert "F*" in panel and "Δ1…Δ6" in panel and "feasible" in panel


def test_export_port_downloads_what_portopt_export_writes(
    app: App, page, small_search, tmp_path: Path
):
    doc = small_search["doc"]
    target = doc["best"] or doc["best_plain"]
    if app.selected != key(target["z_m"], target["alpha_deg"]):
        button(page, "Select best").click()
    exp = button(page, "Export port")
    wait_for(exp.is_enabled, STATE_TIMEOUT_S, "Export port enabled")
    with page.expect_download(timeout=STATE_TIMEOUT_MS) as dl:
        exp.click()
    got_path = tmp_path / "page_port.json"
    dl.value.save_as(got_path)
    got = json.loads(got_path.read_text())
    port, is_best = find_port(doc, target["z_m"], target["alpha_deg"])
    want = port_document(port, scene_from_dict(doc["scene"]), is_best, search=search_summary(doc))
    assert got["schema"] == "portopt.port/1"
    # The file says whether its search was complete (issue 9.6.4): this one was.
    assert got["search"] == {
        "complete": True,
        "cancelled": False,
        "ports_scored": 2,
        "ports_total": 2,
    }
    assert got.pop("created") and want.pop("created")
    assert got == json.loads(json.dumps(want))
    assert got["resilient"] == (doc["best"] is not None)
    # And byte for byte (but `created`) what the command line writes from the same search.
    run = tmp_path / "search.json"
    run.write_text(json.dumps(doc))
    out = tmp_path / "cli_port.json"
    from portopt_core.cli import main as cli_main

    rc = cli_main(
        [
            "export",
            "--run",
            str(run),
            "--z",
            repr(target["z_m"]),
            "--alpha",
            repr(target["alpha_deg"]),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    cli = json.loads(out.read_text())
    cli.pop("created")
    assert got == cli


def test_export_to_slicer_downloads_what_portopt_export_format_slicer_writes(
    app: App, page, small_search, tmp_path: Path
):
    """The export format dropdown: 3D Slicer markups, the command line's own document."""
    from portopt_app.server import EXPORT_FORMATS

    doc = small_search["doc"]
    target = doc["best"] or doc["best_plain"]
    if app.selected != key(target["z_m"], target["alpha_deg"]):
        button(page, "Select best").click()
    fmt = page.get_by_label("Export format", exact=True)
    fmt.click()
    page.get_by_role("option", name=EXPORT_FORMATS[1]).click()
    wait_for(
        lambda: app.export_format.value == EXPORT_FORMATS[1], STATE_TIMEOUT_S, "the Slicer format"
    )
    exp = button(page, "Export port")
    wait_for(exp.is_enabled, STATE_TIMEOUT_S, "Export port enabled")
    try:
        with page.expect_download(timeout=STATE_TIMEOUT_MS) as dl:
            exp.click()
        assert dl.value.suggested_filename.endswith(".mrk.json")
        got_path = tmp_path / "page_port.mrk.json"
        dl.value.save_as(got_path)
    finally:  # the later tests export portopt.port/1
        fmt.click()
        page.get_by_role("option", name=EXPORT_FORMATS[0]).click()
        wait_for(
            lambda: app.export_format.value == EXPORT_FORMATS[0], STATE_TIMEOUT_S, "the JSON format"
        )
    got = got_path.read_bytes()
    assert json.loads(got)["markups"][0]["coordinateSystem"] == "LPS"
    run = tmp_path / "search.json"
    run.write_text(json.dumps(doc))
    out = tmp_path / "cli_port.mrk.json"
    from portopt_core.cli import main as cli_main

    z, a = repr(target["z_m"]), repr(target["alpha_deg"])
    args = ["export", "--run", str(run), "--z", z, "--alpha", a, "--format", "slicer"]
    assert cli_main([*args, "--out", str(out)]) == 0
    assert json.loads(got) == json.loads(out.read_text())


def test_a_stored_case_reopens_in_a_new_app_coloured_with_no_new_simulation(
    app: App, page, small_search, store_path: Path
):
    """A second server on the same store (as after a restart): Open case in its page shows
    the small search's ports, coloured, from the store alone."""
    from portopt_core.outputs.colours import PENDING_RGB

    doc = small_search["doc"]
    searched = scene_from_dict(doc["scene"])
    other = serve(
        default_scene(),
        host="127.0.0.1",
        port=0,
        workers=1,
        block=False,
        test_mode=True,
        store_path=store_path,
    )
    tab = None
    try:
        assert other.scene.region != searched.region and other.state.document is None
        tab = open_tab(page.context.browser, other, clients=1)
        tab.get_by_text("Stored cases", exact=True).click()  # the folder starts collapsed
        tab.get_by_text(str(store_path)).first.wait_for(timeout=STATE_TIMEOUT_MS)
        wait_for(
            lambda: other.stored.selected_key() is not None, STATE_TIMEOUT_S, "the stored-case list"
        )
        label = other.stored.dropdown.value
        assert label.startswith("default · ") and "2-port region" in label, label
        tab.get_by_label("Stored case", exact=True).click()
        tab.get_by_role("option", name=label, exact=True).click()
        button(tab, "Open case").click()
        wait_for(
            lambda: other.state.document is not None and not other.state.running,
            STATE_TIMEOUT_S,
            "the reopened case",
        )
        after = other.state.document
        assert after["stats"]["simulations"] == 0
        assert after["stats"]["reused"] == after["stats"]["unique_locations"]
        assert after["stats"]["unique_locations"] == doc["stats"]["unique_locations"] == 26
        assert after["ports"] == doc["ports"] and after["best"] == doc["best"]
        assert other.scene == searched  # the region came back with the case
        assert len(other.markers.keys) == 2
        wait_for(
            lambda: (
                other.markers.handle is not None
                and not np.any(
                    np.all(other.markers.colours == PENDING_RGB, axis=1)
                )
            ),
            STATE_TIMEOUT_S,
            "every reopened port coloured",
        )
        tab.get_by_text("26 stored simulations shown, 0 new.").first.wait_for(timeout=60_000)
        wait_for(
            lambda: progress_now(tab) == pytest.approx(100.0),
            STATE_TIMEOUT_S,
            "a full progress bar",
        )
        # The reopened search is a real one: Select best picks its optimum in the page.
        button(tab, "Select best").click()
        target = doc["best"] or doc["best_plain"]
        want = (target["z_m"], target["alpha_deg"])
        wait_for(
            lambda: (
                selected_in_panel(tab) is not None and np.allclose(selected_in_panel(tab), want)
            ),
            STATE_TIMEOUT_S,
            f"Selected port {want}",
        )
    finally:
        if tab is not None:
            tab.context.close()
        other.stop()


def test_clicking_a_port_marker_in_the_canvas_selects_it(app: App, page):
    keys = app.markers.keys
    target = next(k for k in keys if k != app.selected)
    p = app.markers.world_point(target)
    n = app.scene.torso.normal(target[1])
    client = client_of(app)
    view = n + np.array([0.0, -0.6, 0.3])
    eye = p + 0.3 * view / np.linalg.norm(view)
    client.camera.up_direction = (0.0, 0.0, 1.0)
    client.camera.position = tuple(eye)
    client.camera.look_at = tuple(p)
    wait_for(
        lambda: (
            np.allclose(client.camera.position, eye, atol=2e-3)
            and np.allclose(client.camera.look_at, p, atol=2e-3)
        ),
        STATE_TIMEOUT_S,
        "the client camera",
    )
    wait_canvas_settled(page, app)  # the page has the camera and has drawn its view
    import viser.transforms as tf

    cam = client.camera
    R = tf.SO3(np.asarray(cam.wxyz)).as_matrix()
    pc = R.T @ (p - np.asarray(cam.position))
    f = 0.5 / math.tan(cam.fov / 2)
    u = 0.5 + f * pc[0] / pc[2] / cam.aspect
    v = 0.5 + f * pc[1] / pc[2]
    box = page.locator("canvas[data-engine]").bounding_box()
    assert 0.1 < u < 0.9 and 0.1 < v < 0.9, (u, v)
    page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
    try:
        wait_for(
            lambda: app.selected == target, STATE_TIMEOUT_S, f"selection of {target} by a click"
        )
    except AssertionError:
        page.screenshot(path=str(Path(os.environ.get("TMPDIR", "/tmp")) / "click_fail.png"))
        raise
    wait_for(
        lambda: (
            selected_in_panel(page) is not None and np.allclose(selected_in_panel(page), target)
        ),
        STATE_TIMEOUT_S,
        "the panel to show it",
    )


def test_cancel_stops_the_search_and_a_second_run_replaces_it(app: App, page):
    set_region_in_page(page, app, MEDIUM)
    set_resilience(page, True)
    first_grid = {key(z, a) for z, a in app.scene.region.ports()}
    run_then_cancel(page, app, after=2)
    assert app.state.document["cancelled"] is True
    snap = app.state.snapshot()
    assert snap["done"] < snap["total"], "cancelled before the end"
    # The buttons reset in the page.
    wait_for(
        lambda: button(page, "Run search").is_enabled() and button(page, "Cancel").is_disabled(),
        STATE_TIMEOUT_S,
        "buttons reset",
    )
    # No more results arrive after the cancel: until the search thread has ended (results
    # are taken only in it), then the UI loop's redraws after it, as applied in the page.
    done, version, bar = snap["done"], snap["version"], progress_now(page)
    wait_for(lambda: not app.runner.running, STATE_TIMEOUT_S, "the search thread to end")
    wait_ui_passes(app, 2)
    sync_page(page, app)
    assert app.state.snapshot()["done"] == done
    assert app.state.snapshot()["version"] == version
    assert progress_now(page) == pytest.approx(bar)
    assert not app.runner.running, "the search thread ended"
    # A second run (quick look: resilience off) on another region replaces the first.
    set_region_in_page(page, app, SMALL)
    set_resilience(page, False)
    button(page, "Run search").click()
    wait_for(
        lambda: (
            app.state.document is not None and not app.state.running and not app.state.resilience
        ),
        90,
        "the second search",
    )
    doc = app.state.document
    assert not doc["cancelled"] and doc["resilience_enabled"] is False
    second_grid = {key(z, a) for z, a in app.scene.region.ports()}
    assert {key(p["z_m"], p["alpha_deg"]) for p in doc["ports"]} == second_grid
    assert set(app.state.ports) == second_grid
    assert not (set(app.state.ports) & (first_grid - second_grid))
    assert app.state.total == len(second_grid) == 2
    wait_for(
        lambda: progress_now(page) == pytest.approx(100.0), STATE_TIMEOUT_S, "a full progress bar"
    )
    page.get_by_text("2 / 2").first.wait_for(timeout=STATE_TIMEOUT_MS)
    # Without resilience the page colours by F and F* has no value.
    assert "F fitness" in page.get_by_label("Colour by", exact=True).input_value()


def test_two_tabs_share_one_session_and_tab_b_cancels_tab_as_search_and_runs_its_own(
    app: App, page
):
    """While tab A's resilient search runs, tab B sees it (Run search off, Cancel on),
    cancels it and runs a quick look: one clean search remains, both tabs show it, and a
    selection in one shows in the other. (Run search is off in every tab while a search
    runs; a Run that reaches the server before its tab knows replaces the running search
    cleanly: tests/test_app_logic.py.)"""
    tab_b = open_tab(page.context.browser, app, clients=2)
    try:
        set_region_in_page(page, app, TWO_TABS)
        set_resilience(page, True)
        grid = {key(z, a) for z, a in app.scene.region.ports()}
        assert len(grid) == 21
        # Tab B shows the region tab A typed (one shared set of controls).
        wait_for(
            lambda: tab_b.get_by_label("α step [°]", exact=True).input_value() == "5",
            STATE_TIMEOUT_S,
            "tab B's α step",
        )
        # Tab A runs; tab B sees it running and cancels it.
        a_run = run_then_cancel(page, app, after=2, cancel_in=tab_b)
        assert app.state.document["cancelled"]
        set_resilience(tab_b, False)
        wait_for(
            lambda: button(tab_b, "Run search").is_enabled(), STATE_TIMEOUT_S, "tab B's Run search"
        )
        button(tab_b, "Run search").click()
        wait_for(
            lambda: (
                app.state.run_id > a_run
                and app.state.document is not None
                and not app.state.running
            ),
            90,
            "tab B's search",
        )
        st = app.state
        doc = st.document
        assert st.run_id == a_run + 1 and not st.resilience and not doc["cancelled"]
        assert set(st.summaries) == grid  # none of tab A's neighbour results
        assert set(st.ports) == grid == {key(p["z_m"], p["alpha_deg"]) for p in doc["ports"]}
        assert st.done == st.total == doc["stats"]["unique_locations"] == 21
        for tab in (page, tab_b):  # both tabs show the same finished search
            wait_for(
                lambda tab=tab: progress_now(tab) == pytest.approx(100.0),
                STATE_TIMEOUT_S,
                "full bar",
            )
            tab.get_by_text("21 / 21").first.wait_for(timeout=STATE_TIMEOUT_MS)
            wait_for(
                lambda tab=tab: (
                    button(tab, "Run search").is_enabled() and button(tab, "Cancel").is_disabled()
                ),
                STATE_TIMEOUT_S,
                "buttons reset",
            )
        # Select best in tab B selects the port in the session: tab A's panel shows it.
        target = doc["best"] or doc["best_plain"]
        assert target is not None
        want = (target["z_m"], target["alpha_deg"])
        button(tab_b, "Select best").click()
        for tab in (tab_b, page):
            wait_for(
                lambda tab=tab: (
                    selected_in_panel(tab) is not None and np.allclose(selected_in_panel(tab), want)
                ),
                STATE_TIMEOUT_S,
                f"Selected port {want}",
            )
    finally:
        tab_b.context.close()
    # Tab A keeps working after tab B left.
    wait_for(lambda: len(app.server.get_clients()) == 1, STATE_TIMEOUT_S, "tab B's disconnection")
    assert button(page, "Run search").is_enabled()
    assert np.allclose(selected_in_panel(page), want)


def test_a_case_file_is_loaded_in_the_page_and_a_bad_one_is_explained(app: App, page, tmp_path):
    doc = default_scene().to_dict()
    doc["name"] = "uploaded case"
    doc["organs"][0]["center_m"] = [0.51, 0.0, 0.06]
    good = tmp_path / "good.json"
    good.write_text(json.dumps(doc))
    doc["torso"]["radius_m"] = -0.1
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    page.get_by_text("Case", exact=True).click()
    upload = button(page, "Load scene JSON")
    with page.expect_file_chooser() as chooser:
        upload.click()
    chooser.value.set_files(str(bad))
    page.get_by_text("torso.radius_m must be > 0, got -0.1").first.wait_for(timeout=60_000)
    assert app.scene.name == "default"
    with page.expect_file_chooser() as chooser:
        upload.click()
    chooser.value.set_files(str(good))
    wait_for(lambda: app.scene.name == "uploaded case", STATE_TIMEOUT_S, "the uploaded case")
    assert app.scene.organs[0].center_m.tolist() == [0.51, 0.0, 0.06]
    assert app.state.document is None  # the old case's results are gone
    page.get_by_text("Case loaded from good.json").first.wait_for(timeout=STATE_TIMEOUT_MS)
    wait_for(lambda: "reachable" in app.case.reach.content, 60, "the reach re-check")
