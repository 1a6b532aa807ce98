"""Work the page hands to a helper process: one recorded simulation, a reach check.

These run in a separate (spawned) process so that the server's own threads never
hold the GIL for the ~0.5 s a simulation takes. Each keeps one Simulator per scene
(keyed by the scene's hash) for the life of the process.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

_SIMS: dict[str, Any] = {}


def warm_up(scene_doc: dict[str, Any] | None = None) -> bool:
    """Import the engine and replay one reachable port of ``scene_doc`` (default: the
    shipped scene), so that the first real request does not pay the one-off costs
    (imports, the compiled control step's load)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from portopt_core.scene import default_scene

    sim = _simulator(scene_doc if scene_doc is not None else default_scene().to_dict())
    ports = list(sim.scene.region.ports())
    zc = sum(z for z, _ in ports) / len(ports)
    ac = sum(a for _, a in ports) / len(ports)
    ports.sort(key=lambda p: (p[0] - zc) ** 2 / 0.01 + (p[1] - ac) ** 2 / 100.0)
    for z, a in ports[:12]:  # centre outwards, until one is reached (tracking runs too)
        if sim.run(z, a, record=True).steps > 0:
            break
    return True


def _simulator(scene_doc: dict[str, Any]):
    from portopt_core.scene import scene_from_dict
    from portopt_core.simulate import Simulator

    scene = scene_from_dict(scene_doc)
    h = scene.hash()
    if h not in _SIMS:
        _SIMS.clear()
        _SIMS[h] = Simulator(scene)
    return _SIMS[h]


def simulate_port(scene_doc: dict[str, Any], z_m: float, alpha_deg: float) -> dict[str, Any]:
    """Simulate one port with its trajectory recorded.

    Returns ``{"summary": <search summary>, "trajectory": {...arrays...}}``; the
    trajectory holds ``dt_s``, ``phases`` and per-step ``q`` (joint angles [rad]),
    ``tip``, ``tip_ref``, ``rcm_point`` [m], ``rcm_error`` [m], ``c``, ``dex``, ``s``,
    ``nearest`` [m] and ``v_rep`` [m/s] (NaN where not defined).
    """
    from portopt_core.search import summarise

    sim = _simulator(scene_doc)
    run = sim.run(float(z_m), float(alpha_deg), record=True)
    tr = run.trajectory
    traj = None
    if tr is not None:
        traj = {
            "dt_s": float(tr.dt_s),
            "phases": [(str(n), int(a), int(b)) for n, a, b in tr.phases],
            **{
                name: np.asarray(getattr(tr, name), dtype=float)
                for name in (
                    "q",
                    "tip",
                    "tip_ref",
                    "rcm_point",
                    "rcm_error",
                    "c",
                    "dex",
                    "s",
                    "nearest",
                    "v_rep",
                )
            },
        }
    return {"summary": summarise(run), "trajectory": traj}


def check_reach(
    scene_doc: dict[str, Any], keys: list[tuple[float, float]]
) -> dict[tuple[float, float], str]:
    """Reach IK (the search's own reach phase) at each (z [m], α [deg]).

    Returns, per key, "" when the arm can bring the tool to the port with the shaft on
    the line port → tumour (the same tolerances as the search), else the reason (the
    engine's ``off_skin`` when the port's ray misses the skin mesh).
    """
    from portopt_core.reach import solve_reach
    from portopt_core.simulate import ControllerConfig
    from portopt_core.task_plan import port_geometry

    sim = _simulator(scene_doc)
    cfg = ControllerConfig()
    out = {}
    for z, a in keys:
        g = port_geometry(sim.scene, z, a)
        if g.off_skin:  # no skin there: no port to reach (the search says the same)
            out[(z, a)] = g.off_skin
            continue
        r = solve_reach(sim.robot, g.position_m, g.direction)
        ax = float(np.rad2deg(r.axis_error_rad))
        if r.position_error_m <= cfg.reach_tol_m and ax <= cfg.reach_axis_tol_deg:
            out[(z, a)] = ""
        else:
            out[(z, a)] = (
                f"reach: tool tip {r.position_error_m * 1e3:.1f} mm from the port, "
                f"axis {ax:.1f}° off"
            )
    return out
