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

Cold (``--cold-only`` runs only this part): ``stats.first_result_s`` (issue 18 §5: from
the search's start to its first port's result) of ``portopt search`` in a new process
each time, with a new empty store, stopped with SIGINT once its first result is stored
(it then writes what finished, ``stats`` included): the default case, and an imported
11-organ segmentation (a synthetic TotalSegmentator folder, 4 mm voxels, imported with
``portopt_core.imaging``; needs ``portopt[imaging]``); median of ``--cold-runs`` (3), each
run printed too, with the time from the process's start. The distance-grid cache
(``PORTOPT_CACHE_DIR``) is a new folder for the benchmark: the first imported run
builds the organs' grids, the later runs load them (as a second search of a case does).
The numba cache is whatever this install has (``controller compiled`` says which).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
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
    runs: int, workers: int | None, resilience: bool, tmp: Path, scene_path: Path | None = None
) -> tuple[list[float], list[float]]:
    """The app with the case open (the default case, or the scene at ``scene_path``)."""
    from portopt_app.server import serve

    from portopt_core.case.io import default_scene, load_scene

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
        if scene_path is not None:
            # The surgeon opens the case (an upload, a stored case): the workers build its
            # Simulators while the page shows it (App.set_case → SearchRunner.prepare).
            t = time.monotonic()
            app.set_case(load_scene(scene_path), "opened for the benchmark")
            for f in getattr(app.runner, "prepared", []):
                f.result(timeout=300)
            print(f"app: case opened, workers ready in {time.monotonic() - t:.2f} s", flush=True)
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
    from portopt_core.case.io import default_scene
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


#: The synthetic segmentation's structures: RAS centre [mm] and semi-axes [mm]; 11 organs
#: and the tumour (on the right kidney's anterior face), inside a body ellipse.
SEG_BLOBS = {
    "kidney_right": ((55.0, -30.0, 0.0), (25.0, 20.0, 50.0)),
    "kidney_left": ((-55.0, -30.0, 15.0), (25.0, 20.0, 50.0)),
    "liver": ((75.0, 10.0, 110.0), (60.0, 55.0, 50.0)),
    "spleen": ((-80.0, -10.0, 100.0), (30.0, 25.0, 40.0)),
    "stomach": ((-40.0, 45.0, 110.0), (35.0, 25.0, 30.0)),
    "pancreas": ((0.0, 5.0, 50.0), (40.0, 12.0, 12.0)),
    "gallbladder": ((60.0, 45.0, 60.0), (15.0, 12.0, 20.0)),
    "aorta": ((-15.0, -40.0, 0.0), (10.0, 10.0, 190.0)),
    "inferior_vena_cava": ((15.0, -35.0, 0.0), (10.0, 10.0, 190.0)),
    "duodenum": ((30.0, 20.0, 20.0), (20.0, 10.0, 20.0)),
    "colon": ((0.0, 60.0, -80.0), (90.0, 20.0, 25.0)),
    "tumour": ((55.0, -2.0, 25.0), (14.0, 7.0, 14.0)),
}
SEG_BODY_MM = (160.0, 110.0, 200.0)  # R-L, A-P semi-axes, half length along S
SEG_VOXEL_MM = 4.0


def imported_case(tmp: Path) -> Path:
    """Write the synthetic TotalSegmentator folder and import it: the scene's path."""
    import nibabel as nib
    import numpy as np

    from portopt_core.imaging import ImportOptions, import_segmentation

    half = np.array([180.0, 130.0, 215.0])
    shape = tuple(int(np.ceil(2 * h / SEG_VOXEL_MM)) + 1 for h in half)
    A = np.eye(4)
    A[:3, :3] *= SEG_VOXEL_MM
    A[:3, 3] = -SEG_VOXEL_MM * (np.array(shape) - 1) / 2.0
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    P = ijk @ A[:3, :3].T + A[:3, 3]
    a, b, h = SEG_BODY_MM
    masks = {"body": ((P[..., 0] / a) ** 2 + (P[..., 1] / b) ** 2 <= 1) & (np.abs(P[..., 2]) <= h)}
    for name, (c, r) in SEG_BLOBS.items():
        masks[name] = (((P - np.array(c)) / np.array(r)) ** 2).sum(-1) <= 1.0
    masks["kidney_right"] &= ~masks["tumour"]
    src = tmp / "ts"
    src.mkdir()
    for name, m in masks.items():
        nib.save(nib.Nifti1Image(m.astype(np.uint8), A), src / f"{name}.nii.gz")
    organs = [n for n in SEG_BLOBS if n != "tumour"]
    res = import_segmentation(src, tmp / "case", ImportOptions(tumor_label="tumour", organs=organs))
    return Path(res.scene_path)


def cold_first_result(scene: Path | None, tmp: Path, tag: str, env: dict) -> tuple[float, float]:
    """One ``portopt search`` in a new process, stopped after its first stored result:
    (stats.first_result_s, seconds from the process's start to the first stored result)."""
    db, out = tmp / f"{tag}.db", tmp / f"{tag}.json"
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--quiet", "--store", str(db)]
    if scene is not None:
        cmd += ["--scene", str(scene)]
    t = time.monotonic()
    pr = subprocess.Popen(
        [*cmd, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env
    )
    try:
        while _stored(db) < 1:
            if pr.poll() is not None or time.monotonic() - t > 600:
                raise SystemExit(f"the CLI search ended or stalled: {pr.stderr.read()!r}")
            time.sleep(0.005)
        wall = time.monotonic() - t
        pr.send_signal(signal.SIGINT)  # writes what finished, stats included
        pr.wait(120)
    finally:
        if pr.poll() is None:
            pr.kill()
            pr.wait(60)
    st = json.loads(out.read_text())["stats"]
    return float(st["first_result_s"]), wall


def bench_cold(runs: int, tmp: Path) -> Path:
    """The cold-process figures; returns the imported case's scene file."""
    from portopt_core.sim.controller_cache import controller_compiled

    env = dict(os.environ, PORTOPT_CACHE_DIR=str(tmp / "grid-cache"))
    print(f"controller compiled (numba cache warm): {controller_compiled()}", flush=True)
    t = time.monotonic()
    imported = imported_case(tmp)
    n_org = len(json.loads(imported.read_text())["organs"])
    print(f"imported the {n_org}-organ segmentation in {time.monotonic() - t:.1f} s", flush=True)
    for name, scene in (("default case", None), (f"imported {n_org}-organ case", imported)):
        firsts, walls = [], []
        for i in range(runs):
            f, w = cold_first_result(scene, tmp, f"cold-{'imp' if scene else 'def'}-{i}", env)
            firsts.append(f)
            walls.append(w)
            print(
                f"  {name}, run {i + 1}: stats.first_result_s {f:.2f} s "
                f"({w:.2f} s from the process's start)",
                flush=True,
            )
        print(
            f"cold process, {name}: first_result_s median {statistics.median(firsts):.2f} s "
            f"(min {min(firsts):.2f}, max {max(firsts):.2f}, {runs} runs); from the process's "
            f"start median {statistics.median(walls):.2f} s",
            flush=True,
        )
    return imported


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-resilience", action="store_true")
    ap.add_argument("--cold-runs", type=int, default=3)
    ap.add_argument("--cold-only", action="store_true", help="only the cold-process part")
    ap.add_argument(
        "--imported-app", action="store_true",
        help="only the cold part and the app with the imported case open (goal <= 3 s)",
    )  # fmt: skip
    args = ap.parse_args()
    resilience = not args.no_resilience
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    load = os.getloadavg()[0]
    print(f"load average (1 min) at start: {load:.2f} on {os.cpu_count()} cores", flush=True)
    with tempfile.TemporaryDirectory(prefix="portopt-bench-") as d:
        tmp = Path(d)
        imported = bench_cold(args.cold_runs, tmp)
        if args.cold_only:
            return
        if args.imported_app:
            times, _ = bench_app(args.runs, args.workers, resilience, tmp, imported)
            med = statistics.median(times)
            print(
                f"app, imported case open, warm pool: first port result median {med:.2f} s "
                f"(min {min(times):.2f}, max {max(times):.2f}, {len(times)} runs); goal <= 3 s: "
                f"{'met' if med <= 3.0 else 'NOT met'}"
            )
            return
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
