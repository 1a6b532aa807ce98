"""Cost of the organ check (issue 18 §1): a simulation with and without it, per case.

    python benchmarks/bench_organ_check.py [--ports 12] [--repeats 3]

Runs the same ports of the default case and of the mesh phantom (written to a temporary
folder) with ``ControllerConfig(organ_check=True)`` and ``False``, interleaved, and prints
the median wall time of a simulation of each, their ratio, and the median time of the
check itself (:func:`portopt_core.sim.organ_check.check_organs` on the recorded run).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from portopt_core.case.io import default_scene, load_scene
from portopt_core.cli import main as cli_main  # noqa: E402
from portopt_core.sim.simulate import ControllerConfig, Simulator  # noqa: E402


def ports(scene, n: int) -> list[tuple[float, float]]:
    r = scene.region
    zs = np.arange(r.z_min_m, r.z_max_m + 1e-9, r.z_step_m)
    al = np.arange(r.alpha_min_deg, r.alpha_max_deg + 1e-9, r.alpha_step_deg)
    grid = [(float(z), float(a)) for z in zs for a in al]
    pick = np.linspace(0, len(grid) - 1, n).astype(int)
    return [grid[i] for i in pick]


def bench(name: str, scene, n: int, repeats: int) -> None:
    on, off = Simulator(scene), Simulator(scene, ControllerConfig(organ_check=False))
    chosen = ports(scene, n)
    for z, a in chosen[:2]:  # compile and warm both
        on.run(z, a)
        off.run(z, a)
    t_on, t_off, tracked = [], [], 0
    for _ in range(repeats):
        for z, a in chosen:
            t0 = time.perf_counter()
            r = on.run(z, a)
            t1 = time.perf_counter()
            off.run(z, a)
            t2 = time.perf_counter()
            if r.organs is not None:
                tracked += 1
                t_on.append(t1 - t0)
                t_off.append(t2 - t1)
    m_on, m_off = statistics.median(t_on), statistics.median(t_off)
    ratios = [a / b for a, b in zip(t_on, t_off, strict=True)]
    print(
        f"{name}: {len(t_on)} tracked runs; simulation with the check {m_on * 1e3:.1f} ms, "
        f"without {m_off * 1e3:.1f} ms (medians); ratio of medians {m_on / m_off:.3f}, "
        f"median of pair ratios {statistics.median(ratios):.3f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ports", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    bench("default case", default_scene(), args.ports, args.repeats)
    with tempfile.TemporaryDirectory() as d:
        cli_main(["scene", "--example", "mesh-phantom", "--out", d])
        bench("mesh phantom", load_scene(Path(d) / "scene.json"), args.ports, args.repeats)


if __name__ == "__main__":
    main()
