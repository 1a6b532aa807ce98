"""The scene's ``safety.clearance_m`` (issue 11): the whole-robot clearance margin [m].

Default 0.02 m, 0 allowed, finite and within 0..0.2 m. Accepted in /1 and /2 documents
without making a scene /2; written only when not the default, so every existing
document, its hash (the default scene's 164ed628fdaf9510) and the store's case key stay
what they were. Bad values are one ``error:`` line and exit 2 through the command line,
whether the JSON Schema or the dataclass refuses them.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import portopt_core.case.scene as scene_module
from portopt_core.case.io import default_scene, default_scene_path, load_scene, scene_from_json
from portopt_core.case.scene import (
    CLEARANCE_DEFAULT_M,
    CLEARANCE_MAX_M,
    SCHEMA,
    SCHEMA_JSON,
    SCHEMA_JSON_V2,
    SCHEMA_V2,
    Safety,
    Scene,
    scene_from_dict,
)
from portopt_core.cli import main
from portopt_core.errors import SceneError
from portopt_core.search.store import case_key

PORTOPT = [sys.executable, "-m", "portopt_core.cli"]
#: The default scene's hash before the margin existed (tests/test_mesh_scenes.py too).
DEFAULT_HASH = "164ed628fdaf9510"


def _doc(clearance: Any = None, schema: str = SCHEMA) -> dict[str, Any]:
    """The default scene's document, with ``safety.clearance_m`` set unless None."""
    doc = copy.deepcopy(default_scene().to_dict())
    doc["schema"] = schema
    if clearance is not None:
        doc["safety"] = {"clearance_m": clearance}
    return doc


def _write(tmp_path: Path, doc: dict[str, Any], name: str = "scene.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


# ---- values ---------------------------------------------------------------------------


def test_the_default_margin_is_two_centimetres_and_the_limits_are_named() -> None:
    assert CLEARANCE_DEFAULT_M == 0.02 and CLEARANCE_MAX_M == 0.2
    assert Safety().clearance_m == 0.02
    s = default_scene()
    assert isinstance(s.safety, Safety) and s.safety.clearance_m == 0.02
    # A document without the key gets the default, as does a Scene built without it.
    assert "safety" not in s.to_dict()
    assert scene_from_dict(_doc()).safety.clearance_m == 0.02
    bare = Scene(s.name, s.torso, s.organs, s.tumor, s.region, s.robot, s.task, s.description)
    assert bare.safety == Safety() and bare == s
    # The schema's bound is the same constant (one limit, two ways in).
    for schema in (SCHEMA_JSON, SCHEMA_JSON_V2):
        prop = schema["properties"]["safety"]
        assert prop["additionalProperties"] is False
        assert prop["properties"]["clearance_m"]["minimum"] == 0
        assert prop["properties"]["clearance_m"]["maximum"] == CLEARANCE_MAX_M
        assert "safety" not in schema["required"]


@pytest.mark.parametrize("value", [0, 0.0, 0.005, 0.2, 1])
def test_margins_within_zero_to_the_maximum_are_accepted(value: float) -> None:
    if value == 1:  # an integer is a number too, but 1 m is beyond the limit
        with pytest.raises(SceneError, match=r"^safety\.clearance_m must be <= 0\.2, got 1"):
            scene_from_dict(_doc(value))
        return
    s = scene_from_dict(_doc(value))
    assert s.safety.clearance_m == value and isinstance(s.safety.clearance_m, float)
    assert Safety(value).clearance_m == value


def test_zero_is_accepted_and_is_not_the_default() -> None:
    s = scene_from_dict(_doc(0))
    assert s.safety.clearance_m == 0.0
    assert s != default_scene()
    assert s.to_dict()["safety"] == {"clearance_m": 0.0}


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (-0.1, "safety.clearance_m must be >= 0, got -0.1 (units: metres)"),
        (-1e-12, "safety.clearance_m must be >= 0, got -1e-12 (units: metres)"),
        (0.3, "safety.clearance_m must be <= 0.2, got 0.3 (units: metres)"),
        (0.2000001, "safety.clearance_m must be <= 0.2, got 0.2000001 (units: metres)"),
        ("abc", "safety.clearance_m must be a number, got 'abc'"),
        (True, "safety.clearance_m must be a number, got true"),
        (None, "safety.clearance_m must be a number, got null"),
        ([0.02], "safety.clearance_m must be a number, got [0.02]"),
    ],
)
def test_bad_margins_are_refused_alike_by_the_schema_and_the_dataclass(
    value: Any, expected: str
) -> None:
    # The JSON-Schema path (a document), in both versions ...
    for schema in (SCHEMA, SCHEMA_V2):
        doc = _doc(schema=schema)
        doc["safety"] = {"clearance_m": value}
        with pytest.raises(SceneError) as err:
            scene_from_dict(doc)
        assert str(err.value) == expected
    # ... and the dataclass path (the API, no schema): the same one line.
    with pytest.raises(SceneError) as err:
        Safety(value)
    assert str(err.value) == expected
    assert "\n" not in expected


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_margins_are_refused(value: float) -> None:
    with pytest.raises(SceneError, match=r"^safety\.clearance_m must be a finite number"):
        Safety(value)
    with pytest.raises(SceneError, match=r"^safety\.clearance_m must be a finite number"):
        scene_from_dict(_doc(value))
    text = json.dumps(_doc(0.05)).replace('"clearance_m": 0.05', '"clearance_m": NaN')
    with pytest.raises(SceneError, match=r"^safety\.clearance_m must be a finite number, got NaN"):
        scene_from_json(text)


def test_the_safety_object_is_strict() -> None:
    doc = _doc()
    doc["safety"] = {"clearance_m": 0.03, "clearance": 0.03}
    with pytest.raises(SceneError, match=r"^unknown key 'clearance' in safety"):
        scene_from_dict(doc)
    doc["safety"] = {"clearence_m": 0.03}
    with pytest.raises(
        SceneError, match=r"^unknown key 'clearence_m' in safety \(did you mean 'clearance_m'\?\)$"
    ):
        scene_from_dict(doc)
    doc["safety"] = 0.03
    with pytest.raises(SceneError, match=r"^safety must be an object, got 0\.03"):
        scene_from_dict(doc)
    # An empty object is the default.
    doc["safety"] = {}
    assert scene_from_dict(doc).safety == Safety()
    with pytest.raises(SceneError, match=r"^safety must be a Safety, got float"):
        s = default_scene()
        Scene(s.name, s.torso, s.organs, s.tumor, s.region, safety=0.03)  # type: ignore[arg-type]


# ---- versions and serialisation -------------------------------------------------------


def test_a_v1_document_with_a_margin_stays_v1() -> None:
    s = scene_from_dict(_doc(0.05))
    assert not s.uses_v2 and s.schema == SCHEMA
    doc = s.to_dict()
    assert doc["schema"] == SCHEMA and doc["safety"] == {"clearance_m": 0.05}
    # A /2 document holding only /1 fields and a margin is written back as /1 (same case).
    t = scene_from_dict(_doc(0.05, schema=SCHEMA_V2))
    assert t == s and t.schema == SCHEMA and t.hash() == s.hash()


def test_a_non_default_margin_round_trips_through_to_dict() -> None:
    s = scene_from_dict(_doc(0.035))
    doc = s.to_dict()
    assert doc["safety"] == {"clearance_m": 0.035}
    back = scene_from_dict(json.loads(json.dumps(doc)))
    assert back == s and back.safety.clearance_m == 0.035
    assert back.to_dict() == doc and back.hash() == s.hash() and hash(back) == hash(s)


def test_a_non_default_margin_round_trips_through_a_file(tmp_path: Path) -> None:
    s = scene_from_dict(_doc(0.1))
    path = tmp_path / "s.json"
    path.write_text(s.to_json())
    back = load_scene(path)
    assert back.safety.clearance_m == 0.1 and back == s and back.hash() == s.hash()
    assert json.loads(path.read_text())["safety"] == {"clearance_m": 0.1}


def test_the_default_margin_is_never_written_and_keeps_every_hash(tmp_path: Path) -> None:
    s = default_scene()
    assert s.hash() == DEFAULT_HASH
    # Written out explicitly, the default is the same scene, hash and case key ...
    explicit = scene_from_dict(_doc(0.02))
    assert explicit == s and explicit.hash() == DEFAULT_HASH
    assert explicit.to_dict() == s.to_dict() and "safety" not in explicit.to_dict()
    assert case_key(explicit.to_dict(), {}) == case_key(s.to_dict(), {})
    # ... and the scene writes the same sections the shipped file has (no new one).
    shipped = json.loads(default_scene_path().read_text())
    assert "safety" not in shipped and list(s.to_dict()) == list(shipped)


def test_a_different_margin_is_a_different_scene_and_case() -> None:
    s = default_scene()
    hashes = {scene_from_dict(_doc(v)).hash() for v in (0.0, 0.01, 0.021, 0.2)}
    assert DEFAULT_HASH not in hashes and len(hashes) == 4
    other = scene_from_dict(_doc(0.03))
    assert other != s and hash(other) != hash(s)
    assert case_key(other.to_dict(), {}) != case_key(s.to_dict(), {})


# ---- the command line -----------------------------------------------------------------


BAD_CLI = [
    (-0.1, "error: safety.clearance_m must be >= 0, got -0.1"),
    (0.3, "error: safety.clearance_m must be <= 0.2, got 0.3"),
    ("abc", "error: safety.clearance_m must be a number, got 'abc'"),
]


def _assert_one_error(r: subprocess.CompletedProcess, expected: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(expected), r.stderr
    assert r.stdout == ""


@pytest.mark.parametrize(("value", "expected"), BAD_CLI)
def test_a_bad_margin_through_a_real_process_is_one_error_line(
    tmp_path: Path, value: Any, expected: str
) -> None:
    path = _write(tmp_path, _doc(value))
    out = tmp_path / "o.json"
    for argv in (
        ["scene", "--check", str(path)],
        ["search", "--scene", str(path), "--out", str(out), "--quiet"],
    ):
        r = subprocess.run([*PORTOPT, *argv], capture_output=True, text=True, timeout=300)
        _assert_one_error(r, expected)
    assert not out.exists()


@pytest.mark.parametrize(("value", "expected"), BAD_CLI)
def test_a_bad_margin_refused_by_the_dataclass_reaches_the_cli_as_one_line(
    tmp_path: Path,
    value: Any,
    expected: str,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # Without the JSON Schema the dataclass refuses the value: the same single line.
    monkeypatch.setattr(scene_module, "_check_document", lambda doc: None)
    for schema in (SCHEMA, SCHEMA_V2):
        path = _write(tmp_path, _doc(value, schema=schema))
        capsys.readouterr()
        rc = main(["scene", "--check", str(path)])
        out, err = capsys.readouterr()
        assert rc == 2 and out == "", err
        assert err.startswith(expected) and err.count("\n") == 1, err
        assert "Traceback" not in err


def test_a_good_margin_passes_the_check_and_is_written_by_scene_out(tmp_path: Path) -> None:
    path = _write(tmp_path, _doc(0.0))
    out = tmp_path / "out.json"
    r = subprocess.run(
        [*PORTOPT, "scene", "--check", str(path), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    written = json.loads(out.read_text())
    assert written["schema"] == SCHEMA and written["safety"] == {"clearance_m": 0.0}
    assert load_scene(out) == scene_from_dict(_doc(0.0))


# ---- the avoidance rows' influence distance (issue 20) -------------------------------

BAD_INFLUENCE = [
    (0.02, "safety.influence_m must be > safety.clearance_m (0.02), got 0.02 (units: metres)"),
    (0.01, "safety.influence_m must be > safety.clearance_m (0.02), got 0.01 (units: metres)"),
    (0.31, "safety.influence_m must be <= 0.3, got 0.31 (units: metres)"),
    ("abc", "safety.influence_m must be a number, got 'abc'"),
    (True, "safety.influence_m must be a number, got true"),
]


def test_the_influence_distance_defaults_to_the_margin_plus_five_centimetres() -> None:
    assert Safety().influence_m is None
    assert Safety().influence_distance_m == pytest.approx(CLEARANCE_DEFAULT_M + 0.05)
    assert Safety(clearance_m=0.1).influence_distance_m == pytest.approx(0.15)
    assert Safety(influence_m=0.3).influence_distance_m == 0.3
    # A margin within 5 cm of the largest influence keeps a valid default.
    assert Safety(clearance_m=CLEARANCE_MAX_M).influence_distance_m <= 0.3


@pytest.mark.parametrize(("value", "expected"), BAD_INFLUENCE)
def test_a_bad_influence_distance_is_one_line_naming_the_field(value: Any, expected: str) -> None:
    for schema in (SCHEMA, SCHEMA_V2):
        doc = _doc(schema=schema)
        doc["safety"] = {"clearance_m": CLEARANCE_DEFAULT_M, "influence_m": value}
        with pytest.raises(SceneError) as err:
            scene_from_dict(doc)
        assert str(err.value) == expected
    with pytest.raises(SceneError) as err:
        Safety(influence_m=value)
    assert str(err.value) == expected


def test_the_influence_distance_is_checked_against_the_scenes_own_margin() -> None:
    assert Safety(clearance_m=0.0, influence_m=0.01).influence_distance_m == 0.01
    with pytest.raises(SceneError, match=r"> safety\.clearance_m \(0\.1\), got 0\.05"):
        Safety(clearance_m=0.1, influence_m=0.05)


def test_an_influence_distance_round_trips_and_the_default_is_not_written(tmp_path: Path) -> None:
    doc = _doc(schema=SCHEMA)
    doc["safety"] = {"clearance_m": CLEARANCE_DEFAULT_M, "influence_m": 0.1}
    s = scene_from_dict(doc)
    assert s.safety.influence_m == 0.1 and s.to_dict()["safety"]["influence_m"] == 0.1
    assert s.to_dict()["schema"] == SCHEMA  # allowed in /1: it stays /1
    assert load_scene(_write(tmp_path, s.to_dict())) == s
    assert s != default_scene()
    assert "influence_m" not in json.dumps(default_scene().to_dict())
    assert default_scene().hash() == DEFAULT_HASH


def test_a_bad_influence_distance_through_a_real_process_is_one_error_line(tmp_path: Path) -> None:
    doc = _doc()
    doc["safety"] = {"clearance_m": 0.05, "influence_m": 0.04}
    r = subprocess.run(
        [*PORTOPT, "scene", "--check", str(_write(tmp_path, doc))],
        capture_output=True,
        text=True,
        timeout=300,
    )
    _assert_one_error(r, "error: safety.influence_m must be > safety.clearance_m (0.05), got 0.04")
