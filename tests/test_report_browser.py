"""The case report in a real browser (issue 12 §3): headless Chromium opens the report from
a file with the network blocked (every request that is not file:// or data: is aborted and
counted: none may be made), the plots and the 3D pictures render, no page or console
error, and the page prints to an A4 PDF of several pages."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from browser_util import CHROMIUM, HAVE_CHROMIUM, PageErrors

from portopt_core.case.io import default_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.outputs.case_report import render_report
from portopt_core.search import run_search

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not HAVE_CHROMIUM, reason=f"browser tests need Chromium at {CHROMIUM}"),
]

REGION = dict(z_min_m=0.0, z_max_m=0.0, z_step_m=0.05, alpha_min_deg=95.0,
              alpha_max_deg=100.0, alpha_step_deg=5.0)  # fmt: skip
#: The report's plotly figures: 8 Fig. 6 maps and the per-step curves.
N_PLOTS = 9


@pytest.fixture(scope="module")
def report_file(tmp_path_factory) -> Path:
    scene = default_scene().with_region(**REGION)
    doc = run_search(scene, workers=2, resilience=True, progress=False).to_dict()
    path = tmp_path_factory.mktemp("report") / "report.html"
    path.write_text(render_report(doc, scene_from_dict(doc["scene"])), encoding="utf-8")
    return path


def test_report_renders_offline_and_prints_to_pdf(browser, report_file: Path, tmp_path: Path):
    ctx = browser.new_context(viewport={"width": 820, "height": 1100})
    blocked: list[str] = []
    allowed: list[str] = []

    def route(r) -> None:
        url = r.request.url
        if url.startswith(("file:", "data:")):
            allowed.append(url)
            r.continue_()
        else:
            blocked.append(url)
            r.abort()

    ctx.route("**/*", route)
    errors = PageErrors()
    page = ctx.new_page()
    errors.watch(page)
    page.set_default_timeout(60_000)
    t0 = time.perf_counter()
    page.goto(report_file.as_uri())
    page.wait_for_function(
        f"document.querySelectorAll('.js-plotly-plot .main-svg').length >= {N_PLOTS}"
    )
    print(f"report rendered in {time.perf_counter() - t0:.1f} s")
    plots = page.evaluate(
        """() => [...document.querySelectorAll('.js-plotly-plot')].map(d => ({
             svg: d.querySelectorAll('.main-svg').length,
             w: d.getBoundingClientRect().width,
             cells: d.querySelectorAll('.hm image, .heatmaplayer image').length,
             lines: d.querySelectorAll('.scatterlayer path.js-line').length}))"""
    )
    assert len(plots) == N_PLOTS, plots
    assert all(p["svg"] >= 1 and p["w"] > 200 for p in plots), plots
    assert all(p["cells"] >= 1 for p in plots[:8]), plots  # every map drew its heatmap
    assert plots[8]["lines"] >= 4, plots  # c, δ, s and clearance curves
    imgs = page.evaluate(
        "() => [...document.images].map(i => [i.complete, i.naturalWidth, i.naturalHeight])"
    )
    assert len(imgs) == 3 and all(c and w > 300 and h > 300 for c, w, h in imgs), imgs
    shot = tmp_path / "report.png"
    page.screenshot(path=str(shot), full_page=False)
    assert shot.stat().st_size > 20_000
    pdf = tmp_path / "report.pdf"
    page.pdf(path=str(pdf), format="A4", print_background=True)
    data = pdf.read_bytes()
    pages = len(re.findall(rb"/Type\s*/Page(?!s)", data))
    print(f"PDF {len(data) / 1e3:.0f} kB, {pages} pages")
    assert data.startswith(b"%PDF") and len(data) > 100_000
    assert 5 <= pages <= 12, pages  # one section a page, none spilling over many
    errors.check()
    assert blocked == [], f"the report asked the network for {blocked}"
    assert allowed and all(u.startswith(("file:", "data:")) for u in allowed)
    ctx.close()
