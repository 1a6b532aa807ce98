"""``run_search(refine=True)`` (issue 13 §3): a 1 cm / 1° lattice round the best
resilient ports, reusing every simulation, and ``best_refined``.

The lattice and window bookkeeping first, then a real refinement of a small region of
the default case against the full 1 cm / 1° search of the same region: the same best
port (or one at least as good), with fewer simulations than that search.
"""

from __future__ import annotations

import pytest

from portopt_core.case.io import default_scene
from portopt_core.search import key, run_search
from portopt_core.search.refine import WINDOW, lattice, seeds, window

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True


def test_the_lattice_holds_the_grid_and_windows_stay_in_the_region():
    region = default_scene().region  # z -15..15 cm by 5, α 90..210 by 5
    zs, als = lattice(region)
    assert len(zs) == 31 and len(als) == 121
    grid = {key(z, a) for z, a in region.ports()}
    assert grid <= {key(z, a) for z in zs for a in als}
    # A window is ±WINDOW fine steps round its centre, clipped at the region's edges.
    w = window(region, key(0.0, 150.0))
    assert len(w) == (2 * WINDOW + 1) ** 2
    corner = window(region, key(region.z_min_m, region.alpha_min_deg))
    assert len(corner) == (WINDOW + 1) ** 2
    assert all(region.z_min_m - 1e-9 <= z <= region.z_max_m + 1e-9 for z, _ in corner)
    assert all(region.alpha_min_deg - 1e-9 <= a for _, a in corner)


def test_seeds_are_the_best_ports_with_a_full_f_star():
    def port(z, a, F_star, feasible=True):
        res = {"F_star": F_star, "deltas": None, "infeasible_neighbours": 0}
        return {"z_m": z, "alpha_deg": a, "feasible": feasible, "metrics": {"F": -1.0},
                "resilience": res}  # fmt: skip

    ports = [
        port(0.0, 100.0, -1e3), port(0.0, 105.0, None), port(0.0, 110.0, -1e9),
        port(0.0, 115.0, -1e5), port(0.0, 120.0, -1e7), port(0.0, 125.0, -1e20, False),
    ]  # fmt: skip
    assert seeds(ports) == [key(0.0, 110.0), key(0.0, 120.0), key(0.0, 115.0)]


@pytest.fixture(scope="module")
def refined_and_fine():
    # z 0, α 100..110 on the default case: the grid has 3 ports; its 1° lattice 11.
    coarse = default_scene().with_region(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=100.0, alpha_max_deg=110.0
    )
    fine = coarse.with_region(alpha_step_deg=1.0)
    return (
        run_search(coarse, workers=2, refine=True).to_dict(),
        run_search(fine, workers=2).to_dict(),
        run_search(coarse, workers=2).to_dict(),
    )


def test_refine_finds_the_full_fine_searchs_best_reusing_the_grid(refined_and_fine):
    doc, full, _ = refined_and_fine
    assert full["best"] is not None and doc["best_refined"] is not None
    got, want = doc["best_refined"], full["best"]
    # The same port, or one at least as good (more negative F* is better).
    assert got["resilience"]["F_star"] <= want["resilience"]["F_star"]
    assert (got["z_m"], got["alpha_deg"]) == (want["z_m"], want["alpha_deg"])
    # At least as good as the grid's own best, which it reports beside.
    assert got["resilience"]["F_star"] <= doc["best"]["resilience"]["F_star"]
    st = doc["stats"]
    # Every grid simulation is reused: the refinement itself runs fewer than the fine
    # search, and grid plus refinement no more (here the windows cover this tiny region;
    # on the default region benchmarks/bench_refine.py measures the saving).
    assert 0 < st["refine_simulations"] < full["stats"]["simulations"]
    assert st["simulations"] + st["refine_simulations"] <= full["stats"]["simulations"]
    # Every refined port's F* is the full fine search's own value (same simulations).
    by_key = {key(p["z_m"], p["alpha_deg"]): p for p in full["ports"]}
    for p in doc["refined"]["ports"]:
        q = by_key[key(p["z_m"], p["alpha_deg"])]
        assert p["F"] == q["metrics"]["F"] if q["metrics"] else p["F"] is None
        assert p["F_star"] == (q["resilience"] or {}).get("F_star")


def test_the_grid_answers_are_those_of_a_search_without_refine(refined_and_fine):
    doc, full, plain = refined_and_fine
    for d in (full, plain):
        assert "best_refined" not in d and "refined" not in d
        assert "refine_simulations" not in d["stats"]
    assert doc["refined"]["z_step_m"] == 0.01 and doc["refined"]["alpha_step_deg"] == 1.0
    for k in ("ports", "best", "best_plain", "table"):
        assert doc[k] == plain[k], k


def _cli(*args: str):
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", *args], capture_output=True, text=True
    )


@pytest.fixture(scope="module")
def refined_off_grid():
    # z 0..5 cm, α 100..110 on the default case: the grid's best (0, 100) refines to a
    # lattice port between the grid's (measured: (1 cm, 100°)).
    scene = default_scene().with_region(
        z_min_m=0.0, z_max_m=0.05, alpha_min_deg=100.0, alpha_max_deg=110.0
    )
    return run_search(scene, workers=2, refine=True).to_dict()


def test_the_refined_optimum_is_exported_and_reported_like_a_grid_port(refined_off_grid, tmp_path):
    """best_refined is a lattice port, in no other list of the document: `portopt export`
    (both formats) and `portopt report` take it by its (z, α), as the resilient optimum;
    another lattice port, kept only as its F and F*, is refused in one line that names
    the port to use."""
    import json

    doc = refined_off_grid
    r = doc["best_refined"]
    grid = {key(p["z_m"], p["alpha_deg"]) for p in doc["ports"]}
    assert key(r["z_m"], r["alpha_deg"]) not in grid, "expected a lattice optimum here"
    run = tmp_path / "s.json"
    run.write_text(json.dumps(doc))
    z, a = f"{r['z_m']:g}", f"{r['alpha_deg']:g}"

    out = _cli(
        "export", "--run", str(run), "--z", z, "--alpha", a, "--out", str(tmp_path / "p.json")
    )
    assert out.returncode == 0, out.stderr
    port = json.loads((tmp_path / "p.json").read_text())
    assert (port["z_m"], port["alpha_deg"]) == (r["z_m"], r["alpha_deg"])
    assert port["resilient"] is True and port["position_base_m"] == r["position_m"]
    assert port["metrics"]["F"] == r["metrics"]["F"]
    assert port["metrics"]["F_star"] == r["resilience"]["F_star"] is not None
    assert r["resilience"]["F_star"] <= doc["best"]["resilience"]["F_star"]

    out = _cli("export", "--run", str(run), "--z", z, "--alpha", a, "--format", "slicer",
               "--out", str(tmp_path / "p.mrk.json"))  # fmt: skip
    assert out.returncode == 0, out.stderr

    out = _cli(
        "report", "--run", str(run), "--z", z, "--alpha", a, "--out", str(tmp_path / "r.html")
    )
    assert out.returncode == 0, out.stderr
    html = (tmp_path / "r.html").read_text()
    assert "<b>Stale</b>" not in html  # the re-simulation agrees with the search's F
    assert "the refined optimum" in html
    assert html.count("<tr") > 0 and "id='neighbours'" in html  # its 12 neighbours listed

    other = next(
        p for p in doc["refined"]["ports"]
        if key(p["z_m"], p["alpha_deg"]) not in grid | {key(r["z_m"], r["alpha_deg"])}
    )  # fmt: skip
    out = _cli("export", "--run", str(run), "--z", f"{other['z_m']:g}", "--alpha",
               f"{other['alpha_deg']:g}", "--out", str(tmp_path / "q.json"))  # fmt: skip
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ")
    assert "refined lattice port" in lines[0] and f"--z {z} --alpha {a}" in lines[0]
    assert not (tmp_path / "q.json").exists()
