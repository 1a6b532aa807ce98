"""portopt_core.case.skin: outermost ray hits on a skin mesh, their normals, inside tests.

Skins are real files (STL) read with read_mesh, or MeshData built from trimesh shapes;
hits are checked against closed forms and against an independent float64 brute-force
ray-triangle intersection of every ray with every triangle.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from portopt_core.case.meshes import MeshData, read_mesh
from portopt_core.case.skin import SkinSurface

RADIUS = 0.11  # [m]
LENGTH = 0.5  # [m]
AXIS_POINT = np.array([0.55, 0.0, 0.10])  # the cylinder's axis runs along +y through it [m]


def _cylinder_skin(tmp_path, sections: int = 256) -> SkinSurface:
    """The torso cylinder as a tessellated skin file (caps included), read back."""
    mesh = trimesh.creation.cylinder(radius=RADIUS, height=LENGTH, sections=sections)
    T = trimesh.transformations.rotation_matrix(-np.pi / 2, [1.0, 0.0, 0.0])  # z -> y
    T[:3, 3] = AXIS_POINT
    mesh.apply_transform(T)
    path = tmp_path / "skin.stl"
    mesh.export(path)
    return SkinSurface(read_mesh(path, where="skin.mesh"))


def _n(alpha: np.ndarray) -> np.ndarray:
    """The outward direction n(α) = cos α x̂ + sin α ẑ, (k, 3)."""
    return np.column_stack([np.cos(alpha), np.zeros_like(alpha), np.sin(alpha)])


def _surface(mesh: trimesh.Trimesh) -> SkinSurface:
    return SkinSurface(MeshData(mesh.vertices, mesh.faces, "0" * 64, "skin.stl"))


def _all_hits(tri: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float64 brute force (Möller–Trumbore): each ray's largest t > 0 (NaN: none), triangle."""
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("rfk,fk->rf", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o[:, None, :] - v0[None]
        u = np.einsum("rfk,rfk->rf", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("rk,rfk->rf", d, q) * inv
        t = np.einsum("fk,rfk->rf", e2, q) * inv
    ok = (np.abs(det) > 1e-15) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, -np.inf)
    best = t.max(axis=1)
    return np.where(np.isfinite(best), best, np.nan), t.argmax(axis=1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_ports_on_a_cylinder_skin_are_the_analytic_ports(tmp_path):
    skin = _cylinder_skin(tmp_path)
    z = np.linspace(-0.2, 0.2, 7)  # the default grid's 7 x 25 = 175 ports [m]
    alpha = np.radians(np.linspace(-90.0, 90.0, 25))
    Z, A = (g.ravel() for g in np.meshgrid(z, alpha, indexing="ij"))
    centre = AXIS_POINT + Z[:, None] * [0.0, 1.0, 0.0]
    n = _n(A)
    hits = skin.cast(centre, n)
    assert hits.hit.all()
    err = np.linalg.norm(hits.points - (centre + RADIUS * n), axis=1)
    assert err.max() < 0.5e-3, err.max()
    assert _angle_deg(hits.normals, n).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(hits.normals, axis=1), 1.0, atol=1e-12)


def test_a_whole_turn_of_rays_hits_the_cylinder_all_round(tmp_path):
    skin = _cylinder_skin(tmp_path)
    alpha = np.radians(np.arange(0.0, 360.0, 1.0))  # 1 deg steps: through vertices too
    hits = skin.cast(AXIS_POINT, _n(alpha))  # one origin, broadcast over the directions
    assert hits.hit.all()
    err = np.linalg.norm(hits.points - (AXIS_POINT + RADIUS * _n(alpha)), axis=1)
    assert err.max() < 0.5e-3
    assert _angle_deg(hits.normals, _n(alpha)).max() < 0.5


def test_normals_are_interpolated_between_vertices_not_the_flat_facets():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    rng = np.random.default_rng(3)  # seed 3
    d = rng.normal(size=(300, 3))
    hits = _surface(sphere).cast(np.zeros(3), d)
    assert hits.hit.all()
    radial = hits.points / np.linalg.norm(hits.points, axis=1, keepdims=True)
    _, tri = _all_hits(sphere.triangles, np.zeros((300, 3)), d / np.linalg.norm(d, axis=1)[:, None])
    smooth, flat = _angle_deg(hits.normals, radial), _angle_deg(sphere.face_normals[tri], radial)
    assert np.median(smooth) < np.median(flat) / 3, (np.median(smooth), np.median(flat))


def test_a_ray_crossing_a_concave_skin_several_times_gives_its_last_exit():
    # A torus: from inside its tube along -x the ray leaves the tube (x = 0.15), enters
    # it again across the hole (x = -0.15) and leaves for good at x = -0.25.
    torus = trimesh.creation.torus(
        major_radius=0.2, minor_radius=0.05, major_sections=128, minor_sections=64
    )
    hits = _surface(torus).cast([[0.2, 0.0, 0.0]], [[-1.0, 0.0, 0.0]])
    assert hits.hit[0]
    np.testing.assert_allclose(hits.points[0], [-0.25, 0.0, 0.0], atol=1e-4)
    assert _angle_deg(hits.normals, np.array([[-1.0, 0.0, 0.0]]))[0] < 0.5


def test_outermost_hits_agree_with_a_float64_brute_force_far_from_the_origin():
    # Metres away from the base origin (where float32 keeps ~0.2 µm), on a concave skin:
    # rays from inside the tube and from outside, some missing.
    shift = np.array([3.0, -2.0, 1.5])
    torus = trimesh.creation.torus(major_radius=0.2, minor_radius=0.06)
    torus.apply_translation(shift)
    rng = np.random.default_rng(7)  # seed 7
    angle = rng.uniform(0, 2 * np.pi, 150)
    inside = shift + np.column_stack([0.2 * np.cos(angle), 0.2 * np.sin(angle), np.zeros(150)])
    outside = shift + rng.uniform(-0.4, 0.4, (150, 3)) * [1, 1, 0] + [0, 0, 0.3]
    o = np.vstack([inside, outside])
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_ref, _ = _all_hits(torus.triangles, o, d)
    hits = _surface(torus).cast(o, d)
    np.testing.assert_array_equal(hits.hit, np.isfinite(t_ref))
    assert 100 < np.count_nonzero(~hits.hit) < 150  # half the outside rays miss
    ref = o[hits.hit] + t_ref[hits.hit, None] * d[hits.hit]
    assert np.abs(hits.points[hits.hit] - ref).max() < 1e-9


def test_a_ray_that_misses_gives_no_hit_and_nan_rows(tmp_path):
    skin = _cylinder_skin(tmp_path)
    # Outside, pointing away; and outside beyond the cap, pointing along the axis away.
    o = np.array([[0.8, 0.0, 0.1], [0.55, 0.4, 0.1], [0.55, 0.0, 0.1]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    hits = skin.cast(o, d)
    np.testing.assert_array_equal(hits.hit, [False, False, True])
    assert np.isnan(hits.points[:2]).all() and np.isnan(hits.normals[:2]).all()
    assert np.isfinite(hits.points[2]).all()
    with pytest.raises(ValueError):
        hits.hit[0] = True  # read-only result


def test_an_origin_outside_pointing_in_gets_the_far_side_exit(tmp_path):
    skin = _cylinder_skin(tmp_path)
    hits = skin.cast([[0.8, 0.0, 0.1]], [[-1.0, 0.0, 0.0]])
    np.testing.assert_allclose(hits.points[0], [0.55 - RADIUS, 0.0, 0.1], atol=0.5e-3)


def test_zero_or_nan_directions_are_refused(tmp_path):
    skin = _cylinder_skin(tmp_path, sections=32)
    with pytest.raises(ValueError, match="non-zero"):
        skin.cast([AXIS_POINT], [[0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        skin.cast([AXIS_POINT], [[np.nan, 0.0, 1.0]])
    assert skin.cast(np.empty((0, 3)), np.empty((0, 3))).hit.shape == (0,)


def test_contains_is_true_on_the_axis_and_false_outside(tmp_path):
    skin = _cylinder_skin(tmp_path)
    axis = AXIS_POINT + np.linspace(-0.24, 0.24, 9)[:, None] * [0.0, 1.0, 0.0]
    assert skin.contains(axis).all()
    outside = np.array(
        [
            AXIS_POINT + [RADIUS + 0.002, 0.0, 0.0],  # just beyond the side
            AXIS_POINT + [0.0, 0.0, -RADIUS - 0.002],
            AXIS_POINT + [0.0, LENGTH / 2 + 0.002, 0.0],  # just beyond a cap
            AXIS_POINT + [0.105, 0.2, 0.105],  # within the bounds, outside the round
            [0.0, 0.0, 0.0],
        ]
    )
    assert not skin.contains(outside).any()
    inside = AXIS_POINT + [RADIUS - 0.002, 0.0, 0.0]
    assert skin.contains(inside[None])[0]


def test_contains_follows_a_concave_skin():
    torus = _surface(trimesh.creation.torus(major_radius=0.2, minor_radius=0.05))
    got = torus.contains(np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -0.2, 0.04]]))
    np.testing.assert_array_equal(got, [True, False, True])  # tube, hole, tube
