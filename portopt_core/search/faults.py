"""Fault injection (the ``PORTOPT_FAULT`` test hook) and how one port's simulation is
run so that an exception, or a fault, marks only that port."""

from __future__ import annotations

import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from ..case.scene import Scene
from ..sim.simulate import PortRun, Simulator
from .summary import Key, key, summarise

#: Test hook (off unless set): ``PORTOPT_FAULT="raise@0.05,100;exit@0,95"`` makes the
#: worker fail at those (z [m], α [deg]) ports. Kinds: ``raise`` (the simulation raises),
#: ``exit`` (the worker process calls ``os._exit(86)``), ``kill`` (it SIGKILLs itself),
#: ``segv`` (it segfaults), ``qpfail`` (from control step :data:`QPFAIL_STEP` on, the real
#: QP backend is handed constraints no velocity satisfies, so the QP levels really fail),
#: ``hang`` (the simulation never returns: the watchdog's test).
#: Read in the worker at every batch, so spawned workers see it through the environment.
FAULT_ENV = "PORTOPT_FAULT"
FAULT_KINDS = ("raise", "exit", "kill", "segv", "qpfail", "hang")


#: Control step (counted from the first tracked step) from which ``qpfail`` starts.
QPFAIL_STEP = 40
#: Exit status of a worker killed by the ``exit`` fault.
FAULT_EXIT_CODE = 86


def parse_faults(text: str | None) -> dict[Key, str]:
    """``"kind@z,alpha;..."`` → {(z [m], α [deg]): kind} (see :data:`FAULT_ENV`)."""
    out: dict[Key, str] = {}
    for item in (text or "").replace(" ", "").split(";"):
        if not item:
            continue
        kind, sep, where = item.partition("@")
        parts = where.split(",")
        if kind not in FAULT_KINDS or not sep or len(parts) != 2:
            raise ValueError(
                f"{FAULT_ENV}: expected 'kind@z,alpha' with kind in {FAULT_KINDS}, got {item!r}"
            )
        out[key(float(parts[0]), float(parts[1]))] = kind
    return out


class _EmptyBoxQP:
    """Stands in for ``daqp.solve`` (the QP backend both simulator paths call, directly or
    through qpsolvers) for one run: from call ``start`` on, every QP it is handed gets
    lower bounds above its upper bounds — constraints no q̇ satisfies — and goes to the
    real daqp, which reports it infeasible. The simulator's own failure path then marks
    the port (the ``qpfail`` test hook)."""

    def __init__(self, real: Callable[..., Any], start: int) -> None:
        self._real = real
        self._start = start
        self.calls = 0
        self.failed = 0

    def __call__(self, H: Any, f: Any, A: Any, bupper: Any, blower: Any, *args: Any, **kw: Any):
        self.calls += 1
        if self.calls > self._start:
            blower = np.asarray(bupper, dtype=float) + 1.0
            self.failed += 1
        return self._real(H, f, A, bupper, blower, *args, **kw)


def _run_with_failing_qp(sim: Simulator, z_m: float, alpha_deg: float) -> PortRun:
    """``sim.run`` with :class:`_EmptyBoxQP` in place of ``daqp.solve`` (3 QPs a step),
    on the reference path: the compiled path calls daqp's C function from inside its
    compiled step (portopt_core/sim/daqp_c.py), where no Python hook can stand in for it,
    while the reference path reaches daqp through ``daqp.solve`` (via qpsolvers)."""
    import dataclasses

    import daqp

    real, config = daqp.solve, sim.config
    shim = _EmptyBoxQP(real, 3 * QPFAIL_STEP)
    daqp.solve = shim
    sim.config = dataclasses.replace(config, implementation="reference")
    try:
        run = sim.run(z_m, alpha_deg)
    finally:
        daqp.solve = real
        sim.config = config
    if shim.failed == 0:
        # Say so loudly rather than pass a clean run off as an injected failure.
        raise RuntimeError(
            f"{FAULT_ENV} qpfail did not reach the QP solver ({shim.calls} daqp calls): the "
            "simulator no longer calls daqp.solve; move the hook"
        )
    return run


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
        if kind == "exit":
            os._exit(FAULT_EXIT_CODE)
        elif kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        elif kind == "segv":
            import ctypes

            ctypes.string_at(0)  # a real segmentation fault
        elif kind == "hang":
            while True:  # a simulation that never returns (the watchdog's test)
                time.sleep(1.0)
        elif kind == "raise":
            raise RuntimeError(
                f"injected fault ({FAULT_ENV}) at z={z_m:g} m, alpha={alpha_deg:g} deg"
            )
        if kind == "qpfail":
            run = _run_with_failing_qp(sim, z_m, alpha_deg)
        else:
            run = sim.run(z_m, alpha_deg)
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
