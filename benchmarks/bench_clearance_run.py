"""What the whole-robot clearance check adds to a simulation (issue 11 §6: at most 20 %).

    python benchmarks/bench_clearance_run.py [--ports 12] [--repeats 3] [--scene FILE]

The same ports are simulated with the check (``ControllerConfig()``: the replayed reach
built and the whole run swept every 20 steps) and without it
(``ControllerConfig(clearance=False)``), alternating port by port so that the machine's
drift hits both alike. Only ports whose first arm posture is used are timed (a port
whose arm comes too close is simulated again with other postures: those extra
simulations are counted separately, as a search's). Reported: median ms per simulation
with and without, their ratio, and the two pieces of the check (the replay's waypoint IK
and the sweep), each timed on its own.
"""

from __future__ import annotations

import argparse
import statistics
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ports", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scene", default=None, help="scene JSON (default: the shipped case)")
    args = ap.parse_args()

    from portopt_core.case.io import default_scene, load_scene
    from portopt_core.sim.simulate import ControllerConfig, Simulator

    scene = load_scene(args.scene) if args.scene else default_scene()
    on = Simulator(scene)
    off = Simulator(scene, ControllerConfig(clearance=False))
    t0 = time.perf_counter()
    on.collision  # noqa: B018 - built once per worker; timed here, not per simulation
    t_model = time.perf_counter() - t0
    on.run(0.0, 120.0)
    off.run(0.0, 120.0)
    clear, colliding, retried = [], [], 0
    for z, a in scene.region.ports():
        r = on.run(z, a)
        if r.clearance is None:
            continue
        if r.postures_tried > 1:
            retried += 1
        elif r.feasible:
            clear.append((z, a))
        elif r.clearance.violated:
            colliding.append((z, a))

    # Spread over the region (every k-th), not its first rows.
    def spread(ps: list) -> list:
        return ps[:: max(1, len(ps) // args.ports)][: args.ports]

    print(f"collision model built in {t_model:.2f} s")
    print(f"ports of the region: {len(clear)} clear, {len(colliding)} colliding with the first")
    print(f"arm posture, {retried} retried with other postures (extra simulations)")
    for name, ports in (("clear ports", spread(clear)), ("colliding ports", spread(colliding))):
        measure(name, ports, on, off, scene, args.repeats)


def measure(name, ports, on, off, scene, repeats: int) -> None:
    """Median ms with and without the check over ports, alternated; the pieces alone."""
    import numpy as np

    from portopt_core.clearance.check import check_clearance, link_margins

    def timed(sim, z: float, a: float) -> float:
        t = time.perf_counter()
        sim.run(z, a)
        return time.perf_counter() - t

    t_on, t_off, t_replay, t_sweep = [], [], [], []
    for _ in range(repeats):
        for z, a in ports:
            t_off.append(timed(off, z, a))
            t_on.append(timed(on, z, a))
            run = on.run(z, a, record=False)
            t = time.perf_counter()
            pre = on._reach_path(run.reach, run.geometry)
            t_replay.append(time.perf_counter() - t)
            # The tracked states again (a recorded run has them) for the sweep alone.
            rec = off.run(z, a, record=True).trajectory
            xs = rec.x[len(rec.x) - (run.steps + 1) :]
            n_pre = len(pre)
            cm = on.collision
            t = time.perf_counter()
            check_clearance(
                cm, np.vstack([pre, xs]), run.geometry.position_m, n_pre,
                [("reach", 0, n_pre), ("task", n_pre, n_pre + len(xs))], scene.task.dt_s,
                link_margins(cm, scene.safety.clearance_m), on.config.clearance_every,
            )  # fmt: skip
            t_sweep.append(time.perf_counter() - t)
    m_on, m_off = statistics.median(t_on), statistics.median(t_off)
    print(f"{name} ({len(ports)}):")
    print(f"simulation without the check: {m_off * 1e3:.1f} ms (median of {len(t_off)})")
    print(f"simulation with the check:    {m_on * 1e3:.1f} ms")
    print(f"ratio: {m_on / m_off:.3f}  (goal <= 1.20)")
    print(f"  replay (waypoint IK): {statistics.median(t_replay) * 1e3:.2f} ms")
    print(f"  sweep of the run:     {statistics.median(t_sweep) * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
