"""`portopt search --dask` against a cluster started with Dask's own commands on loopback.

`dask scheduler` and `dask worker` run as separate processes, as a user would start
them; the search's results must equal a local run's exactly.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

REGION = ["--z-min", "0.0", "--z-max", "0.05", "--alpha-min", "95", "--alpha-max", "100"]


def _dask() -> list[str]:
    exe = shutil.which("dask") or str(Path(sys.executable).with_name("dask"))
    if not Path(exe).exists():
        pytest.skip("the dask command is not installed")
    return [exe]


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def test_search_on_a_dask_cli_cluster_equals_local(tmp_path: Path) -> None:
    sched_file = tmp_path / "scheduler.json"
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    sched = subprocess.Popen(
        [*_dask(), "scheduler", "--host", "127.0.0.1", "--port", "0",
         "--no-dashboard", "--scheduler-file", str(sched_file)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )  # fmt: skip
    worker = None
    try:
        t0 = time.monotonic()
        while not sched_file.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.2)
        assert sched_file.exists(), "the dask scheduler did not start"
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        worker = subprocess.Popen(
            [*_dask(), "worker", "--scheduler-file", str(sched_file), "--nworkers", "2",
             "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
        )  # fmt: skip
        cmd = [sys.executable, "-m", "portopt_core.cli", "search", *REGION, "--quiet"]
        r = subprocess.run(
            [*cmd, "--dask", address, "--out", str(tmp_path / "d.json")],
            capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
    finally:
        if worker is not None:
            _stop(worker)
        _stop(sched)
    r = subprocess.run(
        [*cmd, "--workers", "2", "--out", str(tmp_path / "l.json")],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    d = json.loads((tmp_path / "d.json").read_text())
    loc = json.loads((tmp_path / "l.json").read_text())
    assert d["stats"]["backend"] == "dask" and loc["stats"]["backend"] == "local"
    assert d["stats"]["simulations"] == loc["stats"]["simulations"] > 4  # neighbours too

    def strip(doc):
        return [{k: v for k, v in p.items() if k != "rank"} for p in doc["ports"]]

    assert strip(d) == strip(loc)  # exactly: same floats, same reasons
    assert d["best"] == loc["best"] and d["table"] == loc["table"]
