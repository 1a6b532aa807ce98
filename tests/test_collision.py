"""Whole-robot clearance (portopt_core.clearance.collision, .geometry), against independent
computations: exact mesh distances (libigl's, checked against trimesh's), finite
differences, analytic depths."""

from __future__ import annotations

import igl
import numpy as np
import pinocchio as pin
import pytest
import trimesh
from portopt_core.assets import path as asset_path

from portopt_core.case.body import patient_body
from portopt_core.case.io import default_scene, load_scene
from portopt_core.clearance import geometry as cg
from portopt_core.clearance.collision import (
    DISTANCE_TOL_M,
    OBSTACLE_BODY,
    OBSTACLE_SKIN,
    OBSTACLE_TABLE,
    PORT_EXCLUSION_M,
    CollisionModel,
)
from portopt_core.robot.model import Robot
from portopt_core.sim.reach import READY_POSTURES, solve_reach
from portopt_core.sim.simulate import Simulator
from portopt_core.sim.task_plan import port_geometry

#: Each capsule's overshoot over its own link mesh [mm] (largest distance from the
#: capsule's surface to the mesh; docs/method.md, "Whole-robot clearance"), measured at
#: 2 mm sampling. The capsule of a cylindrical link runs past its ends by its radius
#: (into the neighbouring joint housing), so the overshoot there equals the radius.
OVERSHOOT_MM = {
    "iiwa_link_0": 79.5,
    "iiwa_link_1": 95.0,
    "iiwa_link_2": 33.2,
    "iiwa_link_3": 70.0,
    "iiwa_link_4": 38.1,
    "iiwa_link_5": 65.0,
    "iiwa_link_6": 29.0,
    "iiwa_link_7": 37.4,
    "iiwa_flange": 32.8,
    "iges_motor_pack": 55.1,
    "iges_shaft": 3.9,
}
#: Ports of the default case whose reach is used as a test configuration (z [m], α [deg]):
#: two clear ones and two of the issue's (the arm in the table at α ≥ 185°).
PORTS = ((0.0, 120.0), (0.1, 150.0), (0.0, 190.0), (-0.15, 205.0))
#: Link meshes are sampled this densely for the mesh–mesh distances [m].
SAMPLE_M = 0.002


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def robot(scene) -> Robot:
    return Robot(base_transform=scene.robot.base_transform())


@pytest.fixture(scope="module")
def cm(robot, scene) -> CollisionModel:
    return CollisionModel(robot, scene)


@pytest.fixture(scope="module")
def phantom():
    return load_scene(asset_path("scenes", "mesh-phantom", "scene.json"))


@pytest.fixture(scope="module")
def cm_skin(phantom) -> CollisionModel:
    return CollisionModel(Robot(base_transform=phantom.robot.base_transform()), phantom)


def _reach_q(robot: Robot, scene, z: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    g = port_geometry(scene, z, alpha)
    r = solve_reach(robot, g.position_m, g.direction)
    assert r.converged, (z, alpha)
    return robot.joint_config(r.x), g.position_m


def _configs(robot: Robot, scene) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {
        "home": (robot.joint_config(np.zeros(12)), None),
        "ready 1": (robot.joint_config(np.r_[READY_POSTURES[1], np.zeros(5)]), None),
    }
    for z, a in PORTS:
        out[f"reach ({z:g}, {a:g})"] = _reach_q(robot, scene, z, a)
    return out


# ------------------------------------------------------------------------ capsules
def test_fit_capsule_of_a_cylinder_is_its_axis_and_radius() -> None:
    """A 24-gon cylinder (r 5 cm, 0.3 m along a tilted axis): the capsule's segment is the
    axis from end to end and its radius the cylinder's (the vertices lie on the rims)."""
    u = np.array([1.0, 2.0, 2.0]) / 3.0
    m = trimesh.creation.cylinder(radius=0.05, segment=[[0.1, 0, 0], 0.3 * u + [0.1, 0, 0]])
    c = cg.fit_capsule(m.vertices)
    assert c.radius_m == pytest.approx(0.05, abs=1e-9)
    assert abs(c.axis @ u) == pytest.approx(1.0, abs=1e-9)
    # √(r² − ρ²) of rim vertices (ρ = r to rounding) is ~1e-9: the ends to 1e-7.
    assert c.length_m == pytest.approx(0.3, abs=1e-7)
    assert np.linalg.norm(c.center_m - (0.15 * u + [0.1, 0, 0])) < 1e-7


def test_fit_capsule_of_a_flat_disc_takes_the_thin_axis() -> None:
    """A disc (r 4 cm, 1.6 cm thick): the largest-variance axis lies in its plane, and a
    capsule along it is fatter; the fit keeps the least volume, a near-sphere."""
    m = trimesh.creation.cylinder(radius=0.04, height=0.016, sections=48)
    c = cg.fit_capsule(m.vertices)
    assert c.radius_m == pytest.approx(np.hypot(0.04, 0.008), abs=1e-6)
    assert c.length_m < 1e-9


def test_every_capsule_holds_its_link_mesh_with_the_documented_overshoot() -> None:
    for spec, cap in zip(cg.ROBOT_LINKS, cg.link_capsules(), strict=True):
        mesh = cg.link_mesh(spec)
        worst = float(cap.distance_to_points(mesh.vertices).max())
        assert worst <= cap.radius_m + 1e-12, spec.name  # every vertex inside: it encloses
        over = cg.capsule_overshoot_m(cap, mesh, SAMPLE_M) * 1e3
        assert over == pytest.approx(OVERSHOOT_MM[spec.name], abs=0.5), spec.name


def test_the_shaft_hub_lies_inside_the_flange_capsule() -> None:
    """The motor pack's capsule leaves out the shaft's clamp hub: the flange's holds it."""
    links = [s.name for s in cg.ROBOT_LINKS]
    flange = cg.link_capsules()[links.index("iiwa_flange")]
    hub = cg.link_mesh(cg.LinkSpec("hub", "hub", "iges_base", ("iges_base",), "hub"))
    assert len(hub.vertices) > 20
    # Both are in frames with the same origin and axes (iges_mount is the identity).
    assert np.all(flange.distance_to_points(hub.vertices) <= flange.radius_m)


def test_links_are_in_a_fixed_order_with_surgeon_labels(cm: CollisionModel) -> None:
    assert cm.links == tuple(f"iiwa_link_{i}" for i in range(8)) + (
        "iiwa_flange",
        "iges_motor_pack",
        "iges_shaft",
    )
    assert cm.labels[4] == "arm link 4" and cm.labels[-1] == "tool shaft"
    assert cm.labels[-2] == "IGES motor pack"


# ------------------------------------------------------------- against trimesh
def _real_obstacles(cm: CollisionModel, scene) -> dict:
    """What each of the model's obstacle pieces stands for, and how far the piece stands
    outside it at most [m]: the table box and the torso cylinder (exact distances, no
    excess), each body part's mesh (its hull's measured gap); the torso parts beyond the
    cylinder's ends as their faces there (the cylinder stands for the rest of them)."""
    from portopt_core.case.body import TORSO_PARTS

    extents, T = cg.table_box(scene)
    t = scene.torso
    out: dict = {
        "table": (lambda p: _box_distance(p, extents, T), 0.0),
        "torso cylinder": (lambda p: _cylinder_distance(p, t), 0.0),
    }
    parts = {p.name: p.mesh for p in patient_body(scene)}
    for piece in cm.body_pieces:
        base = piece.name.split(" ")[0]
        mesh = parts[base]
        hull = trimesh.Trimesh(piece.vertices, piece.faces)
        gap = cg.hull_overshoot_m(hull, mesh, n=800)
        if base in TORSO_PARTS:
            z, _ = t.axial_radial(mesh.vertices)
            beyond = np.abs(z) > t.half_length_m
            side = z > 0 if "above" in piece.name else z < 0
            keep = np.all((beyond & side)[mesh.faces], axis=1)
            mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
        out[piece.name] = (mesh, gap)
    return out


def _samples(mesh: trimesh.Trimesh) -> np.ndarray:
    """Points of a mesh's surface about SAMPLE_M apart (seed 0), and its vertices."""
    n = int(np.ceil(mesh.area / SAMPLE_M**2))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.vstack([pts, mesh.vertices])


def _box_distance(points: np.ndarray, extents: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Exact distance [m] of points (n, 3) to a solid box (extents, pose T: world ← box)."""
    local = (points - T[:3, 3]) @ T[:3, :3]
    return np.linalg.norm(np.maximum(np.abs(local) - 0.5 * extents, 0.0), axis=1)


def _cylinder_distance(points: np.ndarray, torso) -> np.ndarray:
    """Exact distance [m] of points (n, 3) to the solid torso cylinder."""
    z, radial = torso.axial_radial(points)
    return np.hypot(
        np.maximum(radial - torso.radius_m, 0.0), np.maximum(np.abs(z) - torso.half_length_m, 0.0)
    )


def _distance(points: np.ndarray, other) -> float:
    """Smallest distance [m] from ``points`` to ``other``: a callable (exact distances to
    the table box or the torso cylinder) or a mesh: the exact point–triangle distance by
    libigl's AABB tree. (trimesh's proximity.closest_point gives the same distances —
    checked in test_the_reference_distances_agree_with_trimesh — but took ~3 s a query
    here: the 6 configurations × 10 links × ~20 obstacles took 10 minutes.)"""
    if callable(other):
        return float(np.min(other(points)))
    V = np.ascontiguousarray(other.vertices, dtype=np.float64)
    F = np.ascontiguousarray(other.faces, dtype=np.int64)
    sq, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64), V, F)
    return float(np.sqrt(sq.min()))


def _box_gap(points: np.ndarray, other) -> float:
    """Distance [m] from the points' bounding box to ``other``'s (0 for callables)."""
    if callable(other):
        return 0.0
    lo, hi = points.min(axis=0), points.max(axis=0)
    olo, ohi = other.bounds
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(olo - hi, lo - ohi))))


def _posed_link_mesh(cm: CollisionModel, i: int, q: np.ndarray) -> trimesh.Trimesh:
    spec = cg.ROBOT_LINKS[i]
    model, data = cm.model, cm.model.createData()
    pin.framesForwardKinematics(model, data, q)
    M = data.oMf[model.getFrameId(spec.frame)]
    if spec.frame == "iiwa_link_0":
        M = cm.model.jointPlacements[1] * M  # the base link carries the base transform
    mesh = cg.link_mesh(spec).copy()
    mesh.apply_transform(M.homogeneous)
    return mesh


def test_capsule_clearance_is_within_the_overshoot_of_the_exact_mesh_distance(
    cm: CollisionModel, robot: Robot, scene
) -> None:
    """For each link (but the shaft, shortened at the port: tested below) at home, a
    clear ready posture and the reach of four ports, against trimesh's distance from the
    posed link mesh to the real obstacles (table box, torso cylinder, body part meshes):
    d_capsule ≤ d_mesh (to all of them), and d_mesh (to the one the capsule's nearest
    piece stands for) ≤ d_capsule + the link's overshoot + that piece's gap."""
    real = _real_obstacles(cm, scene)
    n_checked = 0
    for name, (q, port) in _configs(robot, scene).items():
        for i, c in enumerate(cm.contacts(q, port)[:-1]):
            if c.distance_m <= 0.0:
                continue  # the capsule overlaps: the mesh may or may not
            P = _samples(_posed_link_mesh(cm, i, q))
            # Every point of the mesh is inside the capsule: none is nearer to any obstacle.
            for part, (om, _) in real.items():
                if _box_gap(P, om) <= c.distance_m:
                    d = _distance(P, om)
                    assert d >= c.distance_m - 1e-6, (name, c.link, part, c.distance_m, d)
            om, gap = real[c.part]
            limit = c.distance_m + OVERSHOOT_MM[c.link] * 1e-3 + gap + SAMPLE_M
            d_part = _distance(P, om)
            assert d_part <= limit, (name, c.link, c.part, c.distance_m, d_part)
            n_checked += 1
    assert n_checked >= 40


def test_skin_clearance_is_within_the_overshoot_of_the_exact_skin_distance(
    cm_skin: CollisionModel, phantom
) -> None:
    """The same against the phantom's skin mesh (convex slabs, each ≤ its measured gap
    outside the skin): at a clear ready posture and at the reach of two ports."""
    robot = cm_skin.robot
    skin = phantom.skin.data.to_trimesh()
    extents, T = cg.table_box(phantom)

    def table(p: np.ndarray) -> np.ndarray:
        return _box_distance(p, extents, T)

    configs = {"ready 1": (robot.joint_config(np.r_[READY_POSTURES[1], np.zeros(5)]), None)}
    for z, a in ((0.0, 120.0), (0.05, 140.0)):
        configs[f"reach ({z:g}, {a:g})"] = _reach_q(robot, phantom, z, a)
    gaps = {p.name: p.gap_m for p in cm_skin.skin_pieces}
    for name, (q, port) in configs.items():
        for i, c in enumerate(cm_skin.contacts(q, port)[:-1]):
            assert c.distance_m > 0.0, (name, c.link)
            P = _samples(_posed_link_mesh(cm_skin, i, q))
            for om in (skin, table):
                assert _distance(P, om) >= c.distance_m - 1e-6, (name, c.link)
            om, gap = (table, 0.0) if c.part == "table" else (skin, gaps[c.part])
            limit = c.distance_m + OVERSHOOT_MM[c.link] * 1e-3 + gap + SAMPLE_M
            d_real = _distance(P, om)
            assert d_real <= limit, (name, c.link, c.part, c.distance_m, d_real)


def test_the_reference_distances_agree_with_trimesh(robot: Robot, scene) -> None:
    """libigl's exact point–triangle distances (the reference above) are trimesh's, on
    300 points (seed 3) round the patient's right forearm and the phantom's skin."""
    rng = np.random.default_rng(3)
    print("seed 3")
    part = next(p.mesh for p in patient_body(scene) if p.name == "right_lowerarm_0")
    skin = load_scene(asset_path("scenes", "mesh-phantom", "scene.json")).skin.data.to_trimesh()
    for mesh in (part, skin):
        lo, hi = mesh.bounds
        P = rng.uniform(lo - 0.05, hi + 0.05, (300, 3))
        _, d_tm, _ = trimesh.proximity.closest_point(mesh, P)
        V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
        F = np.ascontiguousarray(mesh.faces, dtype=np.int64)
        sq, _, _ = igl.point_mesh_squared_distance(P, V, F)
        assert np.max(np.abs(np.sqrt(sq) - d_tm)) < 1e-5
        assert _distance(P, mesh) == pytest.approx(float(d_tm.min()), abs=1e-5)


# ---------------------------------------------------------------- known contacts
def test_link_4_through_a_raised_table_is_as_deep_as_the_table_top_above_it(
    robot: Robot, scene
) -> None:
    """The arm straight out over the table (q2 = 90°: links 3–5 horizontal at the
    shoulder's height, z = 0.36 m) and the table raised until its top is 2 cm above
    that line: link 4's capsule (radius r, axis at z = 0.36) must rise by 2 cm + r to
    leave it, which is less than any way out sideways or down."""
    _, T = cg.table_box(scene)
    extents, _ = cg.table_box(scene)
    top = T[2, 3] + 0.5 * extents[0]
    raise_m = 0.36 + 0.02 - top
    cm = CollisionModel(robot, scene, table_raise_m=raise_m)
    x = np.zeros(12)
    x[1] = np.pi / 2
    q = robot.joint_config(x)
    d = cm.per_link(q, None)
    i4 = cm.links.index("iiwa_link_4")
    r4 = cg.link_capsules()[i4].radius_m
    assert d[i4] == pytest.approx(-(0.02 + r4), abs=1e-4)
    c = cm.closest(q, None)
    assert c.obstacle == OBSTACLE_TABLE and c.distance_m < 0
    # Same configuration, table where it is: link 4 is clear.
    assert CollisionModel(robot, scene).per_link(q, None)[i4] > 0.02


def test_contact_points_lie_on_the_capsule_and_the_obstacle(cm: CollisionModel, robot, scene):
    q, port = _reach_q(robot, scene, 0.0, 190.0)  # the motor pack 8 cm inside the table
    c = cm.closest(q, port)
    assert c.link == "iges_motor_pack" and c.label == "IGES motor pack"
    assert c.obstacle == OBSTACLE_TABLE and c.distance_m < -0.05
    caps = {label: (a, b, r) for label, a, b, r in cm.capsules_world(q, port)}
    a, b, r = caps[c.label]
    seg = cg.Capsule(a, b, r)
    assert seg.distance_to_points(c.robot_point_m)[0] == pytest.approx(r, abs=1e-6)
    # Penetration: the two witness points are |d| apart, the obstacle's on the table top.
    assert np.linalg.norm(c.robot_point_m - c.obstacle_point_m) == pytest.approx(
        -c.distance_m, abs=1e-5
    )
    extents, T = cg.table_box(scene)
    local = np.linalg.solve(T, np.r_[c.obstacle_point_m, 1.0])[:3]
    assert np.max(np.abs(local) - 0.5 * extents) == pytest.approx(0.0, abs=1e-6)
    # A clear port: the pair is |d| apart, on the capsule, nearest to the torso.
    q, port = _reach_q(robot, scene, 0.0, 120.0)
    c = cm.closest(q, port)
    assert c.distance_m > 0 and c.obstacle == OBSTACLE_BODY
    assert np.linalg.norm(c.robot_point_m - c.obstacle_point_m) == pytest.approx(
        c.distance_m, abs=1e-6
    )


# ------------------------------------------------------------------- the shaft
@pytest.fixture(scope="module")
def run_top(scene):
    """A port on top of the torso (well placed), simulated and recorded."""
    sim = Simulator(scene)
    run = sim.run(0.0, 120.0, record=True)
    assert run.feasible, run.reason
    return run


def test_the_inserted_shaft_does_not_collide_with_the_body(cm: CollisionModel, run_top) -> None:
    """Insertion, orientation and cut: with the port given, the shaft's capsule ends
    PORT_EXCLUSION_M before the port and clears the body at every step; without it (the
    whole shaft counted) it would be inside the body — so the exclusion is what clears it."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    start = tr.phases[1][1]
    ishaft = cm.links.index("iges_shaft")
    inside = 0
    for t in range(start + 60, len(tr.q), 7):  # from 0.6 s into the insertion on
        d = cm.per_link(tr.q[t], port)
        assert d[ishaft] > 0.0, t
        _, a, b, _ = cm.capsules_world(tr.q[t], port)[ishaft]
        length = float(np.linalg.norm(b - a))
        gap = float((port - b) @ (b - a)) / length
        # It ends E before the port (to the RCM's 5 mm), or is whole while the port is on
        # the articulated part, less than E beyond the shaft (the first cm of insertion).
        assert gap >= PORT_EXCLUSION_M - 0.006, t
        assert abs(gap - PORT_EXCLUSION_M) < 0.006 or abs(length - 0.25) < 1e-9, t
        inside += cm.per_link(tr.q[t], None)[ishaft] < -0.01
    assert inside > 50


def test_the_inserted_shaft_does_not_collide_with_the_skin(cm_skin: CollisionModel, phantom):
    sim = Simulator(phantom)
    run = sim.run(0.0, 120.0, record=True)
    assert run.feasible, run.reason
    tr = run.trajectory
    port = run.geometry.position_m
    ishaft = cm_skin.links.index("iges_shaft")
    start = tr.phases[1][1]
    inside = 0
    for t in range(start + 60, len(tr.q), 13):
        assert cm_skin.per_link(tr.q[t], port)[ishaft] > 0.0, t
        inside += cm_skin.per_link(tr.q[t], None)[ishaft] < -0.01  # the whole shaft
    assert inside > 25
    assert cm_skin.closest(tr.q[-1], None).obstacle == OBSTACLE_SKIN


def test_skin_depth_is_the_deepest_axis_point_minus_the_radius(cm_skin: CollisionModel, phantom):
    """The shaft pushed 8 cm into the phantom's skin: its signed distance is the smallest
    signed distance along its axis minus its radius, checked against trimesh's exact
    signed distance of the axis points (the grid value is conservative by ≤ 1 mm)."""
    sim = Simulator(phantom)
    run = sim.run(0.0, 120.0, record=True)
    tr = run.trajectory
    q = tr.q[-1]
    ishaft = cm_skin.links.index("iges_shaft")
    d = cm_skin.per_link(q, None)[ishaft]
    _, a, b, r = cm_skin.capsules_world(q, None)[ishaft]
    s = np.linspace(0.0, 1.0, 2001)
    axis = a + s[:, None] * (b - a)
    exact = -trimesh.proximity.signed_distance(phantom.skin.data.to_trimesh(), axis)
    expected = float(exact.min()) - r
    assert expected < -0.03
    assert expected - 0.0015 <= d <= expected + 1e-4  # conservative, within a mm


# ------------------------------------------------------------------ speed bounds
def _capsule_points(cm: CollisionModel, q: np.ndarray, n: int = 200) -> list[np.ndarray]:
    """Material points of each capsule's surface (the whole shaft), in its joint's frame."""
    out = []
    for i, cap in enumerate(cm._caps_local):
        h = 0.5 * cap.length_m
        along_z = cg.Capsule(np.array([0, 0, -h]), np.array([0, 0, h]), cap.radius_m)
        local = cg.capsule_surface_points(along_z, spacing_m=max(cap.radius_m, 0.01))
        M = cm._local[i]  # as built: the whole shaft
        out.append(np.array([M.act(p) for p in local[:: max(1, len(local) // n)]]))
    return out


def test_speed_bounds_hold_for_finite_difference_point_speeds(cm: CollisionModel) -> None:
    """Random configurations and joint velocities (seed 7): the speed of every sampled
    point of every capsule, by central differences, never exceeds link_speed_bounds nor
    the configuration-free bound; the largest ratio is printed (how tight they are)."""
    rng = np.random.default_rng(7)
    print("seed 7")
    model = cm.model
    data = model.createData()
    pts = _capsule_points(cm, np.zeros(12))
    worst_q, worst_any = np.zeros(len(cm.links)), np.zeros(len(cm.links))
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for _ in range(20):
        q = rng.uniform(lo, hi)
        qd = rng.uniform(-1.0, 1.0, 12) * model.velocityLimit
        bound = cm.link_speed_bounds(q, qd)
        bound_any = cm.link_speed_bounds_any_q(qd)
        h = 1e-6
        pin.forwardKinematics(model, data, q + h * qd)
        plus = [data.oMi[j].homogeneous for j in range(model.njoints)]
        pin.forwardKinematics(model, data, q - h * qd)
        minus = [data.oMi[j].homogeneous for j in range(model.njoints)]
        for i in range(len(cm.links)):
            j = cm._joint[i]
            P = pts[i]
            v = (
                P @ (plus[j][:3, :3] - minus[j][:3, :3]).T + (plus[j][:3, 3] - minus[j][:3, 3])
            ) / (2 * h)
            speed = float(np.max(np.linalg.norm(v, axis=1)))
            assert speed <= bound[i] * (1 + 1e-6) + 1e-9, (cm.links[i], speed, bound[i])
            assert speed <= bound_any[i] * (1 + 1e-6) + 1e-9, (cm.links[i], speed, bound_any[i])
            if bound[i] > 0:
                worst_q[i] = max(worst_q[i], speed / bound[i])
                worst_any[i] = max(worst_any[i], speed / bound_any[i])
    assert cm.speed_bound(q, qd) == pytest.approx(float(np.max(bound)))
    print("largest speed / bound per link, at q:", np.round(worst_q, 2))
    print("                             any q:", np.round(worst_any, 2))


def test_the_shaft_bound_covers_its_sliding_end(cm: CollisionModel, run_top) -> None:
    """During the insertion the shaft's capsule end (PORT_EXCLUSION_M before the port)
    slides along the shaft as the tool goes in: its speed, by differences of
    capsules_world between steps, stays below the shaft's bounds."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    ishaft = cm.links.index("iges_shaft")
    a, b = tr.phases[1][1], tr.phases[1][2]
    dt = tr.dt_s
    for t in range(a + 5, b - 1, 5):
        e0 = cm.capsules_world(tr.q[t], port)[ishaft][2]
        e1 = cm.capsules_world(tr.q[t + 1], port)[ishaft][2]
        speed = np.linalg.norm(e1 - e0) / dt
        qd = (tr.q[t + 1] - tr.q[t]) / dt
        assert speed <= cm.link_speed_bounds(tr.q[t], qd)[ishaft] * 1.01 + 1e-6
        assert speed <= cm.link_speed_bounds_any_q(qd)[ishaft] + 1e-9


@pytest.fixture(scope="module")
def dense_top(cm: CollisionModel, run_top) -> np.ndarray:
    """(0, 120)'s clearance per link evaluated at every step (reach replay: no port)."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    n_free = tr.phases[0][2]
    return np.array([cm.per_link(q, None if t < n_free else port) for t, q in enumerate(tr.q)])


def test_capsule_path_is_capsules_world_at_every_step(cm: CollisionModel, run_top) -> None:
    """The compiled forward kinematics of the sweep against pinocchio's, shaft length
    included (reach without the port, then with it)."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    n_free = tr.phases[0][2]
    ends = cm.capsule_path(tr.q, port, n_free)
    for t in range(0, len(tr.q), 17):
        for i, (_, a, b, _) in enumerate(cm.capsules_world(tr.q[t], None if t < n_free else port)):
            assert np.allclose(ends[t, i], [a, b], atol=1e-12), (t, cm.links[i])


def test_the_swept_bound_holds_on_a_real_trajectory(
    cm: CollisionModel, run_top, dense_top: np.ndarray
) -> None:
    """Reach replay and the whole task at (0, 120): the clearance evaluated at every step
    never falls below the sweep's bound (checks every 20 steps, swept in between), and the
    sweep's per-link minima are the dense ones to its tolerance."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    n_free = tr.phases[0][2]
    dense = dense_top
    # A 3 cm margin: the replayed reach and the task keep every link 2 cm clear here, so
    # this margin puts the shaft (2.0 cm at its closest) below it and the others above:
    # both of the sweep's branches are exercised.
    margin = 0.03
    sw = cm.sweep(tr.q, port, n_free, every=20, refine_below_m=margin)
    assert np.all(dense.min(axis=1) >= sw.lower_bound_m - 2 * DISTANCE_TOL_M)
    tol = 0.005 + 0.1 * np.maximum(dense.min(axis=0) - margin, 0)
    assert np.all(sw.min_m >= dense.min(axis=0) - 2 * DISTANCE_TOL_M)
    assert np.all(sw.min_m <= dense.min(axis=0) + tol)
    assert sw.n_evaluated < 0.5 * len(tr.q)
    # A link closer than the margin somewhere is found so (its steps below the margin need
    # not all be evaluated: its minimum is what is reported).
    assert np.array_equal(sw.min_m < margin, dense.min(axis=0) < margin)
    assert np.any(dense.min(axis=0) < margin) and np.any(dense.min(axis=0) > margin)


def test_each_steps_distance_changes_by_at_most_its_ends_displacement(
    cm: CollisionModel, run_top, dense_top: np.ndarray
) -> None:
    """The bound alone, without refinement, from every step to the next 20 (across the
    port's coming in too): |d(t+m) − d(t)| ≤ Σ of the capsule ends' larger displacement,
    and the configuration-free speed bound × dt is never below that displacement."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    n_free = tr.phases[0][2]
    ends = cm.capsule_path(tr.q, port, n_free)
    step = np.linalg.norm(np.diff(ends, axis=0), axis=3).max(axis=2)
    C = np.vstack([np.zeros((1, len(cm.links))), np.cumsum(step, axis=0)])
    for t0 in range(0, len(tr.q) - 20, 3):
        drop = C[t0 + 1 : t0 + 21] - C[t0]
        change = np.abs(dense_top[t0 + 1 : t0 + 21] - dense_top[t0])
        assert np.all(change <= drop + 2 * DISTANCE_TOL_M), t0
    V = cm.link_speed_bounds_any_q(np.diff(tr.q, axis=0) / tr.dt_s) * tr.dt_s
    moving = np.arange(len(tr.q) - 1) != n_free - 1  # the shaft's end jumps there
    shaft = cm.links.index("iges_shaft")
    ok = step <= V * (1 + 1e-9) + 1e-12
    ok[~moving, shaft] = True
    assert np.all(ok)


def test_the_broad_phase_leaves_every_distance_as_all_pairs_give_it(
    cm: CollisionModel, robot, scene, run_top
) -> None:
    """per_link (only the obstacles that can be nearest computed) against every pair
    computed, on a fresh GeometryData, at 40 random configurations (seed 11) and along
    (0, 120)'s trajectory."""
    rng = np.random.default_rng(11)
    print("seed 11")
    model = cm.model
    qs = [rng.uniform(model.lowerPositionLimit, model.upperPositionLimit) for _ in range(40)]
    tr = run_top.trajectory
    n_free = tr.phases[0][2]
    port = run_top.geometry.position_m
    cases = [(q, None) for q in qs] + [
        (tr.q[t], None if t < n_free else port) for t in range(0, len(tr.q), 23)
    ]
    gd = pin.GeometryData(cm.geom_model)
    data = model.createData()
    for q, p in cases:
        d = cm.per_link(q, p)  # also sets the shaft's length for p
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, cm.geom_model, gd)
        for i in range(len(cm.links)):
            if d[i] < 0 and cm.scene.skin is not None:
                continue  # the skin's depth comes from its grid
            full = min(
                pin.computeDistance(cm.geom_model, gd, ob.pairs[i]).min_distance
                for ob in cm.obstacles
            )
            assert d[i] == pytest.approx(full, abs=1e-5), (cm.links[i], d[i], full)


@pytest.mark.parametrize("which", ["cm", "cm_skin"])
def test_nearest_bound_first_gives_the_distance_and_pair_of_every_pair_computed(
    which: str, request, run_top
) -> None:
    """A moving capsule's obstacles are computed nearest lower bound first, stopping when
    no bound left is below the closest found (_eval_moving): the distance and pair equal,
    to the bit, every one of its pairs computed with the same requests (the first pair of
    the smallest distance, as pin.computeDistances picks it), at 60 random configurations
    (seed 12) and along (0, 120)'s trajectory with its port."""
    cm: CollisionModel = request.getfixturevalue(which)
    rng = np.random.default_rng(12)
    print("seed 12")
    model = cm.model
    tr = run_top.trajectory
    n_free = tr.phases[0][2]
    port = run_top.geometry.position_m
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    cases = [(rng.uniform(lo, hi), None) for _ in range(60)]
    cases += [(tr.q[t], None if t < n_free else port) for t in range(0, len(tr.q), 31)]
    computed = 0
    for q, p in cases:
        d, k = cm._evaluate(q, p)
        for i in cm._dynamic:
            gd = cm._gdata[i]
            pairs = [ob.pairs[i] for ob in cm.obstacles]
            full = [pin.computeDistance(cm.geom_model, gd, pair).min_distance for pair in pairs]
            j = int(np.argmin(full))  # the first of the smallest
            if k[i] < 0 or (full[j] < 0 and pairs[j] in cm._skin_pairs):
                continue  # a capsule inside the skin: its depth is the grid's
            computed += 1
            assert (d[i], k[i]) == (full[j], pairs[j]), (cm.links[i], d[i], full[j])
    assert computed > 0.8 * len(cases) * len(cm._dynamic)


def test_segment_distance_kernel_matches_dense_sampling() -> None:
    """The compiled segment–segment distance (broad phase) against the two segments
    sampled 2001 × 2001 (seed 5), parallel and degenerate segments included."""
    from portopt_core.clearance.collision import _segment_segment

    rng = np.random.default_rng(5)
    print("seed 5")
    t = np.linspace(0.0, 1.0, 2001)
    for k in range(60):
        p1, q1, p2, q2 = rng.normal(size=(4, 3))
        if k % 5 == 1:
            q1 = p1.copy()  # a point
        if k % 5 == 2:
            q2 = p2 + 0.7 * (q1 - p1)  # parallel
        A = p1 + t[:, None] * (q1 - p1)
        ref = cg.Capsule(p2, q2, 0.0).distance_to_points(A).min()  # exact on the second
        d = _segment_segment(p1, q1, p2, q2)
        assert ref - 1e-3 * np.linalg.norm(q1 - p1) - 1e-12 <= d <= ref + 1e-12


def test_repeated_evaluations_agree_within_the_distance_tolerance(cm, robot, scene) -> None:
    """coal keeps state between calls: the same configuration, evaluated again after
    others (with penetrations), gives the same distances to DISTANCE_TOL_M."""
    configs = list(_configs(robot, scene).values())
    first = [cm.per_link(q, p) for q, p in configs]
    again = [cm.per_link(q, p) for q, p in reversed(configs)][::-1]
    assert np.max(np.abs(np.array(first) - np.array(again))) <= DISTANCE_TOL_M


def test_a_table_raise_must_be_finite(robot, scene) -> None:
    with pytest.raises(ValueError, match="table_raise_m must be finite"):
        CollisionModel(robot, scene, table_raise_m=float("nan"))


def test_a_distance_depends_on_the_configuration_only(cm: CollisionModel, run_top) -> None:
    """The same configuration after another history of evaluations gives the same
    distances bit for bit (coal's warm start from previous results is off)."""
    tr = run_top.trajectory
    port = run_top.geometry.position_m
    n_free = tr.phases[0][2]
    q = tr.q[n_free // 2]
    first = cm.per_link(q, None)
    for t in range(0, len(tr.q), 7):
        cm.per_link(tr.q[t], None if t < n_free else port)
    assert np.array_equal(cm.per_link(q, None), first)
