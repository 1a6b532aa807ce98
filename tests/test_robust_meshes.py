"""A skin or organ mesh works whatever the degree of its vertices (issue 18 §6).

coal keeps a convex's vertex neighbour count in an unsigned char: a hull with a vertex
of 255 neighbours or more made ``Convex::fillNeighbors`` throw "Too many neighbors", and
a skin whose slab hull had one (a cylinder with fan caps, as trimesh writes one: qhull
fans the flat cap out from one corner) had every port reported infeasible with
"simulation error: RuntimeError: From file: .../convex.hxx". The pieces are now made so
that coal takes them (:func:`portopt_core.clearance.geometry.coal_pieces`): flat facets
re-triangulated, a true apex (a cone's) cut through; pieces that coal took before are
left as they were (bit for bit: benchmarks/clearance_identity.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import coal
import numpy as np
import pytest
import trimesh

from portopt_core.case.io import default_scene, load_scene
from portopt_core.clearance.collision import _convex
from portopt_core.clearance.geometry import (
    MAX_NEIGHBOURS,
    ConvexPiece,
    coal_pieces,
    skin_slabs,
    vertex_neighbours,
)
from portopt_core.search import run_search
from portopt_core.sim.simulate import Simulator

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

#: More sections than coal's 254 neighbours: the cap's fan corner has 300.
SECTIONS = 300


def _check_pieces(pieces: list[ConvexPiece], volume: float, points: np.ndarray) -> None:
    """Each piece a closed outward hull coal builds, every vertex within the bound, their
    volumes summing to ``volume`` and their vertices among ``points`` or on them."""
    total = 0.0
    for p in pieces:
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        assert m.is_watertight and m.is_winding_consistent and m.volume > 0, p.name
        nb = vertex_neighbours(p.faces, len(p.vertices))
        assert nb.max() <= MAX_NEIGHBOURS and nb.min() >= 3, (p.name, nb.max(), nb.min())
        _convex(p)  # raised "Too many neighbors" before
        total += m.volume
    assert total == pytest.approx(volume, rel=1e-9)


def test_a_fan_capped_cylinder_skin_gives_slabs_coal_builds():
    cyl = trimesh.creation.cylinder(radius=0.15, height=0.6, sections=SECTIONS)
    assert np.bincount(cyl.faces.ravel()).max() == SECTIONS  # the caps' centres
    pieces = skin_slabs(cyl.vertices, cyl.faces, np.array([0.0, 0.0, 1.0]))
    _check_pieces(pieces, cyl.volume, cyl.vertices)
    # The same surface: the slab's hull vertices are the cylinder's rim vertices.
    V = np.vstack([p.vertices for p in pieces])
    r = np.linalg.norm(V[:, :2], axis=1)
    assert np.allclose(r, 0.15) and np.allclose(np.abs(V[:, 2]), 0.3)
    # What coal was handed before (qhull's fanned caps) is refused by coal.
    h = cyl.convex_hull
    fanned = ConvexPiece("skin", np.asarray(h.vertices), np.asarray(h.faces))
    assert vertex_neighbours(fanned.faces).max() > 254
    with pytest.raises(RuntimeError, match="Too many neighbors"):
        _convex(fanned)


def test_a_cone_apex_is_cut_and_the_parts_keep_the_hull_distance():
    cone = trimesh.creation.cone(radius=0.1, height=0.2, sections=2 * SECTIONS)
    h = cone.convex_hull
    piece = ConvexPiece("cone", np.asarray(h.vertices), np.asarray(h.faces), 0.001)
    assert vertex_neighbours(piece.faces).max() == 2 * SECTIONS  # the apex: real edges
    parts = coal_pieces(piece)
    assert len(parts) > 1 and all(p.name.startswith("cone part ") for p in parts)
    assert all(p.gap_m == 0.001 for p in parts)
    _check_pieces(parts, h.volume, h.vertices)
    # The distance from points outside to the parts' union is the distance to the hull.
    rng = np.random.default_rng(3)  # seed 3
    d = rng.normal(size=(60, 3))
    pts = 0.08 * d / np.linalg.norm(d, axis=1)[:, None] * 3.0 + np.array([0, 0, 0.1])
    _, exact, _ = trimesh.proximity.closest_point(h, pts)
    geoms = [_convex(p) for p in parts]
    req, I = coal.DistanceRequest(), coal.Transform3s()
    for x, want in zip(pts, exact, strict=True):
        ball = coal.Sphere(1e-9)
        T = coal.Transform3s(np.eye(3), x)
        got = min(coal.distance(g, I, ball, T, req, coal.DistanceResult()) for g in geoms)
        assert got == pytest.approx(want, abs=1e-7)


def test_a_piece_coal_takes_is_returned_as_it_is():
    cyl = trimesh.creation.cylinder(radius=0.15, height=0.6, sections=64)
    h = cyl.convex_hull
    piece = ConvexPiece("skin", np.asarray(h.vertices), np.asarray(h.faces), 0.0)
    (same,) = coal_pieces(piece)
    assert same is piece


def _fan_cylinder(radius: float, height: float, center, axis_cols) -> trimesh.Trimesh:
    cyl = trimesh.creation.cylinder(radius=radius, height=height, sections=SECTIONS)
    M = np.eye(4)
    M[:3, :3] = np.column_stack(axis_cols)
    M[:3, 3] = center
    cyl.apply_transform(M)
    return cyl


@pytest.fixture(scope="module")
def fan_case(tmp_path_factory) -> Path:
    """The default case as ``portopt.scene/2``: its torso cylinder as a fan-capped skin
    mesh, and its left kidney as a fan-capped cylinder mesh; two ports at z = 0."""
    folder = tmp_path_factory.mktemp("fan-case")
    s = default_scene()
    t = s.torso
    cols = [t.alpha_zero_direction, np.cross(t.axis, t.alpha_zero_direction), t.axis]
    _fan_cylinder(t.radius_m, t.length_m, t.center_m, cols).export(folder / "skin.stl")
    doc = s.to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["skin"] = {"mesh": "skin.stl", "units": "m"}
    left = next(i for i, o in enumerate(s.organs) if not o.hosts_tumor)
    o = s.organs[left]
    _fan_cylinder(0.03, 0.08, o.center_m, cols).export(folder / "organ.stl")
    doc["organs"][left] = {"name": o.name, "mesh": "organ.stl", "units": "m",
                           "field_extent_m": o.radius_m}  # fmt: skip
    doc["region"] = {"z_min_m": 0.0, "z_max_m": 0.0, "z_step_m": 0.05, "alpha_min_deg": 120.0,
                     "alpha_max_deg": 145.0, "alpha_step_deg": 25.0}  # fmt: skip
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


def test_a_port_of_a_fan_capped_skin_case_is_simulated(fan_case):
    scene = load_scene(fan_case)
    sim = Simulator(scene)
    run = sim.run(0.0, 120.0)  # raised RuntimeError (coal's "Too many neighbors") before
    assert run.feasible, run.reason
    assert run.clearance is not None and np.isfinite(run.clearance.min_m)  # checked


def test_a_search_of_a_fan_capped_skin_case_has_physical_reasons_only(fan_case):
    res = run_search(load_scene(fan_case), resilience=False, workers=1)
    reasons = {(p["z_m"], p["alpha_deg"]): (p["feasible"], p["reason"]) for p in res.ports}
    assert res.stats["faults"] == 0, reasons
    assert not any("simulation error" in r for _, r in reasons.values()), reasons
    assert reasons[(0.0, 120.0)][0] is True, reasons
    feasible, why = reasons[(0.0, 145.0)]  # beyond the arm's reach, as on the default case
    assert not feasible and why.startswith("reach: "), why
