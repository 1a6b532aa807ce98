"""A search where no port has an F* says why in one line, with counts (issue 18 §3, last
bullet), and the page's progress line gives no estimate before 5 results (issue 18 §5).

The real case: the default scene on a skin slab 1.8 cm long (the torso cylinder, cut
round the tumour), searched at z = 2.5 cm for α = 100, 110, 120° (3 ports the arm
reaches): every neighbour at ±1 cm (and so ±3, ±5 cm) is "no skin there", as on a short
imported scan, so no port has an F*. 6 simulations (~5 s on 2 workers).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from portopt_app.search_panel import (
    ETA_MIN_RESULTS,
    colour_bar_note,
    eta_s,
    no_resilient_text,
    progress_text,
)

from portopt_core.case.io import default_scene, load_scene
from portopt_core.outputs.colours import BY_KEY, NO_VALUES_YET, colour_bar_html
from portopt_core.search.ranking import no_resilient_reason
from portopt_core.search.resilience import neighbours
from portopt_core.sim.controller_cache import COMPILING

REASON = "no resilient port: 3 of 3 have a neighbour off the skin"
OFF = "skin: the ray from the torso axis … does not leave the skin mesh (no skin there)"
REACH = "reach: the arm cannot bring the tool to the port (tip 14.7 mm from it)"
HIT = "iiwa link 4 comes within 1.2 cm of the operating table (margin 2 cm) at t = 1 s"


# ------------------------------------------------------------- the reason, on documents
def _n(feasible: bool, reason: str = "", simulated: bool = True) -> dict:
    e = {"z_m": 0.0, "alpha_deg": 0.0, "feasible": feasible if simulated else None,
         "reason": reason or None, "metrics": {"F": -1.0} if feasible else None}  # fmt: skip
    if not simulated:
        e["simulated"] = False
    return e


def _port(feasible: bool = True, neigh: list[dict] | None = None, F_star=None, **kw) -> dict:
    res = None
    if neigh is not None:
        bad = sum(1 for n in neigh if n["feasible"] is False)
        res = {"deltas": None, "F_star": F_star, "neighbours": neigh,
               "infeasible_neighbours": bad}  # fmt: skip
    return {"feasible": feasible, "reason": kw.get("reason", ""), "resilience": res,
            "metrics": {"F": -1.0} if feasible else None}  # fmt: skip


def test_the_reason_counts_ports_by_what_their_neighbours_lack():
    off = [_n(True), _n(False, OFF), *[_n(True, simulated=False)] * 10]
    assert no_resilient_reason([_port(neigh=off) for _ in range(25)]) == (
        "no resilient port: 25 of 25 have a neighbour off the skin"
    )
    ports = [
        _port(neigh=off),
        _port(neigh=[_n(False, REACH), *[_n(True)] * 11]),
        _port(neigh=[_n(False, HIT), _n(False, OFF), *[_n(True)] * 10]),
        _port(False, reason=REACH),
        _port(neigh=None),  # F* still open: a cancelled search
    ]
    assert no_resilient_reason(ports) == (
        "no resilient port: 2 of 5 have a neighbour off the skin; 2 of 5 have an infeasible "
        "neighbour (collision 1, reach 1); 1 of 5 has neighbours not simulated (the search "
        "did not finish); 1 of 5 is infeasible itself"
    )
    assert no_resilient_reason([_port(False, reason=REACH)] * 2) == (
        "no resilient port: 2 of 2 are infeasible themselves"
    )
    # One port with an F* is a resilient optimum: nothing to explain.
    assert no_resilient_reason([*ports, _port(neigh=[_n(True)] * 12, F_star=-2.0)]) is None


def test_the_page_reads_the_documents_reason_and_never_says_run_a_search_after_one():
    doc = {"resilience_enabled": True, "best": None, "ports": [_port(neigh=[_n(False, OFF)])],
           "stats": {"no_resilient_reason": REASON}}  # fmt: skip
    assert no_resilient_text(doc) == REASON  # the document's line, as the CLI prints it
    old = dict(doc, stats={})  # written before the key: the same rule on its ports
    assert no_resilient_text(old) == "no resilient port: 1 of 1 has a neighbour off the skin"
    assert no_resilient_text(dict(doc, best={"z_m": 0.0})) == ""
    assert no_resilient_text(dict(doc, resilience_enabled=False)) == ""
    assert no_resilient_text(None) == ""

    finished = {"running": False, "finished": True, "error": ""}
    note = colour_bar_note(finished, "F_star", doc)
    html = colour_bar_html(None, BY_KEY["F_star"], note)
    assert "No resilient port: 3 of 3 have a neighbour off the skin." in html
    assert NO_VALUES_YET not in html and "Run a search" not in html
    running = {"running": True, "finished": False, "error": ""}
    assert "Run a search" not in colour_bar_html(
        None, BY_KEY["F_star"], colour_bar_note(running, "F_star", None)
    )
    infeasible = dict(doc, ports=[_port(False, reason=REACH)] * 4)
    assert "none of the 4 ports simulated is feasible" in colour_bar_note(finished, "F", infeasible)
    # Before any search, the bar still invites one.
    assert colour_bar_note({"running": False, "finished": False, "error": ""}, "F", None) is None
    assert NO_VALUES_YET in colour_bar_html(None, BY_KEY["F"], None)


# ------------------------------------------------------------- the progress line (§5)
def test_no_time_estimate_before_five_results_and_none_from_the_start_up():
    assert ETA_MIN_RESULTS == 5
    # The case: 265 s of compiling, then 1 result: no "~211804 s left".
    assert eta_s(1, 1643, 265.0, (265.0, 1)) is None
    text = progress_text(1, 1643, 265.0, first=(265.0, 1))
    assert text == "Simulations: <b>1 / 1643</b> · 265 s" and "left" not in text
    for done in range(ETA_MIN_RESULTS):
        assert eta_s(done, 1643, 300.0, (265.0, 1)) is None
    # 5 results, 4 of them in the 2 s after the first: the rate is 2 /s, not 5 / 267 s.
    eta = eta_s(5, 1643, 267.0, (265.0, 1))
    assert eta == pytest.approx((1643 - 5) / 2.0)
    assert progress_text(5, 1643, 267.0, first=(265.0, 1)).endswith("· 267 s · ~14 min left")
    # Bounded by the search's average rate since its start.
    slow = eta_s(20, 100, 10.0, (9.9, 19))
    assert slow is None  # one result since the first: not a rate yet
    assert eta_s(20, 100, 10.0, (1.0, 1)) == pytest.approx(min(80 * 9.0 / 19, 80 * 10.0 / 20))
    assert eta_s(50, 100, 10.0, (1.0, 1)) <= 50 * 10.0 / 50
    assert progress_text(10, 40, 5.0, first=(1.0, 2)) == (
        "Simulations: <b>10 / 40</b> · 5 s · ~15 s left"
    )


def test_while_the_controller_compiles_the_line_says_so_with_the_time():
    text = progress_text(0, 175, 23.4, compiling=True)
    assert text == f"Simulations: <b>0 / 175</b> · {COMPILING} 23 s"
    assert "compiling the controller (first run only)…" in text
    # Once a result is in, compiling is over whatever the flag says.
    assert "compiling" not in progress_text(1, 175, 30.0, first=(30.0, 1), compiling=True)


def test_a_cold_numba_cache_is_told_apart_from_a_warm_one(tmp_path):
    from portopt_core.sim.controller_cache import controller_compiled

    # The session compiled the step (conftest): this process's cache is warm.
    assert controller_compiled() is True
    code = "from portopt_core.sim.controller_cache import controller_compiled as c; print(c())"
    env = {**__import__("os").environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


# ------------------------------------------------------------- a real search with no F*
def short_skin_case(folder: Path) -> Path:
    """The default case on a 1.8 cm skin slab round the tumour (z 1.6–3.4 cm), region
    z = 2.5 cm, α 100–120° step 10° (see the module): the scene file's path."""
    base = default_scene()
    t = base.torso
    slab = trimesh.creation.cylinder(radius=t.radius_m, height=0.018, sections=128)
    R = np.column_stack([t.alpha_zero_direction, np.cross(t.axis, t.alpha_zero_direction), t.axis])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(t.center_m) + 0.025 * np.asarray(t.axis)
    slab.apply_transform(M)
    slab.export(folder / "skin.stl")
    doc = base.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["skin"] = {"mesh": "skin.stl", "units": "m"}
    doc["tumor"]["contour_radius_m"] = 0.005  # inside the slab
    doc["region"].update(z_min_m=0.025, z_max_m=0.025, alpha_min_deg=100.0,
                         alpha_max_deg=120.0, alpha_step_deg=10.0)  # fmt: skip
    path = folder / "scene.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def short_search(tmp_path_factory):
    """``portopt search`` of the short-skin case in a new process: (stderr, document)."""
    folder = tmp_path_factory.mktemp("short-skin")
    scene = short_skin_case(folder)
    out = folder / "search.json"
    pr = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "search", "--scene", str(scene),
         "--workers", "2", "--quiet", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert pr.returncode == 0, pr.stderr
    return pr.stderr, json.loads(out.read_text()), scene


def test_every_neighbour_off_the_skin_is_said_in_the_cli_and_the_document(short_search):
    err, doc, _ = short_search
    assert doc["best"] is None and doc["best_plain"] is not None
    assert all(p["feasible"] for p in doc["ports"]) and len(doc["ports"]) == 3
    st = doc["stats"]
    assert st["no_resilient_reason"] == REASON
    assert REASON in err.splitlines()
    assert "best plain (not resilient)" in err
    # The figures behind it: each port's +1 cm neighbour (the first one tried) is off.
    for p in doc["ports"]:
        first = p["resilience"]["neighbours"][0]
        assert (first["z_m"], first["alpha_deg"]) == neighbours(p["z_m"], p["alpha_deg"])[0]
        assert first["feasible"] is False and "no skin there" in first["reason"]


def test_first_result_s_is_the_time_to_the_first_port(short_search):
    _, doc, _ = short_search
    st = doc["stats"]
    assert 0 < st["first_result_s"] <= st["wall_s"]


def test_the_case_report_says_why_there_is_no_resilient_port(short_search):
    from portopt_core.outputs.case_report import render_report

    _, doc, scene = short_search
    html = render_report(doc, load_scene(scene))
    assert "No resilient port: 3 of 3 have a neighbour off the skin" in html
    assert "not resilient</b>: a neighbour is infeasible" not in html


def test_the_page_after_the_search_says_why_and_ranks_by_f(short_search, tmp_path):
    from portopt_app.server import serve

    from portopt_core.search import key

    _, doc, scene_path = short_search
    app = serve(load_scene(scene_path), port=0, block=False, test_mode=True, workers=1,
                store_path=tmp_path / "runs.db")  # fmt: skip
    try:
        app.run_search(resilience=True)
        assert app.wait_until(
            lambda: app.state.document is not None and not app.runner.running, 180
        ), str(app.state.snapshot())
        line = "No resilient port: 3 of 3 have a neighbour off the skin."
        assert app.wait_until(lambda: line in app.search_panel.status.content, 10), (
            app.search_panel.status.content
        )
        assert app.wait_until(lambda: line in app.colour_bar.content, 10), app.colour_bar.content
        assert "no values yet" not in app.colour_bar.content
        assert "Run a search" not in app.colour_bar.content
        plain = app.state.document["best_plain"]
        app.select(key(plain["z_m"], plain["alpha_deg"]))
        panel = app.port_info.content
        assert "1st</b> of 3 ports simulated" in panel, panel
        assert "(by F)" in panel and "(by F*)" not in panel
    finally:
        app.stop()


@pytest.mark.parametrize("quiet", [True, False])
def test_a_search_on_a_cold_cache_says_it_compiles_the_controller(tmp_path, quiet):
    """A fresh install (an empty numba cache): the CLI says so at once, and its progress
    bar says it with the elapsed time until the first result; stopped then (SIGTERM)."""
    import os
    import re
    import signal
    import threading
    import time

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--no-resilience",
           "--z-min", "0", "--z-max", "0", "--alpha-min", "120", "--alpha-max", "120",
           "--workers", "1", "--out", str(tmp_path / "s.json")]  # fmt: skip
    cmd += ["--quiet"] if quiet else []
    pr = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    seen: list[str] = []
    want = (
        re.compile(r"compiling the controller \(first run only, ~1 min\)…\n")
        if quiet
        else re.compile(r"compiling the controller \(first run only\)… [1-9]\d* s")
    )

    def read() -> None:
        while chunk := pr.stderr.read1(4096):
            seen.append(chunk.decode(errors="replace"))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not want.search("".join(seen)):
            time.sleep(0.2)
        assert want.search("".join(seen)), "".join(seen)
    finally:
        pr.send_signal(signal.SIGTERM)
        pr.wait(60)
        reader.join(10)
