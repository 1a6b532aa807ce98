"""The full resilient search without and with the avoidance rows, on three cases (issue 20
§3): the default case, the mesh phantom, and an imported segmentation.

    python benchmarks/avoidance_cases.py [--workers 2] [--out RESULTS.json]

Each case is searched twice in one run, ``portopt search`` as a user calls it, with and
without ``--avoidance`` (the default region, resilience on, the shortcut): printed side by
side, the feasible ports, the ports with a full F*, the resilient and the plain optimum
(z, α, F, F*), the simulations and the wall time, and how many feasible ports changed
their values (the rest keep them to the bit). The imported case is the synthetic
TotalSegmentator folder of tests/test_imaging.py (an elliptic body, both kidneys, the
liver and a tumour on the right kidney, 4 mm voxels, supine), imported with
``portopt import segmentation --tumor tumour`` (needs the test extra: nibabel).
About 3 minutes on 2 idle cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _imported_case(folder: Path) -> Path:
    """The synthetic segmentation imported as a case folder; its scene.json."""
    sys.path.insert(0, str(REPO / "tests"))
    from test_imaging import _grid, _save_folder  # the tests' own phantom

    A, shape = _grid(4.0)
    src = _save_folder(folder / "ts", A, shape)
    subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "import", "segmentation", str(src),
         "--tumor", "tumour", "--out", str(folder / "case")],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    return folder / "case" / "scene.json"


def _search(scene: Path | None, avoidance: bool, workers: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "portopt_core.cli", "search", "--workers", str(workers),
           "--quiet", "--out", str(out)]  # fmt: skip
    if scene is not None:
        cmd += ["--scene", str(scene)]
    if avoidance:
        cmd.append("--avoidance")
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    doc = json.loads(out.read_text())
    doc["_wall_s"] = time.perf_counter() - t0
    return doc


def _summary(doc: dict) -> dict:
    ports = doc["ports"]

    def opt(p: dict | None) -> str:
        if p is None:
            return "none"
        fs = (p.get("resilience") or {}).get("F_star")
        fs_s = "—" if fs is None else f"{fs:.3g}"
        return f"({p['z_m'] * 100:g}, {p['alpha_deg']:g}°) F {p['metrics']['F']:.3g} F* {fs_s}"

    return {
        "feasible": sum(bool(p["feasible"]) for p in ports),
        "full F*": sum((p.get("resilience") or {}).get("F_star") is not None for p in ports),
        "resilient optimum": opt(doc["best"]),
        "plain optimum": opt(doc["best_plain"]),
        "simulations": doc["stats"]["simulations"],
        "search wall [s]": round(doc["stats"]["wall_s"], 1),
        "steered ports": sum(1 for p in ports if p.get("avoidance_steps")),
    }


def _changed(a: dict, b: dict) -> tuple[int, int]:
    """(feasible in both with other values, feasible in both)."""
    key = lambda p: (round(p["z_m"], 9), round(p["alpha_deg"], 9))  # noqa: E731
    pa = {key(p): p for p in a["ports"] if p["feasible"]}
    pb = {key(p): p for p in b["ports"] if p["feasible"]}
    both = set(pa) & set(pb)
    return sum(pa[k]["metrics"] != pb[k]["metrics"] for k in both), len(both)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        cases = {
            "default": None,
            "mesh phantom": REPO / "assets" / "scenes" / "mesh-phantom" / "scene.json",
            "imported segmentation": _imported_case(t / "imported"),
        }
        for name, scene in cases.items():
            without = _search(scene, False, args.workers, t / f"{len(results)}-off.json")
            with_rows = _search(scene, True, args.workers, t / f"{len(results)}-on.json")
            changed, both = _changed(without, with_rows)
            results[name] = {
                "without": _summary(without),
                "with avoidance": _summary(with_rows),
                "changed": f"{changed} of {both} feasible in both",
            }
            print(f"## {name}", flush=True)
            for field in results[name]["without"]:
                print(f"  {field:18s} {results[name]['without'][field]!s:44s} "
                      f"{results[name]['with avoidance'][field]!s}")  # fmt: skip
            print(f"  values changed     {results[name]['changed']}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
