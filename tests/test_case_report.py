"""The case report (issue 12 §3): ``render_report`` and ``portopt report`` on a small real
search (two ports of the top of the torso, resilience on: 12 neighbours each).

Checked: the page holds the search's own numbers (the chosen port's F and F*, every Table I
row, the neighbours), the case's hash and the software version; nothing refers to the
network (plotly.js inlined once, the 3D pictures as data URIs); the warnings of a stale or
cancelled search; the command's bad-input exits (one ``error:`` line, exit 2).
"""

from __future__ import annotations

import copy
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from portopt_core import __version__
from portopt_core.case.io import default_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.errors import InputError
from portopt_core.outputs.case_report import curves_input, render_report, simulate_trajectory
from portopt_core.outputs.table import _g
from portopt_core.search import run_search

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

REGION = dict(z_min_m=0.0, z_max_m=0.0, z_step_m=0.05, alpha_min_deg=95.0,
              alpha_max_deg=100.0, alpha_step_deg=5.0)  # fmt: skip
NETWORK_REF = re.compile(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", re.I)


@pytest.fixture(scope="module")
def search(tmp_path_factory):
    scene = default_scene().with_region(**REGION)
    doc = run_search(scene, workers=2, resilience=True, progress=False).to_dict()
    assert doc["best"] is not None, "the small region must have a resilient optimum"
    path = tmp_path_factory.mktemp("report") / "search.json"
    path.write_text(json.dumps(doc))
    return {"doc": doc, "scene": scene_from_dict(doc["scene"]), "path": path}


@pytest.fixture(scope="module")
def page(search):
    return render_report(search["doc"], search["scene"])


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", *args], capture_output=True, text=True
    )


def test_report_holds_the_chosen_ports_numbers_and_every_table_row(search, page):
    doc = search["doc"]
    best = doc["best"]
    assert f"z = {best['z_m'] * 100:.1f} cm, α = {best['alpha_deg']:g}°" in page
    assert _g(best["metrics"]["F"]) in page  # F as the search recorded it
    assert _g(best["resilience"]["F_star"]) in page
    for r in doc["table"]:
        m = r["metrics"]
        row = re.search(r"<tr[^>]*><td>" + re.escape(r["name"]) + r"</td>(.*?)</tr>", page)
        assert row, r["name"]
        cells = re.findall(r"<td>(.*?)</td>", row.group(1))
        assert cells[:2] == [f"{r['z_m'] * 100:.0f}", f"{r['alpha_deg']:.0f}"]
        keys = ("c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max")
        assert cells[2:8] == [_g(m[k]) for k in keys]
        assert cells[8] == _g(abs(m["F"]), 3)
    for d in doc["table"][-2].get("deltas") or []:
        assert _g(d) in page
    # The 12 neighbours with their own F (``best`` is a summary: the port entry has them).
    entry = next(p for p in doc["ports"]
                 if (p["z_m"], p["alpha_deg"]) == (best["z_m"], best["alpha_deg"]))  # fmt: skip
    assert len(entry["resilience"]["neighbours"]) == 12
    for n in entry["resilience"]["neighbours"]:
        assert _g(n["metrics"]["F"]) in page
    assert search["scene"].hash() in page and f"portopt {__version__}" in page


def test_report_has_every_figure_and_no_network_reference(page):
    # The markup outside the scripts (plotly.js's own code holds URLs in strings, e.g. its
    # map tiles, that a heatmap never loads: the browser test blocks the network and counts).
    markup = re.sub(r"<script\b[^>]*>.*?</script>", "<script></script>", page, flags=re.S)
    assert not NETWORK_REF.search(markup), NETWORK_REF.search(markup).group(0)
    assert not re.search(r"<script\b[^>]*\bsrc\s*=", page, re.I)  # every script inline
    assert "<link" not in markup.lower() and "@import" not in markup and "url(" not in markup
    assert page.count("window.PlotlyConfig") == 1  # plotly.js inlined once
    assert page.count("Plotly.newPlot(") == 9  # 8 maps + the per-step curves
    for mk in ("F_star", "F", "c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max"):
        assert f"data-measure='{mk}'" in page
    imgs = re.findall(r"<img src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(imgs) == 3 and all(len(b) > 10_000 for b in imgs)
    assert "clearance [cm]" in page  # the clearance row of the step curves
    assert "id='warnings'" not in page  # a complete, fresh, resilient search


def test_a_given_port_and_trajectory_are_reported_and_a_stale_case_is_said(search):
    doc, scene = search["doc"], search["scene"]
    best = (doc["best"]["z_m"], doc["best"]["alpha_deg"])
    # The other port of the region (the best one if the other has no result: a port that
    # timed out on a loaded machine is kept without metrics).
    other = next(
        (p for p in doc["ports"] if (p["z_m"], p["alpha_deg"]) != best and p["metrics"]),
        next(p for p in doc["ports"] if (p["z_m"], p["alpha_deg"]) == best),
    )
    print("reported port:", other["z_m"], other["alpha_deg"], doc["stats"])
    traj, summary, _caps = simulate_trajectory(scene, other)
    assert summary["metrics"]["F"] == pytest.approx(other["metrics"]["F"], rel=1e-9)
    page = render_report(doc, scene, port=(other["z_m"], other["alpha_deg"]), trajectory=traj)
    assert f"z = {other['z_m'] * 100:.1f} cm, α = {other['alpha_deg']:g}°" in page
    assert "Re-simulated" not in page  # the trajectory was given: nothing simulated
    moved = scene.with_region(alpha_max_deg=105.0)
    stale = render_report(doc, moved, port=(other["z_m"], other["alpha_deg"]), trajectory=traj)
    assert "<b>Stale</b>" in stale and moved.hash() in stale
    cancelled = copy.deepcopy(doc)
    cancelled["cancelled"] = True
    cancelled["ports"] = [p for p in cancelled["ports"] if p["alpha_deg"] != other["alpha_deg"]]
    assert len(cancelled["ports"]) == 1
    with pytest.raises(InputError, match="not simulated"):
        render_report(cancelled, scene, port=(other["z_m"], other["alpha_deg"]),
                      trajectory=traj)  # fmt: skip
    kept = cancelled["ports"][0]
    if kept["metrics"]:  # (not when it timed out on a loaded machine: see above)
        page = render_report(
            cancelled, scene, port=(kept["z_m"], kept["alpha_deg"]), trajectory=traj
        )
        assert "<b>cancelled</b>" in page


def test_curves_take_a_trajectory_document_as_portopt_simulate_writes_it(search):
    from portopt_core.outputs.export import trajectory_document
    from portopt_core.sim.simulate import Simulator

    scene = search["scene"]
    sim = Simulator(scene)
    run = sim.run(0.0, 95.0, record=True)
    doc = json.loads(json.dumps(trajectory_document(run, sim.robot.lower, sim.robot.upper)))
    got = curves_input(doc)
    assert [p[0] for p in got["phases"]] == ["reach", "insert", "orient", "cut"]
    assert len(got["clearance"]) == len(got["c"])  # per step, not the summary block


def test_cli_writes_the_report_of_the_best_port(search, tmp_path: Path):
    out = tmp_path / "r.html"
    r = _cli("report", "--run", str(search["path"]), "--out", str(out))
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert text.startswith("<!DOCTYPE html>") and _g(search["doc"]["best"]["metrics"]["F"]) in text
    assert "wrote" in r.stderr and "MB" in r.stderr


@pytest.mark.parametrize(
    "case, extra, message",
    [
        ("missing", [], "file not found"),
        ("scene", [], "expected a 'portopt.search/1' document"),
        ("search", ["--z", "0.03", "--alpha", "95"], "no port at z=0.03 m"),
        ("noresult", ["--z", "0", "--alpha", "95"], "has no result"),
        ("search", ["--z", "0"], "--z and --alpha must be given together"),
    ],
)
def test_cli_bad_input_is_one_error_line_and_exit_2(search, tmp_path, case, extra, message):
    run = tmp_path / "in.json"
    if case == "scene":
        run.write_text(json.dumps(search["doc"]["scene"]))
    elif case == "noresult":
        doc = copy.deepcopy(search["doc"])
        for p in doc["ports"]:
            if p["z_m"] == 0.0 and p["alpha_deg"] == 95.0:
                p["metrics"] = None
        run.write_text(json.dumps(doc))
    elif case == "search":
        run = search["path"]
    r = _cli("report", "--run", str(run), *extra, "--out", str(tmp_path / "r.html"))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], r.stderr
    assert not (tmp_path / "r.html").exists()
