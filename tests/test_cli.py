"""The command line: contract of outputs, and one clear line + exit 2 for every bad input."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.cli import main

PORTOPT = [sys.executable, "-m", "portopt_core.cli"]
#: Searches run in this process (run()) use the session's warm worker pool (conftest.py).
SHARED_SEARCH_POOL = True


def run_process(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``portopt ARGS`` in a process of its own (the entry point, as a user runs it)."""
    return subprocess.run([*PORTOPT, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``portopt ARGS`` in this process (:func:`portopt_core.cli.main`), its exit code and
    its output as a process would give them; for what does not depend on the process."""
    out, err = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(list(args))
            except SystemExit as stop:  # argparse's refusals
                rc = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess([*PORTOPT, *args], rc, out.getvalue(), err.getvalue())


def scene_file(tmp_path: Path, mutate) -> str:
    doc = default_scene().to_dict()
    mutate(doc)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(doc))
    return str(p)


def _set(path: str, value):
    def f(doc):
        *head, last = path.split(".")
        d = doc
        for k in head:
            d = d[int(k)] if k.isdigit() else d[k]
        d[int(last) if last.isdigit() else last] = value

    return f


BAD_SCENES = [
    (_set("torso.radius_m", -0.1), "torso.radius_m must be > 0, got -0.1"),
    (_set("region.z_min_m", 0.2), "region"),
    (_set("region.z_step_m", 0), "region.z_step_m must be > 0"),
    (_set("torso.length_m", float("nan")), "torso.length_m"),
    (_set("torso.radius_m", "abc"), "torso.radius_m must be a number"),
    (_set("tumor.center_m", [2.0, 0.0, 0.1]), "tumor.center_m"),
    (_set("torso.colour", "red"), "unknown key 'colour' in torso"),
    (_set("schema", "portopt.scene/3"), "schema must be 'portopt.scene/1' or"),
]


@pytest.mark.parametrize(("mutate", "expected"), BAD_SCENES)
def test_bad_scene_exits_2_with_one_line(tmp_path: Path, mutate, expected: str) -> None:
    r = run("search", "--scene", scene_file(tmp_path, mutate), "--out", str(tmp_path / "o.json"))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert expected in lines[0]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o.json").exists()


BAD_FLAGS = [
    (["search", "--z-step", "0", "--out", "{o}"], "--z-step"),
    (["search", "--z-min", "0.1", "--z-max", "-0.1", "--out", "{o}"], "--z-m"),
    (["search", "--alpha-step", "nan", "--out", "{o}"], "--alpha-step"),
    (["search", "--z-min", "abc", "--out", "{o}"], "--z-min"),
    (["search", "--workers", "0", "--out", "{o}"], "--workers"),
    (["search", "--scene", "/nonexistent/scene.json", "--out", "{o}"], "not found"),
    (["search", "--out", "/nonexistent/dir/o.json"], "--out"),
    (["search", "--bogus", "--out", "{o}"], "--bogus"),
    (["search"], "--out"),
    (["simulate", "--z", "0.5", "--alpha", "90", "--out", "{o}"], "--z"),
    # An angle beyond one turn is a typo (1000 for 100), never wrapped to 280 (issue 9.4).
    (["simulate", "--z", "0.1", "--alpha", "1000", "--out", "{o}"], "error: --alpha must be"),
    (["simulate", "--z", "0.1", "--alpha", "-400", "--out", "{o}"], "error: --alpha must be"),
    (["export", "--run", "{o}", "--z", "0", "--alpha", "1000", "--out", "{o}"], "--alpha"),
    (["search", "--alpha-max", "1000", "--out", "{o}"], "error: --alpha-max must be"),
    (["search", "--alpha-min", "-361", "--out", "{o}"], "error: --alpha-min must be"),
    (["export", "--run", "/nonexistent.json", "--out", "{o}"], "--run"),
    (["serve", "--port", "99999"], "--port"),
]


@pytest.mark.parametrize(("argv", "expected"), BAD_FLAGS)
def test_bad_flags_exit_2_with_one_line(tmp_path: Path, argv: list[str], expected: str) -> None:
    r = run(*[a.replace("{o}", str(tmp_path / "o.json")) for a in argv])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert expected in lines[0]


def test_export_refuses_a_file_that_is_not_a_search(tmp_path: Path) -> None:
    p = tmp_path / "x.json"
    p.write_text(json.dumps({"schema": "portopt.scene/1"}))
    r = run("export", "--run", str(p), "--out", str(tmp_path / "port.json"))
    assert r.returncode == 2 and r.stderr.startswith("error: --run")


def test_scene_default_prints_a_valid_scene() -> None:
    r = run("scene", "--default")
    assert r.returncode == 0
    doc = json.loads(r.stdout)
    assert doc["schema"] == "portopt.scene/1"
    assert doc == default_scene().to_dict()


PORT_KEYS = {
    "z_m",
    "alpha_deg",
    "position_m",
    "direction",
    "feasible",
    "reason",
    "metrics",
    "resilience",
    "errors",
}
METRIC_KEYS = {"c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max", "F"}


def check_resilience_independently(port: dict) -> None:
    """Recompute Δ1..Δ6 and F* from the neighbours' aggregates, by hand."""
    keys = ["c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max"]
    m0 = port["metrics"]
    d = [max(abs(n["metrics"][k] - m0[k]) for n in port["resilience"]["neighbours"]) for k in keys]
    assert d == pytest.approx(port["resilience"]["deltas"], rel=1e-12, abs=0)
    c1, c2 = m0["c_mean"] * d[0], m0["c_max"] * d[1]
    d1, d2 = m0["dex_mean"] / d[2], m0["dex_min"] / d[3]
    s1, s2 = m0["s_mean"] * d[4], m0["s_max"] * d[5]
    f_star = -(1 / (c1 * c2)) * (d1 * d2) * (1 / (s1 * s2))
    assert port["resilience"]["F_star"] == pytest.approx(f_star, rel=1e-9)
    assert port["resilience"]["F_star"] == pytest.approx(m0["F"] / np.prod(d), rel=1e-9)


SMALL_REGION = (
    "--z-min",
    "-0.05",
    "--z-max",
    "0.0",
    "--z-step",
    "0.05",
    "--alpha-min",
    "95",
    "--alpha-max",
    "100",
    "--alpha-step",
    "5",
)


def test_small_search_end_to_end_through_the_cli(tmp_path: Path) -> None:
    """A 2×2 region with resilience: contract keys, neighbours, Table I, export."""
    out = tmp_path / "s.json"
    db = str(tmp_path / "s.db")
    r = run_process("search", *SMALL_REGION, "--workers", "2", "--out", str(out), "--store", db)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["schema"] == "portopt.search/1"
    assert {"scene", "ports", "best", "best_plain", "table", "stats"} <= doc.keys()
    assert {"simulations", "steps", "wall_s", "workers", "backend", "reused"} <= doc["stats"].keys()
    assert doc["stats"]["backend"] == "local" and doc["stats"]["workers"] == 2
    assert len(doc["ports"]) == 4
    # 4 ports + 48 neighbours, of which the ±5 cm/5° corners coincide with grid ports.
    assert doc["stats"]["simulations"] < 52
    for p in doc["ports"]:
        assert p.keys() >= PORT_KEYS
        assert {"rcm_max_m", "tip_max_m"} <= p["errors"].keys()
        if p["feasible"]:
            assert p["metrics"].keys() >= METRIC_KEYS
        res = p["resilience"]
        assert len(res["neighbours"]) == 12
        assert {"deltas", "F_star"} <= res.keys()
        for n in res["neighbours"]:
            assert {"z_m", "alpha_deg", "metrics"} <= n.keys()
        if res["F_star"] is not None:
            check_resilience_independently(p)
    names = [row["name"] for row in doc["table"]]
    assert "Optimal Location Not Resilient" in names
    for row in doc["table"]:
        assert {"name", "z_m", "alpha_deg", "metrics"} <= row.keys()
    # Re-running with the store reuses every simulation.
    out2 = tmp_path / "s2.json"
    r2 = run("search", *SMALL_REGION, "--out", str(out2), "--store", db)
    assert r2.returncode == 0, r2.stderr
    doc2 = json.loads(out2.read_text())
    assert doc2["stats"]["simulations"] == 0
    assert doc2["stats"]["reused"] == doc["stats"]["unique_locations"]
    assert [p["metrics"] for p in doc2["ports"]] == [p["metrics"] for p in doc["ports"]]
    # Export the resilient optimum (or the plain one) as portopt.port/1.
    port_json = tmp_path / "port.json"
    best = doc["best"] or doc["best_plain"]
    r3 = run(
        "export",
        "--run",
        str(out),
        "--z",
        str(best["z_m"]),
        "--alpha",
        str(best["alpha_deg"]),
        "--out",
        str(port_json),
    )
    assert r3.returncode == 0, r3.stderr
    port = json.loads(port_json.read_text())
    assert port["schema"] == "portopt.port/1"
    assert {
        "scene",
        "z_m",
        "alpha_deg",
        "position_base_m",
        "insertion_direction",
        "resilient",
        "metrics",
        "robot",
        "created",
        "software",
    } <= port.keys()
    assert {
        "c_mean",
        "c_max",
        "dex_mean",
        "dex_min",
        "s_mean",
        "s_max",
        "F",
        "F_star",
        "deltas",
    } <= port["metrics"].keys()


def test_simulate_writes_the_trajectory_contract(tmp_path: Path) -> None:
    out = tmp_path / "t.json"
    r = run("simulate", "--z", "0", "--alpha", "90", "--out", str(out))
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["schema"] == "portopt.trajectory/1"
    assert [p["name"] for p in doc["phases"]] == ["reach", "insert", "orient", "cut"]
    n = len(doc["q"])
    for k in ("tip_m", "tip_ref_m", "rcm_error_m", "c", "dex", "s"):
        assert len(doc[k]) == n
    assert len(doc["q"][0]) == 12
    assert {"lower", "upper"} <= doc["joint_limits"].keys()
    # The robot's clearance at every step (issue 11): exact at every step, so never above
    # the smallest link minimum the sweep found (it checks some steps, from above).
    assert len(doc["clearance_m"]) == n and len(doc["closest_pair_m"]) == n
    assert len(doc["closest_link"]) == n
    sweep_min = min(lc["min_m"] for lc in doc["clearance"]["links"])
    assert min(doc["clearance_m"]) <= sweep_min + 1e-9


def test_simulate_with_avoidance_records_the_steps_the_rows_steered(tmp_path: Path) -> None:
    """(0.15 m, 110°): lost to arm link 6 without the rows, feasible with them; the
    trajectory says at which steps a row bound (none over the replayed reach), the same
    count the port's summary gives."""
    out = tmp_path / "t.json"
    plain = tmp_path / "p.json"
    r = run("simulate", "--z", "0.15", "--alpha", "110", "--avoidance", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert run("simulate", "--z", "0.15", "--alpha", "110", "--out", str(plain)).returncode == 0
    doc, without = json.loads(out.read_text()), json.loads(plain.read_text())
    assert "avoidance_rows" not in without and not without["feasible"]
    rows = doc["avoidance_rows"]
    assert doc["feasible"] and len(rows) == len(doc["q"])
    n_reach = next(p["end"] - p["start"] for p in doc["phases"] if p["name"] == "reach")
    assert not any(rows[:n_reach]) and any(rows)


# ---- hostile files and failed writes ---------------------------------------------------


def _in_process(argv: list[str], capsys) -> tuple[int, str, str]:

    capsys.readouterr()
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_scene_check_refuses_hostile_files_with_one_error_line(tmp_path: Path, capsys) -> None:
    bomb = tmp_path / "bomb.json"
    bomb.write_text("[" * 200_000 + "]" * 200_000)
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(2 * 1024 * 1024)
    nul = tmp_path / "nan.json"
    nul.write_text(default_scene().to_json().replace('"length_m": 0.5', '"length_m": NaN'))
    cases = [
        (bomb, "is nested too deeply: 200000 levels"),
        (big, "is too large: 2097152 bytes (limit 1048576 bytes"),
        (nul, "torso.length_m must be a finite number, got NaN"),
        (tmp_path / "a\nb.json", "scene file not found: " + str(tmp_path) + "/a\\nb.json"),
    ]
    for path, expected in cases:
        rc, out, err = _in_process(["scene", "--check", str(path)], capsys)
        assert rc == 2 and out == "", (path, err)
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert expected in err


def test_a_failed_write_keeps_the_old_output_file(tmp_path: Path) -> None:
    # A real failure part-way through the write: files may grow to 512 bytes only
    # (RLIMIT_FSIZE; SIGXFSZ ignored so the write returns EFBIG instead of killing us).
    import resource
    import signal

    out = tmp_path / "scene_out.json"
    out.write_text('{"old": true}\n')

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (512, 512))

    r = subprocess.run(
        [*PORTOPT, "scene", "--default", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        preexec_fn=limit,
    )
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith(f"error: --out: cannot write {out}: File too large"), r.stderr
    assert r.stderr.count("\n") == 1
    assert out.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene_out.json"]


def test_a_result_that_cannot_be_written_is_saved_elsewhere(tmp_path: Path, monkeypatch) -> None:
    import tempfile

    from portopt_core.cli import _write_json
    from portopt_core.errors import InputError

    rescue_dir = tmp_path / "tmp"
    rescue_dir.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(rescue_dir))
    gone = tmp_path / "removed_meanwhile" / "result.json"  # checked at start, gone at the end
    doc = {"schema": "portopt.search/1", "ports": [1, 2, 3]}
    with pytest.raises(InputError) as info:
        _write_json(gone, doc)
    (saved,) = rescue_dir.iterdir()
    assert str(info.value) == (
        f"--out: cannot write {gone}: No such file or directory; the result was saved to {saved}"
    )
    assert json.loads(saved.read_text()) == doc
    assert saved.name.endswith("-result.json")


def test_export_refuses_a_malformed_search_document(tmp_path: Path, capsys) -> None:
    run_file = tmp_path / "run.json"
    doc = {"schema": "portopt.search/1", "scene": default_scene().to_dict(), "ports": [1, 2]}
    run_file.write_text(json.dumps(doc))
    argv = ["export", "--run", str(run_file), "--z", "0", "--alpha", "90"]
    rc, out, err = _in_process([*argv, "--out", str(tmp_path / "p.json")], capsys)
    assert rc == 2 and err.startswith("error: --run: malformed search document"), err
    run_file.write_text("[" * 100_000)
    rc, out, err = _in_process([*argv, "--out", str(tmp_path / "p.json")], capsys)
    assert rc == 2 and "nested too deeply" in err and err.count("\n") == 1, err
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["search", "--output", "x.json"],
         "error: unrecognized argument --output; did you mean --out? (see: portopt search --help)"),
        (["search", "--zmin", "0", "--out", "x.json"],
         "error: unrecognized argument --zmin; did you mean --z-min? (see: portopt search --help)"),
        (["export", "--run", "r.json", "--alfa", "3", "--out", "p.json"],
         "error: unrecognized argument --alfa; did you mean --alpha? (see: portopt export --help)"),
        (["import", "segmentation", "p", "--out", "d", "--tumour", "x"],
         "error: unrecognized argument --tumour; did you mean --tumor? "
         "(see: portopt import segmentation --help)"),
    ],
)  # fmt: skip
def test_an_unknown_flag_names_the_nearest_and_the_subcommands_help(argv, expected, capsys):
    """Issue 22 §5: the flag a user meant and the subcommand's help, before argparse's own
    "required" complaint (which, for --output, named --out as missing)."""
    rc, _out, err = _in_process(argv, capsys)
    assert rc == 2 and err.strip().splitlines() == [expected]


def test_the_search_summary_gives_the_port_in_the_flags_units(tmp_path, capsys):
    """Issue 22 §5: "z = 0.1 m, alpha = 100 deg (--z 0.1 --alpha 100)", as --z (metres)
    and --alpha take it, not "z = 10.0 cm"."""
    out = tmp_path / "s.json"
    rc, _o, err = _in_process(
        ["search", "--z-min", "0.1", "--z-max", "0.1", "--alpha-min", "100", "--alpha-max",
         "100", "--no-resilience", "--quiet", "--workers", "1", "--out", str(out)], capsys,
    )  # fmt: skip
    assert rc == 0
    doc = json.loads(out.read_text())
    b = doc["best_plain"]
    assert b is not None
    assert f"best port: z = {b['z_m']:g} m, alpha = {b['alpha_deg']:g} deg (--z {b['z_m']:g} " \
        f"--alpha {b['alpha_deg']:g})" in err
    assert " cm," not in err
