"""Faults inside a search: a port whose simulation raises, a QP that fails, a worker
process that dies (exit, SIGKILL, segfault). The search finishes, the faulty port is
marked with its reason, and every other port equals a clean run's exactly.

The faults are real: the ``PORTOPT_FAULT`` test hook is read by the real worker processes
(spawned, so they see it through their environment), which then really raise, really die,
or really hand the real QP solver constraints it cannot satisfy.
"""

from __future__ import annotations

import re

import pytest

from portopt_core.case.io import default_scene
from portopt_core.search import WorkerPool, key, run_search
from portopt_core.search.store import ResultStore
from portopt_core.testing import FAULT_ENV, FAULT_EXIT_CODE, parse_faults

#: 8 ports at z = 5 cm, α = 95..130°. With 2 workers the batches are
#: [95] [100] [105, 110] [115, 120] [125, 130]: single ports first, then pairs.
SCENE = default_scene().with_region(
    z_min_m=0.05, z_max_m=0.05, alpha_min_deg=95, alpha_max_deg=130, alpha_step_deg=5
)
FAULTS = {
    95.0: "kill",  # alone in its batch: dies twice, then marked
    100.0: "segv",
    105.0: "raise",
    110.0: "qpfail",  # the partner of a port whose simulation raises
    115.0: "exit",  # shares a batch with 120: the batch dies twice, is split, 120 survives
}


def _strip(p: dict) -> dict:
    return {k: v for k, v in p.items() if k != "rank"}  # rank depends on the other ports


@pytest.fixture(scope="module")
def clean() -> dict:
    res = run_search(SCENE, resilience=False, workers=2)
    assert not res.stats["faults"] and not res.stats["worker_deaths"]
    return {key(p["z_m"], p["alpha_deg"]): p for p in res.ports}


def test_fault_hook_is_parsed_strictly() -> None:
    assert parse_faults(None) == {}
    assert parse_faults("raise@0.05,100; exit@0,95") == {
        (0.05, 100.0): "raise",
        (0.0, 95.0): "exit",
    }
    with pytest.raises(ValueError, match=FAULT_ENV):
        parse_faults("explode@0,95")


def test_faulty_ports_are_marked_and_every_other_port_equals_a_clean_run(
    clean: dict, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture
) -> None:
    monkeypatch.setenv(FAULT_ENV, ";".join(f"{k}@0.05,{a:g}" for a, k in FAULTS.items()))
    seen: list[tuple[float, float]] = []
    res = run_search(
        SCENE,
        resilience=False,
        workers=2,
        on_result=lambda s, done, total: seen.append(key(s["z_m"], s["alpha_deg"])),
    )
    ports = {key(p["z_m"], p["alpha_deg"]): p for p in res.ports}
    assert sorted(ports) == sorted(clean), "every port is in the result"
    assert sorted(seen) == sorted(clean), "each port delivered exactly once"
    why = {a: ports[(0.05, a)]["reason"] for a in FAULTS}
    assert why[95.0] == "worker died while simulating this port (exit code -9, SIGKILL)"
    assert why[100.0] == "worker died while simulating this port (exit code -11, SIGSEGV)"
    assert why[115.0] == (f"worker died while simulating this port (exit code {FAULT_EXIT_CODE})")
    assert why[105.0].startswith("simulation error: RuntimeError: injected fault")
    assert "\n" not in why[105.0] and "Traceback" not in why[105.0]
    assert re.fullmatch(r"QP level [12] failed at step \d+", why[110.0]), why[110.0]
    for a in FAULTS:
        p = ports[(0.05, a)]
        assert p["feasible"] is False
        assert p["position_m"] == clean[(0.05, a)]["position_m"]
        if a != 110.0:
            assert p["metrics"] is None and p["fault"] in ("worker_died", "simulation_error")
    # The QP failure went through the engine's own path: a real (scored) run, no fault tag.
    assert "fault" not in ports[(0.05, 110.0)] and ports[(0.05, 110.0)]["steps"] > 0
    assert ports[(0.05, 110.0)]["feasible"] is False
    for k, p in ports.items():
        if k[1] not in FAULTS:
            assert _strip(p) == _strip(clean[k]), k
    st = res.stats
    assert st["faults"] == 4  # kill, segv, exit, raise (the QP failure is a real result)
    # kill and segv die twice alone; exit twice with its partner, then twice alone.
    assert st["worker_deaths"] >= 8 and 1 <= st["pool_restarts"] <= st["worker_deaths"]
    assert st["simulations"] == len(clean)
    # The traceback is on stderr (once per time the port ran: a batch that was running
    # beside a dying worker is redone), and only for the port that raised.
    err = capfd.readouterr().err
    logged = re.findall(r"simulation of z=(\S+) m, alpha=(\S+) deg raised:\nTraceback", err)
    assert logged and set(logged) == {("0.05", "105")}, err
    assert err.count("Traceback") == len(logged)


def test_fault_marked_ports_are_not_stored_so_a_rerun_retries_them(
    clean: dict, monkeypatch: pytest.MonkeyPatch, tmp_path
) -> None:
    two = SCENE.with_region(alpha_min_deg=120, alpha_max_deg=125)
    db = tmp_path / "s.db"
    monkeypatch.setenv(FAULT_ENV, "raise@0.05,120")
    first = run_search(two, resilience=False, workers=1, store_path=db)
    assert first.stats["faults"] == 1
    with ResultStore(db) as st:
        assert st.count() == 1
    monkeypatch.delenv(FAULT_ENV)
    again = run_search(two, resilience=False, workers=1, store_path=db)
    assert again.stats["reused"] == 1 and again.stats["simulations"] == 1
    for p in again.ports:
        assert _strip(p) == _strip(clean[key(p["z_m"], p["alpha_deg"])])


def test_a_warm_pool_survives_a_dying_worker_and_serves_the_next_search(clean: dict) -> None:
    # The hook is off here: the death is a worker killed from outside mid-search.
    import os
    import signal
    import time

    with WorkerPool(2, warm=None) as pool:
        assert pool.wait_ready(120)
        killed: list[int] = []

        def on_result(summary, done, total):
            if not killed:
                pid = next(iter(pool._executor._processes))  # a live worker of this pool
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        t0 = time.monotonic()
        res = run_search(SCENE, resilience=False, pool=pool, on_result=on_result)
        assert killed and res.stats["pool_restarts"] >= 1
        ports = {key(p["z_m"], p["alpha_deg"]): p for p in res.ports}
        # A worker killed from outside while idle or busy: its port is simply redone.
        assert {k: _strip(p) for k, p in ports.items()} == {k: _strip(p) for k, p in clean.items()}
        again = run_search(SCENE, resilience=False, pool=pool)
        assert again.stats["pool_restarts"] == 0
        assert [_strip(p) for p in again.ports] == [_strip(p) for p in res.ports]
        print(f"two searches on one pool with a worker killed: {time.monotonic() - t0:.1f} s")
