"""Work the page hands to a helper process: one recorded simulation, a reach check.

These run in a separate (spawned) process so that the server's own threads never
hold the GIL for the ~0.5 s a simulation takes. Each keeps one Simulator per scene
(keyed by the scene's hash) for the life of the process.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

#: Simulators by (scene hash, avoidance): one case's, with and without the rows.
_SIMS: dict[tuple[str, bool], Any] = {}


def warm_up(scene_doc: dict[str, Any] | None = None) -> bool:
    """Import the engine and replay one reachable port of ``scene_doc`` (default: the
    shipped scene), so that the first real request does not pay the one-off costs
    (imports, the compiled control step's load)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from portopt_core.case.io import default_scene

    sim = _simulator(scene_doc if scene_doc is not None else default_scene().to_dict())
    ports = list(sim.scene.region.ports())
    zc = sum(z for z, _ in ports) / len(ports)
    ac = sum(a for _, a in ports) / len(ports)
    ports.sort(key=lambda p: (p[0] - zc) ** 2 / 0.01 + (p[1] - ac) ** 2 / 100.0)
    for z, a in ports[:12]:  # centre outwards, until one is reached (tracking runs too)
        if sim.run(z, a, record=True).steps > 0:
            break
    return True


def _simulator(scene_doc: dict[str, Any], avoidance: bool = False):
    from portopt_core.case.scene import scene_from_dict
    from portopt_core.sim.simulate import ControllerConfig, Simulator

    scene = scene_from_dict(scene_doc)
    h = scene.hash()
    if not any(k[0] == h for k in _SIMS):
        _SIMS.clear()
    if (h, avoidance) not in _SIMS:
        _SIMS[(h, avoidance)] = Simulator(scene, ControllerConfig(avoidance=avoidance))
    return _SIMS[(h, avoidance)]


def simulate_port(
    scene_doc: dict[str, Any], z_m: float, alpha_deg: float, avoidance: bool = False
) -> dict[str, Any]:
    """Simulate one port with its trajectory recorded (``avoidance``: with the rows).

    Returns ``{"summary": <search summary>, "trajectory": {...arrays...}}``; the
    trajectory holds ``dt_s``, ``phases`` and per-step ``q`` (joint angles [rad]),
    ``tip``, ``tip_ref``, ``rcm_point`` [m], ``rcm_error`` [m], ``c``, ``dex``, ``s``,
    ``nearest`` [m] and ``v_rep`` [m/s] (NaN where not defined). With the engine's
    whole-robot clearance check also ``clearance`` (n,) [m], ``closest``
    (n, 2, 3) [m] and ``closest_link`` (n labels) as the engine records them, and the
    collision capsules for drawing (:func:`capsule_track`) and every part's clearance
    with the part nearest its margin at each step (:func:`binding_track`). With
    avoidance: ``avoidance_rows`` (n,) the rows binding at each step, and for a feasible
    port the rows steered, ``without_avoidance`` = {"feasible", "reason"} of the same port
    without them (one more simulation: whether avoidance saved it).
    """
    from portopt_core.search import summarise

    sim = _simulator(scene_doc, avoidance)
    run = sim.run(float(z_m), float(alpha_deg), record=True)
    without = None
    if avoidance and run.feasible and run.avoidance_steps:
        plain = _simulator(scene_doc, False).run(float(z_m), float(alpha_deg))
        without = {"feasible": bool(plain.feasible), "reason": plain.reason}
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
        if getattr(tr, "clearance", None) is not None and getattr(tr, "closest", None) is not None:
            traj["clearance"] = np.asarray(tr.clearance, dtype=float)
            traj["closest"] = np.asarray(tr.closest, dtype=float)
            traj["closest_link"] = [str(v) for v in (tr.closest_link or [])]
            traj.update(capsule_track(sim, tr, run.geometry.position_m))
            traj.update(binding_track(sim, tr, run.geometry.position_m))
        if tr.avoidance_rows is not None:
            traj["avoidance_rows"] = np.asarray(tr.avoidance_rows, dtype=float)
    return {"summary": summarise(run), "trajectory": traj, "without_avoidance": without}


def render_report(
    search_doc: dict[str, Any],
    port: tuple[float, float] | None,
    base: tuple[float, float, float] | None = None,
) -> str:
    """The case report (HTML) of a search for ``port`` (z [m], α [deg]; None: the
    search's best) from robot base ``base`` (a search over bases: the base in view),
    exactly what ``portopt report`` writes from the same search."""
    from portopt_core.case.scene import scene_from_dict
    from portopt_core.outputs import case_report

    scene = scene_from_dict(search_doc["scene"])
    return case_report.render_report(search_doc, scene, port=port, base=base)


def _n_free(tr) -> int:
    """Steps of the run before the tool enters (the reach, when the first phase is it)."""
    phases = list(tr.phases)
    return min(int(phases[0][2]), len(tr.q)) if phases and phases[0][0] == "reach" else 0


def binding_track(sim, tr, port_m) -> dict[str, Any]:
    """Every robot part's clearance at every step, and the part nearest its own margin.

    The engine records the robot's nearest part at each step (``closest``); with the tool
    shaft judged by contact (margin 0) that is often the shaft a centimetre off the skin
    while an arm link is inside its 2 cm margin, the very step a port fails on. The
    replay shows the part that decides instead (:func:`portopt_core.clearance.check.
    step_clearance` at the scene's ``safety.clearance_m``). Returns ``link_clearance``
    (n, n_links) [m], ``link_margin`` (n_links,) [m], ``binding_link`` (n,) the index of
    the part with the smallest clearance − margin, ``binding_pair`` (n, 2, 3) its [robot
    point, obstacle point] [m], ``binding_obstacle`` (n names) and ``link_labels``; {}
    without the engine's collision model.
    """
    cm = getattr(sim, "collision", None)
    if cm is None or not hasattr(cm, "contacts"):
        return {}
    from portopt_core.clearance.check import step_clearance

    from .clearance import scene_margin

    sc = step_clearance(cm, tr.q, port_m, _n_free(tr), scene_margin(sim.scene))
    return {
        "link_clearance": sc.distance_m.astype(np.float32),
        "link_margin": sc.margin_m,
        "binding_link": sc.binding,
        "binding_pair": sc.pair_m,
        "binding_obstacle": list(sc.obstacle),
        "link_labels": [str(v) for v in cm.labels],
    }


def capsule_track(sim, tr, port_m) -> dict[str, Any]:
    """The robot's collision capsules at every step of a recorded run, for the replay.

    Returns ``capsules`` (n, n_links, 2, 3) float32, each capsule's axis ends [m] in the
    world frame (the engine's :meth:`CollisionModel.capsule_path`, compiled, the same
    segments as ``capsules_world`` at each step: the shaft's end stops short of the port
    once the tool is in), ``capsule_radius`` (n_links,) [m] and ``capsule_labels``. The
    reach (the first phase when it is named so) is without the port, as the engine checks
    it. {} when the engine has no collision model.
    """
    cm = getattr(sim, "collision", None)
    if cm is None or not hasattr(cm, "capsules_world"):
        return {}
    q = np.asarray(tr.q, dtype=float)
    n_free = _n_free(tr)
    port = np.asarray(port_m, dtype=float)
    first = cm.capsules_world(q[0], None if n_free > 0 else port)
    if hasattr(cm, "capsule_path"):
        ends = cm.capsule_path(q, port, n_free)
    else:  # one step at a time (slower, the same segments)
        ends = np.array(
            [
                [[a, b] for _l, a, b, _r in cm.capsules_world(qi, None if i < n_free else port)]
                for i, qi in enumerate(q)
            ]
        )
    return {
        "capsules": np.asarray(ends, dtype=np.float32),
        "capsule_radius": np.array([c[3] for c in first], dtype=float),
        "capsule_labels": [str(c[0]) for c in first],
    }


def check_reach(
    scene_doc: dict[str, Any], keys: list[tuple[float, float]]
) -> dict[tuple[float, float], str]:
    """Reach IK (the search's own reach phase) at each (z [m], α [deg]).

    Returns, per key, "" when the arm can bring the tool to the port with the shaft on
    the line port → tumour (the same tolerances as the search), else the reason (the
    engine's ``off_skin`` when the port's ray misses the skin mesh).
    """
    from portopt_core.sim.reach import solve_reach
    from portopt_core.sim.simulate import ControllerConfig
    from portopt_core.sim.task_plan import port_geometry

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
