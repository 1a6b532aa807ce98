"""How one port's simulation is run so that an exception marks only that port, and the
summary of such a port (its fault)."""

from __future__ import annotations

import os
import sys
import traceback

from .. import testing
from ..case.scene import Scene
from ..sim.simulate import Simulator
from .summary import Key, key, summarise


def injected_faults() -> dict[Key, str]:
    """The faults the test harness injects, by port: empty unless testing is enabled
    (:func:`portopt_core.testing.requested_faults`). Read by the workers at every batch."""
    return {key(z, a): kind for (z, a), kind in testing.requested_faults().items()}


def fault_summary(scene: Scene, z_m: float, alpha_deg: float, reason: str, kind: str) -> dict:
    """The summary of a port whose simulation could not finish: infeasible, with its
    reason; ``fault`` names the kind (such summaries are never stored, so a rerun retries)."""
    try:
        from ..sim.task_plan import port_geometry

        g = port_geometry(scene, z_m, alpha_deg)
        pos: list[float] | None = [float(v) for v in g.position_m]
        direction: list[float] | None = [float(v) for v in g.direction]
    except Exception:  # the geometry itself may be what failed
        pos = direction = None
    return {
        "z_m": float(z_m),
        "alpha_deg": float(alpha_deg),
        "position_m": pos,
        "direction": direction,
        "feasible": False,
        "reason": reason,
        "metrics": None,
        "errors": {
            "rcm_max_m": None,
            "tip_max_m": None,
            "tip_cut_max_m": None,
            "rcm_reach_m": None,
            "clearance_link": None,
            "organ": None,
        },
        "steps": 0,
        "qp_fallbacks": 0,
        "fault": kind,
    }


#: Causes (``"Type: message"``) whose traceback this process has written (at most
#: :data:`MAX_LOGGED_CAUSES` are remembered).
_LOGGED_CAUSES: set[str] = set()
MAX_LOGGED_CAUSES = 1000


def _run_port(sim: Simulator, z_m: float, alpha_deg: float, faults: dict[Key, str]) -> dict:
    """One port's summary; an exception inside the simulation marks only this port."""
    kind = faults.get(key(z_m, alpha_deg))
    try:
        if kind is None:
            run = sim.run(z_m, alpha_deg)
        else:  # only while testing (injected_faults)
            run = testing.faulty_run(sim, z_m, alpha_deg, kind)
        return summarise(run)
    except Exception as err:
        # The traceback goes to stderr once, here, the first time this process meets the
        # cause (a bug that fails every port would otherwise print it at every port); the
        # result keeps one line.
        cause = " ".join(f"{type(err).__name__}: {err}".split())
        where = f"portopt worker {os.getpid()}: simulation of z={z_m:g} m, alpha={alpha_deg:g} deg"
        if cause in _LOGGED_CAUSES:
            sys.stderr.write(f"{where} raised {cause} again (traceback above)\n")
        else:
            if len(_LOGGED_CAUSES) < MAX_LOGGED_CAUSES:
                _LOGGED_CAUSES.add(cause)
            sys.stderr.write(f"{where} raised:\n{traceback.format_exc()}")
        sys.stderr.flush()
        return fault_summary(
            sim.scene, z_m, alpha_deg, f"simulation error: {cause}", "simulation_error"
        )
