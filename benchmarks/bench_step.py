"""The fast path's control step, side by side with an older commit, and equal results.

    python benchmarks/bench_step.py [--base daf364c] [--rounds 3] [--repeats 3] [--ports 5]

Issue 13 §2: the compiled control step ≤ 30 µs median with identical results. Each
tree (this checkout, and ``--base`` checked out with ``git worktree`` into
``--worktree``, kept there so its numba cache stays warm between runs) is measured in
its own subprocess with PYTHONPATH pointing at it; the trees alternate over
``--rounds`` rounds (the order flipped each round) so that the shared machine's drift
hits both alike. A subprocess simulates the default case's first ``--ports`` ports of
PORTS ``--repeats`` times after one warm-up run, and times:

* the control step: ``Simulator._track_fast`` (the tracked steps: pinocchio's
  kinematics, the compiled arithmetic, the three QPs) divided by its steps [µs], in
  wall time and in the thread's CPU time (which leaves out the waits for a core that
  other jobs cause on a loaded machine, though not their effect on caches);
* the whole simulation per tracked step: ``Simulator.run`` (reach IK, plan, tracking,
  the replayed reach and the whole-robot clearance sweep) / steps [µs].

``--head-config`` / ``--base-config`` (JSON: ControllerConfig fields) run a tree with
another controller, e.g. issue 20's goals: the step with avoidance rows against the
step without (``--head-config '{"avoidance": true}'``), and a simulation with avoidance
against one without any clearance (``--base-config '{"clearance": false}'``); results
then differ on purpose (reported, exit status 0).

Printed: median and interquartile range over every (port, repeat, round) sample, the
ratio of the medians, the 1-minute load before and after, and the equality of every
port's summary between the trees (feasible, reason, F, the six measures, RCM and tip
errors, QP fallbacks and failures, postures tried, the clearance): "identical" means
equal to the bit; otherwise the largest relative difference. Exit status 1 when a
summary differs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

#: The last commit before the faster step (issue 13 §2).
BASE = "daf364c"
#: Default-case ports (z [m], α [deg]): the resilient optimum first, then a spread.
PORTS = (
    (0.10, 100.0),
    (0.0, 95.0),
    (-0.15, 165.0),
    (0.10, 120.0),
    (-0.05, 155.0),
    (0.15, 140.0),
    (-0.10, 120.0),
)
REPO = Path(__file__).resolve().parents[1]


def _summary(run: Any) -> dict[str, Any]:
    """A port's result as the search reports it: floats as repr, so equal means bit-equal."""
    m = run.metrics
    clr = run.clearance
    return {
        "feasible": run.feasible,
        "reason": run.reason,
        "F": repr(m.F) if m is not None else None,
        "metrics": [repr(v) for v in m.as_tuple()] if m is not None else None,
        "errors": [repr(v) for v in (run.rcm_max_m, run.tip_max_m, run.tip_cut_max_m,
                                     run.rcm_reach_m)],
        "steps": run.steps,
        "qp": [run.qp_fallbacks, run.qp_failures],
        "postures_tried": run.postures_tried,
        "clearance": None if clr is None else _exact(clr),
    }  # fmt: skip


def _exact(obj: Any) -> Any:
    """A dataclass / array / float tree as JSON with every float as repr (bit-exact)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _exact(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _exact(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_exact(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _exact(obj.tolist())
    return repr(obj) if isinstance(obj, float) else obj


def worker(n_ports: int, repeats: int, config: dict[str, Any] | None = None) -> dict[str, Any]:
    """Measure the tree on sys.path (run in a subprocess): per-sample µs and the summaries."""
    import portopt_core

    try:
        from portopt_core.case.io import default_scene
        from portopt_core.sim.simulate import ControllerConfig, Simulator
    except ModuleNotFoundError:  # a tree before the packages of issue 19 (daf364c)
        from portopt_core.scene import default_scene  # type: ignore[no-redef]
        from portopt_core.simulate import ControllerConfig, Simulator  # type: ignore[no-redef]

    sim = Simulator(default_scene(), ControllerConfig(**(config or {})))
    track = sim._track_fast
    last = [0.0, 0.0]

    def timed(plan: Any, reach: Any) -> Any:
        t0, c0 = time.perf_counter(), time.thread_time()
        ser = track(plan, reach)
        last[0] += time.perf_counter() - t0
        last[1] += time.thread_time() - c0
        return ser

    sim._track_fast = timed  # type: ignore[method-assign]
    ports = PORTS[:n_ports]
    sim.run(*ports[0])  # warm-up: compiled code from the cache, the collision model
    step_us: list[float] = []
    cpu_us: list[float] = []
    run_us: list[float] = []
    summaries: dict[str, Any] = {}
    for _ in range(repeats):
        for z, a in ports:
            last[0] = last[1] = 0.0
            t0 = time.perf_counter()
            r = sim.run(z, a)
            wall = time.perf_counter() - t0
            if r.steps:
                # Posture retries track more than r.steps steps; count what was tracked.
                tracked = r.steps * r.postures_tried
                step_us.append(1e6 * last[0] / tracked)
                cpu_us.append(1e6 * last[1] / tracked)
                run_us.append(1e6 * wall / tracked)
            s = _summary(r)
            key = f"{z:g},{a:g}"
            if key in summaries and summaries[key] != s:
                raise RuntimeError(f"port {key}: a repeat differs from the first run")
            summaries[key] = s
    return {
        "source": str(Path(portopt_core.__file__).parent),
        "step_us": step_us,
        "cpu_us": cpu_us,
        "run_us": run_us,
        "summaries": summaries,
    }


def worktree(commit: str, path: Path) -> Path:
    """``commit`` checked out (detached) at ``path``; reused when already there."""
    want = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", f"{commit}^{{commit}}"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    if path.exists():
        have = subprocess.run(
            ["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        if have == want:
            return path
        raise SystemExit(f"{path} holds {have or 'no checkout'}, not {commit}: pass --worktree")
    path.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        ["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), want],
        check=True, capture_output=True,
    )  # fmt: skip
    return path


def run_worker(tree: Path, n_ports: int, repeats: int, config: str = "{}") -> dict[str, Any]:
    """The worker in a fresh interpreter with ``tree`` first on PYTHONPATH."""
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--worker",
         "--ports", str(n_ports), "--repeats", str(repeats), "--config", config],
        cwd=tree, env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if Path(res["source"]).resolve() != (tree / "portopt_core").resolve():
        raise RuntimeError(f"the worker imported {res['source']}, not {tree}'s portopt_core")
    return res


def quartiles(v: list[float]) -> tuple[float, float, float]:
    """(median, first quartile, third quartile)."""
    q1, q2, q3 = statistics.quantiles(v, n=4)
    return statistics.median(v), q1, q3


def compare(a: dict[str, Any], b: dict[str, Any]) -> tuple[int, float]:
    """(fields that differ, their largest relative difference) between two summary sets."""
    n, worst = 0, 0.0
    for key in a:
        for field, va in a[key].items():
            vb = b[key][field]
            if va == vb:
                continue
            n += 1
            pairs = zip(va, vb, strict=True) if isinstance(va, list) else [(va, vb)]
            for x, y in pairs:
                try:
                    fx, fy = float(x), float(y)
                except (TypeError, ValueError):
                    worst = math.inf if x != y else worst
                    continue
                if fx != fy:
                    worst = max(worst, abs(fx - fy) / max(abs(fx), abs(fy)))
    return n, worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--base", default=BASE, help="commit to compare with (default %(default)s)")
    ap.add_argument("--worktree", type=Path, default=None,
                    help="the base's checkout (/tmp/portopt_bench_step/<commit>)")  # fmt: skip
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ports", type=int, default=5, help=f"first n of PORTS (≤ {len(PORTS)})")
    ap.add_argument("--head-config", default="{}", help="JSON ControllerConfig fields (head)")
    ap.add_argument("--base-config", default="{}", help="JSON ControllerConfig fields (base)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--config", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(args.ports, args.repeats, json.loads(args.config))))
        return 0
    configs = {"base": args.base_config, "head": args.head_config}
    same_config = json.loads(args.base_config) == json.loads(args.head_config)
    base_tree = worktree(args.base, args.worktree or Path("/tmp/portopt_bench_step") / args.base)
    trees = {"base": base_tree, "head": REPO}
    load0 = os.getloadavg()[0]
    print(f"# {os.cpu_count()} cores, load {load0:.2f}; base {args.base} at {base_tree}; "
          f"head {REPO}; {args.ports} ports x {args.repeats} repeats x {args.rounds} "
          f"rounds; configs base {args.base_config} head {args.head_config}")  # fmt: skip
    res: dict[str, dict[str, Any]] = {n: {"step_us": [], "cpu_us": [], "run_us": []} for n in trees}
    for r in range(args.rounds):
        for name in ("base", "head") if r % 2 == 0 else ("head", "base"):
            got = run_worker(trees[name], args.ports, args.repeats, configs[name])
            res[name]["step_us"] += got["step_us"]
            res[name]["cpu_us"] += got["cpu_us"]
            res[name]["run_us"] += got["run_us"]
            res[name]["summaries"] = got["summaries"]
            print(f"  round {r + 1} {name}: control step median "
                  f"{statistics.median(got['step_us']):.1f} µs", flush=True)  # fmt: skip
    print(f"# load after {os.getloadavg()[0]:.2f}")
    rows = (
        ("step_us", "control step (wall)"),
        ("cpu_us", "control step (CPU)"),
        ("run_us", "whole simulation / step"),
    )
    for what, label in rows:
        mb, qb1, qb3 = quartiles(res["base"][what])
        mh, qh1, qh3 = quartiles(res["head"][what])
        print(f"{label:24s} base {mb:6.1f} µs (IQR {qb1:.1f}–{qb3:.1f})  head {mh:6.1f} µs "
              f"(IQR {qh1:.1f}–{qh3:.1f})  head/base {mh / mb:.3f}  "
              f"n={len(res['head'][what])}")  # fmt: skip
    n, worst = compare(res["base"]["summaries"], res["head"]["summaries"])
    ports = len(res["base"]["summaries"])
    if n == 0:
        print(f"summaries of {ports} ports (F, measures, errors, QP counts, clearance): identical")
    else:
        print(f"summaries of {ports} ports: {n} fields differ, largest relative "
              f"difference {worst:.3g}")  # fmt: skip
    return 1 if n and same_config else 0


if __name__ == "__main__":
    sys.exit(main())
