"""A surgeon's session in real headless Chromium (issue 9.6): type the region exactly,
search, edit the case and keep the region, refuse a bad step, cancel, and reopen.

Each step is done in the page (typing, clicking) and asserted on what the page shows;
the server's state is only read to know when to look. One server, one tab, tiny
regions (2 and 93 ports): the module takes about two minutes here. Every step fails on
an uncaught page error or a console error (``tests/browser_util.py``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    launch,
    open_ready_tab,
    record_toasts,
    run_then_cancel,
    start_app,
    wait_for,
    wait_toast,
)

if not HAVE_CHROMIUM:
    pytest.skip(
        f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)",
        allow_module_level=True,
    )
sync_api = pytest.importorskip("playwright.sync_api")

from portopt_app.server import App  # noqa: E402

SHOTS = Path("/tmp")
ERRORS = PageErrors()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app: App):
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        yield open_ready_tab(browser, app, ERRORS, 1, 1280, 900)
        browser.close()


@pytest.fixture(autouse=True)
def no_page_errors():
    yield
    ERRORS.check()


def shows(page, text: str, timeout: float = STATE_TIMEOUT_S) -> None:
    """Wait until the page shows ``text`` (visible somewhere)."""
    page.get_by_text(text).first.wait_for(state="visible", timeout=timeout * 1000)


def vector_inputs(page, handle):
    """The number boxes of a viser vector input (the first carries the handle's id)."""
    uuid = handle._impl.uuid
    n = len(handle.value)
    return page.locator(f"xpath=//input[@id='{uuid}']/ancestor::*[count(.//input)={n}][1]//input")


def type_into(box, value: str) -> None:
    box.fill(value)
    box.press("Tab")


def open_folder(page, name: str) -> None:
    page.get_by_text(name, exact=True).first.click()


def test_range_ends_are_typed_exactly_and_a_search_runs_what_is_shown(app: App, page):
    z_box = vector_inputs(page, app.region.z_ends)
    a_box = vector_inputs(page, app.region.a_ends)
    assert z_box.count() == 2 and a_box.count() == 2
    # z 0 … 0 cm, α 100 … 105°: 2 ports whose robot clears the table and body (issue 11).
    # Typed: no slider imprecision (9.6.8).
    type_into(z_box.nth(0), "0")
    type_into(z_box.nth(1), "0")
    type_into(a_box.nth(0), "100")
    type_into(a_box.nth(1), "105")
    wait_for(lambda: app.scene.region.size == 2, STATE_TIMEOUT_S, "the typed region")
    r = app.scene.region
    assert (r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg) == (0.0, 0.0, 100, 105)
    shows(page, "2 candidate ports = 1 z × 2 α")
    box = page.get_by_label("Resilience (12 neighbours)", exact=True)
    if box.is_checked():
        box.click()
    shows(page, "Run search will simulate 2 candidate ports: 2 simulations")
    button(page, "Run search").click()
    wait_for(lambda: app.state.document is not None and not app.state.running, 90, "search")
    shows(page, "2 / 2")
    shows(page, "search done · 2 of 2 ports scored")
    page.screenshot(path=str(SHOTS / "session_1_searched.png"))


def test_editing_the_tumour_keeps_the_region_and_marks_the_results_stale(app: App, page):
    doc = app.state.document
    open_folder(page, "Case")
    tumour = vector_inputs(page, app.case.fields[len(app.scene.organs) * 2])
    assert tumour.count() == 3
    record_toasts(page)  # the notification closes itself: seen even if gone before looked for
    type_into(tumour.nth(0), "0.52")
    wait_for(lambda: app.scene.tumor.center_m[0] == 0.52, STATE_TIMEOUT_S, "the edited tumour")
    # The page says what changed, that the region stayed, and what to rerun.
    shows(page, "tumour centre (0.515, 0.025, 0.12) → (0.52, 0.025, 0.12) m")
    shows(page, "The permitted region is kept (2 candidate ports)")
    # The notification names the change in the page's words, not as a field path (9.6.9).
    title = re.compile(r"^Case edited: tumour centre \(0\.515, 0\.025, 0\.12\) → .* m$")
    wait_toast(page, title, "the notification of the edit")
    assert page.get_by_text("tumor.center_m").count() == 0
    shows(page, "Stale results")
    shows(page, "2 candidate ports = 1 z × 2 α")  # the region line, unchanged
    assert app.state.document is doc  # the results stay (marked stale), not dropped
    page.screenshot(path=str(SHOTS / "session_2_stale.png"))
    # Select best: the panel marks the port's numbers stale and Export is off.
    button(page, "Select best").click()
    shows(page, "stale: this port's results are from before a change")
    assert button(page, "Export port").is_disabled()
    open_folder(page, "Case")  # fold it again: the panel is long


def test_a_bad_step_is_refused_shown_and_run_search_is_off(app: App, page):
    region = app.scene.region
    step = page.get_by_label("z step [cm]", exact=True)
    for bad in ("0", "-5"):
        type_into(step, bad)
        shows(page, "Refused, not applied")
        shows(page, "z step must be larger than 0 cm")
        # What is in effect is said beside it, and Run search cannot start another region.
        shows(page, "Still in effect: 2 candidate ports")
        wait_for(
            lambda: button(page, "Run search").is_disabled(), STATE_TIMEOUT_S, "Run search off"
        )
        assert app.scene.region == region and len(app.markers.keys) == 2
    # The box keeps what was typed (it was not clamped to 0.1)...
    assert float(step.input_value()) == -5.0
    page.screenshot(path=str(SHOTS / "session_3_refused.png"))
    # ...until a valid value: Run search is back, for exactly what is shown.
    type_into(step, "5")
    wait_for(lambda: button(page, "Run search").is_enabled(), STATE_TIMEOUT_S, "Run search on")
    assert page.get_by_text("Refused, not applied").count() == 0


def test_cancel_shows_the_best_so_far_with_counts_that_agree(app: App, page):
    # 93 ports with resilience (~850 simulations), held after 25 results (held_search):
    # still running when Cancel is pressed. (Unheld, 15 ports ended before the click
    # under CI load.)
    z_box = vector_inputs(page, app.region.z_ends)
    a_box = vector_inputs(page, app.region.a_ends)
    # On top of the torso (the robot clears the table and body there: issue 11), away
    # from the first test's ports and their neighbours (stored ones would be reused and
    # the search would end before Cancel).
    type_into(z_box.nth(0), "5")
    type_into(z_box.nth(1), "15")
    type_into(a_box.nth(0), "115")
    type_into(a_box.nth(1), "175")
    type_into(page.get_by_label("α step [°]", exact=True), "2")
    wait_for(lambda: app.scene.region.size == 93, STATE_TIMEOUT_S, "the 93-port region")
    box = page.get_by_label("Resilience (12 neighbours)", exact=True)
    if not box.is_checked():
        box.click()
    run_then_cancel(page, app, after=25)
    doc = app.state.document
    assert doc["cancelled"]
    st = doc["stats"]
    # The bar's total leaves out what the search skipped (no answer depended on it).
    done, total = st["simulations"] + st["reused"], st["unique_locations"] - st["skipped"]
    scored = sum(1 for p in doc["ports"] if p["resilience"] is not None)
    assert scored <= len(doc["ports"]) <= done < total
    # The page's counts are the search's own: no more ports scored than simulations.
    shows(page, f"{done} / {total}")
    shows(page, f"search cancelled · {scored} of 93 ports scored")
    button(page, "Select best").click()
    shows(page, f"so far (search cancelled: {scored} of 93 ports)")
    assert page.get_by_text("resilient optimum (min F*)").count() == 0
    page.screenshot(path=str(SHOTS / "session_4_cancelled.png"))


def test_the_cancelled_case_reopens_from_stored_cases(app: App, page):
    searched = app.scene
    open_folder(page, "Case")
    button(page, "Reset to default case").click()
    wait_for(lambda: app.scene.region.size == 175, STATE_TIMEOUT_S, "the default case")
    shows(page, "175 candidate ports")
    open_folder(page, "Case")
    open_folder(page, "Stored cases")
    button(page, "Refresh list").click()
    dropdown = page.get_by_label("Stored case", exact=True)
    wait_for(lambda: len(app.stored._labels) == 2, STATE_TIMEOUT_S, "both searched cases listed")
    dropdown.click()
    page.get_by_role("option", name=re.compile("93-port region")).click()
    wait_for(lambda: "93-port region" in dropdown.input_value(), STATE_TIMEOUT_S, "the case chosen")
    button(page, "Open case").click()
    wait_for(lambda: app.scene == searched, STATE_TIMEOUT_S, "the reopened case")
    shows(page, "stored simulations shown, 0 new")
    shows(page, "93 candidate ports = 3 z × 31 α")  # its region came back
    z_box = vector_inputs(page, app.region.z_ends)
    assert [float(z_box.nth(i).input_value()) for i in (0, 1)] == [5.0, 15.0]
    doc = app.state.document
    scored = sum(1 for p in doc["ports"] if p["resilience"] is not None)
    assert scored < 93
    button(page, "Select best").click()
    shows(page, f"so far ({scored} of 93 ports scored)")
    page.screenshot(path=str(SHOTS / "session_5_reopened.png"))
    assert np.isclose(app.scene.region.alpha_step_deg, 2.0)
