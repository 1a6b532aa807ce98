"""What the page shows a surgeon (issue 9, items 6.6, 6.7, 6.10, 6.11, 6.12).

First the logic on real viser servers without a browser (colour scale, panel text,
picking, the replay's reset, the drawn kidneys and skin), then the page itself in
headless Chromium: kidneys visible in the default view, a label click that selects its
own port, the colour bar's ticks inside the bar, the time slider without a port, the
legend at 1024 px, and two tabs that see each other's changes. One app and one
browser serve the browser part (~1.5 min on two cores).
"""

from __future__ import annotations

import math
import re
from io import BytesIO
from types import SimpleNamespace

import numpy as np
import pytest
import viser
import viser.transforms as tf
from portopt_app.markers import PortMarkers, project, ray_cylinder
from portopt_app.port_panel import fmt_mm_s, ordinal, percentile, port_html
from portopt_app.replay import Replay
from portopt_app.scene_view import KIDNEY_RGB, CaseView

from portopt_core.case.io import default_scene
from portopt_core.outputs.colours import BY_KEY, colour_bar_html, make_scale
from portopt_core.search import key


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


# ------------------------------------------------------------------ 6.12 colour scale
def test_one_outlier_does_not_flatten_a_linear_colour_scale():
    c = BY_KEY["c_mean"]
    rng = np.random.default_rng(0)
    regular = list(rng.uniform(0.10, 0.30, 40))
    scale = make_scale(c, regular + [5.0])  # 50x the others: still a linear scale
    assert not scale.log and scale.robust and scale.above == 2 and scale.below == 2
    ts = [scale.t(v) for v in regular]
    # The regular ports use (almost) the whole colour range, not 4 % of it.
    assert max(ts) - min(ts) > 0.85, (min(ts), max(ts))
    assert scale.t(5.0) == 0.0  # the outlier takes the worse end's colour
    html = colour_bar_html(scale, c)
    assert "middle 90 % of the values" in html and "≥ " in html and "≤ " in html
    # Few values: the plain min-max range (quantiles of 3 values mean nothing).
    few = make_scale(c, [0.1, 0.2, 5.0])
    assert not few.robust and few.hi == 5.0


def test_colour_bar_end_ticks_are_anchored_inside_the_bar():
    scale = make_scale(BY_KEY["F_star"], [-1e-20, -1.0, -1e7])
    html = colour_bar_html(scale, BY_KEY["F_star"])
    spans = re.findall(r"<span class='portopt-tick' style='([^']*)'", html)
    assert len(spans) == 5
    assert spans[0].startswith("position:absolute;left:0") and "translateX" not in spans[0]
    assert spans[-1].startswith("position:absolute;right:0") and "translateX" not in spans[-1]
    assert all("translateX(-50%)" in s for s in spans[1:-1])


# ------------------------------------------------------------------ 6.10 panel numbers
PORT = {
    "feasible": True,
    "position_m": [0.4412, -0.1, 0.0637],
    "direction": [0.6, 0.1, 0.79],
    "metrics": {
        "c_mean": 0.21,
        "c_max": 0.5,
        "dex_mean": 0.04,
        "dex_min": 0.02,
        "s_mean": 1.67e-32,
        "s_max": 0.0123,
        "F": -7.27e7,
    },
    "resilience": {"F_star": -6.65e28, "deltas": [0.1] * 6, "infeasible_neighbours": 0},
    "errors": {"rcm_max_m": 0.00021, "tip_max_m": 0.0012},
}


def _text(html: str) -> str:
    return re.sub(r"<[^>]+>", "", html)


def test_selected_port_panel_leads_with_rank_and_percentile_then_raw_values():
    html = port_html(
        key(-0.1, 195.0),
        PORT,
        rank=(3, 146),
        is_best=False,
        is_best_plain=False,
        resilience=True,
        source="search",
    )
    text = _text(html)
    assert "3rd of 146 ports simulated" in text
    assert "99 %" in text and "better than 99 % of the other ports" in text
    # Rank and score come before the raw engine values, which are still there.
    raw_at = text.index("Raw values")
    assert text.index("3rd") < text.index("99 %") < raw_at < text.index("resilient fitness")
    assert "-6.65·10<sup>28</sup>" in html and "-7.27·10<sup>7</sup>" in html
    # One unit system: cm for the position, mm/s for the field (10^-32 m/s is ≈ 0).
    assert "(44.1, -10.0, 6.4) cm (world)" in text
    assert "≈ 0 / 12.3 mm/s" in text and "m/s organ" not in text.replace("mm/s", "")
    assert "RCM 0.21 mm" in text
    # The tests' hooks stay.
    assert "data-z-m='-0.1'" in html and "data-alpha-deg='195'" in html


def test_rank_words_and_percentiles():
    assert [ordinal(n) for n in (1, 2, 3, 4, 11, 12, 13, 21, 22, 103, 111)] == [
        "1st", "2nd", "3rd", "4th", "11th", "12th", "13th", "21st", "22nd", "103rd", "111th",
    ]  # fmt: skip
    assert percentile(1, 146) == 100 and percentile(146, 146) == 0
    assert percentile(3, 146) == 99 and percentile(1, 1) == 100
    assert fmt_mm_s(1.67e-32) == "≈ 0" and fmt_mm_s(0.0123) == "12.3" and fmt_mm_s(None) == "—"


def test_an_infeasible_port_is_not_given_a_rank_or_percentile():
    bad = {"feasible": False, "reason": "reach: no IK solution", "metrics": None}
    text = _text(
        port_html(
            key(0.0, 90.0),
            bad,
            rank=(146, 146),
            is_best=False,
            is_best_plain=False,
            resilience=True,
            source="search",
        )
    )
    assert "not ranked" in text and "146th" not in text and " %" not in text


# ------------------------------------------------------------------ 6.12 replay slider
def _traj(n: int = 901, dt: float = 0.01) -> dict:
    z = np.zeros((n, 3))
    return {
        "q": np.zeros((n, 12)),
        "dt_s": dt,
        "tip": z + [0.5, 0.0, 0.1],
        "rcm_point": z + [0.45, 0.0, 0.1],
        "rcm_error": np.zeros(n),
        "nearest": np.zeros((n, 2, 3)) + [0.5, 0.0, 0.08],
        "v_rep": np.zeros((n, 2, 3)),
        "phases": [("reach", 0, 100), ("insert", 100, 400), ("cut", 400, n - 1)],
    }


def test_the_time_slider_is_blank_and_disabled_without_a_port(server):
    rep = Replay(server, lambda q: None, autoplay=False)
    try:
        rep.load(_traj(), np.zeros((2, 3)))
        rep.time.value = 7.5
        assert rep.time.max == pytest.approx(9.0) and not rep.time.disabled
        rep.load(None, np.zeros((0, 3)))  # the selection is gone (case changed)
        assert rep.time.disabled and rep.time.value == 0.0 and rep.time.max == 1.0
        assert rep.play.disabled and "No port selected" in rep.info.content
    finally:
        rep.stop()


# ------------------------------------------------------------------ 6.6 organs
def test_kidneys_are_drawn_opaque_and_the_skin_stays_under_the_ports(server):
    scene = default_scene()
    view = CaseView(server)
    view.draw(scene)
    spheres = [h for h in view.organ_handles if isinstance(h, viser.IcosphereHandle)]
    assert len(spheres) == len(scene.organs) == 2
    # Opaque meshes are drawn before every translucent one: the skin and the torso then
    # blend over the kidneys instead of hiding them.
    assert all(h.opacity is None for h in spheres)
    # Nothing of the drawn trunk lies outside the torso cylinder along its length: the
    # ports, rings and region patch (on the cylinder) are never under the skin.
    t = scene.torso
    trunk = view.body_handles[0]
    d = np.asarray(trunk.vertices, dtype=float) - t.center_m
    z = d @ t.axis
    r = np.linalg.norm(d - z[:, None] * t.axis, axis=1)
    inside = np.abs(z) <= t.half_length_m
    assert inside.sum() > 1000 and r[inside].max() <= t.radius_m - 0.0009


# ------------------------------------------------------------------ 6.7 picking
def _camera_looking_at(p: np.ndarray, eye: np.ndarray, w: int = 800, h: int = 600):
    """A viser-convention camera (OpenCV axes) at ``eye`` looking at ``p``."""
    fwd = (p - eye) / np.linalg.norm(p - eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd], axis=1)
    return SimpleNamespace(
        wxyz=tf.SO3.from_matrix(R).wxyz,
        position=eye,
        fov=math.radians(45),
        aspect=w / h,
        image_width=w,
        image_height=h,
    )


def _ray(cam, u: float, v: float) -> tuple[np.ndarray, np.ndarray]:
    R = tf.SO3(np.asarray(cam.wxyz)).as_matrix()
    f = 0.5 / math.tan(cam.fov / 2)
    d = np.array([(u - 0.5) * cam.aspect / f, (v - 0.5) / f, 1.0])
    return np.asarray(cam.position, float), R @ (d / np.linalg.norm(d))


def test_a_click_anywhere_in_a_ports_cell_or_on_its_label_selects_that_port(server):
    scene = default_scene().with_region(
        z_min_m=-0.10,
        z_max_m=0.0,
        z_step_m=0.05,
        alpha_min_deg=170.0,
        alpha_max_deg=200.0,
        alpha_step_deg=5.0,
    )
    picked = []
    m = PortMarkers(server, picked.append)
    m.set_ports(scene, [key(z, a) for z, a in scene.region.ports()])
    t = scene.torso
    target = key(-0.05, 185.0)
    # 1. In the cell but well off the disc (the disc has radius ~4 mm; here 3/4 of the
    #    way to the cell's edge in α and in z): still that port.
    r_disc = m._radius
    da = 0.75 * 2.5  # half a 5° step is 2.5°
    off = t.port(-0.05 + 0.75 * 0.025, 185.0 + da)
    assert np.linalg.norm(off - t.port(*target)) > 2.5 * r_disc
    eye = off + 0.4 * t.normal(185.0) + np.array([0.0, -0.1, 0.15])
    o = eye
    d = off - eye
    assert m.pick(o, d) == target
    # 2. Past the region's edge by more than half a cell: nothing.
    far = t.port(-0.05, 200.0 + 6.0)
    assert m.pick(eye, far - eye) is None
    # 3. The optimum's label, whose pin stands over a neighbour from this camera: a
    #    click on it selects the optimum, not the port under the label.
    m.mark("best_plain", scene, target, "best F")
    top = m.marked["best_plain"][1]
    cam = _camera_looking_at(top, t.port(*target) + np.array([-0.25, -0.35, 0.05]))
    u, v = project(top, cam)
    click = (u, v - 6.0 / cam.image_height)  # in the text, just above its anchor
    o, d = _ray(cam, *click)
    under = ray_cylinder(scene, o, d, 0.0)
    assert under is not None and m.cell_port(scene, under) not in (None, target)
    assert m.pick(o, d, click, cam) == target
    # Off the label (60 px to its side) the label does not take the click: the skin
    # point under it decides, as for any click.
    aside = (u + 60.0 / cam.image_width, v - 6.0 / cam.image_height)
    o2, d2 = _ray(cam, *aside)
    assert m.label_box("best_plain", cam)[2] < aside[0]
    without_label = m.pick(o2, d2)
    assert m.pick(o2, d2, aside, cam) == without_label


# ================================================================== in the browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    open_ready_tab,
    record_toasts,
    start_app,
    wait_canvas_settled,
    wait_for,
    wait_toast,
)

needs_chromium = pytest.mark.skipif(
    not HAVE_CHROMIUM, reason=f"browser tests need Chromium at {CHROMIUM}"
)
ERRORS = PageErrors()

#: 12 ports, searched without resilience (12 simulations: seconds), on top of the torso
#: where the whole robot clears the table and body (issue 11).
QUICK = dict(
    z_min_m=0.0,
    z_max_m=0.05,
    z_step_m=0.05,
    alpha_min_deg=95.0,
    alpha_max_deg=120.0,
    alpha_step_deg=5.0,
)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


def open_tab(browser, app, clients: int, width: int = 1280, height: int = 720):
    return open_ready_tab(browser, app, ERRORS, clients, width, height)


@pytest.fixture(scope="module")
def page(app, browser):
    pg = open_tab(browser, app, clients=1)
    yield pg
    pg.context.close()


@pytest.fixture(autouse=True)
def no_page_errors():
    yield
    ERRORS.check()


def client_of(app):
    return next(iter(app.server.get_clients().values()))


def canvas_image(page) -> np.ndarray:
    from PIL import Image

    shot = page.locator("canvas[data-engine]").screenshot()
    return np.asarray(Image.open(BytesIO(shot)).convert("RGB")).astype(int)


def screen_px(page, cam, p: np.ndarray) -> tuple[float, float]:
    box = page.locator("canvas[data-engine]").bounding_box()
    u, v = project(p, cam)
    return u * box["width"], v * box["height"]


@needs_chromium
@pytest.mark.browser
def test_kidneys_show_in_the_default_view(app, page):
    wait_canvas_settled(page, app)  # the default view drawn
    cam = client_of(app).camera
    img = canvas_image(page)
    kr = np.array(KIDNEY_RGB)
    from PIL import Image

    Image.fromarray(img.astype(np.uint8)).save("/tmp/portopt_kidneys.png")
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    for o in app.scene.organs:
        x, y = screen_px(page, cam, o.center_m)
        # The kidney's screen radius [px], from a point on its sphere beside the centre.
        right = tf.SO3(np.asarray(cam.wxyz)).as_matrix()[:, 0]
        x1, y1 = screen_px(page, cam, o.center_m + o.radius_m * right)
        r_px = max(math.hypot(x1 - x, y1 - y), 6.0)
        inner = (xx - x) ** 2 + (yy - y) ** 2 <= (0.5 * r_px) ** 2
        px = img[inner]
        # Seen through the skin and the torso the kidney's red is muted but clearly
        # red (skin is beige, the torso blue, the port discs white): most of the
        # kidney's middle must be red, well above green and blue.
        red = np.mean((px[:, 0] - px[:, 1] > 35) & (px[:, 0] - px[:, 2] > 25))
        assert red > 0.4, (o.name, red, px.mean(axis=0), kr)


@needs_chromium
@pytest.mark.browser
def test_the_time_slider_is_blank_without_a_selected_port(app, page):
    slider = page.locator(f"[id='{app.replay.time._impl.uuid}']")
    assert slider.locator("input").first.input_value() in ("0", "0.00", "")
    assert slider.locator("[role=slider]").first.is_disabled() or (
        slider.locator("[role=slider]").first.get_attribute("aria-disabled") == "true"
    )
    page.get_by_text("No port selected: nothing to replay.").first.wait_for(
        timeout=STATE_TIMEOUT_MS
    )


@pytest.fixture(scope="module")
def quick_search(app, page):
    assert app.region.set_region(*QUICK.values())
    app.search_panel.resilience.value = False
    app.run_search(resilience=False)
    wait_for(lambda: app.state.document is not None and not app.state.running, 120, "the search")
    doc = app.state.document
    final = key(doc["best_plain"]["z_m"], doc["best_plain"]["alpha_deg"])
    # The search's own optimum (not the "best so far" ring drawn while it ran).
    wait_for(
        lambda: app.markers.marked.get("best_plain", (None,))[0] == final,
        STATE_TIMEOUT_S,
        "the optimum's ring",
    )
    return doc


@needs_chromium
@pytest.mark.browser
def test_the_colour_bar_tick_labels_stay_inside_the_bar(app, page, quick_search):
    page.locator(".portopt-tick").first.wait_for(timeout=STATE_TIMEOUT_MS)
    # The bar and its ticks measured in one page call: the bar's HTML is replaced when the
    # scale changes, and boxes read one by one could come from two renderings (or from a
    # node already gone: a None box).
    measure = """() => {
        const bar = document.querySelector('.portopt-colour-bar');
        if (!bar) return null;
        const r = (e) => { const b = e.getBoundingClientRect(); return [b.left, b.right]; };
        return {bar: r(bar), ticks: [...bar.querySelectorAll('.portopt-tick')].map(r)};
    }"""
    wait_for(
        lambda: (m := page.evaluate(measure)) is not None and len(m["ticks"]) == 5,
        STATE_TIMEOUT_S,
        "the colour bar's 5 ticks",
    )
    m = page.evaluate(measure)
    (left, right), ticks = m["bar"], m["ticks"]
    assert len(ticks) == 5
    for i, (a, b) in enumerate(ticks):
        assert a >= left - 0.5 and b <= right + 0.5, (i, (a, b), (left, right))


@needs_chromium
@pytest.mark.browser
def test_clicking_an_optimums_label_selects_that_port(app, page, quick_search):
    k, top = app.markers.marked["best_plain"]
    client = client_of(app)
    t = app.scene.torso
    p = t.port(*k)
    # Look from the foot end and the side, so that the label floats over other ports.
    eye = p + 0.28 * t.normal(k[1]) + np.array([0.0, -0.22, 0.12])
    client.camera.up_direction = (0.0, 0.0, 1.0)
    client.camera.position = tuple(eye)
    client.camera.look_at = tuple(p)
    wait_for(
        lambda: np.allclose(client.camera.position, eye, atol=2e-3), STATE_TIMEOUT_S, "the camera"
    )
    wait_canvas_settled(page, app)  # the page has the camera and has drawn the view
    cam = client.camera
    box = page.locator("canvas[data-engine]").bounding_box()
    x, y = screen_px(page, cam, top)
    # The region's drag handles stay on (drawn over everything): they have no arrow out
    # of the skin, where the label stands, so they must not take the label's press.
    assert app.region.drag.value
    other = next(q for q in app.markers.keys if q != k)
    app.select(other)
    wait_for(lambda: app.selected == other, STATE_TIMEOUT_S, "another port selected first")
    page.screenshot(path="/tmp/portopt_label_click.png")
    page.mouse.click(box["x"] + x, box["y"] + y - 6)  # on the label's text
    wait_for(lambda: app.selected == k, STATE_TIMEOUT_S, f"the label's port {k} selected")
    # A click in a port's cell, away from its disc, selects it too. The handles are hidden
    # for this one: where a handle is drawn over a cell, a press there is the handle's.
    app.region.drag.value = False
    q = next(q for q in app.markers.keys if q not in (k,) and q[0] == k[0])
    mid = t.port(q[0], q[1] + 0.35 * app.scene.region.alpha_step_deg)
    if np.linalg.norm(mid - t.port(*k)) > 0:
        x2, y2 = screen_px(page, cam, mid)
        page.mouse.click(box["x"] + x2, box["y"] + y2)
        wait_for(lambda: app.selected == q, STATE_TIMEOUT_S, f"the cell's port {q} selected")
    app.region.drag.value = True


@needs_chromium
@pytest.mark.browser
def test_the_legend_leaves_the_view_free_at_1024_px(app, browser, page):
    tab = open_tab(browser, app, clients=2, width=1024, height=768)
    try:
        canvas = tab.locator("canvas[data-engine]").bounding_box()
        legend = tab.locator(".portopt-legend").first

        def small() -> bool:
            b = legend.bounding_box()
            return b is not None and b["width"] < 0.5 * canvas["width"]

        wait_for(small, STATE_TIMEOUT_S, "the narrow legend")
        b = legend.bounding_box()
        share = b["width"] * b["height"] / (canvas["width"] * canvas["height"])
        assert share < 0.16, share
        tab.screenshot(path="/tmp/portopt_legend_1024.png")
    finally:
        tab.context.close()
    wait_for(lambda: len(app.server.get_clients()) == 1, STATE_TIMEOUT_S, "the tab to leave")


@needs_chromium
@pytest.mark.browser
def test_a_tab_sees_the_other_tab_and_who_changed_the_region(app, browser, page):
    tab_b = open_tab(browser, app, clients=2)
    try:
        page.get_by_text(re.compile(r"2 tabs connected")).first.wait_for(timeout=STATE_TIMEOUT_MS)
        box = tab_b.get_by_label("α step [°]", exact=True)
        box.fill("10")
        box.press("Tab")
        wait_for(lambda: app.scene.region.alpha_step_deg == 10.0, STATE_TIMEOUT_S, "tab B's α step")
        line = page.locator(".portopt-last-change").first
        wait_for(lambda: "by tab" in (line.text_content() or ""), STATE_TIMEOUT_S, "tab A told")
        n_b = max(app.viewers._number.values())
        assert f"changed the region, by tab {n_b}" in line.text_content()
        own = tab_b.locator(".portopt-last-change").first
        wait_for(
            lambda: "by you" in (own.text_content() or ""), STATE_TIMEOUT_S, "tab B's own line"
        )
        # A Case edit in tab B (the Case boxes are made again for every case, so they
        # report themselves) is told in tab A's line and as a notification there (which
        # closes itself: recorded from before the edit, see browser_util.record_toasts).
        record_toasts(page)
        tab_b.get_by_text("Case", exact=True).first.click()
        radius = tab_b.get_by_label("contour radius [m]", exact=True)
        radius.fill("0.013")
        radius.press("Tab")
        wait_for(
            lambda: app.scene.tumor.contour_radius_m == 0.013, STATE_TIMEOUT_S, "tab B's case edit"
        )
        wait_for(
            lambda: f"changed the case, by tab {n_b}" in (line.text_content() or ""),
            STATE_TIMEOUT_S,
            "tab A told of the case edit",
        )

        wait_toast(page, re.compile(r"Tab \d+ changed the case"), "tab A's notification")
    finally:
        tab_b.context.close()
    wait_for(lambda: len(app.server.get_clients()) == 1, STATE_TIMEOUT_S, "tab B to leave")
    page.get_by_text("Only this tab is connected").first.wait_for(timeout=STATE_TIMEOUT_MS)
