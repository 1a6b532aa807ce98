"""Compare two search outputs (portopt.search/1) location by location.

    python benchmarks/compare_runs.py A.json B.json

For example a search with the compiled implementation against one with the reference
implementation (or with an older version of portopt). Prints, over every simulated
location (grid ports and neighbours): locations in both, feasibility disagreements,
the largest relative difference of each of the six measures and of F, of Δ1..Δ6 and
F*, and whether the resilient and plain optima are the same ports. Exit status 1 when
the feasibility, the optima or the set of locations differ.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

MEASURES = ("c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max", "F")


def locations(doc: dict[str, Any]) -> dict[tuple[float, float], dict[str, Any]]:
    out = {}
    for p in doc["ports"]:
        out[(round(p["z_m"], 9), round(p["alpha_deg"], 9))] = p
        for n in (p.get("resilience") or {}).get("neighbours", []):
            out.setdefault((round(n["z_m"], 9), round(n["alpha_deg"], 9)), n)
    return out


def rel(a: float | None, b: float | None) -> float:
    if a is None or b is None:
        return 0.0 if a is b else math.inf
    if a == b:
        return 0.0
    return abs(a - b) / max(abs(a), abs(b))


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    return compare(Path(sys.argv[1]), Path(sys.argv[2]))


def compare(path_a: Path, path_b: Path) -> int:
    """Print the comparison of two search files; 1 when they disagree (see module doc)."""
    A, B = (json.loads(Path(f).read_text()) for f in (path_a, path_b))
    la, lb = locations(A), locations(B)
    common = la.keys() & lb.keys()
    bad = len(la) != len(common) or len(lb) != len(common)
    feas = [k for k in common if bool(la[k].get("feasible")) != bool(lb[k].get("feasible"))]
    print(f"locations: {len(la)} / {len(lb)}, in both {len(common)}; feasibility differs at "
          f"{len(feas)} {sorted(feas)[:5]}")  # fmt: skip
    for m in MEASURES:
        worst, where = 0.0, None
        for k in common:
            ma, mb = la[k].get("metrics"), lb[k].get("metrics")
            r = rel(ma and ma.get(m), mb and mb.get(m))
            if r > worst:
                worst, where = r, k
        print(f"  {m:9s} max relative difference {worst:.2e} at {where}")
    ga = {(round(p["z_m"], 9), round(p["alpha_deg"], 9)): p for p in A["ports"]}
    gb = {(round(p["z_m"], 9), round(p["alpha_deg"], 9)): p for p in B["ports"]}
    for name in ("F_star",) + tuple(f"delta{i}" for i in range(1, 7)):
        worst = 0.0
        for k in ga.keys() & gb.keys():
            ra, rb = ga[k].get("resilience"), gb[k].get("resilience")
            if not ra or not rb:
                continue
            if name == "F_star":
                r = rel(ra.get("F_star"), rb.get("F_star"))
            else:
                i = int(name[-1]) - 1
                r = rel((ra.get("deltas") or [None] * 6)[i], (rb.get("deltas") or [None] * 6)[i])
            worst = max(worst, r)
        print(f"  {name:9s} max relative difference {worst:.2e}")

    def at(doc: dict[str, Any], key: str) -> tuple[float, float] | None:
        p = doc.get(key)
        return None if p is None else (p["z_m"], p["alpha_deg"])

    for key in ("best", "best_plain"):
        same = at(A, key) == at(B, key)
        bad |= not same
        print(f"{key:10s} {at(A, key)} vs {at(B, key)}: {'same' if same else 'DIFFERENT'}")
    return 1 if bad or feas else 0


if __name__ == "__main__":
    sys.exit(main())
