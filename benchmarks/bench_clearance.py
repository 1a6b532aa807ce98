"""Cost of the whole-robot clearance check (issue 11 §6: at most +20 % on a simulation).

    python benchmarks/bench_clearance.py [--ports 8] [--repeats 5]

For ports of the default case (torso cylinder + posed body) and of the mesh-phantom case
(its skin's convex slabs), each port is simulated once recorded (the trajectory to check)
and then, alternating so that the machine's drift hits all alike: the simulation itself
(unrecorded, what a search runs), one ``CollisionModel.per_link`` per step of its
trajectory, and ``CollisionModel.sweep`` at check intervals k (bounded in between by the
capsules' displacements, refined where that bound falls below the margin; minima to
5 mm + 10 % of their height above it), with a 2 cm margin for every link, or for every
link but the shaft (0: contact), over the whole run and over the task phases only (the
reach replay of today's ready postures passes the tool through the body, which a sweep
must then check step by step). Reported: medians of µs per evaluation, ms per simulation
and per sweep, the sweep / simulation ratio and the share of steps evaluated; then the
pieces: closest(), the speed bounds, the shaft's half-length set vs the capsule rebuilt,
and the model's construction.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np


def median_us(f, n: int = 200, repeats: int = 5) -> float:
    """Median over ``repeats`` of the mean time of n calls of f [µs]."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)


EVERIES = (10, 20, 40)


def bench_case(name: str, scene, n_ports: int, repeats: int) -> None:
    """Everything above, for one scene."""
    import coal
    import pinocchio as pin

    from portopt_core.clearance.collision import PORT_EXCLUSION_M, CollisionModel
    from portopt_core.sim.simulate import Simulator

    sim = Simulator(scene)
    t0 = time.perf_counter()
    cm = CollisionModel(sim.robot, scene)
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    CollisionModel(sim.robot, scene)
    t_again = time.perf_counter() - t0
    ports = [(z, a) for z, a in scene.region.ports() if 100 <= a <= 150][::3][:n_ports]
    runs = []
    for z, a in ports:
        r = sim.run(z, a, record=True)
        if r.trajectory is not None and r.feasible:
            runs.append(((z, a), r))
    print(
        f"\n{name}: {len(cm.obstacles)} obstacle pieces, {len(runs)} feasible ports of "
        f"{len(ports)}; CollisionModel built in {t_first:.2f} s (the first in a process fits "
        f"the posed body), {t_again:.2f} s again"
    )
    # Margins: 2 cm for every link; or 2 cm for the arm and the IGES base, 0 (contact) for
    # the shaft, whose capsule ends only PORT_EXCLUSION_M before the port.
    margins = {"2 cm all": np.full(len(cm.links), 0.02)}
    margins["2 cm, shaft 0"] = margins["2 cm all"].copy()
    margins["2 cm, shaft 0"][cm.links.index("iges_shaft")] = 0.0
    spans = ("whole run", "task phases")
    sim_ms: list[float] = []
    eval_us: list[float] = []
    ms: dict[tuple, list[float]] = {}
    share: dict[tuple, list[float]] = {}
    min_clear: list[float] = []
    for _ in range(repeats):
        for (z, a), run in runs:
            tr = run.trajectory
            n_free = tr.phases[0][2]
            port = run.geometry.position_m
            t0 = time.perf_counter()
            sim.run(z, a)
            sim_ms.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            for t, q in enumerate(tr.q):
                cm.per_link(q, None if t < n_free else port)
            eval_us.append((time.perf_counter() - t0) / len(tr.q) * 1e6)
            for mname, margin in margins.items():
                for k in EVERIES:
                    for span in spans:
                        qs, nf = (tr.q, n_free) if span == "whole run" else (tr.q[n_free:], 0)
                        t0 = time.perf_counter()
                        sw = cm.sweep(qs, port, nf, every=k, refine_below_m=margin)
                        key = (mname, k, span)
                        ms.setdefault(key, []).append((time.perf_counter() - t0) * 1e3)
                        share.setdefault(key, []).append(sw.n_evaluated / len(qs))
                        if span == "task phases":
                            min_clear.append(float(sw.min_m.min()))
    med_sim = statistics.median(sim_ms)
    n_steps = len(runs[0][1].trajectory.q)
    print(f"  simulation (unrecorded; {n_steps} steps with the reach replay): {med_sim:.1f} ms")
    print(f"  per_link at every step of the trajectories: {statistics.median(eval_us):.1f} µs")
    print(
        f"  smallest clearance in the task phases over the ports: {min(min_clear) * 100:.1f} cm "
        f"(the shaft's capsule ends {PORT_EXCLUSION_M * 100:g} cm before the port)"
    )
    print("  sweep (check every k steps; minima to 5 mm + 10 % of the height above the margin):")
    for mname in margins:
        for k in EVERIES:
            cells = []
            for span in spans:
                m = statistics.median(ms[(mname, k, span)])
                ev = statistics.median(share[(mname, k, span)]) * 100
                cells.append(
                    f"{span} {m:5.1f} ms = {m / med_sim * 100:5.1f} % ({ev:4.1f} % of steps)"
                )
            print(f"    {mname:14s} k={k:3d}: " + "; ".join(cells))
    # The pieces, at the last configuration of the last run.
    tr = runs[-1][1].trajectory
    q, port = tr.q[-1], runs[-1][1].geometry.position_m
    qd = np.r_[0.3 * np.ones(7), np.zeros(5)]
    qds = np.diff(tr.q, axis=0) / tr.dt_s
    print(
        f"  closest(): {median_us(lambda: cm.closest(q, port)):.1f} µs; speed_bound(q): "
        f"{median_us(lambda: cm.speed_bound(q, qd)):.1f} µs; link_speed_bounds_any_q of a "
        f"whole trajectory ({len(qds)} steps): "
        f"{median_us(lambda: cm.link_speed_bounds_any_q(qds), n=50):.1f} µs"
    )
    pin.forwardKinematics(cm.model, cm.data, q)
    geom = cm._geoms[cm._shaft]
    lengths = iter(np.tile([0.10, 0.12], 10_000))

    def set_length() -> None:
        geom.halfLength = next(lengths)
        geom.computeLocalAABB()

    def rebuild() -> None:
        # A new capsule, and the shaft's GeometryData made again: its distance functors
        # hold the geometry they were built with.
        coal.Capsule(0.004, next(lengths))
        pin.GeometryData(cm.geom_model)

    print(
        f"  shaft length: halfLength set {median_us(set_length):.2f} µs, capsule rebuilt "
        f"(+ its GeometryData) {median_us(rebuild, n=20):.1f} µs"
    )
    cm._set_shaft_length(cm._shaft_len)  # back to the whole shaft


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ports", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from portopt_core.assets import path as asset_path

    from portopt_core.case.io import default_scene, load_scene

    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores)")
    bench_case("default (cylinder + body)", default_scene(), args.ports, args.repeats)
    phantom = load_scene(asset_path("scenes", "mesh-phantom", "scene.json"))
    bench_case("mesh-phantom (skin)", phantom, args.ports, args.repeats)
    print(f"\nload average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
