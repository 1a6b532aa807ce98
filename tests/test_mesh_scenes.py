"""Mesh scenes reproduce sphere-and-cylinder scenes, and mesh organs matter (issue 10 §6).

Real searches (fast compiled path, 2 worker processes) on a 36-port region of the
default case: 3 z values × 12 α values.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from portopt_core.case.io import default_scene, load_scene
from portopt_core.case.scene import Scene
from portopt_core.search import run_search
from portopt_core.sim.simulate import ControllerConfig, Simulator
from portopt_core.sim.task_plan import port_geometry

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

#: 3 × 12 = 36 ports round the paper's optimum region.
REGION = {"z_min_m": -0.05, "z_max_m": 0.05, "z_step_m": 0.05,
          "alpha_min_deg": 120.0, "alpha_max_deg": 175.0, "alpha_step_deg": 5.0}  # fmt: skip


def _base() -> Scene:
    return default_scene().with_region(**REGION)


def _write(doc: dict, folder: Path) -> Scene:
    path = folder / "scene.json"
    path.write_text(json.dumps(doc))
    return load_scene(path)


def _icosphere_doc(scene: Scene, folder: Path) -> dict:
    """``scene`` with every sphere organ replaced by an icosphere (subdivision 4) mesh of
    the same centre and radius δ = field_extent_m."""
    doc = scene.to_dict()
    doc["schema"] = "portopt.scene/2"
    for i, o in enumerate(scene.organs):
        ico = trimesh.creation.icosphere(subdivisions=4, radius=o.radius_m)
        ico.apply_translation(o.center_m)
        ico.export(folder / f"{o.name}.stl")
        doc["organs"][i] = {"name": o.name, "mesh": f"{o.name}.stl", "field_extent_m": o.radius_m}
    return doc


def _cylinder_skin(scene: Scene, folder: Path) -> Path:
    """The torso cylinder tessellated (256 sections, closed), in the base frame."""
    t = scene.torso
    cyl = trimesh.creation.cylinder(radius=t.radius_m, height=t.length_m, sections=256)
    # trimesh's cylinder runs along its z; the torso axis is t.axis (+y by default).
    R = np.column_stack([t.alpha_zero_direction, np.cross(t.axis, t.alpha_zero_direction), t.axis])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t.center_m
    cyl.apply_transform(M)
    path = folder / "skin.stl"
    cyl.export(path)
    return path


NO_CLEARANCE = ControllerConfig(clearance=False, organ_check=False)


def _search(scene: Scene) -> dict:
    # These searches compare ways of describing organs and skin; the whole-robot clearance
    # (a cylinder's posed body vs a skin's slabs are different obstacles) is tested on its
    # own (tests/test_clearance_runs.py), so it is left out here, and so is the organ
    # check (tests/test_organ_check.py): it turns ports whose tool dips into a kidney
    # infeasible, which would only thin out the ports these tests compare the fields on.
    return run_search(scene, resilience=False, workers=2, config=NO_CLEARANCE).to_dict()


def _by_key(doc: dict) -> dict[tuple[float, float], dict]:
    return {(round(p["z_m"], 6), round(p["alpha_deg"], 6)): p for p in doc["ports"]}


def _median_rel(a: list[float], b: list[float]) -> float:
    a_, b_ = np.asarray(a), np.asarray(b)
    return float(np.median(np.abs(a_ - b_) / np.maximum(np.abs(a_), 1e-300)))


def _assert_same_search(ref: dict, got: dict, tol: float = 0.02) -> dict[str, float]:
    """Same feasibility port by port, same best port, median relative F and s̄ ≤ tol."""
    A, B = _by_key(ref), _by_key(got)
    assert A.keys() == B.keys()
    diff = [k for k in A if A[k]["feasible"] != B[k]["feasible"]]
    assert not diff, f"feasibility differs at {diff}"
    both = [k for k in A if A[k]["feasible"]]
    assert len(both) >= 10, "too few feasible ports to compare"
    F = _median_rel([A[k]["metrics"]["F"] for k in both], [B[k]["metrics"]["F"] for k in both])
    s = _median_rel(
        [A[k]["metrics"]["s_mean"] for k in both], [B[k]["metrics"]["s_mean"] for k in both]
    )
    assert tol >= F, f"median relative difference of F {F:.3%}"
    assert s <= tol, f"median relative difference of s_mean {s:.3%}"
    best_a = (ref["best_plain"]["z_m"], ref["best_plain"]["alpha_deg"])
    best_b = (got["best_plain"]["z_m"], got["best_plain"]["alpha_deg"])
    assert best_a == best_b
    return {"F": F, "s": s}


@pytest.fixture(scope="module")
def sphere_search() -> dict:
    return _search(_base())


@pytest.mark.slow
def test_icosphere_organs_reproduce_the_sphere_search(sphere_search, tmp_path):
    mesh = _write(_icosphere_doc(_base(), tmp_path), tmp_path)
    assert mesh.schema == "portopt.scene/2"
    got = _assert_same_search(sphere_search, _search(mesh))
    print(f"icosphere vs sphere: median rel. F {got['F']:.2e}, s_mean {got['s']:.2e}")


@pytest.mark.slow
def test_a_cylinder_skin_puts_ports_where_the_cylinder_does(sphere_search, tmp_path):
    base = _base()
    _cylinder_skin(base, tmp_path)
    doc = base.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["skin"] = {"mesh": "skin.stl", "units": "m"}
    skinned = _write(doc, tmp_path)
    worst = 0.0
    for z, a in base.region.ports():
        g0, g1 = port_geometry(base, z, a), port_geometry(skinned, z, a)
        assert g1.on_skin and not g1.off_skin
        worst = max(worst, float(np.linalg.norm(g0.position_m - g1.position_m)))
        assert np.degrees(np.arccos(min(1.0, g0.normal @ g1.normal))) < 0.5
    assert worst <= 0.5e-3, f"a skin port is {worst * 1e3:.3f} mm from the cylinder's"
    got = _search(skinned)
    _assert_same_search(sphere_search, got)
    assert all("normal" in p for p in got["ports"])


def _tumour_host(scene: Scene, folder: Path, *, hosts: bool) -> Scene:
    """The default case with its right kidney a bean-sized ellipsoid mesh (11 × 6 × 4 cm)
    on whose surface the tumour sits: the tumour's plane normal is the ellipsoid's short
    axis, so the tumour is the top of the kidney's anterior face."""
    tu = scene.tumor
    n = tu.plane_normal
    long_ax = np.cross(n, [1.0, 0.0, 0.0])
    long_ax /= np.linalg.norm(long_ax)
    wide_ax = np.cross(n, long_ax)
    ell = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    ell.apply_scale([0.03, 0.055, 0.02])  # semi-axes along (wide, long, short)
    M = np.eye(4)
    M[:3, :3] = np.column_stack([wide_ax, long_ax, n])
    M[:3, 3] = tu.center_m - 0.02 * n  # the tumour at the end of the short axis
    ell.apply_transform(M)
    folder.mkdir(parents=True, exist_ok=True)
    ell.export(folder / "kidney_right.stl")
    doc = scene.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["organs"][0] = {"name": "kidney_right", "mesh": "kidney_right.stl", "field_extent_m": 0.05}
    if hosts:
        doc["organs"][0]["hosts_tumor"] = True
    return _write(doc, folder)


def _host_push_during_cut(scene: Scene, z: float, a: float) -> float:
    """Largest repulsive speed [m/s] of organ 0 (the right kidney) during the cut."""
    tr = Simulator(scene).run(z, a, record=True).trajectory
    _, lo, hi = next(p for p in tr.phases if p[0] == "cut")
    return float(np.max(np.linalg.norm(tr.v_rep[lo:hi, 0], axis=1)))


@pytest.mark.slow
def test_the_host_kidney_as_a_mesh_keeps_the_cut_as_accurate(tmp_path):
    base = _base()
    host = _tumour_host(base, tmp_path / "host", hosts=True)
    # The cut's accuracy, not the organ check: the default case's kidney_right is a 5 cm
    # bounding sphere that the cut's tip dips into (tests/test_organ_check.py), which the
    # host mesh, never checked, is not; both are simulated without the check.
    unchecked = ControllerConfig(organ_check=False)
    sa, sb = Simulator(base, unchecked), Simulator(host, unchecked)
    worse = []
    # Every fourth port of the region that today's case can cut from.
    for z, a in base.region.ports()[::4]:
        ra = sa.run(z, a)
        if not ra.feasible:
            continue
        rb = sb.run(z, a)
        assert rb.feasible, (z, a, rb.reason)
        # today's accuracy of the cut, to within 0.1 mm or 10 %
        limit = max(ra.tip_cut_max_m * 1.1, ra.tip_cut_max_m + 1e-4)
        worse.append((rb.tip_cut_max_m, ra.tip_cut_max_m))
        assert rb.tip_cut_max_m <= limit, (z, a, rb.tip_cut_max_m, ra.tip_cut_max_m)
    assert len(worse) >= 4
    print(
        "cut error mesh host vs sphere [mm]:",
        [(f"{b * 1e3:.3f}", f"{a * 1e3:.3f}") for b, a in worse],
    )
    # The kidney the tumour sits on does not push the tool during the cut; unflagged, the
    # same mesh pushes at ~0.15 m/s (k1·e^−k2 on its surface): that is what the fade is for.
    # (The cut's accuracy itself is safe either way: level 3 acts in the null space of the
    # tip task; what the push spoils is s̄, the port's score.)
    plain = _tumour_host(base, tmp_path / "plain", hosts=False)
    faded, unfaded = (
        _host_push_during_cut(host, 0.05, 120.0),
        _host_push_during_cut(plain, 0.05, 120.0),
    )
    assert faded < 1e-3 < 0.05 < unfaded, (faded, unfaded)


@pytest.mark.slow
def test_an_organ_on_the_insertion_line_raises_its_score_and_moves_the_optimum(
    sphere_search, tmp_path
):
    base = _base()
    best = sphere_search["best_plain"]
    port = np.array(best["position_m"])
    line = base.tumor.center_m - port
    # A 2 cm ball half way along the best port's insertion line.
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.02)
    ball.apply_translation(port + 0.5 * line)
    ball.export(tmp_path / "vessel.stl")
    doc = base.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["organs"].append({"name": "vessel", "mesh": "vessel.stl", "field_extent_m": 0.05})
    got = _search(_write(doc, tmp_path))
    A, B = _by_key(sphere_search), _by_key(got)
    k = (round(best["z_m"], 6), round(best["alpha_deg"], 6))
    s_before = A[k]["metrics"]["s_mean"]
    s_after = B[k]["metrics"]["s_mean"] if B[k]["metrics"] else float("inf")
    new = got["best_plain"]
    print(
        f"best port {k}: s_mean {s_before:.3g} -> {s_after:.3g} m/s; best plain now "
        f"{None if new is None else (new['z_m'], new['alpha_deg'])}"
    )
    assert s_after > 10 * s_before, (s_before, s_after)
    moved = got["best_plain"] is None or (
        got["best_plain"]["z_m"],
        got["best_plain"]["alpha_deg"],
    ) != (
        best["z_m"],
        best["alpha_deg"],
    )
    assert moved


def test_a_v1_document_is_the_same_scene_and_results_as_before():
    """/1 scenes are untouched by /2: the same document, hash and results, bit for bit.

    The numbers are those of commit e5f2989 (before mesh scenes), fast path."""
    s = default_scene()
    assert s.schema == "portopt.scene/1"
    doc = s.to_dict()
    assert doc["schema"] == "portopt.scene/1"
    assert "sha256" not in json.dumps(doc)
    assert s.hash() == "164ed628fdaf9510"
    # e5f2989's numbers, to 1e-12 relative: bit for bit within one set of installed
    # libraries, but the dependencies are not pinned, and on 2026-12-22 (numpy 2.4.6,
    # numba 0.68.1, daqp 0.11.0) e5f2989's own code gives F = -2031555.7554701047 here,
    # 9e-14 relative from its value of last week. Within one environment, a /1 search
    # before and after /2 is compared value for value in docs/reproduction.md.
    run = Simulator(s, ControllerConfig()).run(0.0, 120.0)
    assert pytest.approx(-2031555.755469931, rel=1e-12) == run.metrics.F
    assert run.metrics.s_mean == pytest.approx(0.002429719586738923, rel=1e-12)
    assert run.tip_cut_max_m == pytest.approx(0.010776031788225946, rel=1e-12)
    assert (
        pytest.approx(-0.007471928652772693, rel=1e-12) == Simulator(s).run(-0.1, 150.0).metrics.F
    )
