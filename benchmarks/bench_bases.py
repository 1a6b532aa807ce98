"""The search over robot bases against one base's search (issue 21).

    python benchmarks/bench_bases.py [--workers 2] [--dx -0.1 0.1 0.1] [--dy -0.1 0.1 0.1]
                                      [--dyaw 0 0 0] [--rounds 1] [--out FILE.json]

For the default case: (1) each base of the grid searched on its own, as a team would run
one ``portopt search`` per base (each its own pool); (2) the same grid in one
``portopt search --base-dx … --base-dy …`` (one pool, ports proven out of reach not
simulated). Prints the walls, the simulations, the ratio to the default base's own
search (goal: ≤ the number of bases) and to the sum of the separate searches, and checks
that every base's optimum is the separate search's. Rounds alternate the two.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from portopt_core.case.io import default_scene
from portopt_core.search import run_search
from portopt_core.search.bases import base_scene
from portopt_core.search.ranking import rank_key_resilient


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dx", type=float, nargs=3, default=[-0.1, 0.1, 0.1])
    ap.add_argument("--dy", type=float, nargs=3, default=[-0.1, 0.1, 0.1])
    ap.add_argument("--dyaw", type=float, nargs=3, default=[0.0, 0.0, 0.0])
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args()
    scene = default_scene().with_base_grid(dx_m=args.dx, dy_m=args.dy, dyaw_deg=args.dyaw)
    offsets = scene.robot.base_grid.offsets()
    sep_walls, grid_walls, alone_walls = [], [], []
    sep_sims = grid_sims = proved = 0
    grid_doc: dict = {}
    sep_best: dict = {}
    for _ in range(args.rounds):
        t = time.perf_counter()
        sep_sims = 0
        for off in offsets:
            t1 = time.perf_counter()
            doc = run_search(base_scene(scene, off), workers=args.workers).to_dict()
            if off == (0.0, 0.0, 0.0):
                alone_walls.append(time.perf_counter() - t1)
            sep_sims += doc["stats"]["simulations"]
            sep_best[off] = doc["best"]
        sep_walls.append(time.perf_counter() - t)
        t = time.perf_counter()
        grid_doc = run_search(scene, workers=args.workers).to_dict()
        grid_walls.append(time.perf_counter() - t)
        grid_sims, proved = grid_doc["stats"]["simulations"], grid_doc["stats"]["proved"]
    same = all(
        (b["best"] is None) == (sep_best[o] is None)
        and (b["best"] is None or b["best"]["F_star"] == sep_best[o]["resilience"]["F_star"])
        for b in grid_doc["bases"]
        for o in [(b["offset"]["dx_m"], b["offset"]["dy_m"], b["offset"]["dyaw_deg"])]
    )
    alone = statistics.median(alone_walls)
    grid = statistics.median(grid_walls)
    sep = statistics.median(sep_walls)
    default_best = sep_best[(0.0, 0.0, 0.0)]
    best = grid_doc["best"]
    out = {
        "bases": len(offsets),
        "ports_per_base": scene.region.size,
        "workers": args.workers,
        "one_base_wall_s": alone,
        "separate_searches_wall_s": sep,
        "separate_simulations": sep_sims,
        "grid_wall_s": grid,
        "grid_simulations": grid_sims,
        "grid_proved_out_of_reach": proved,
        "grid_over_one_base": grid / alone,
        "grid_over_separate": grid / sep,
        "every_base_optimum_as_separate": same,
        "best": None if best is None else {
            "z_m": best["z_m"], "alpha_deg": best["alpha_deg"],
            "F_star": best["resilience"]["F_star"], "base": best["base"]["offset"],
        },
        "default_base_best_F_star": None if default_best is None
        else default_best["resilience"]["F_star"],
        "best_at_least_as_good": default_best is None
        or (best is not None and rank_key_resilient(best) <= rank_key_resilient(default_best)),
        "feasible_per_base": {str(b["offset"]): b["feasible_ports"] for b in grid_doc["bases"]},
    }  # fmt: skip
    print(json.dumps(out, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
