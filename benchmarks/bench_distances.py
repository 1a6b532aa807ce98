"""Compiled capsule distances (clearance/distances.py) vs coal (CollisionModel.per_link).

    python benchmarks/bench_distances.py [--ports 3] [--random 300] [--repeats 5]
                                         [--max-nodes 1000000] [--step 0.005] [--accuracy]

For the default case (torso cylinder + body hulls, one grid) and the mesh phantom (its
skin's grid), on the same configurations: every step of a few recorded port runs and
random configurations (seed 0). Timed per configuration, medians over ``repeats``:
``CollisionModel.per_link`` (coal; the closest obstacle only, broad phase first), the
compiled distances of every moving capsule to the table and the body/skin through
``ArmDistances.raw`` (one Python call), and the same kernel called in a compiled loop
(what the compiled control step will pay); the ratios. The grid's build (cold and
cached) is timed too. ``--accuracy``: the compiled rows against coal's pairs on those
configurations (d − coal where 0 < coal ≤ 0.1 m, the normals' angles to coal's).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np
from numba import njit

from portopt_core.clearance.distances import arm_capsule_distances


@njit
def _batch(qs, ports, has_port, placements, H, rows, joint, ends, radius, shaft, shaft_a,
           shaft_u, shaft_len, box_c, box_R, box_half, meta, data, step, out):  # fmt: skip
    """arm_capsule_distances at every configuration (a compiled loop, no Python between)."""
    acc = 0.0
    for t in range(qs.shape[0]):
        arm_capsule_distances(
            qs[t], placements, H, rows, joint, ends, radius, shaft, shaft_a, shaft_u,
            shaft_len, ports[t], has_port[t], box_c, box_R, box_half, meta, data, 0, step,
            out,
        )  # fmt: skip
        acc += out[rows[0], 1, 0]
    return acc


def _configs(sim, scene, n_ports: int, n_random: int):
    """(qs (n, 12), ports (n, 3), has_port (n,)): recorded runs' steps + random ones."""
    ports = [(z, a) for z, a in scene.region.ports() if 100 <= a <= 150][::5][: 3 * n_ports]
    qs, pp, hp = [], [], []
    n_runs = 0
    for z, a in ports:
        r = sim.run(z, a, record=True)
        if r.trajectory is None or not r.feasible:
            continue
        tr = r.trajectory
        n_free = tr.phases[0][2]
        for t, q in enumerate(tr.q):
            qs.append(q)
            pp.append(r.geometry.position_m)
            hp.append(t >= n_free)
        n_runs += 1
        if n_runs == n_ports:
            break
    model = sim.robot.model
    rng = np.random.default_rng(0)
    for _ in range(n_random):
        qs.append(rng.uniform(model.lowerPositionLimit, model.upperPositionLimit))
        pp.append(np.zeros(3))
        hp.append(False)
    return np.array(qs), np.array(pp), np.array(hp), n_runs


def _times(fs, repeats: int) -> list[float]:
    """Median over repeats of each f's wall time [s], the fs interleaved in every repeat
    (the machine's drift hits all alike)."""
    out: list[list[float]] = [[] for _ in fs]
    for _ in range(repeats):
        for k, f in enumerate(fs):
            t0 = time.perf_counter()
            f()
            out[k].append(time.perf_counter() - t0)
    return [statistics.median(o) for o in out]


def _accuracy(cm, ad, qs, pp, hp) -> None:
    """d − coal (0 < coal ≤ 0.1 m) per obstacle, and the normals' angles to coal's."""
    import pinocchio as pin

    data = cm.model.createData()
    gd = pin.GeometryData(cm.geom_model)
    err: dict[int, list[float]] = {0: [], 1: []}
    ang: dict[int, list[float]] = {0: [], 1: []}
    for q, p, h in zip(qs, pp, hp, strict=True):
        port = p if h else None
        o = ad.raw(q, port)
        cm.per_link(q, port)  # the shaft's length
        pin.forwardKinematics(cm.model, data, q)
        pin.updateGeometryPlacements(cm.model, data, cm.geom_model, gd)
        for i in cm._dynamic:
            res = [pin.computeDistance(cm.geom_model, gd, ob.pairs[i]) for ob in cm.obstacles]
            best = [res[0], min(res[1:], key=lambda r: r.min_distance)]
            for k in (0, 1):
                dc = best[k].min_distance
                if 0.0 < dc <= 0.1:
                    err[k].append(o[i, k, 0] - dc)
                    n = np.array(best[k].getNearestPoint1()) - best[k].getNearestPoint2()
                    n /= np.linalg.norm(n)
                    ang[k].append(np.degrees(np.arccos(np.clip(n @ o[i, k, 4:7], -1, 1))))
    for k, name in ((0, "table"), (1, "body/skin")):
        e, a = np.array(err[k]), np.array(ang[k])
        if not len(e):
            continue
        print(
            f"    {name:9s}: {len(e)} rows within 0.1 m: d − coal median {np.median(e):+.2e}, "
            f"[{e.min():+.2e}, {e.max():+.2e}] m; normal vs coal's: median {np.median(a):.2f}°, "
            f"95th pct {np.percentile(a, 95):.2f}°, max {a.max():.2f}°"
        )


def bench_case(name: str, scene, args) -> None:
    from portopt_core.clearance.collision import CollisionModel
    from portopt_core.clearance.distances import ArmDistances
    from portopt_core.sim.simulate import Simulator

    sim = Simulator(scene)
    cm = CollisionModel(sim.robot, scene)
    with tempfile.TemporaryDirectory() as cold:  # the grid's build, without the cache
        old = os.environ.get("PORTOPT_CACHE_DIR")
        os.environ["PORTOPT_CACHE_DIR"] = cold
        t0 = time.perf_counter()
        ArmDistances(cm, args.step, max_nodes=args.max_nodes)
        t_cold = time.perf_counter() - t0
        if old is None:
            os.environ.pop("PORTOPT_CACHE_DIR")
        else:
            os.environ["PORTOPT_CACHE_DIR"] = old
    ArmDistances(cm, args.step, max_nodes=args.max_nodes)  # into the usual cache
    t0 = time.perf_counter()
    ad = ArmDistances(cm, args.step, max_nodes=args.max_nodes)
    t_warm = time.perf_counter() - t0
    g = ad.grid
    qs, pp, hp, n_runs = _configs(sim, scene, args.ports, args.random)
    n = len(qs)
    print(
        f"\n{name}: grid {g.shape} nodes at {g.spacing_m * 1e3:.2f} mm, built in "
        f"{t_cold:.1f} s cold, {t_warm:.2f} s from the cache; {n} configurations "
        f"({n_runs} runs' steps + {args.random} random); axis step {args.step * 1e3:g} mm"
    )
    q7 = np.ascontiguousarray(qs[:, :7])
    H = np.zeros((8, 4, 4))
    out = np.full((len(cm.links), 2, 8), np.nan)
    batch_args = (
        q7, pp, hp, ad._placements, H, ad._rows, ad._joint, ad._ends, ad._radius, ad._shaft,
        ad._shaft_a, ad._shaft_u, ad._shaft_len, ad._box_c, ad._box_R, ad._box_half,
        ad.meta, ad.data, ad.step_m, out,
    )  # fmt: skip
    _batch(*batch_args)  # compile

    def coal_all() -> None:
        for q, p, h in zip(qs, pp, hp, strict=True):
            cm.per_link(q, p if h else None)

    def compiled_calls() -> None:
        for q, p, h in zip(qs, pp, hp, strict=True):
            ad.raw(q, p if h else None)

    times = _times([coal_all, compiled_calls, lambda: _batch(*batch_args)], args.repeats)
    t_coal, t_call, t_loop = (t / n * 1e6 for t in times)
    n_rows = len(ad._rows)
    print(
        f"  per configuration (medians of {args.repeats}, interleaved): coal per_link "
        f"{t_coal:.1f} µs; compiled, {n_rows} capsules × (table + grid): {t_call:.1f} µs "
        f"through ArmDistances.raw, {t_loop:.2f} µs in a compiled loop"
    )
    print(
        f"  ratio coal / compiled: {t_coal / t_call:.1f}× (Python call), "
        f"{t_coal / t_loop:.1f}× (compiled loop)"
    )
    if args.accuracy:
        _accuracy(cm, ad, qs, pp, hp)


def main() -> None:
    from portopt_core.assets import path as asset_path

    from portopt_core.case.io import default_scene, load_scene

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ports", type=int, default=3, help="recorded runs per case")
    ap.add_argument("--random", type=int, default=300, help="random configurations")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--max-nodes", type=int, default=1_000_000, help="the grid's node budget")
    ap.add_argument("--step", type=float, default=0.005, help="axis step in the grid [m]")
    ap.add_argument("--accuracy", action="store_true", help="also compare with coal's pairs")
    args = ap.parse_args()
    bench_case("default case (torso cylinder + body hulls)", default_scene(), args)
    phantom = load_scene(asset_path("scenes", "mesh-phantom", "scene.json"))
    bench_case("mesh phantom (skin grid)", phantom, args)


if __name__ == "__main__":
    main()
