"""Compiled capsule distances (portopt_core.clearance.distances) against coal, the
reference: capsule–box in closed form to coal's GJK tolerance, capsule–grid within the
stated bound (distances.capsule_grid), on the default body and the phantom's skin."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest
from portopt_core.assets import path as asset_path

from portopt_core.case.io import default_scene, load_scene
from portopt_core.clearance.collision import GJK_TOLERANCE, CollisionModel
from portopt_core.clearance.distances import ArmDistances, capsule_box, capsule_grid
from portopt_core.clearance.geometry import rotation_z_to
from portopt_core.robot.model import Robot

#: Closed-form vs coal where separated [m]: coal's GJK stops at GJK_TOLERANCE (1e-8).
BOX_TOL_M = 1e-7
#: Node budget of the tests' grids (coarser than the default's: a faster build, and the
#: bound, in units of the spacing, is tested where it is widest).
TEST_NODES = 150_000
#: Axis step of the tests' grid distances [m].
STEP_M = 0.005
#: Random robot configurations per scene.
N_CONFIGS = 200


# ------------------------------------------------------------------ capsule vs box
def _sdbox(p: np.ndarray, c: np.ndarray, R: np.ndarray, half: np.ndarray) -> float:
    """Independent signed distance [m] of p to the box (numpy, the textbook formula)."""
    q = np.abs(R.T @ (p - c)) - half
    return float(np.linalg.norm(np.maximum(q, 0.0)) + min(q.max(), 0.0))


def _coal_box(a, b, r, c, R, half) -> tuple[float, np.ndarray, np.ndarray]:
    """coal's signed distance [m] (and nearest points) of the capsule a–b, r to the box."""
    L = float(np.linalg.norm(b - a))
    u = (b - a) / L if L > 0.0 else np.array([0.0, 0.0, 1.0])
    req = coal.DistanceRequest()
    req.gjk_tolerance = GJK_TOLERANCE
    res = coal.DistanceResult()
    d = coal.distance(
        coal.Capsule(r, L), coal.Transform3s(rotation_z_to(u), 0.5 * (a + b)),
        coal.Box(*(2.0 * half)), coal.Transform3s(R, c), req, res,
    )  # fmt: skip
    return float(d), np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())


def _box_cases(rng: np.random.Generator, n_each: int):
    """(kind, a, b, r, c, R, half) in five families of n_each."""
    out = []
    for kind in ("random", "touching", "penetrating", "parallel", "corner"):
        for _ in range(n_each):
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            half = rng.uniform(0.02, 0.5, 3)
            c = rng.normal(size=3) * 0.3
            r = float(rng.uniform(0.003, 0.1))
            if kind in ("random", "touching"):
                a = c + rng.normal(size=3) * 0.6
                b = a + rng.normal(size=3) * 0.3
            elif kind == "penetrating":  # the axis through the box's inside
                a = c + R @ (half * rng.uniform(-0.9, 0.9, 3))
                b = a + rng.normal(size=3) * 0.4
            elif kind == "parallel":  # along a face's edge direction, off that face
                k, j = rng.choice(3, 2, replace=False)
                x = half * rng.uniform(-1.5, 1.5, 3)
                x[k] = rng.choice([-1.0, 1.0]) * (half[k] + rng.uniform(-0.05, 0.1))
                a = c + R @ x
                b = a + R[:, j] * rng.uniform(-0.4, 0.4)
            else:  # an end in a corner's Voronoi region (all three coordinates beyond)
                s = rng.choice([-1.0, 1.0], 3)
                a = c + R @ (s * (half + rng.uniform(0.001, 0.2, 3)))
                b = a + rng.normal(size=3) * 0.3
            if kind == "touching":  # the radius set to the segment's distance: d = 0
                out_ = np.empty(7)
                r = capsule_box(a, b, 0.0, c, R, half, out_)
                if r <= 1e-4:
                    continue
            out.append((kind, a, b, r, c, R, half))
    return out


def test_capsule_box_is_coals_distance_and_its_normal_is_the_gradient() -> None:
    """2500 capsule–box pairs (seed 7; five families of 500): separated → |d − coal| ≤
    1e-7 m; penetrating → both < 0 and d ≥ coal − 1e-7 (the deepest axis point vs
    coal's separating translation); the witness's own sdbox − r is d; n·ṗ(t*) is the
    central difference of d for a random motion of both ends (translation only when the
    axis runs parallel to a face: d is not differentiable for turns there)."""
    rng = np.random.default_rng(7)
    print("seed 7")
    out, tmp = np.empty(7), np.empty(7)
    n_sep = n_pen = 0
    for kind, a, b, r, c, R, half in _box_cases(rng, 500):
        d = capsule_box(a, b, r, c, R, half, out)
        p, n, t = out[:3].copy(), out[3:6].copy(), float(out[6])
        dc, p1, p2 = _coal_box(a, b, r, c, R, half)
        where = (kind, d, dc)
        if dc >= 0.0 or d >= 0.0:
            assert abs(d - dc) <= BOX_TOL_M, where
            n_sep += 1
        else:
            assert d < 0.0 and dc < 0.0 and d >= dc - BOX_TOL_M, where
            n_pen += 1
        assert 0.0 <= t <= 1.0
        assert np.allclose(p, a + t * (b - a), atol=1e-12)
        assert _sdbox(p, c, R, half) - r == pytest.approx(d, abs=1e-12), where
        if d > 0.0:  # the box point nearest the axis point is r + d from it, along n
            assert _sdbox(p - (r + d) * n, c, R, half) == pytest.approx(0.0, abs=1e-12)
            assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-12)
        va = rng.normal(size=3)
        vb = va if kind == "parallel" else rng.normal(size=3)
        e = 1e-7
        fd = (
            capsule_box(a + e * va, b + e * vb, r, c, R, half, tmp)
            - capsule_box(a - e * va, b - e * vb, r, c, R, half, tmp)
        ) / (2 * e)
        assert fd == pytest.approx(n @ ((1 - t) * va + t * vb), abs=1e-5), where
    assert n_sep > 1500 and n_pen > 400, (n_sep, n_pen)


def test_capsule_box_of_a_point_and_of_a_segment_inside_along_a_face() -> None:
    """A sphere (a = b) and an axis inside, parallel to the nearest face: the analytic
    values (distance from the centre − r; −(depth to that face) − r) and normals."""
    c, R, half = np.zeros(3), np.eye(3), np.array([0.3, 0.2, 0.1])
    out = np.empty(7)
    a = np.array([0.5, 0.5, 0.0])
    d = capsule_box(a, a, 0.05, c, R, half, out)
    assert d == pytest.approx(np.hypot(0.2, 0.3) - 0.05, abs=1e-15)
    assert np.allclose(out[3:6], np.array([0.2, 0.3, 0.0]) / np.hypot(0.2, 0.3))
    a, b = np.array([-0.1, 0.0, 0.07]), np.array([0.1, 0.0, 0.07])
    assert capsule_box(a, b, 0.01, c, R, half, out) == pytest.approx(-0.03 - 0.01, abs=1e-15)
    assert np.allclose(out[3:6], [0.0, 0.0, 1.0])


# ------------------------------------------------------------------ robot and scenes
@pytest.fixture(scope="module")
def cm() -> CollisionModel:
    scene = default_scene()
    return CollisionModel(Robot(base_transform=scene.robot.base_transform()), scene)


@pytest.fixture(scope="module")
def cm_skin() -> CollisionModel:
    phantom = load_scene(asset_path("scenes", "mesh-phantom", "scene.json"))
    return CollisionModel(Robot(base_transform=phantom.robot.base_transform()), phantom)


@pytest.fixture(scope="module")
def ad(cm: CollisionModel) -> ArmDistances:
    return ArmDistances(cm, step_m=STEP_M, max_nodes=TEST_NODES)


@pytest.fixture(scope="module")
def ad_skin(cm_skin: CollisionModel) -> ArmDistances:
    return ArmDistances(cm_skin, step_m=STEP_M, max_nodes=TEST_NODES)


def _coal_per_obstacle(cm: CollisionModel, q: np.ndarray, port):
    """{capsule: (table d, body d, closest body pair)} from coal, every pair computed."""
    cm.per_link(q, port)  # sets the shaft's length for the port
    data = cm.model.createData()
    gd = pin.GeometryData(cm.geom_model)
    for req in gd.distanceRequests:
        req.gjk_tolerance = GJK_TOLERANCE
    pin.forwardKinematics(cm.model, data, q)
    pin.updateGeometryPlacements(cm.model, data, cm.geom_model, gd)
    out = {}
    for i in cm._dynamic:
        dt = pin.computeDistance(cm.geom_model, gd, cm.obstacles[0].pairs[i]).min_distance
        body = [
            (pin.computeDistance(cm.geom_model, gd, ob.pairs[i]).min_distance, ob)
            for ob in cm.obstacles[1:]
        ]
        db, ob = min(body, key=lambda x: x[0])
        out[i] = (dt, db, ob)
    return out


def _configs(cm: CollisionModel, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    print(f"seed {seed}")
    lo, hi = cm.model.lowerPositionLimit, cm.model.upperPositionLimit
    return [rng.uniform(lo, hi) for _ in range(N_CONFIGS)]


def _eps(ad: ArmDistances) -> float:
    """The interpolation bound (3√3/4)·spacing [m] (capsule_grid)."""
    return 3.0 * np.sqrt(3.0) / 4.0 * ad.grid.spacing_m


def _check_rows(ad: ArmDistances, cm: CollisionModel, q, port, o: np.ndarray) -> None:
    """Each row's witness lies on its capsule (capsules_world) and its normal is unit."""
    caps = cm.capsules_world(q, port)
    for i in cm._dynamic:
        _, a, b, _ = caps[i]
        for k in range(2):
            t = o[i, k, 7]
            assert np.allclose(o[i, k, 1:4], a + t * (b - a), atol=1e-12), cm.links[i]
        assert np.linalg.norm(o[i, 1, 4:7]) == pytest.approx(1.0, abs=1e-12)


def test_table_rows_are_coals_table_pair(ad: ArmDistances, cm: CollisionModel) -> None:
    """Every moving capsule against the table at 100 random configurations (seed 21):
    coal's table pair to 1e-7 m where separated, ≥ it (both < 0) where penetrating."""
    n_pen = 0
    for q in _configs(cm, 21)[:100]:
        o = ad.raw(q, None)
        for i, (dt, _, _) in _coal_per_obstacle(cm, q, None).items():
            d = o[i, 0, 0]
            if dt >= 0.0 or d >= 0.0:
                assert abs(d - dt) <= BOX_TOL_M, (cm.links[i], d, dt)
            else:
                n_pen += 1
                assert dt - BOX_TOL_M <= d < 0.0, (cm.links[i], d, dt)
    assert n_pen > 0


def test_body_grid_rows_are_coals_body_distance_within_the_bound(
    ad: ArmDistances, cm: CollisionModel
) -> None:
    """The default body (torso cylinder + hulls, one grid of min_i sd_i): at 200 random
    configurations (seed 22), d* ≥ coal always (= where the axis is outside every
    piece), so d ≥ coal − ε; and where 0 < coal ≤ GRID_READ_M, d ≤ coal + step/2 + ε
    (capsule_grid's bound, ε = (3√3/4)·spacing). Measured, far tighter: ≤ 2 mm (the
    grid's spacing is ~25 mm here). The fixed capsules are left as they were."""
    eps, step = _eps(ad), ad.step_m
    fixed = ad.raw(np.zeros(7), None)[cm._static].copy()
    near = []
    for q in _configs(cm, 22):
        o = ad.raw(q, None)
        for i, (_, db, _) in _coal_per_obstacle(cm, q, None).items():
            d = o[i, 1, 0]
            assert d >= db - eps - 1e-9, (cm.links[i], d, db)
            if 0.0 < db <= 0.1:
                assert d <= db + step / 2 + eps, (cm.links[i], d, db)
                near.append(d - db)
    _check_rows(ad, cm, q, None, o)
    assert np.array_equal(ad.raw(q, None)[cm._static], fixed, equal_nan=True)
    near = np.array(near)
    print(f"{len(near)} rows within 0.1 m: d − coal in [{near.min():.2e}, {near.max():.2e}] m")
    assert len(near) >= 50
    assert np.all(np.abs(near) <= 0.002)


def test_skin_grid_rows_are_within_coals_slab_distance_and_the_gaps(
    ad_skin: ArmDistances, cm_skin: CollisionModel
) -> None:
    """The phantom's skin (its own grid) against coal's convex slabs of it, which hold
    the skin and stand ≤ gap_j outside it: at 200 random configurations (seed 23),
    separated within 0.1 m: coal − ε ≤ d ≤ coal + gap_j + step/2 + ε (j: coal's closest
    slab; its gap is measured on 1500 samples, so + 1 mm for the sampling)."""
    cm = cm_skin
    eps, step = _eps(ad_skin), ad_skin.step_m
    gaps = {p.name: p.gap_m for p in cm.skin_pieces}
    n = 0
    for q in _configs(cm, 23):
        o = ad_skin.raw(q, None)
        for i, (_, db, ob) in _coal_per_obstacle(cm, q, None).items():
            d = o[i, 1, 0]
            if 0.0 < db <= 0.1:
                n += 1
                assert db - eps - 1e-9 <= d <= db + gaps[ob.part] + 1e-3 + step / 2 + eps, (
                    cm.links[i], d, db, ob.part,
                )  # fmt: skip
    assert n >= 20


def test_skin_depth_is_collision_models_grid_depth(
    ad_skin: ArmDistances, cm_skin: CollisionModel
) -> None:
    """Capsules inside the skin (random configurations, seed 23): CollisionModel's depth
    (its own grid, 2 mm steps, − 1 mm) and this one estimate the same d* within both
    bounds: the difference is ≤ both grids' ε and steps."""
    cm = cm_skin
    h_cm = cm._skin_grid.spacing_m
    tol = _eps(ad_skin) + ad_skin.step_m / 2 + 3.0 * np.sqrt(3.0) / 4.0 * h_cm + 0.002
    n = 0
    for q in _configs(cm, 23)[:100]:
        d_cm, k = cm._evaluate(q, None)
        o = ad_skin.raw(q, None)
        for i in cm._dynamic:
            if k[i] < 0:  # the grid's depth
                n += 1
                assert abs(min(0.0, o[i, 1, 0]) - d_cm[i]) <= tol, (cm.links[i], o[i, 1, 0])
    assert n > 0


def test_the_shaft_ends_before_the_port_as_in_collision_model(
    ad: ArmDistances, cm: CollisionModel
) -> None:
    """With a port on the tool's axis the shaft's row is that of the shortened capsule
    (its witness on capsules_world's segment), and its grid distance is the grid
    sampled on that segment (capsule_grid called directly)."""
    q = _configs(cm, 24)[0]
    caps = cm.capsules_world(q, None)
    i = cm.links.index("iges_shaft")
    _, a, b, r = caps[i]
    port = a + 0.8 * (b - a)
    o = ad.raw(q, port).copy()
    _check_rows(ad, cm, q, port, o)
    _, a2, b2, _ = cm.capsules_world(q, port)[i]
    assert np.linalg.norm(b2 - a2) < np.linalg.norm(b - a)
    out = np.empty(7)
    d = capsule_grid(ad.meta, ad.data, 0, a2, b2, r, ad.step_m, out)
    assert d == pytest.approx(o[i, 1, 0], abs=1e-12)  # pinocchio's FK vs the compiled one


def test_capsule_grid_is_the_smallest_sample_of_the_grid(ad_skin: ArmDistances) -> None:
    """capsule_grid against SdfGrid.sample (numpy) at the same axis points ≤ step apart,
    200 random capsules round the skin (seed 25), some leaving the grid's box: min − r,
    the witness at the smallest sample, its gradient; the value-only sampler is
    sample_packed's value to the bit (5000 points)."""
    from portopt_core.case.sdf import sample_packed
    from portopt_core.clearance.distances import _sdf_value

    rng = np.random.default_rng(25)
    print("seed 25")
    g = ad_skin.grid
    lo, hi = g.origin_m - 0.1, g.upper_m + 0.1
    out, buf = np.empty(7), np.empty(4)
    for p in rng.uniform(lo, hi, (5000, 3)):
        sample_packed(ad_skin.meta, ad_skin.data, 0, p[0], p[1], p[2], buf)
        assert _sdf_value(ad_skin.meta, ad_skin.data, 0, p[0], p[1], p[2]) == buf[0]
    for _ in range(200):
        a = rng.uniform(lo, hi)
        b = a + rng.normal(size=3) * 0.15
        r = float(rng.uniform(0.004, 0.1))
        d = capsule_grid(ad_skin.meta, ad_skin.data, 0, a, b, r, STEP_M, out)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / STEP_M)) + 1)
        P = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        assert np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) <= STEP_M + 1e-15)
        sd, grad = g.sample(P)
        j = int(np.argmin(sd))
        assert d == pytest.approx(sd[j] - r, abs=1e-12)
        assert np.allclose(out[:3], P[j], atol=1e-12)
        assert np.allclose(out[3:6], grad[j], atol=1e-9)


def test_cylinder_signed_distance_is_the_closed_form_and_its_gradient() -> None:
    """The body grid's torso cylinder (r 0.11, half length 0.25, axis (1, 1, 1)/√3) at
    2000 points (seed 26) inside and outside, 20 on its axis: the distance to the
    nearest of the side, the caps and their rims; the gradient is the central
    difference of the value (1e-6; 130 points), on the axis a unit vector ⟂ the axis."""
    from portopt_core.clearance.distances import _cylinder_sd

    rng = np.random.default_rng(26)
    print("seed 26")
    c, ax = np.array([0.5, 0.0, 0.1]), np.ones(3) / np.sqrt(3.0)
    R, H = 0.11, 0.25
    P = c + rng.uniform(-0.5, 0.5, (2000, 3))
    P[:20] = c + rng.uniform(-0.1, 0.1, (20, 1)) * ax  # nearer the side than the caps
    out = np.empty((len(P), 4))
    _cylinder_sd(P, c, ax, R, H, out)
    s = (P - c) @ ax
    rho = np.linalg.norm(P - c - s[:, None] * ax, axis=1)
    dr, da = rho - R, np.abs(s) - H
    exact = np.hypot(np.maximum(dr, 0), np.maximum(da, 0)) + np.minimum(np.maximum(dr, da), 0)
    assert np.allclose(out[:, 0], exact, atol=1e-15)
    assert np.allclose(np.linalg.norm(out[:, 1:], axis=1), 1.0, atol=1e-12)
    assert np.allclose(out[:20, 1:] @ ax, 0.0, atol=1e-12)
    e, tmp = 1e-6, np.empty((1, 4))
    for p, row in zip(P[20:150], out[20:150], strict=True):
        fd = np.empty(3)
        for k in range(3):
            v = np.zeros(3)
            v[k] = e
            _cylinder_sd((p + v)[None], c, ax, R, H, tmp)
            up = tmp[0, 0]
            _cylinder_sd((p - v)[None], c, ax, R, H, tmp)
            fd[k] = (up - tmp[0, 0]) / (2 * e)
        assert np.allclose(fd, row[1:], atol=1e-5), p


def test_body_grid_nodes_are_the_exact_min_over_the_pieces(
    ad: ArmDistances, cm: CollisionModel
) -> None:
    """400 nodes of the default body's grid (seed 27) within its margin of the body: the
    smallest of the torso cylinder's closed form and every hull's exact signed distance
    (libigl's point–triangle distance, winding-number sign), to 1e-9 m; elsewhere the
    node is no closer than it."""
    import igl

    from portopt_core.clearance.distances import _cylinder_sd

    rng = np.random.default_rng(27)
    print("seed 27")
    g = ad.grid
    nx, ny, nz = g.shape
    idx = np.column_stack([rng.integers(0, m, 400) for m in (nx, ny, nz)])
    P = np.ascontiguousarray(g.origin_m + idx * g.spacing_m)
    t = cm.scene.torso
    ref = np.empty((len(P), 4))
    _cylinder_sd(P, t.center_m, t.axis, t.radius_m, t.half_length_m, ref)
    exact = ref[:, 0].copy()
    for p in cm.body_pieces:
        V = np.ascontiguousarray(p.vertices, dtype=np.float64)
        F = np.ascontiguousarray(p.faces, dtype=np.int64)
        # (igl.signed_distance with the fast winding number's sign is not exact: up to
        # 6e-5 m short at 0.25 m, measured against trimesh; the squared distance is.)
        sq, _, _ = igl.point_mesh_squared_distance(P, V, F)
        inside = igl.fast_winding_number(V, F, P) > 0.5
        exact = np.minimum(exact, np.where(inside, -1.0, 1.0) * np.sqrt(sq))
    node = g.data[idx[:, 0], idx[:, 1], idx[:, 2], 0]
    margin = ad.grid_margin
    near = exact <= margin
    assert np.count_nonzero(near) > 100
    assert np.allclose(node[near], exact[near], atol=1e-9)
    assert np.all(node[~near] >= exact[~near] - 1e-9)


@pytest.mark.parametrize("which", ["body", "skin"])
def test_the_skips_change_nothing_nearer_than_far(
    which: str, ad: ArmDistances, ad_skin: ArmDistances, cm: CollisionModel
) -> None:
    """arm_capsule_distances with far_m (the avoidance rows' influence distance: the
    midpoint bounds and capsule_grid_pruned) against the exact one, 300 random
    configurations (seed 31) and the same ports: wherever the exact distance is < far_m,
    the same distance, witness and normal to the bit; elsewhere a value ≥ far_m."""
    from portopt_core.clearance.distances import arm_capsule_distances

    dist = ad if which == "body" else ad_skin
    far = 0.07
    near = 0
    for q in _configs(cm, 31)[:300]:
        exact = dist.raw(q, None).copy()
        arm_capsule_distances(
            np.ascontiguousarray(q[:7], dtype=float), dist.placements, dist.H, dist.rows,
            dist.joint, dist.ends, dist.radius, dist.shaft, dist.shaft_a, dist.shaft_u,
            dist.shaft_len, dist.no_port, False, dist.box_c, dist.box_R, dist.box_half,
            dist.meta, dist.data, 0, dist.step_m, dist.out, far,
        )  # fmt: skip
        fast = dist.out
        for n in dist.rows:
            for o in (0, 1):
                if exact[n, o, 0] < far:
                    near += 1
                    assert np.array_equal(fast[n, o], exact[n, o]), (n, o)
                else:
                    assert fast[n, o, 0] >= far, (n, o, fast[n, o, 0])
    assert near >= 50  # the test exercised near pairs (92 and more seen)
