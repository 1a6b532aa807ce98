"""``--refine`` against the full 1 cm / 1° search of the default region (issue 13 §3, §4).

    python benchmarks/bench_refine.py [--workers 2] [--out-dir DIR]

Runs, each from the command line with its own worker processes:

* ``portopt search --refine`` on the default case (the 5 cm / 5° grid, then the 1 cm /
  1° lattice round its best resilient ports);
* ``portopt search`` of the same region on the full 1 cm / 1° grid (about 3751 ports,
  with resilience and the search's shortcut): the reference answer, and the §4 target
  (≤ 60 s on 2 workers).

Reports both wall times, the simulations of each (the refinement's own and in all), the
ratio refine / full (goal ≤ 25 %), and whether ``best_refined`` is the full fine search's
``best`` or at least as good (more negative F*). Exit status 1 if it is worse.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _search(out: Path, workers: int, extra: list[str]) -> tuple[dict, float]:
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--quiet", "--out", str(out)]
    t = time.perf_counter()
    r = subprocess.run(
        [*cmd, "--workers", str(workers), *extra],
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
        cwd=str(ROOT),
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        raise SystemExit(f"search {extra} failed:\n{r.stderr[-2000:]}")
    return json.loads(out.read_text()), time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out-dir", type=Path, default=None)
    args = ap.parse_args()
    out = args.out_dir or Path(tempfile.mkdtemp(prefix="portopt-bench-refine-"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"default region, {args.workers} workers, load at start {os.getloadavg()[0]:.2f}")
    ref, t_ref = _search(out / "refine.json", args.workers, ["--refine"])
    fine, t_fine = _search(
        out / "fine.json", args.workers, ["--z-step", "0.01", "--alpha-step", "1"]
    )
    rs, fs = ref["stats"], fine["stats"]
    n_ref = rs["simulations"] + rs["refine_simulations"]
    n_fine = fs["simulations"]
    got, want = ref["best_refined"], fine["best"]
    f_got = got["resilience"]["F_star"] if got else None
    f_want = want["resilience"]["F_star"] if want else None
    grid = ref["best"]
    print("\n| search | wall [s] | simulations | best (z cm, α °) | F* |")
    print("|---|---|---|---|---|")
    for name, t, n, b in (
        ("grid 5 cm / 5° (its best)", t_ref, rs["simulations"], grid),
        ("--refine (best_refined)", t_ref, n_ref, got),
        ("full 1 cm / 1°", t_fine, n_fine, want),
    ):
        where = f"{b['z_m'] * 100:+.0f}, {b['alpha_deg']:g}" if b else "-"
        fs_ = f"{b['resilience']['F_star']:.4g}" if b else "-"
        print(f"| {name} | {t:.1f} | {n} | {where} | {fs_} |")
    print(f"\nfull 1 cm / 1° grid: {fine['stats']['grid_ports']} ports, {fs['wall_s']:.1f} s")
    print(f"refine's simulations / the full fine search's = {n_ref / n_fine:.3f}")
    ok = f_got is not None and f_want is not None and f_got <= f_want
    same = got and want and (got["z_m"], got["alpha_deg"]) == (want["z_m"], want["alpha_deg"])
    print(
        "best_refined: "
        + ("the same port" if same else "another port")
        + (" at least as good" if ok else " WORSE than the full fine search's best")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
