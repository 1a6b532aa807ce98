"""The search's watchdog: a simulation that never returns is stopped and its port marked;
every other port equals a clean run's exactly.

The hang is real: the ``PORTOPT_FAULT`` hook makes the real worker process sleep for ever
inside that port's simulation, and the watchdog really kills it.
"""

from __future__ import annotations

import time

import pytest

from portopt_core.case.io import default_scene
from portopt_core.search import key, run_search
from portopt_core.testing import FAULT_ENV

#: 4 ports at z = 5 cm, α = 95..110°; with 2 workers the batches are [95] [100] [105, 110].
SCENE = default_scene().with_region(
    z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95, alpha_max_deg=110, alpha_step_deg=5
)
TIMEOUT_S = 3.0


def _strip(p: dict) -> dict:
    return {k: v for k, v in p.items() if k != "rank"}


def test_a_hanging_port_is_stopped_marked_and_the_rest_equals_a_clean_run(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clean = {
        key(p["z_m"], p["alpha_deg"]): p
        for p in run_search(SCENE, resilience=False, workers=2).ports
    }
    # 105° hangs; it shares its batch with 110°, which must still get its real result.
    monkeypatch.setenv(FAULT_ENV, "hang@0.05,105")
    t0 = time.monotonic()
    res = run_search(SCENE, resilience=False, workers=2, port_timeout_s=TIMEOUT_S)
    wall = time.monotonic() - t0
    ports = {key(p["z_m"], p["alpha_deg"]): p for p in res.ports}
    assert sorted(ports) == sorted(clean)
    hung = ports[(0.05, 105.0)]
    assert hung["feasible"] is False and hung["fault"] == "timeout"
    assert hung["reason"] == (
        f"simulation timed out: no result after {TIMEOUT_S:g} s (its worker was stopped)"
    )
    for k, p in ports.items():
        if k != (0.05, 105.0):
            assert _strip(p) == _strip(clean[k]), k
    st = res.stats
    # The pair timed out (2 × 3 s) and was split; 105° alone timed out again (3 s).
    assert st["timeouts"] == 2 and st["faults"] == 1
    assert wall < 60, f"the watchdog took {wall:.0f} s"


def test_a_hung_batch_left_by_a_cancelled_search_is_stopped_by_the_pool_watchdog(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """On a warm pool (the app's), Cancel leaves running batches to finish; one that hangs
    would hold a worker for ever. The pool's watchdog stops it once overdue, between
    searches too, and the pool then serves the next search in full."""
    from portopt_core.search import WorkerPool

    rest = SCENE.with_region(
        z_min_m=0.05, z_max_m=0.05, alpha_min_deg=100, alpha_max_deg=110, alpha_step_deg=5
    )
    clean = {
        key(p["z_m"], p["alpha_deg"]): p
        for p in run_search(rest, resilience=False, workers=2).ports
    }
    monkeypatch.setenv(FAULT_ENV, "hang@0.05,95")  # seen by the pool's workers from spawn
    with WorkerPool(2, warm=None) as pool:
        assert pool.wait_ready()
        t0 = time.monotonic()
        first = run_search(
            SCENE.with_region(
                z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95, alpha_max_deg=95,
                alpha_step_deg=5,
            ),
            resilience=False, pool=pool, port_timeout_s=None,
            # Cancelled once the hung batch runs (a worker builds its Simulator, with
            # the collision model, before it announces the batch: 1.5-4 s).
            should_stop=lambda: (time.monotonic() - t0 > 1.0 and bool(pool.running_since()))
            or time.monotonic() - t0 > 60,
        )  # fmt: skip
        assert first.cancelled
        stale = pool.running_since()
        assert len(stale) == 1, "the hung batch still holds a worker after the cancel"
        ((tid, (pid, _, _)),) = stale.items()
        res = run_search(rest, resilience=False, pool=pool, port_timeout_s=TIMEOUT_S)
        ports = {key(p["z_m"], p["alpha_deg"]): p for p in res.ports}
        assert {k: _strip(p) for k, p in ports.items()} == {k: _strip(p) for k, p in clean.items()}
        # Between searches, the pool's watchdog stops the stale batch once overdue.
        deadline = time.monotonic() + 30
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(pid), "the worker of the stale hung batch was never stopped"
        assert tid in pool.stopped
        # The pool (broken by that kill) serves the next search in full.
        again = run_search(rest, resilience=False, pool=pool, port_timeout_s=TIMEOUT_S)
        assert {key(p["z_m"], p["alpha_deg"]): _strip(p) for p in again.ports} == {
            k: _strip(p) for k, p in clean.items()
        }
        assert again.stats["timeouts"] == 0


def _alive(pid: int) -> bool:
    psutil = pytest.importorskip("psutil")
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_a_workers_first_simulator_loads_the_compiled_step_before_any_port_is_timed() -> None:
    """A fresh process (as a spawned worker is) building its first Simulator leaves with
    numba's compiled step loaded: on a fresh install that is its ~50 s compile, which
    must not fall inside the first port's watchdog time (`pool._warm`)."""
    import json
    import subprocess
    import sys

    code = (
        "import json, sys\n"
        "from portopt_core.search import pool\n"
        "from portopt_core.sim import step_kernel\n"
        "from portopt_core.case.io import default_scene\n"
        "doc = default_scene().with_region(z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95,"
        " alpha_max_deg=110, alpha_step_deg=5).to_dict()\n"
        "before = len(step_kernel.step.signatures)\n"
        "pool._new_simulator(doc, {})\n"
        "print(json.dumps([before, len(step_kernel.step.signatures), pool._TRACKED]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    before, after, tracked = json.loads(out.stdout.strip().splitlines()[-1])
    assert before == 0 and after >= 1 and tracked
