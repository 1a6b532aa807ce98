"""The port in bedside terms (issue 22 §2): depth, the shaft's angle to the skin normal,
and the port's place from the midline and the iliac crest, each at a known place on the
default case's torso cylinder (radius 11 cm, axis along world y through (0.55, 0, 0.10))."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.outputs.bedside import MIDLINE_TOL_M, bedside, bedside_words
from portopt_core.sim.task_plan import port_geometry


def test_a_port_on_the_top_of_the_cylinder_is_on_the_midline_at_its_depth_and_angle():
    scene = default_scene()
    g = port_geometry(scene, 0.0, 90.0)
    np.testing.assert_allclose(g.position_m, [0.55, 0.0, 0.21], atol=1e-12)
    b = bedside(scene, g.position_m, g.direction)
    tumour = np.asarray(scene.tumor.center_m)
    assert b["insertion_depth_m"] == pytest.approx(np.linalg.norm(tumour - g.position_m))
    # The skin normal is +z there: the angle is the shaft's from the vertical.
    up = -np.asarray(g.direction)
    assert b["shaft_angle_to_normal_deg"] == pytest.approx(math.degrees(math.acos(up[2])))
    assert b["side"] == "midline" and b["from_midline_m"] < MIDLINE_TOL_M


def test_the_flank_port_is_one_radius_from_the_midline_on_the_robots_side():
    scene = default_scene()
    g = port_geometry(scene, 0.0, 180.0)  # x = 0.55 − 0.11: the side facing the robot
    b = bedside(scene, g.position_m, g.direction)
    assert b["from_midline_m"] == pytest.approx(0.11, abs=1e-12)
    assert b["side"] == "patient's right"  # the body's right is world −x (docs/method.md)
    assert bedside(scene, *_pd(scene, 0.0, 0.0))["side"] == "patient's left"  # the far flank


def test_the_iliac_crest_level_moves_with_the_port_along_the_axis():
    scene = default_scene()
    lo = bedside(scene, *_pd(scene, 0.0, 100.0))
    hi = bedside(scene, *_pd(scene, 0.05, 100.0))
    assert hi["above_iliac_crest_m"] - lo["above_iliac_crest_m"] == pytest.approx(0.05, abs=1e-12)
    assert lo["above_iliac_crest_m"] > 0  # the renal level is above the crest
    words = bedside_words(hi)
    assert words.startswith(f"insert {hi['insertion_depth_m'] * 100:.1f} cm deep")
    assert "above the iliac crest" in words


def _pd(scene, z, a):
    g = port_geometry(scene, z, a)
    return g.position_m, g.direction


def test_the_export_the_slicer_file_and_the_report_carry_it(tmp_path):
    from portopt_core.cli import main

    run = tmp_path / "s.json"
    assert main(["search", "--z-min", "0.1", "--z-max", "0.1", "--alpha-min", "100",
                 "--alpha-max", "100", "--no-resilience", "--quiet", "--workers", "1",
                 "--out", str(run)]) == 0  # fmt: skip
    doc = json.loads(run.read_text())
    best = doc["best_plain"]
    scene = default_scene()
    want = bedside(scene, best["position_m"], best["direction"], best.get("normal"))
    out = tmp_path / "p.json"
    assert main(["export", "--run", str(run), "--z", "0.1", "--alpha", "100",
                 "--out", str(out)]) == 0  # fmt: skip
    assert json.loads(out.read_text())["bedside"] == want
    mrk = tmp_path / "p.mrk.json"
    assert main(["export", "--run", str(run), "--z", "0.1", "--alpha", "100",
                 "--format", "slicer", "--out", str(mrk)]) == 0  # fmt: skip
    point = json.loads(mrk.read_text())["markups"][0]["controlPoints"][0]
    assert point["description"].endswith(bedside_words(want))
    rep = tmp_path / "r.html"
    assert main(["report", "--run", str(run), "--out", str(rep)]) == 0
    assert "At the bedside" in rep.read_text()
