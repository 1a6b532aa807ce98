"""The full default resilient search with the shortcut, exhaustive, and at an earlier
commit, side by side in one run (issue 13 §1 and §4).

    python benchmarks/bench_skip.py [--baseline COMMIT] [--repeats 3] [--workers 2]
                                    [--out-dir DIR] [--no-baseline]

Each repeat runs, one after the other (so that the three share the machine's load):

* ``baseline``: ``portopt search`` of the default case at ``--baseline`` (a git worktree
  of that commit, made in a temporary folder, with its own numba cache);
* ``shortcut``: ``portopt search`` here (only the simulations that can change an
  answer, portopt_core/search/needed.py);
* ``exhaustive``: ``portopt search --exhaustive`` here (every location).

Every run starts its own worker processes, as the command line does. It reports the
median wall time of each (the CLI's own ``stats.wall_s`` and the process's), the ratios
shortcut / baseline and shortcut / exhaustive, the simulations and control steps of
each, and checks the results: the shortcut against the exhaustive run
(:func:`portopt_core.search.compare.shortcut_differences`: every F, F*, rank, best,
best_plain and Table I identical) and the exhaustive run against the baseline (every
port and neighbour identical, statistics aside). Exit status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from portopt_core.search.compare import shortcut_differences  # noqa: E402

#: The last commit before issue 13's work (the search package split came next).
DEFAULT_BASELINE = "b9995df"


def _search(src: Path, out: Path, workers: int, extra: list[str], cache: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), NUMBA_CACHE_DIR=str(cache))
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--quiet", "--out", str(out)]
    t = time.perf_counter()
    # cwd too: `python -m` puts the working directory before PYTHONPATH on sys.path.
    r = subprocess.run(
        [*cmd, "--workers", str(workers), *extra],
        env=env,
        cwd=str(src),
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"search failed ({src}, {extra}):\n{r.stderr[-2000:]}")
    doc = json.loads(out.read_text())
    doc["_process_wall_s"] = wall
    return doc


def _warm(src: Path, cache: Path) -> None:
    """Compile the control step into ``cache`` before any timed run: a fresh numba cache
    costs ~50 s of CPU in each worker's first port, inside the search's 120 s watchdog
    (on a loaded machine a port then times out and the results differ)."""
    code = (
        "from portopt_core.case.io import default_scene;"
        "from portopt_core.sim.simulate import Simulator;"
        "Simulator(default_scene()).run(0.0, 100.0)"
    )
    env = dict(os.environ, PYTHONPATH=str(src), NUMBA_CACHE_DIR=str(cache))
    subprocess.run([sys.executable, "-c", code], env=env, cwd=str(src), check=True)


def _without_stats(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k not in ("stats", "_process_wall_s", "software")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", default=DEFAULT_BASELINE, help="commit to compare against")
    ap.add_argument("--no-baseline", action="store_true", help="only shortcut vs exhaustive")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out-dir", type=Path, default=None, help="keep the search documents")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="portopt-bench-skip-"))
    out_dir = args.out_dir or tmp
    out_dir.mkdir(parents=True, exist_ok=True)
    kinds = {"shortcut": (ROOT, []), "exhaustive": (ROOT, ["--exhaustive"])}
    if not args.no_baseline:
        wt = tmp / "baseline"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(wt), args.baseline],
            check=True,
        )
        kinds = {"baseline": (wt, []), **kinds}
    print(
        f"default case, {args.workers} workers, {args.repeats} repeats, load at start "
        f"{os.getloadavg()[0]:.2f}; baseline {args.baseline if not args.no_baseline else '-'}"
    )
    for name, (src, _) in kinds.items():
        _warm(src, tmp / f"nc_{name}")
    runs: dict[str, list[dict]] = {k: [] for k in kinds}
    failures: list[str] = []
    try:
        for i in range(args.repeats):
            for name, (src, extra) in kinds.items():
                doc = _search(
                    src, out_dir / f"{name}_{i}.json", args.workers, extra, tmp / f"nc_{name}"
                )
                runs[name].append(doc)
                st = doc["stats"]
                print(
                    f"  {i + 1}/{args.repeats} {name:10s} {st['wall_s']:6.1f} s "
                    f"({doc['_process_wall_s']:.1f} s process), {st['simulations']} "
                    f"simulations, {st['steps']} steps"
                )
            diff = shortcut_differences(runs["shortcut"][-1], runs["exhaustive"][-1])
            failures += [f"shortcut vs exhaustive: {d}" for d in diff]
            if "baseline" in runs and _without_stats(runs["baseline"][-1]) != _without_stats(
                runs["exhaustive"][-1]
            ):
                failures.append("exhaustive vs baseline: results differ")
    finally:
        if not args.no_baseline:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp / "baseline")],
                check=False,
            )

    med = {k: statistics.median(d["stats"]["wall_s"] for d in v) for k, v in runs.items()}
    print("\n| search | median wall [s] | simulations | control steps | skipped |")
    print("|---|---|---|---|---|")
    for k, v in runs.items():
        st = v[0]["stats"]
        print(
            f"| {k} | {med[k]:.1f} | {st['simulations']} | {st['steps']} | {st.get('skipped', 0)} |"
        )
    if "baseline" in med:
        print(f"\nshortcut / baseline   = {med['shortcut'] / med['baseline']:.2f}")
    print(f"shortcut / exhaustive = {med['shortcut'] / med['exhaustive']:.2f}")
    print("results: " + ("identical (see the module's checks)" if not failures else "DIFFER"))
    for f in failures[:20]:
        print("  " + f)
    (out_dir / "bench_skip.json").write_text(
        json.dumps(
            {
                "median_wall_s": med,
                "walls_s": {k: [d["stats"]["wall_s"] for d in v] for k, v in runs.items()},
                "failures": failures,
            },
            indent=1,
        )
    )
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
