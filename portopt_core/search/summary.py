"""A simulation's summary: the JSON-ready record of one port's run (no trajectory),
and the canonical key of a location."""

from __future__ import annotations

import math
from typing import Any

from ..sim.simulate import PortRun

SCHEMA = "portopt.search/1"

Key = tuple[float, float]


def key(z_m: float, alpha_deg: float) -> Key:
    """Canonical (z [m], α [deg]) key, rounded so that float grids coincide."""
    return (round(float(z_m), 9), round(float(alpha_deg), 9))


def _finite(v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def summarise(run: PortRun) -> dict[str, Any]:
    """The JSON-ready summary of one simulation (no trajectory)."""
    g = run.geometry
    out: dict[str, Any] = {
        "z_m": g.z_m,
        "alpha_deg": g.alpha_deg,
        "position_m": [float(v) for v in g.position_m],
        "direction": [float(v) for v in g.direction],
        "feasible": bool(run.feasible),
        "reason": run.reason,
        "metrics": None
        if run.metrics is None
        else {k: _finite(v) for k, v in run.metrics.to_dict().items()},
        "errors": {
            "rcm_max_m": _finite(run.rcm_max_m),
            "tip_max_m": _finite(run.tip_max_m),
            "tip_cut_max_m": _finite(run.tip_cut_max_m),
            "rcm_reach_m": _finite(run.rcm_reach_m),
        },
        "steps": run.steps,
        "qp_fallbacks": run.qp_fallbacks,
    }
    if run.clearance is not None:
        # The whole robot's clearance to the table and the body: the binding
        # link's smallest signed distance, which link, and the per-link detail.
        if out["metrics"] is not None:
            out["metrics"]["clearance_m"] = _finite(run.clearance.min_m)
        out["errors"]["clearance_link"] = run.clearance.binding.label
        out["clearance"] = run.clearance.to_dict()
    if run.organs is not None:
        # The tool against the organs it must not cross: the binding organ's
        # clearance of the tool's surface [m] (< 0: inside by that depth), which organ,
        # and every organ's closest approach.
        if out["metrics"] is not None:
            out["metrics"]["organ_clearance_m"] = _finite(run.organs.min_m)
        out["errors"]["organ"] = None if run.organs.binding is None else run.organs.binding.name
        out["organs"] = run.organs.to_dict()
    if run.warnings:
        out["warnings"] = list(run.warnings)
    if run.postures_tried > 1:
        out["postures_tried"] = run.postures_tried
    if run.avoidance_steps:
        # Steps at which the avoidance rows steered the arm (written only then: a run
        # without avoidance, or one no row touched, keeps its document).
        out["avoidance_steps"] = run.avoidance_steps
    if g.extrapolated:
        # On skin swept beyond a short scan's end: written only when so, so
        # every other document stays byte-identical.
        out["extrapolated"] = True
    if g.on_skin:
        # A skin port: its outward normal (a /1 or cylinder port's is n(α), not written, so
        # old documents stay byte-identical).
        out["normal"] = [float(v) for v in g.normal]
    return out
