"""The typed search document (``portopt_core.search.document``) on stored outputs of real
searches: the default case, the mesh phantom and an imported segmentation.

Checked: reading a file ``portopt search --out`` wrote and writing it back gives the same
bytes; every typed field holds the value of its JSON key (records, lists, numbers as
parsed); keys the records do not model are kept in place; a mistyped value is refused
with its path; the export reads the same port through it.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest

from portopt_core.errors import InputError
from portopt_core.outputs.export import find_port, port_document, search_entry
from portopt_core.search.document import (
    JSON_INDENT,
    PortEntry,
    SearchDocument,
    SearchDocumentError,
    as_search_document,
)

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

CASES = ("default", "mesh-phantom", "imported")


def _cli(*args: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", *args], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr


def _search(out: Path, *args: str) -> Path:
    """A small real search (1 worker, z = 0) written by the command line."""
    _cli("search", *args, "--z-min", "0", "--z-max", "0", "--workers", "1", "--quiet",
         "--out", str(out))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def default_search(tmp_path_factory) -> Path:
    """Two ports of the default case with their 12 neighbours each (Table I has both
    optima)."""
    out = tmp_path_factory.mktemp("default") / "s.json"
    return _search(out, "--alpha-min", "95", "--alpha-max", "100", "--alpha-step", "5")


@pytest.fixture(scope="module", params=CASES)
def stored(request, tmp_path_factory) -> Path:
    """The stored output of a search of each case (a few ports each; the mesh cases
    without resilience: each port's block is null)."""
    if request.param == "default":
        return request.getfixturevalue("default_search")
    root = tmp_path_factory.mktemp(request.param)
    if request.param == "mesh-phantom":
        _cli("scene", "--example", "mesh-phantom", "--out", str(root / "case"))
        return _search(root / "s.json", "--scene", str(root / "case" / "scene.json"),
                       "--alpha-min", "120", "--alpha-max", "125", "--alpha-step", "5",
                       "--no-resilience")  # fmt: skip
    # A TotalSegmentator folder of tests/test_imaging.py's synthetic patient, imported.
    pytest.importorskip("nibabel")
    from test_imaging import _grid, _save_folder

    A, shape = _grid(6.0)
    src = _save_folder(root / "ts", A, shape)
    _cli("import", "segmentation", str(src), "--out", str(root / "case"), "--tumor", "tumour")
    return _search(root / "s.json", "--scene", str(root / "case" / "scene.json"),
                   "--alpha-min", "110", "--alpha-max", "110", "--no-resilience")  # fmt: skip


def _check_record(record, d: dict, where: str) -> None:
    """Every modelled field of ``record`` equals the value of its key in ``d`` (None when
    the key is absent), recursively; the other keys are its ``extra``, in ``d``'s order."""
    modelled = set()
    for f in fields(record):
        if "codec" not in f.metadata:
            continue
        modelled.add(f.name)
        got, want = getattr(record, f.name), d.get(f.name)
        path = f"{where}.{f.name}"
        assert record.has(f.name) == (f.name in d), path
        if want is None:
            assert got is None, path
        elif isinstance(want, dict) and f.name not in ("scene", "controller"):
            _check_record(got, want, path)
        elif isinstance(want, list) and want and isinstance(want[0], dict):
            assert len(got) == len(want), path
            for i, (g, w) in enumerate(zip(got, want, strict=True)):
                _check_record(g, w, f"{path}[{i}]")
        elif isinstance(want, list):
            assert isinstance(got, tuple) and list(got) == want, path
        else:
            assert got == want and type(got) is type(want), path
    assert record.extra == {k: v for k, v in d.items() if k not in modelled}, where
    assert record.key_order == tuple(d), where


def test_a_stored_output_is_written_back_byte_for_byte(stored):
    text = stored.read_bytes()
    doc = SearchDocument.from_json(text)
    assert doc.to_json().encode("utf-8") == text
    raw = json.loads(text)
    assert doc.to_dict() == raw
    # The writer's options: those of the file the command wrote.
    assert json.dumps(raw, indent=JSON_INDENT, allow_nan=False) + "\n" == text.decode("utf-8")


def test_typed_fields_hold_the_documents_values(stored):
    raw = json.loads(stored.read_bytes())
    doc = SearchDocument.from_dict(raw)
    _check_record(doc, raw, "document")
    # The names a reader uses, spelled out once.
    p, q = doc.ports[0], raw["ports"][0]
    assert (p.z_m, p.alpha_deg, p.feasible, p.reason) == (
        q["z_m"], q["alpha_deg"], q["feasible"], q["reason"]
    )  # fmt: skip
    assert p.key == (q["z_m"], q["alpha_deg"]) and list(p.position_m) == q["position_m"]
    assert q["metrics"]["F"] == p.metrics.F and p.errors.rcm_max_m == q["errors"]["rcm_max_m"]
    assert p.clearance.min_m == q["clearance"]["min_m"] == q["metrics"]["clearance_m"]
    assert [lc.margin_m for lc in p.clearance.links] == [
        lc["margin_m"] for lc in q["clearance"]["links"]
    ]
    assert p.organs.binding().name == q["errors"]["organ"]
    assert doc.stats.simulations == raw["stats"]["simulations"]
    assert doc.stats.backend == "local" and doc.stats.workers == 1
    if raw["resilience_enabled"]:
        r = q["resilience"]
        assert p.F_star == r["F_star"] and list(p.resilience.deltas) == r["deltas"]
        assert len(p.resilience.neighbours) == 12
        assert r["neighbours"][3]["metrics"]["F"] == p.resilience.neighbours[3].metrics.F
        # ``best`` is slim: its block has no neighbours.
        assert doc.best.resilience.neighbours is None
        assert not doc.best.resilience.has("neighbours")
    else:
        assert p.resilience is None and p.has("resilience")
    assert [r.name for r in doc.table] == [r["name"] for r in raw["table"]]


def test_the_export_reads_the_same_port_through_the_document(stored):
    raw = json.loads(stored.read_bytes())
    doc = SearchDocument.from_dict(raw)
    from portopt_core.case.scene import scene_from_dict

    scene = scene_from_dict(raw["scene"])
    best = raw["best"] or raw["best_plain"]
    where = (best["z_m"], best["alpha_deg"])
    entry = next(q for q in raw["ports"] if (q["z_m"], q["alpha_deg"]) == where)
    assert search_entry(raw, best["z_m"], best["alpha_deg"]) == entry
    assert doc.entry(best["z_m"], best["alpha_deg"]) == PortEntry.from_dict(entry)
    port, is_best = find_port(raw, best["z_m"], best["alpha_deg"])
    assert port == entry and is_best == (raw["best"] is not None)
    assert find_port(doc, best["z_m"], best["alpha_deg"]) == (port, is_best)
    typed = port_document(doc.entry(best["z_m"], best["alpha_deg"]), scene, is_best, "t")
    assert typed == port_document(entry, scene, is_best, "t")
    assert typed["position_base_m"] == entry["position_m"]


@pytest.fixture(scope="module")
def default_doc(default_search) -> dict:
    return json.loads(default_search.read_bytes())


def _decorated(raw: dict) -> dict:
    """``raw`` with keys no record models, at every level, between the modelled ones, and a
    refined optimum and lattice (``--refine``) beside them."""
    doc = {}
    for k, v in raw.items():
        doc[k] = v
        if k == "scene_hash":
            doc["made_by"] = {"tool": "a later portopt", "n": [1, 2.50, None]}
    port = doc["ports"][0]
    port["cart"] = {"xyz_m": [0.0, 0.1, 0.0], "rpy_deg": [0, 0, 90]}
    port["metrics"] = {"future_m": 1e-300, **port["metrics"], "last": -0.0}
    port["clearance"]["links"][1]["note"] = "kept"
    port["organs"]["organs"][0]["extra_part"] = None
    port["resilience"] = {
        "deltas": [1.5, 2, 3e-17, 4.0, 5.0, 6.0], "F_star": -1.0e28, "infeasible_neighbours": 0,
        "neighbours": [{"z_m": 0.01, "alpha_deg": 101, "feasible": True, "reason": "",
                        "metrics": {"F": -2.0}, "extrapolated": True, "why": "kept"}] * 12,
    }  # fmt: skip
    doc["stats"]["new_counter"] = 7
    doc["best_refined"] = {**copy.deepcopy(port), "z_m": 0.01, "alpha_deg": 101.0}
    doc["refined"] = {"z_step_m": 0.01, "alpha_step_deg": 1.0, "seeds": [[0.0, 100.0]],
                      "ports": [{"z_m": 0.02, "alpha_deg": 101.0, "feasible": True, "F": -1.0,
                                 "F_star": None, "new": 1}]}  # fmt: skip
    return doc


def test_keys_no_record_models_are_kept_in_place(default_doc):
    raw = _decorated(copy.deepcopy(default_doc))
    text = json.dumps(raw, indent=JSON_INDENT, allow_nan=False) + "\n"
    doc = SearchDocument.from_json(text)
    assert doc.to_json() == text
    _check_record(doc, raw, "document")
    p = doc.ports[0]
    assert p.extra["cart"] == {"xyz_m": [0.0, 0.1, 0.0], "rpy_deg": [0, 0, 90]}
    assert p.metrics.extra == {"future_m": 1e-300, "last": -0.0}
    assert p.metrics.key_order[0] == "future_m" and p.metrics.key_order[-1] == "last"
    assert p.clearance.links[1].extra == {"note": "kept"}
    assert p.resilience.deltas[1] == 2 and type(p.resilience.deltas[1]) is int  # as parsed
    assert doc.extra == {"made_by": raw["made_by"]} and doc.stats.extra["new_counter"] == 7
    # A lattice port is kept whole only as the refined optimum.
    assert doc.entry(0.01, 101.0) == doc.best_refined and doc.is_optimum(doc.best_refined)
    assert doc.entry(0.02, 101.0) is None and doc.refined.ports[0].extra == {"new": 1}
    # The records own their values: changing the source after reading changes nothing.
    raw["ports"][0]["cart"]["xyz_m"][0] = 9.0
    assert doc.to_json() == text


def test_absent_and_null_keys_and_records_built_in_code(default_doc):
    p = PortEntry.from_dict({**default_doc["ports"][0], "resilience": None})
    assert p.has("resilience") and p.resilience is None  # null: written back as null
    assert not p.has("normal") and p.normal is None  # absent: not written
    assert "normal" not in p.to_dict() and p.to_dict()["resilience"] is None
    assert not PortEntry.from_dict({}) and PortEntry.from_dict({"rank": 1})
    built = PortEntry(z_m=0.05, alpha_deg=120.0, feasible=True)
    assert built.to_dict() == {"z_m": 0.05, "alpha_deg": 120.0, "feasible": True}
    assert as_search_document(default_doc).to_dict() == default_doc


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["ports"][0]["clearance"]["links"][2].update(min_m="0.1"),
         "ports[0].clearance.links[2].min_m: expected a number, got '0.1'"),
        (lambda d: d["ports"][0].update(feasible=1), "ports[0].feasible: expected true or false"),
        (lambda d: d["ports"][0].update(metrics=[1.0]), "ports[0].metrics: expected an object"),
        (lambda d: d["ports"].insert(1, 3), "ports[1]: expected an object, got 3"),
        (lambda d: d["stats"].update(steps=1.5), "stats.steps: expected an integer, got 1.5"),
        (lambda d: d.update(schema="portopt.scene/1"),
         "expected a 'portopt.search/1' document, got schema 'portopt.scene/1'"),
    ],
)  # fmt: skip
def test_a_mistyped_value_is_refused_with_its_path(default_doc, change, message):
    raw = copy.deepcopy(default_doc)
    change(raw)
    with pytest.raises(SearchDocumentError) as err:
        SearchDocument.from_dict(raw)
    assert message in str(err.value)
    # An input error (the CLI's one error line), and a TypeError (a malformed document).
    assert isinstance(err.value, InputError) and isinstance(err.value, TypeError)
