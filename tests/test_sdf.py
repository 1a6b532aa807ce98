"""Signed-distance grids of mesh organs (portopt_core.case.sdf) against exact distances.

References, each independent of the grid's own construction: the analytic sphere, the
analytic torus' medial axis, trimesh's exact signed distance (ray-test sign, its own
closest-point code) and libigl's exact point-to-mesh query.
"""

from __future__ import annotations

import time
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh

from portopt_core.case import sdf
from portopt_core.errors import SceneError

SEED = 20260
CENTRE = np.array([0.12, -0.31, 0.27])  # a base-frame place away from the origin [m]
RADIUS = 0.05


def _rng(tag: int) -> np.random.Generator:
    print(f"seed {SEED + tag}")
    return np.random.default_rng(SEED + tag)


def _icosphere(subdivisions: int, centre=CENTRE, radius=RADIUS) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m.apply_translation(centre)
    return m


def _torus() -> trimesh.Trimesh:
    """Torus R = 5 cm, r = 2 cm about the z axis through CENTRE: 16,384 faces, non-convex."""
    m = trimesh.creation.torus(
        major_radius=0.05, minor_radius=0.02, major_sections=128, minor_sections=64
    )
    m.apply_translation(CENTRE)
    return m


@pytest.fixture(scope="module")
def ico4() -> tuple[trimesh.Trimesh, sdf.SdfGrid]:
    m = _icosphere(4)
    return m, sdf.build_sdf_grid(m.vertices, m.faces, cache=False)


@pytest.fixture(scope="module")
def torus() -> tuple[trimesh.Trimesh, sdf.SdfGrid]:
    m = _torus()
    return m, sdf.build_sdf_grid(m.vertices, m.faces, cache=False)


def _points_near_sphere(rng: np.random.Generator, n: int, min_from_centre: float):
    """n points within 5 cm of the sphere's surface, inside and outside, at least
    min_from_centre [m] from its centre; and their unit radial directions."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    rad = rng.uniform(min_from_centre, RADIUS + 0.05, n)
    return CENTRE + u * rad[:, None], u, rad


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# --- accuracy ---------------------------------------------------------------------------


def test_icosphere_field_is_the_sphere_distance_within_0_3_mm(ico4):
    """sdf ≈ |p − c| − r within 0.3 mm, inside and outside, within 5 cm of the surface.

    Excluded: the sphere's medial axis, its centre. There sdf is a cone and trilinear
    interpolation errs by ≈ h²/(4|p − c|) (0.23 mm at 1 cm with h = 3.1 mm), so points
    closer than 1 cm (3.3 spacings) to the centre are left out (the centre itself is
    tested in test_centre_of_the_icosphere_is_minus_r).
    """
    m, grid = ico4
    P, u, rad = _points_near_sphere(_rng(1), 4000, 0.01)
    s, g = grid.sample(P)
    err = np.abs(s - (rad - RADIUS))
    print(f"spacing {grid.spacing_m * 1e3:.2f} mm, max |sdf error| {err.max() * 1e3:.3f} mm")
    assert err.max() <= 0.3e-3
    # The gradient cannot be nearer radial than the mesh's own faces are: a face's normal
    # is up to this angle off radial at its vertices (2.7° for subdivisions=4); the 1°
    # check is test_fine_icosphere_gradient_is_radial_within_1_degree.
    vdir = m.vertices[m.faces] - CENTRE
    vdir /= np.linalg.norm(vdir, axis=2, keepdims=True)
    facet_deg = np.degrees(np.arccos(np.einsum("fj,fkj->fk", m.face_normals, vdir).min()))
    ang = _angle_deg(g, u)
    print(f"gradient off radial: max {ang.max():.2f}°, faceting bound {facet_deg:.2f}°")
    assert ang.max() <= facet_deg
    assert np.median(ang) <= 1.0


def test_fine_icosphere_gradient_is_radial_within_1_degree():
    """Same sphere, subdivisions=6 (81,920 faces, faces ≤ 0.7° off radial): ∇sdf within
    1° of the radial direction, and sdf within 0.3 mm, ≥ 1 cm from the centre."""
    m = _icosphere(6)
    grid = sdf.build_sdf_grid(m.vertices, m.faces, cache=False)
    P, u, rad = _points_near_sphere(_rng(2), 4000, 0.01)
    s, g = grid.sample(P)
    ang = _angle_deg(g, u)
    print(f"max angle {ang.max():.3f}°, max |sdf error| {np.abs(s - rad + RADIUS).max():.2e} m")
    assert ang.max() <= 1.0
    assert np.abs(s - (rad - RADIUS)).max() <= 0.3e-3


def test_centre_of_the_icosphere_is_minus_r(ico4):
    _, grid = ico4
    s, _ = grid.sample(CENTRE[None])
    # -r up to the faceting: the face planes are up to r(1 − cos 2.7°) = 0.06 mm inside.
    assert s[0] == pytest.approx(-RADIUS, abs=0.1e-3)
    s_out, _ = grid.sample(CENTRE[None] + [0.0, 0.0, 0.08])  # 3 cm outside, on a pole
    assert s_out[0] == pytest.approx(0.03, abs=0.1e-3)


def _torus_sdf(P: np.ndarray) -> np.ndarray:
    q = P - CENTRE
    return np.hypot(np.hypot(q[:, 0], q[:, 1]) - 0.05, q[:, 2]) - 0.02


def test_torus_field_matches_trimesh_exact_signed_distance(torus):
    """2000 points within 5 cm of a non-convex mesh (a torus): |sdf − exact| ≤ 1 mm,
    exact = trimesh.proximity.signed_distance (positive inside there: flipped).

    Gradient: within 6° of the exact one, sign · (p − closest)/|p − closest| with libigl's
    exact closest point (trimesh's closest_point missed the closest face at 24 of these
    points, by up to 17 µm: harmless for sdf, but 0.1 mm from the surface it turns the
    direction by 25°). The faceted
    torus' own gradient jumps by up to 5.6° (360°/64, adjacent faces round the tube)
    across its edges' bisector planes; the grid blends the two sides. Excluded for the
    gradient only (all points count for sdf): points within 2 spacings of the smooth
    torus' medial axis, the tube's core circle and the z axis through the hole, where the
    closest point jumps across the surface and no direction is right.
    """
    m, grid = torus
    rng = _rng(3)
    P = np.empty((0, 3))
    while len(P) < 2000:  # uniform in the box, kept within 5 cm of the surface
        c = CENTRE + rng.uniform([-0.12, -0.12, -0.08], [0.12, 0.12, 0.08], (4000, 3))
        P = np.vstack([P, c[np.abs(_torus_sdf(c)) <= 0.05]])
    P = P[:2000]
    exact = -trimesh.proximity.signed_distance(m, P)
    _, _, closest = igl.point_mesh_squared_distance(
        P, np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)
    )
    s, g = grid.sample(P)
    err = np.abs(s - exact)
    print(f"max |sdf − exact| {err.max() * 1e3:.3f} mm over {len(P)} points")
    assert err.max() <= 1e-3
    g_exact = np.sign(exact)[:, None] * (P - closest)
    q = P - CENTRE
    rho = np.hypot(q[:, 0], q[:, 1])
    near_medial = (np.hypot(rho - 0.05, q[:, 2]) < 2 * grid.spacing_m) | (rho < 2 * grid.spacing_m)
    keep = ~near_medial & (np.abs(exact) > 1e-6)
    ang = _angle_deg(g[keep], g_exact[keep])
    print(f"gradient: {keep.sum()} points kept, {near_medial.sum()} near the medial axis; "
          f"max {ang.max():.2f}°, 99th percentile {np.percentile(ang, 99):.2f}°")  # fmt: skip
    assert near_medial.sum() < 0.1 * len(P)  # the exclusion is the thin set it claims
    assert ang.max() <= 6.0


def _nodes(grid: sdf.SdfGrid) -> np.ndarray:
    axes = [grid.origin_m[k] + np.arange(grid.shape[k]) * grid.spacing_m for k in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


@pytest.mark.parametrize("which", ["torus", "bean"])
def test_every_node_holds_libigl_exact_signed_distance(which):
    """The closest-point transform (band + sweeps + walk) gives libigl's exact signed
    distance (winding-number sign) at every node, not just near the surface."""
    if which == "torus":
        m = _torus()
    else:  # a bent ellipsoid: a kidney-like bean, concave along its inner side
        m = trimesh.creation.uv_sphere(radius=1.0, count=[60, 80])
        x, y, z = (m.vertices * [0.055, 0.03, 0.025]).T
        m = trimesh.Trimesh(np.c_[x, y + 0.025 * (1 - (x / 0.055) ** 2), z] + CENTRE, m.faces)
        m.merge_vertices()
        assert m.is_watertight and not m.is_convex
    grid = sdf.build_sdf_grid(m.vertices, m.faces, max_nodes=60_000, cache=False)
    P = _nodes(grid)
    S, _, C, _ = igl.signed_distance(
        P,
        np.asarray(m.vertices, dtype=np.float64),
        np.asarray(m.faces, dtype=np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER,
    )
    d = grid.data.reshape(-1, 4)
    err = np.abs(d[:, 0] - S)
    far = np.abs(S) > 3 * grid.spacing_m  # beyond the exact band: filled by the sweeps
    print(f"{len(P)} nodes, {far.sum()} beyond the band, max error {err.max():.2e} m")
    assert far.sum() > len(P) / 2
    assert err.max() <= 1e-12
    # The gradient points from the same closest point as libigl's, except at ties (nodes
    # equidistant from two places: the torus' core circle and axis, which nodes hit).
    mine = P - d[:, :1] * d[:, 1:]
    same = np.linalg.norm(mine - C, axis=1) <= 1e-12
    assert same.mean() >= 0.99
    on = same & (np.abs(S) > 1e-6)
    g_exact = np.sign(S[on])[:, None] * (P[on] - C[on])
    assert _angle_deg(d[on, 1:], g_exact).max() <= 1e-5
    np.testing.assert_allclose(np.linalg.norm(d[:, 1:], axis=1), 1.0, atol=1e-12)


def _segment_dist2(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t = np.clip((P - a) @ (b - a) / max((b - a) @ (b - a), 1e-300), 0.0, 1.0)
    return np.sum((P - (a + t[:, None] * (b - a))) ** 2, axis=1)


def test_closest_point_on_triangle_matches_libigl_and_degenerate_ones_their_edges():
    rng = _rng(4)
    V = rng.normal(size=(60, 3)) * 0.02
    F = rng.integers(0, 60, size=(40, 3))
    F[:5, 2] = F[:5, 1]  # repeated vertex: a segment
    F[5, :] = F[5, 0]  # a point
    # Zero area with three distinct vertices (collinear): libigl's query errs on these
    # (up to 0.9 mm here), so they are checked against their nearest edge.
    V[F[6:11, 2]] = 0.3 * V[F[6:11, 0]] + 0.7 * V[F[6:11, 1]]
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    T = np.ascontiguousarray(np.hstack([a, b - a, c - a]))
    P = rng.normal(size=(300, 3)) * 0.03
    for f in range(len(F)):
        got = np.array([sdf._dist2(*p, T, f) for p in P])
        if 6 <= f < 11:
            want = np.minimum.reduce([_segment_dist2(P, *e) for e in ((a[f], b[f]), (b[f], c[f]))])
        else:
            want, _, _ = igl.point_mesh_squared_distance(P, V, F[f : f + 1].astype(np.int64))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)


# --- sampling ---------------------------------------------------------------------------


def _random_points(rng: np.random.Generator, grid: sdf.SdfGrid, n: int) -> np.ndarray:
    """Points inside the grid box and outside it (up to 1 m beyond), and exactly on it."""
    lo, hi = grid.origin_m, grid.upper_m
    inside = rng.uniform(lo, hi, (n, 3))
    outside = rng.uniform(lo - 1.0, hi + 1.0, (n, 3))
    on = rng.uniform(lo, hi, (n, 3))
    ax = rng.integers(0, 3, n)
    on[np.arange(n), ax] = np.where(rng.random(n) < 0.5, lo[ax], hi[ax])
    nodes = _nodes(grid)[rng.integers(0, np.prod(grid.shape), n)]
    return np.vstack([inside, outside, on, nodes, [lo, hi]])


def _sample_compiled(meta, data, k, P):
    out = np.empty(4)
    res = np.empty((len(P), 4))
    for i, p in enumerate(P):
        sdf.sample_packed(meta, data, k, p[0], p[1], p[2], out)
        res[i] = out
    return res


def test_compiled_sampler_equals_the_numpy_one(torus):
    _, grid = torus
    P = _random_points(_rng(5), grid, 3000)
    meta, data = sdf.pack_grids([grid])
    got = _sample_compiled(meta, data, 0, P)
    s, g = grid.sample(P)
    assert np.abs(got[:, 0] - s).max() <= 1e-12
    assert np.abs(got[:, 1:] - g).max() <= 1e-12
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, atol=1e-12)


def test_packed_grids_of_different_sizes_each_sample_their_own(ico4, torus):
    _, g0 = ico4
    _, g1 = torus
    g2 = g0.translated([0.5, 0.0, 0.0])
    small = sdf.build_sdf_grid(*_mesh_arrays(_icosphere(2, radius=0.02)), max_nodes=5_000,
                               cache=False)  # fmt: skip
    grids = [g1, None, small, g2]
    meta, data = sdf.pack_grids(grids)
    assert meta.shape == (4, 8) and data.flags.c_contiguous
    assert data.shape == (sum(int(np.prod(g.shape)) for g in grids if g is not None), 4)
    assert meta[1, 4] == 0 and np.all(meta[1] == 0)
    assert len({g.shape for g in grids if g is not None}) == 3
    rng = _rng(6)
    for k, g in enumerate(grids):
        if g is None:
            out = np.empty(4)
            sdf.sample_packed(meta, data, k, 0.1, 0.2, 0.3, out)
            assert out[0] == np.inf and np.all(out[1:] == 0)
            continue
        P = _random_points(rng, g, 300)
        got = _sample_compiled(meta, data, k, P)
        s, gr = g.sample(P)
        assert np.abs(got[:, 0] - s).max() <= 1e-12
        assert np.abs(got[:, 1:] - gr).max() <= 1e-12
    # A known place through the packed path: the moved icosphere's centre, 3rd grid.
    got = _sample_compiled(meta, data, 3, (CENTRE + [0.5, 0.0, 0.0])[None])
    assert got[0, 0] == pytest.approx(-RADIUS, abs=0.1e-3)


def _mesh_arrays(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_translated_grid_is_the_same_field_moved(ico4):
    _, grid = ico4
    off = np.array([0.2, -0.1, 0.05])
    moved = grid.translated(off)
    assert moved.data is grid.data or np.shares_memory(moved.data, grid.data)
    P = _random_points(_rng(7), grid, 500)
    s0, g0 = grid.sample(P)
    s1, g1 = moved.sample(P + off)
    np.testing.assert_allclose(s1, s0, atol=1e-12)
    np.testing.assert_allclose(g1, g0, atol=1e-9)


def test_outside_the_box_the_field_is_continuous_an_upper_bound_and_monotone(ico4):
    _, grid = ico4
    lo, hi = grid.origin_m, grid.upper_m
    rng = _rng(8)
    # Across every face, edge and corner of the box: the two sides agree.
    on = rng.uniform(lo, hi, (600, 3))
    for i in range(600):
        axes = rng.choice(3, size=1 + i % 3, replace=False)  # face, edge or corner
        on[i, axes] = np.where(rng.random(len(axes)) < 0.5, lo[axes], hi[axes])
    outward = np.where(on == lo, -1.0, np.where(on == hi, 1.0, 0.0))
    s_in, g_in = grid.sample(on - 1e-9 * outward)
    s_out, g_out = grid.sample(on + 1e-9 * outward)
    assert np.abs(s_out - s_in).max() <= 1e-8
    assert np.abs(g_out - g_in).max() <= 1e-6
    # An upper bound of the true (sphere) distance, and increasing along rays outward.
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    t = np.geomspace(0.02, 20.0, 120)
    for d in u:
        P = CENTRE + t[:, None] * d
        s, g = grid.sample(P)
        true = t - RADIUS
        assert np.all(s >= true - 0.1e-3)  # 0.1 mm: the faceting and interpolation
        assert np.all(np.diff(s[t > RADIUS]) > 0)
        # Far away the gradient turns to the direction away from the box.
        q = np.clip(P[-1], lo, hi)
        away = (P[-1] - q) / np.linalg.norm(P[-1] - q)
        assert _angle_deg(g[-1:], away[None])[0] < 0.5
        assert s[-1] - np.linalg.norm(P[-1] - q) == pytest.approx(grid.sample(q[None])[0][0])


# --- building: layout, input checks, cache ---------------------------------------------


def test_grid_layout_keeps_margin_node_budget_and_minimum_spacing():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([0.11, 0.06, 0.05])
    origin, h, shape = sdf.grid_layout(lo, hi, 0.06, 400_000, 0.0015)
    assert np.prod(shape) <= 400_000
    assert np.prod(sdf.grid_layout(lo, hi, 0.06, 400_000, 0.0)[2]) > 0.97 * 400_000  # tight
    top = origin + (np.array(shape) - 1) * h
    # (n − 1)·h covers the grown box up to rounding (1e-9 of a spacing)
    assert np.all(origin <= lo - 0.06 + 1e-9 * h) and np.all(top >= hi + 0.06 - 1e-9 * h)
    _, h_small, _ = sdf.grid_layout(lo, hi * 0.01, 0.001, 400_000, 0.0015)
    assert h_small == 0.0015


def test_inside_out_mesh_gives_the_same_field():
    m = _icosphere(3)
    V, F = _mesh_arrays(m)
    a = sdf.build_sdf_grid(V, F, max_nodes=20_000, cache=False)
    b = sdf.build_sdf_grid(V, F[:, ::-1], max_nodes=20_000, cache=False)
    # Reoriented, its triangles start at another vertex: equal up to rounding, except the
    # gradient at nodes with two closest faces (ties: this centred grid puts 0.2 % of its
    # nodes on the icosphere's symmetry planes inside), which may take the other face.
    np.testing.assert_allclose(b.data[..., 0], a.data[..., 0], rtol=0, atol=1e-15)
    same = np.all(np.abs(b.data[..., 1:] - a.data[..., 1:]) <= 1e-12, axis=-1)
    assert same.mean() >= 0.99


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("open", "mesh: not closed (3 boundary edges"),
        ("nan", "mesh vertices: must be finite"),
        ("index", "mesh faces: vertex indices must be in 0..161"),
        ("float_faces", "mesh faces: must be (m ≥ 4, 3) integer vertex indices"),
        ("flat", "mesh: encloses no volume"),
    ],
)
def test_bad_meshes_are_refused_with_one_line_naming_the_field(change, message):
    V, F = _mesh_arrays(_icosphere(2))
    V, F = V.copy(), F.copy()
    if change == "open":
        F = F[1:]
    elif change == "nan":
        V[3, 1] = np.nan
    elif change == "index":
        F[7, 2] = len(V)
    elif change == "float_faces":
        F = F.astype(float)
    elif change == "flat":
        V[:, 2] = 0.0
    with pytest.raises(SceneError) as exc:
        sdf.build_sdf_grid(V, F, cache=False)
    assert str(exc.value).startswith(message)
    assert "\n" not in str(exc.value)


def test_second_build_is_read_from_the_cache_identical_and_10x_faster(tmp_path, monkeypatch):
    monkeypatch.setenv(sdf.CACHE_ENV, str(tmp_path))
    V, F = _mesh_arrays(_torus())
    t0 = time.perf_counter()
    cold = sdf.build_sdf_grid(V, F)
    t_cold = time.perf_counter() - t0
    files = list((tmp_path / "sdf").glob("*.npz"))
    assert len(files) == 1 and not list((tmp_path / "sdf").glob("*.tmp"))
    t0 = time.perf_counter()
    hit = sdf.build_sdf_grid(V, F)
    t_hit = time.perf_counter() - t0
    print(f"cold {t_cold:.3f} s, cache hit {t_hit * 1e3:.1f} ms")
    np.testing.assert_array_equal(hit.data, cold.data)
    np.testing.assert_array_equal(hit.origin_m, cold.origin_m)
    assert hit.spacing_m == cold.spacing_m
    assert t_hit * 10 <= t_cold
    # Another mesh, or other parameters: other entries.
    sdf.build_sdf_grid(V + [0.001, 0.0, 0.0], F)
    sdf.build_sdf_grid(V, F, margin_m=0.05)
    assert len(list((tmp_path / "sdf").glob("*.npz"))) == 3


@pytest.mark.parametrize("damage", ["garbage", "truncated", "wrong_content"])
def test_a_corrupt_cache_file_is_rebuilt(tmp_path, monkeypatch, damage):
    monkeypatch.setenv(sdf.CACHE_ENV, str(tmp_path))
    V, F = _mesh_arrays(_icosphere(3))
    good = sdf.build_sdf_grid(V, F, max_nodes=20_000)
    (path,) = (tmp_path / "sdf").glob("*.npz")
    raw = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not an npz at all")
    elif damage == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    else:  # a readable npz that is not a grid
        np.savez(path, version=np.int64(sdf.FORMAT_VERSION), origin_m=np.zeros(2))
    assert sdf.load_grid(path) is None
    again = sdf.build_sdf_grid(V, F, max_nodes=20_000)
    np.testing.assert_array_equal(again.data, good.data)
    stored = sdf.load_grid(path)  # and the entry is whole again
    assert stored is not None and np.array_equal(stored.data, good.data)


def test_an_unwritable_cache_dir_works_without_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    monkeypatch.setenv(sdf.CACHE_ENV, str(blocker / "cache"))
    V, F = _mesh_arrays(_icosphere(3))
    grid = sdf.build_sdf_grid(V, F, max_nodes=20_000)
    assert grid.data.shape[3] == 4
    assert Path(blocker).read_text() == "not a directory"


def test_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(sdf.CACHE_ENV, str(tmp_path))
    assert sdf.cache_dir() == tmp_path / "sdf"
    monkeypatch.delenv(sdf.CACHE_ENV)
    assert sdf.cache_dir().name == "sdf" and "portopt" in str(sdf.cache_dir())
