"""The dask backend gives the same results as local workers (real LocalCluster, processes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

distributed = pytest.importorskip("distributed")

REGION = (
    "--z-min",
    "0.05",
    "--z-max",
    "0.05",
    "--alpha-min",
    "95",
    "--alpha-max",
    "100",
    "--alpha-step",
    "5",
    "--no-resilience",
)


def test_dask_backend_matches_local_workers(tmp_path: Path) -> None:
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    try:
        cmd = [sys.executable, "-m", "portopt_core.cli", "search", *REGION]
        r1 = subprocess.run(
            [
                *cmd,
                "--dask",
                cluster.scheduler_address,
                "--quiet",
                "--out",
                str(tmp_path / "d.json"),
            ],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r1.returncode == 0, r1.stderr
    finally:
        cluster.close()
    r2 = subprocess.run(
        [*cmd, "--workers", "2", "--quiet", "--out", str(tmp_path / "l.json")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r2.returncode == 0, r2.stderr
    d = json.loads((tmp_path / "d.json").read_text())
    loc = json.loads((tmp_path / "l.json").read_text())
    assert d["stats"]["backend"] == "dask" and loc["stats"]["backend"] == "local"
    assert [p["metrics"] for p in d["ports"]] == [p["metrics"] for p in loc["ports"]]


def test_unreachable_scheduler_is_a_clear_error(tmp_path: Path) -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "portopt_core.cli",
            "search",
            *REGION,
            "--dask",
            "tcp://127.0.0.1:1",
            "--out",
            str(tmp_path / "o.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --dask"), r.stderr


def test_a_port_that_raises_on_a_dask_worker_is_marked_and_the_rest_is_unaffected(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from portopt_core.case.io import default_scene
    from portopt_core.search import run_search, simulate_many
    from portopt_core.testing import FAULT_ENV

    scene = default_scene().with_region(
        z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95, alpha_max_deg=100, alpha_step_deg=5
    )
    # Set before the cluster starts: its worker processes inherit the environment.
    monkeypatch.setenv(FAULT_ENV, "raise@0.05,95")
    cluster = distributed.LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
    )
    try:
        res = run_search(scene, resilience=False, dask_address=cluster.scheduler_address)
    finally:
        cluster.close()
    bad, good = res.ports
    assert bad["alpha_deg"] == 95.0 and not bad["feasible"] and bad["fault"] == "simulation_error"
    assert bad["reason"].startswith("simulation error: RuntimeError: injected fault")
    monkeypatch.delenv(FAULT_ENV)
    (ref,) = simulate_many(scene, [(0.05, 100.0)])
    assert {k: v for k, v in good.items() if k not in ("rank", "resilience")} == ref
    assert res.stats["faults"] == 1 and res.stats["backend"] == "dask"


def test_a_search_over_robot_bases_on_dask_equals_local_workers() -> None:
    """Issue 21 §4: the (base, port) pairs of a two-base search are the same on a dask
    cluster as on local workers, every port block naming its base."""
    from portopt_core.case.io import default_scene
    from portopt_core.search import run_search

    scene = default_scene().with_region(
        z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95, alpha_max_deg=100, alpha_step_deg=5
    ).with_base_grid(dy_m=[0.0, 0.1, 0.1])
    cluster = distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    )
    try:
        d = run_search(scene, resilience=False, dask_address=cluster.scheduler_address)
    finally:
        cluster.close()
    loc = run_search(scene, resilience=False, workers=2)
    dd, ld = d.to_dict(), loc.to_dict()
    assert dd["stats"]["backend"] == "dask" and dd["stats"]["bases"] == 2
    assert dd["ports"] == ld["ports"] and dd["best"] == ld["best"]
    assert [p["base"]["offset"]["dy_m"] for p in dd["ports"]] == [0.0, 0.0, 0.1, 0.1]
