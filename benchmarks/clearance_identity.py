"""Are the clearance check's outputs the same to the bit at two commits?

    python benchmarks/clearance_identity.py dump NEW.pkl                 # this tree
    python benchmarks/clearance_identity.py dump OLD.pkl --src CHECKOUT  # another commit
    python benchmarks/clearance_identity.py compare OLD.pkl NEW.pkl

(CHECKOUT: e.g. ``git worktree add /tmp/old 7e3c83f``.)

``dump`` writes, for the default case and the mesh phantom: at 300 random joint
configurations (seed 3) every capsule's distance [m] and pair (``_evaluate``), the
closest contact and every contact; and for every 4th port of the region a whole run
(feasibility, reason, postures tried, the clearance block, the metrics; and the joint
trajectory [rad] of the recorded run). ``compare`` counts the entries that differ to the
bit (exit status 1 if any). A change meant to be a speed-up only must give 0.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
from typing import Any

import numpy as np


def dump(path: str) -> None:
    from portopt_core.assets import path as asset_path

    from portopt_core.case.io import default_scene, load_scene
    from portopt_core.sim.simulate import Simulator

    cases = {
        "default": default_scene(),
        "phantom": load_scene(asset_path("scenes", "mesh-phantom", "scene.json")),
    }
    out: dict[str, list[tuple[Any, ...]]] = {}
    for name, scene in cases.items():
        sim = Simulator(scene)
        cm = sim.collision
        rng = np.random.default_rng(3)
        lo, hi = cm.model.lowerPositionLimit, cm.model.upperPositionLimit
        evals = []
        for _ in range(300):
            q = rng.uniform(lo, hi)
            d, k = cm._evaluate(q, None)
            evals.append(
                (d.copy(), list(k), _plain(cm.closest(q, None)), _plain(cm.contacts(q, None)))
            )
        out[f"{name}: configurations"] = evals
        runs = []
        for z, a in list(scene.region.ports())[::4]:
            r = sim.run(z, a)  # as a search runs it
            tr = sim.run(z, a, record=True).trajectory  # as the app replays it
            runs.append((
                r.feasible, r.reason, r.postures_tried,
                _plain(r.clearance), _plain(r.metrics),
                None if tr is None else np.asarray(tr.q).copy(),
            ))  # fmt: skip
        out[f"{name}: runs"] = runs
    with open(path, "wb") as f:
        pickle.dump(out, f)
    import portopt_core

    engine = os.path.dirname(portopt_core.__file__)
    print(f"wrote {path} (engine {engine}): " + ", ".join(f"{len(v)} {k}" for k, v in out.items()))


def _plain(x: Any) -> Any:
    """Dataclasses as dicts, sequences as lists, arrays copied: comparable by :func:`_same`
    (a repr would round the arrays)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.copy()
    return x


def _same(u: Any, v: Any) -> bool:
    """Equal to the bit (NaN equal to NaN), through dicts and lists."""
    if isinstance(u, dict) and isinstance(v, dict):
        return u.keys() == v.keys() and all(_same(u[k], v[k]) for k in u)
    if isinstance(u, list | tuple) and isinstance(v, list | tuple):
        return len(u) == len(v) and all(_same(a, b) for a, b in zip(u, v, strict=True))
    if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
        u, v = np.asarray(u), np.asarray(v)
        return u.shape == v.shape and bool(np.array_equal(u, v, equal_nan=True))
    if isinstance(u, float) and isinstance(v, float) and u != u and v != v:
        return True
    return bool(u == v) and type(u) is type(v)


def compare(a_path: str, b_path: str) -> int:
    with open(a_path, "rb") as f:
        a = pickle.load(f)
    with open(b_path, "rb") as f:
        b = pickle.load(f)
    differ = 0
    for key in a:
        n = sum(not _same(x, y) for x, y in zip(a[key], b.get(key, []), strict=False))
        n += abs(len(a[key]) - len(b.get(key, [])))
        print(f"{key}: {len(a[key])} entries, {n} differ")
        differ += n
    return 1 if differ else 0


def dump_from(src: str, path: str) -> None:
    """:func:`dump` with the engine of the checkout ``src``, in a fresh process."""
    # The working directory and PYTHONPATH both: this venv's editable install would
    # otherwise import this tree's portopt_core (its finder runs before PYTHONPATH).
    code = (
        "import runpy, sys; sys.argv = ['clearance_identity', 'dump', sys.argv[1]];"
        f"runpy.run_path({os.path.abspath(__file__)!r}, run_name='__main__')"
    )
    env = dict(os.environ, PYTHONPATH=os.path.abspath(src))
    cmd = [sys.executable, "-c", code, os.path.abspath(path)]
    subprocess.run(cmd, env=env, cwd=src, check=True)


def main() -> int:
    args = sys.argv[1:]
    if len(args) == 2 and args[0] == "dump":
        dump(args[1])
        return 0
    if len(args) == 4 and args[0] == "dump" and args[2] == "--src":
        dump_from(args[3], args[1])
        return 0
    if len(args) == 3 and args[0] == "compare":
        return compare(args[1], args[2])
    print(__doc__.strip().split("\n\n")[1], file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
