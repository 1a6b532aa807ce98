"""Time whole searches of the default case on this machine's worker processes.

    python benchmarks/bench_search.py full    [--repeats 3] [--workers N] [--dask ADDRESS]
    python benchmarks/bench_search.py naive   [--workers N]
    python benchmarks/bench_search.py scaling [--workers-list 1,2] [--sizes 175,637,3751]
    ... [--out FILE.json]

full     the full resilient search (175 ports + 12 neighbours each; coincident
         locations simulated once): median wall time over repeats.
naive    the default grid without resilience, with the compiled implementation and with
         the naive one (numpy + every level through qpsolvers' proxqp) one after the
         other, both on all workers; per-step cost = wall × workers / steps (CPU time per
         simulated step with every core busy) and the ratio; once "cold" (each search
         starts its worker processes, as the CLI) and once "warm" (a pool kept alive and
         warmed beforehand, as the app).
equal    the full resilient search with the reference implementation and with the
         compiled one, written to --out-dir, then compared location by location
         (benchmarks/compare_runs.py): the results must agree to solver tolerance.
scaling  wall time against the number of ports (the default region at 5 cm/5°,
         2.5 cm/2.5° and 1 cm/1°: 175, 637 and 3751 ports; no resilience, so the grid
         alone sets the work) and against the number of workers.

Every mode prints a table and, with --out, writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

from portopt_core.case.io import default_scene
from portopt_core.case.scene import Scene, scene_from_dict
from portopt_core.search import WorkerPool, default_workers, run_search
from portopt_core.sim.simulate import ControllerConfig

NAIVE = ControllerConfig(implementation="reference", qp_backend="qpsolvers-proxqp")
REFERENCE = ControllerConfig(implementation="reference")
#: Region steps (z [m], α [deg]) of the scaling rows, keyed by the grid size they give.
GRIDS = {175: (0.05, 5.0), 637: (0.025, 2.5), 3751: (0.01, 1.0)}


def machine() -> dict[str, Any]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "load_1min_at_start": os.getloadavg()[0],
    }


def scene_with_steps(z_step: float, a_step: float) -> Scene:
    d = default_scene().to_dict()
    d["region"].update(z_step_m=z_step, alpha_step_deg=a_step)
    return scene_from_dict(d)


def timed(scene: Scene, **kw: Any) -> dict[str, Any]:
    t = time.perf_counter()
    res = run_search(scene, **kw)
    wall = time.perf_counter() - t
    st = res.stats
    return {
        "wall_s": wall,
        "ports": st["grid_ports"],
        "simulations": st["simulations"],
        "steps": st["steps"],
        "workers": st["workers"],
        "cpu_us_per_step": 1e6 * wall * st["workers"] / max(st["steps"], 1),
        "best": (res.best or {}).get("z_m"), "best_alpha": (res.best or {}).get("alpha_deg"),
    }  # fmt: skip


def full(args: argparse.Namespace) -> dict[str, Any]:
    rows = [
        timed(default_scene(), workers=args.workers, dask_address=args.dask)
        for _ in range(args.repeats)
    ]
    med = statistics.median(r["wall_s"] for r in rows)
    r0 = rows[0]
    walls = ", ".join(f"{r['wall_s']:.1f}" for r in rows)
    print(
        f"full resilient search: median {med:.1f} s wall over {len(rows)} runs "
        f"({walls}); {r0['simulations']} simulations, "
        f"{r0['steps']} steps, {r0['workers']} workers, best ({r0['best']}, {r0['best_alpha']})"
    )
    return {"mode": "full", "median_wall_s": med, "runs": rows}


def naive(args: argparse.Namespace) -> dict[str, Any]:
    """Cold (each search spawns its workers, as the CLI does) and warm (one pool kept
    alive, as the app does), compiled then naive, on the same grid."""
    sc = default_scene()
    out: dict[str, Any] = {"mode": "naive"}
    for how in ("cold", "warm"):
        pool = WorkerPool(args.workers) if how == "warm" else None
        if pool is not None:
            pool.wait_ready()
        try:
            fast = timed(sc, resilience=False, workers=args.workers, pool=pool)
            slow = timed(sc, resilience=False, workers=args.workers, config=NAIVE, pool=pool)
        finally:
            if pool is not None:
                pool.shutdown()
        ratio = fast["cpu_us_per_step"] / slow["cpu_us_per_step"]
        for name, r in (("compiled", fast), ("naive", slow)):
            print(
                f"{how} {name:9s} {r['ports']} ports, {r['steps']} steps, {r['wall_s']:.1f} s "
                f"wall on {r['workers']} workers: {r['cpu_us_per_step']:.1f} µs per step"
            )
        print(f"{how} compiled / naive per-step cost: {ratio:.3f} ({100 * ratio:.1f} %)")
        out[how] = {"compiled": fast, "naive": slow, "ratio": ratio}
    return out


def equal(args: argparse.Namespace) -> dict[str, Any]:
    from pathlib import Path

    import compare_runs

    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    walls = {}
    for name, cfg in (("reference", REFERENCE), ("compiled", ControllerConfig())):
        t = time.perf_counter()
        res = run_search(default_scene(), workers=args.workers, config=cfg)
        walls[name] = time.perf_counter() - t
        (out / f"{name}.json").write_text(json.dumps(res.to_dict()))
        print(f"{name:9s} full resilient search {walls[name]:.1f} s wall", flush=True)
    code = compare_runs.compare(out / "reference.json", out / "compiled.json")
    return {"mode": "equal", "wall_s": walls, "compare_exit": code}


def scaling(args: argparse.Namespace) -> dict[str, Any]:
    sizes = [int(s) for s in args.sizes.split(",")]
    workers = [int(w) for w in args.workers_list.split(",")]
    rows = []
    print(f"{'ports':>6} {'workers':>7} {'wall s':>8} {'steps':>9} {'µs/step·worker':>15}")
    for n in sizes:
        if n not in GRIDS:
            raise SystemExit(f"error: --sizes: {n} is not one of {sorted(GRIDS)}")
        sc = scene_with_steps(*GRIDS[n])
        for w in workers:
            r = timed(sc, resilience=False, workers=w)
            rows.append(r)
            print(
                f"{r['ports']:6d} {w:7d} {r['wall_s']:8.1f} {r['steps']:9d} "
                f"{r['cpu_us_per_step']:15.1f}",
                flush=True,
            )
    return {"mode": "scaling", "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("mode", choices=("full", "naive", "equal", "scaling"))
    ap.add_argument("--workers", type=int, default=None, help="default: all cores")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sizes", default="175,637,3751")
    ap.add_argument("--workers-list", default="1,2")
    ap.add_argument("--dask", default=None, metavar="ADDRESS", help="full: on this scheduler")
    ap.add_argument("--out-dir", default="out/equal", help="equal: where the two runs go")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    args.workers = args.workers or default_workers()
    info = machine()
    print(f"# {info}")
    out = {
        "machine": info,
        **{"full": full, "naive": naive, "equal": equal, "scaling": scaling}[args.mode](args),
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
