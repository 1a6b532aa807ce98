"""3D Slicer markups export (issue 12 §2): the document's structure against the checks of
Slicer's markups schema v1.0.3 (written here from the schema, read in the Slicer/Slicer
repository: Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json), the
frames (a point at a known place), and a round trip through the command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.outputs.slicer import CURVE_POINTS, slicer_markups
from portopt_core.search import run_search

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

_POINT3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_RGB = {
    "type": "array",
    "items": {"type": "number", "minimum": 0.0, "maximum": 1.0},
    "minItems": 3,
    "maxItems": 3,
}
#: The schema's checks that bear on what portopt writes (required keys, enums, tuple
#: sizes, value ranges), as the v1.0.3 schema states them.
MARKUPS_SCHEMA = {
    "$schema": "http://json-schema.org/draft-07/schema",
    "type": "object",
    "required": ["@schema", "markups"],
    "properties": {
        "@schema": {"type": "string"},
        "markups": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["type"],
                "properties": {
                    "type": {
                        "type": "string",
                        "enum": [
                            "Fiducial",
                            "Line",
                            "Angle",
                            "Curve",
                            "ClosedCurve",
                            "Plane",
                            "ROI",
                        ],
                    },
                    "name": {"type": "string"},
                    "coordinateSystem": {"type": "string", "enum": ["LPS", "RAS"]},
                    "coordinateUnits": {"type": "string", "enum": ["mm", "um"]},
                    "locked": {"type": "boolean"},
                    "fixedNumberOfControlPoints": {"type": "boolean"},
                    "labelFormat": {"type": "string"},
                    "controlPoints": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "properties": {
                                "id": {"type": "string"},
                                "label": {"type": "string"},
                                "description": {"type": "string"},
                                "associatedNodeID": {"type": "string"},
                                "position": _POINT3,
                                "orientation": {
                                    "type": "array",
                                    "items": {"type": "number"},
                                    "minItems": 9,
                                    "maxItems": 9,
                                },
                                "selected": {"type": "boolean"},
                                "locked": {"type": "boolean"},
                                "visibility": {"type": "boolean"},
                                "positionStatus": {
                                    "type": "string",
                                    "enum": ["undefined", "preview", "defined"],
                                },
                            },
                        },
                    },
                    "display": {
                        "type": "object",
                        "properties": {
                            "visibility": {"type": "boolean"},
                            "color": _RGB,
                            "pointLabelsVisibility": {"type": "boolean"},
                        },
                    },
                },
            },
        },
    },
}

#: RAS metres → base: a turn of 90° about the superior axis, then a shift [m].
TO_BASE = np.array(
    [[0.0, -1.0, 0.0, 0.40], [1.0, 0.0, 0.0, -0.20], [0.0, 0.0, 1.0, 0.05], [0, 0, 0, 1.0]]
)


def _framed_scene():
    doc = default_scene().to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["frame"] = {"to_base": TO_BASE.tolist()}
    doc["region"].update(
        z_min_m=0.0, z_max_m=0.05, z_step_m=0.05, alpha_min_deg=100.0, alpha_max_deg=100.0,
        alpha_step_deg=5.0,
    )  # fmt: skip
    return scene_from_dict(doc)


def _port(position_m, z=0.0, a=100.0):
    return {"z_m": z, "alpha_deg": a, "position_m": list(position_m)}


def test_the_document_passes_the_markups_schema_checks():
    scene = default_scene()
    doc = slicer_markups(_port(scene.torso.port(0.0, 100.0)), scene, True)
    jsonschema.validate(doc, MARKUPS_SCHEMA)
    assert doc["@schema"].endswith("markups-schema-v1.0.3.json#")
    kinds = [m["type"] for m in doc["markups"]]
    assert kinds == ["Fiducial", "Line", "Curve", "Fiducial"]
    points, line, curve, base = doc["markups"]
    # The robot's base: the scene's, at the base frame's origin (LPS mm: x, y negated).
    assert [p["label"] for p in base["controlPoints"]] == ["robot base"]
    assert base["controlPoints"][0]["position"] == [-0.0, -0.0, 0.0]
    assert base["description"].startswith("Dock the robot on the patient's right")
    assert [p["label"] for p in points["controlPoints"]] == [
        "port z +0.0 cm, alpha 100 deg",
        "tumour centre",
        "RCM",
    ]
    assert len(line["controlPoints"]) == 2 and 2 < len(curve["controlPoints"]) <= CURVE_POINTS
    for m in doc["markups"]:
        assert m["coordinateSystem"] == "LPS" and m["coordinateUnits"] == "mm"
        assert all(p["positionStatus"] == "defined" for p in m["controlPoints"])
        assert "robot base frame" in m["description"]
    # And a document the schema must refuse does fail (the checks can fail).
    bad = json.loads(json.dumps(doc))
    bad["markups"][0]["controlPoints"][0]["position"] = [1.0, 2.0]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, MARKUPS_SCHEMA)


def test_a_base_frame_point_is_written_with_x_and_y_negated_in_mm():
    scene = default_scene()
    doc = slicer_markups(_port([0.5, 0.1, 0.2]), scene, False)
    port = doc["markups"][0]["controlPoints"][0]["position"]
    assert np.allclose(port, [-500.0, -100.0, 200.0], atol=1e-9)
    tumour = doc["markups"][0]["controlPoints"][1]["position"]
    c = scene.tumor.center_m
    assert np.allclose(tumour, [-1000 * c[0], -1000 * c[1], 1000 * c[2]], atol=1e-9)


def test_a_case_from_an_image_is_written_in_its_patient_frame():
    """A point at a known place: base (0.5, 0.1, 0.2) m is RAS (0.3, −0.1, 0.15) m under
    TO_BASE (x_b = −A + 0.4, y_b = R − 0.2, z_b = S + 0.05), i.e. LPS (−300, 100, 150) mm."""
    scene = _framed_scene()
    doc = slicer_markups(_port([0.5, 0.1, 0.2]), scene, False)
    port = doc["markups"][0]["controlPoints"][0]["position"]
    assert np.allclose(port, [-300.0, 100.0, 150.0], atol=1e-9)
    assert "patient (image) frame" in doc["markups"][0]["description"]


def test_the_planned_tip_path_starts_at_the_port_and_reaches_the_tumour():
    scene = default_scene()
    p = scene.torso.port(0.0, 100.0)
    doc = slicer_markups(_port(p), scene, False)
    curve = np.array([c["position"] for c in doc["markups"][2]["controlPoints"]])
    lps = np.array([-1.0, -1.0, 1.0]) * 1000.0
    assert np.allclose(curve[0], p * lps, atol=1e-6)
    tumour = scene.tumor.center_m * lps
    near = np.min(np.linalg.norm(curve - tumour, axis=1))
    assert near < 1000.0 * 0.02  # the cut runs round the tumour, within its contour


@pytest.mark.slow
def test_round_trip_search_then_export_to_slicer_maps_back_to_the_port(tmp_path: Path):
    scene = _framed_scene()
    res = run_search(scene, workers=1, resilience=False).to_dict()
    run_path = tmp_path / "s.json"
    run_path.write_text(json.dumps(res))
    out = tmp_path / "port.mrk.json"
    r = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "export", "--run", str(run_path),
         "--format", "slicer", "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    jsonschema.validate(doc, MARKUPS_SCHEMA)
    lps_mm = np.array(doc["markups"][0]["controlPoints"][0]["position"])
    ras_m = lps_mm * np.array([-1.0, -1.0, 1.0]) / 1000.0
    back = TO_BASE[:3, :3] @ ras_m + TO_BASE[:3, 3]
    best = res["best"] or res["best_plain"]
    assert np.linalg.norm(back - np.array(best["position_m"])) < 1e-6
