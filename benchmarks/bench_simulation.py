"""Time single simulations of the default case: median wall time per run and per control step.

    python benchmarks/bench_simulation.py [--repeats 7] [--backend daqp|proxsuite|both]

Reports medians (these machines are noisy) and, with --backend both, the ratio.
"""

from __future__ import annotations

import argparse
import statistics
import time

from portopt_core.scene import default_scene
from portopt_core.simulate import ControllerConfig, Simulator

PORTS = ((0.0, 95.0), (-0.15, 165.0), (0.1, 120.0), (-0.05, 155.0))


def bench(backend: str, repeats: int) -> dict[str, float]:
    sim = Simulator(default_scene(), ControllerConfig(qp_backend=backend))
    sim.run(*PORTS[0])  # warm-up (imports, first QP objects)
    per_run, per_step, fallbacks = [], [], 0
    for _ in range(repeats):
        for z, a in PORTS:
            t = time.perf_counter()
            r = sim.run(z, a)
            dt = time.perf_counter() - t
            per_run.append(dt)
            if r.steps:
                per_step.append(dt / r.steps)
            fallbacks += r.qp_fallbacks
    return {
        "run_s": statistics.median(per_run),
        "step_ms": 1e3 * statistics.median(per_step),
        "fallbacks": fallbacks,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--backend", default="daqp", choices=("daqp", "proxsuite", "both"))
    args = ap.parse_args()
    backends = ("daqp", "proxsuite") if args.backend == "both" else (args.backend,)
    res = {}
    for b in backends:
        res[b] = bench(b, args.repeats)
        print(
            f"{b:10s} median {res[b]['run_s']:.3f} s/run, {res[b]['step_ms']:.3f} ms/step, "
            f"QP fallbacks {res[b]['fallbacks']} (ports {PORTS}, {args.repeats} repeats)"
        )
    if len(res) == 2:
        print(
            f"proxsuite / daqp time ratio: {res['proxsuite']['run_s'] / res['daqp']['run_s']:.2f}"
        )


if __name__ == "__main__":
    main()
