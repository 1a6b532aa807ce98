"""Convergence of the scores in the sampling time dt (phase durations fixed in seconds).

    python benchmarks/convergence_dt.py [--dts 0.04,0.02,0.01,0.005] [--ports N]

Simulates a sample of the default grid's ports at each dt (N_t = durations / dt) and
compares every measure with the finest dt: the median and largest relative
difference over the feasible ports, the RCM and tip-error bounds, and the Spearman
rank correlation of F across ports (the ranking is what the planner reports).
The cost of a search is proportional to N_t, so this is what sets dt.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from portopt_core.case.io import default_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.sim.simulate import Simulator

MEASURES = ("c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max", "F")


def ranks(v: np.ndarray) -> np.ndarray:
    r = np.empty(len(v))
    r[np.argsort(v)] = np.arange(len(v))
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--dts", default="0.05,0.025,0.01,0.005,0.0025")
    ap.add_argument("--ports", type=int, default=35, help="every k-th grid port, about N of them")
    args = ap.parse_args()
    dts = sorted((float(s) for s in args.dts.split(",")), reverse=True)
    base = default_scene()
    grid = list(base.region.ports())
    sample = grid[:: max(1, len(grid) // args.ports)]
    results: dict[float, dict] = {}
    for dt in dts:
        d = base.to_dict()
        d["task"]["dt_s"] = dt
        sim = Simulator(scene_from_dict(d))
        t = time.perf_counter()
        runs = {(z, a): sim.run(z, a) for z, a in sample}
        results[dt] = {"runs": runs, "wall": time.perf_counter() - t}
    finest = dts[-1]
    ref = results[finest]["runs"]
    ok = [k for k, r in ref.items() if all(results[dt]["runs"][k].feasible for dt in dts)]
    print(f"# {len(sample)} ports sampled, {len(ok)} feasible at every dt; reference dt = {finest}")
    print(f"{'dt s':>6} {'steps':>6} {'wall s':>7} {'rcm max mm':>10} {'tip cut mm':>10} "
          + " ".join(f"{m:>15}" for m in MEASURES) + "  rank corr F")  # fmt: skip
    for dt in dts:
        runs = results[dt]["runs"]
        steps = next(r.steps for r in runs.values() if r.steps)
        cols = []
        for m in MEASURES:
            rel = [abs(getattr(runs[k].metrics, m) if m != "F" else runs[k].metrics.F) for k in ok]
            want = [abs(getattr(ref[k].metrics, m) if m != "F" else ref[k].metrics.F) for k in ok]
            d = [abs(a - b) / b for a, b in zip(rel, want, strict=True)]
            cols.append(f"{100 * statistics.median(d):6.2f}/{100 * max(d):6.1f}%")
        F = np.array([runs[k].metrics.F for k in ok])
        Fr = np.array([ref[k].metrics.F for k in ok])
        rho = float(np.corrcoef(ranks(F), ranks(Fr))[0, 1])
        rcm = max(runs[k].rcm_max_m for k in ok) * 1e3
        tip = statistics.median(runs[k].tip_cut_max_m for k in ok) * 1e3
        print(f"{dt:6.4f} {steps:6d} {results[dt]['wall']:7.1f} {rcm:10.3f} {tip:10.3f} "
              + " ".join(f"{c:>15}" for c in cols) + f"  {rho:.4f}")  # fmt: skip
    print("columns per measure: median / largest relative difference to the finest dt;"
          " tip cut = median over ports of the largest cut error")  # fmt: skip


if __name__ == "__main__":
    main()
