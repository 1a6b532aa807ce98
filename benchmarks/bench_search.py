"""Time a whole search (default: the full default case, 175 ports with resilience).

    python benchmarks/bench_search.py [--workers N] [--no-resilience] [--out FILE.json]

Prints wall time, simulations run, steps and the per-simulation rate.
"""

from __future__ import annotations

import argparse
import json

from portopt_core.scene import default_scene
from portopt_core.search import run_search


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-resilience", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    res = run_search(
        default_scene(), resilience=not args.no_resilience, workers=args.workers, progress=True
    )
    st = res.stats
    print(
        f"{st['grid_ports']} ports, {st['simulations']} simulations "
        f"({st['requested_simulations']} requested, "
        f"{st['shared_with_grid_or_other_neighbours']} shared), {st['steps']} steps, "
        f"{st['wall_s']:.1f} s on {st['workers']} workers "
        f"({st['wall_s'] / max(st['simulations'], 1) * st['workers']:.3f} s per simulation "
        f"per worker)"
    )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res.to_dict(), f)


if __name__ == "__main__":
    main()
