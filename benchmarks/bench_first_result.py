"""Time to the first port result: in the app (warm worker pool) and from the CLI (cold).

    python benchmarks/bench_first_result.py [--runs 7] [--workers N] [--no-resilience]

App: starts the real app in this process (viser server on a free loopback port, test
mode, no browser), waits until its worker pool is warm, then per run calls the same
entry as the ``Run search`` button (``App.run_search``) on the default case and times
until the first port's result is in the app's state, and until the first feasible
(scored) one is; then cancels. Each run uses a new
empty store, so nothing is reused. Goal: < 1 s.

CLI: ``portopt search --store FILE.db`` on the default case as a subprocess, timed from
start until the first simulation is committed to the store (process start, imports and
worker spawn included), and in-process ``run_search`` without a pool until its first
``on_result``.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

GOAL_S = 1.0


def _stored(db: Path) -> int:
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1)
        try:
            return int(con.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def _first_scored(app) -> bool:
    with app.state.lock:
        return any(s.get("feasible") for s in app.state.summaries.values())


def bench_app(
    runs: int, workers: int | None, resilience: bool, tmp: Path
) -> tuple[list[float], list[float]]:
    from app.server import serve
    from portopt_core.scene import default_scene

    t0 = time.monotonic()
    app = serve(
        default_scene(),
        port=0,
        block=False,
        test_mode=True,
        workers=workers,
        store_path=tmp / "app.db",
    )
    try:
        if not app.runner.wait_warm(300):
            raise SystemExit("the app's worker pool did not get warm in 300 s")
        print(f"app: started and warm in {time.monotonic() - t0:.2f} s", flush=True)
        times, scored = [], []
        for i in range(runs):
            app.runner.store_path = tmp / f"run{i}.db"  # empty: nothing to reuse
            t = time.monotonic()
            app.run_search(resilience=resilience)
            while app.state.snapshot()["done"] < 1:
                if time.monotonic() - t > 120:
                    raise SystemExit("no result in 120 s")
                time.sleep(0.002)
            dt = time.monotonic() - t
            times.append(dt)
            while not _first_scored(app):
                if time.monotonic() - t > 120:
                    raise SystemExit("no feasible port in 120 s")
                time.sleep(0.002)
            scored.append(time.monotonic() - t)
            print(
                f"  run {i + 1}: first port result after {dt * 1e3:.0f} ms, first feasible "
                f"(scored) port after {scored[-1] * 1e3:.0f} ms",
                flush=True,
            )
            app.cancel_search()
            app.wait_until(lambda: not app.runner.running, 60)
            time.sleep(1.0)  # let the cancelled batches drain from the pool
        return times, scored
    finally:
        app.stop()


def bench_cli(resilience: bool, tmp: Path) -> float:
    db = tmp / "cli.db"
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--quiet", "--store", str(db)]
    if not resilience:
        cmd.append("--no-resilience")
    t = time.monotonic()
    pr = subprocess.Popen(
        [*cmd, "--out", str(tmp / "cli.json")], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        while _stored(db) < 1:
            if pr.poll() is not None or time.monotonic() - t > 300:
                raise SystemExit(f"the CLI search ended or stalled: {pr.stderr.read()!r}")
            time.sleep(0.005)
        return time.monotonic() - t
    finally:
        pr.terminate()
        pr.wait(60)


def bench_cold_run_search(resilience: bool) -> float:
    from portopt_core.scene import default_scene
    from portopt_core.search import run_search

    t = time.monotonic()
    first: list[float] = []

    def on_result(summary, done, total):
        if not first:
            first.append(time.monotonic() - t)

    run_search(
        default_scene(), resilience=resilience, on_result=on_result, should_stop=lambda: bool(first)
    )
    return first[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-resilience", action="store_true")
    args = ap.parse_args()
    resilience = not args.no_resilience
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory(prefix="portopt-bench-") as d:
        tmp = Path(d)
        times, scored = bench_app(args.runs, args.workers, resilience, tmp)
        for what, ts in (("first port result", times), ("first feasible port", scored)):
            med = statistics.median(ts)
            print(
                f"app, warm pool: {what} median {med * 1e3:.0f} ms "
                f"(min {min(ts) * 1e3:.0f}, max {max(ts) * 1e3:.0f}, {len(ts)} runs); "
                f"goal < {GOAL_S:g} s: {'met' if med < GOAL_S else 'NOT met'}"
            )
        cold = bench_cold_run_search(resilience)
        print(f"run_search without a pool (spawns its workers): first result {cold:.2f} s")
        cli = bench_cli(resilience, tmp)
        print(f"portopt search (new process): first simulation stored {cli:.2f} s after start")


if __name__ == "__main__":
    main()
