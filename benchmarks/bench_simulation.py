"""Time single simulations of the default case in one process: median time per control step.

    python benchmarks/bench_simulation.py [--repeats 5] [--impl fast,reference,naive,proxsuite]

Implementations (the same controller; tests check fast == reference to 1e-8):
  fast       compiled step arithmetic (numba) + daqp called directly (the default);
  reference  readable numpy + daqp through qpsolvers;
  proxsuite  readable numpy + persistent warm-started proxsuite dense QPs;
  naive      readable numpy + every level through qpsolvers.solve_qp(solver="proxqp"),
             fresh arrays each step (the baseline of the speed issue).
Per-step time = the whole run (reach + plan + tracking) / tracked steps, so it is a
slight over-estimate of the control step alone. Medians over ports × repeats; ratios
are to ``fast``. Machines here are noisy: compare ratios from one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

from portopt_core.case.io import default_scene
from portopt_core.sim.simulate import ControllerConfig, Simulator

PORTS = ((0.10, 100.0), (0.0, 95.0), (-0.15, 165.0), (0.10, 120.0), (-0.05, 155.0))
CONFIGS = {
    "fast": ControllerConfig(),
    "reference": ControllerConfig(implementation="reference"),
    "proxsuite": ControllerConfig(implementation="reference", qp_backend="proxsuite"),
    "naive": ControllerConfig(implementation="reference", qp_backend="qpsolvers-proxqp"),
}


def bench(config: ControllerConfig, repeats: int) -> dict[str, float]:
    sim = Simulator(default_scene(), config)
    sim.run(*PORTS[0])  # warm-up: imports, compiled code, first QP objects
    per_step, fallbacks = [], 0
    for _ in range(repeats):
        for z, a in PORTS:
            t = time.perf_counter()
            r = sim.run(z, a)
            dt = time.perf_counter() - t
            if r.steps:
                per_step.append(dt / r.steps)
            fallbacks += r.qp_fallbacks
    return {"step_us": 1e6 * statistics.median(per_step), "fallbacks": fallbacks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--impl", default="fast,reference,naive")
    args = ap.parse_args()
    names = [n.strip() for n in args.impl.split(",") if n.strip()]
    for n in names:
        if n not in CONFIGS:
            ap.error(f"--impl: unknown implementation {n!r} (choose from {', '.join(CONFIGS)})")
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"load {os.getloadavg()[0]:.2f}; ports {PORTS}, {args.repeats} repeats")  # fmt: skip
    res = {n: bench(CONFIGS[n], args.repeats) for n in names}
    base = res.get("fast")
    for n, r in res.items():
        ratio = f"  ×{r['step_us'] / base['step_us']:.2f} of fast" if base and n != "fast" else ""
        print(f"{n:10s} median {r['step_us']:8.1f} µs/step  QP fallbacks {r['fallbacks']}{ratio}")


if __name__ == "__main__":
    main()
