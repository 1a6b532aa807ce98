"""The search's watchdog: a simulation that never returns is stopped and its port marked;
every other port equals a clean run's exactly.

The hang is real: the ``PORTOPT_FAULT`` hook makes the real worker process sleep for ever
inside that port's simulation, and the watchdog really kills it.
"""

from __future__ import annotations

import time

import pytest

from portopt_core.scene import default_scene
from portopt_core.search import FAULT_ENV, key, run_search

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
