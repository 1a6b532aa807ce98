"""The tool never crosses an organ unsaid (issue 18 §1): the organ check of every run.

Independent references: a sphere's distance in closed form, trimesh's exact signed
distance to a mesh, and the tool's centre line replayed with pinocchio's forward
kinematics at every step of a recorded run."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from portopt_core.case.io import default_scene
from portopt_core.case.scene import Organ, Safety, scene_from_dict
from portopt_core.case.sdf import build_sdf_grid, pack_grids
from portopt_core.errors import SceneError
from portopt_core.robot.model import Robot
from portopt_core.search.summary import summarise
from portopt_core.sim.organ_check import STEP_M, TOOL_RADIUS_M, organ_minima
from portopt_core.sim.organ_fields import KIND_MESH, KIND_SPHERE
from portopt_core.sim.simulate import ControllerConfig, Simulator

#: Default-case ports: the tool tip dips into kidney_right's sphere during the cut (the
#: check found it), and the paper's optimum, which crosses nothing.
CROSSING = (-0.1, 130.0)
CLEAR = (0.1, 100.0)


def _line(a, b, n_steps: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight 'tool' from a (the port point) to b, as the check's arrays: the centre
    line's 6 vertices evenly spaced, the port point on segment 0."""
    verts = np.linspace(np.asarray(a, float), np.asarray(b, float), 6)
    tool = np.repeat(verts[None], n_steps, axis=0)
    return tool, tool[:, 0].copy(), np.zeros(n_steps, dtype=np.int64)


def _minima(tool, rcm, seg, kind, centre, radius, grids=(None,), boxes=None):
    meta, data = pack_grids(list(grids))
    k = len(kind)
    out = np.empty((k, 6))
    organ_minima(
        tool, rcm, seg, np.ones(k, dtype=np.bool_), np.asarray(kind, np.int64),
        np.asarray(centre, float).reshape(k, 3), np.asarray(radius, float), meta, data,
        np.zeros((k, 6)) if boxes is None else boxes, out,
    )  # fmt: skip
    return out


def test_a_line_through_a_sphere_is_as_deep_as_its_radius_at_the_centre():
    tool, rcm, seg = _line([-0.1, 0.0, 0.001], [0.1, 0.0, 0.001])
    out = _minima(tool, rcm, seg, [KIND_SPHERE], [[0.0, 0.0, 0.0]], [0.05])
    assert out[0, 0] == pytest.approx(0.001 - 0.05, abs=1e-12)
    np.testing.assert_allclose(out[0, 3:6], [0.0, 0.0, 0.001], atol=1e-12)
    # A line that passes 3 cm outside it: +3 cm, exactly.
    tool, rcm, seg = _line([-0.1, 0.08, 0.0], [0.1, 0.08, 0.0])
    out = _minima(tool, rcm, seg, [KIND_SPHERE], [[0.0, 0.0, 0.0]], [0.05])
    assert out[0, 0] == pytest.approx(0.03, abs=1e-12)


def test_only_the_part_inside_the_body_counts():
    # The port point on segment 2: the sphere round vertex 1 (outside the body) is not met.
    verts = np.linspace([0.0, 0.0, 0.0], [0.25, 0.0, 0.0], 6)[None]
    rcm = np.array([[0.125, 0.0, 0.0]])  # on segment 2 (0.10 … 0.15)
    out = _minima(verts, rcm, np.array([2]), [KIND_SPHERE], [verts[0, 1]], [0.02])
    assert out[0, 0] == pytest.approx(0.125 - 0.05 - 0.02, abs=1e-12)
    assert int(out[0, 2]) == 2


@pytest.fixture(scope="module")
def ball():
    """A 4 cm icosphere at (0.5, 0, 0.1), its grid, and trimesh's exact distance."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    m.apply_translation([0.5, 0.0, 0.1])
    grid = build_sdf_grid(m.vertices, m.faces, margin_m=0.06, cache=False)
    box = np.concatenate(m.bounds)[None]
    return m, grid, box


def _exact_min(mesh, a, b) -> float:
    """Smallest signed distance (negative inside) of segment a-b to the mesh, by trimesh
    at 0.1 mm."""
    n = int(np.ceil(np.linalg.norm(b - a) / 1e-4)) + 1
    P = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    return float(np.min(-trimesh.proximity.signed_distance(mesh, P)))


def test_the_march_finds_a_mesh_organs_minimum_to_its_stated_accuracy(ball):
    mesh, grid, box = ball
    rng = np.random.default_rng(7)
    centre = np.array([0.5, 0.0, 0.1])
    worst = 0.0
    for _ in range(40):
        # Random 15 cm segments passing 0–5 cm from the surface, some through it.
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        off = rng.normal(size=3)
        off -= (off @ d) * d
        off *= rng.uniform(0.0, 0.09) / np.linalg.norm(off)
        a = centre + off - 0.075 * d
        b = centre + off + 0.075 * d
        tool, rcm, seg = _line(a, b)
        got = _minima(tool, rcm, seg, [KIND_MESH], [[0, 0, 0]], [0.05], [grid], box)[0, 0]
        exact = _exact_min(mesh, a, b)
        # The march never reports more than the true minimum plus its step bound
        # (STEP_M below 5 mm, 10 % above), give or take the grid's interpolation error:
        # ≤ 0.04 mm here, except within 3 mm of the ball's centre (its medial point, where
        # the distance has a kink), ≤ 0.11 mm (measured, h = 2.8 mm).
        grid_err = 1.5e-4
        bound = max(STEP_M, 0.1 * max(exact, 0.0)) + grid_err
        assert exact - grid_err <= got <= exact + bound, (a, b, got, exact)
        worst = max(worst, got - exact)


def test_a_shallow_graze_is_not_stepped_over(ball):
    mesh, grid, box = ball
    # 1 mm deep into the ball over a 15 cm line: the march must not jump across it.
    a = np.array([0.425, 0.0, 0.1 + 0.039])
    b = np.array([0.575, 0.0, 0.1 + 0.039])
    tool, rcm, seg = _line(a, b)
    got = _minima(tool, rcm, seg, [KIND_MESH], [[0, 0, 0]], [0.05], [grid], box)[0, 0]
    assert got < 0.0
    assert got == pytest.approx(_exact_min(mesh, a, b), abs=STEP_M + 1e-4)


@pytest.fixture(scope="module")
def sim():
    return Simulator(default_scene())


def test_a_port_whose_tool_enters_a_kidney_is_infeasible_and_says_so(sim):
    run = sim.run(*CROSSING, record=True)
    assert not run.feasible
    assert "kidney_right" in run.reason and "deep" in run.reason and "step" in run.reason
    oc = run.organs
    assert oc is not None and oc.violated
    assert oc.min_m < -sim.scene.safety.organ_tolerance_m
    # Independent: the tool's centre line from pinocchio's forward kinematics at every
    # tracked step of the recorded run, and the sphere's closed form.
    robot = Robot(base_transform=sim.scene.robot.base_transform())
    kidney = next(o for o in sim.scene.organs if o.name == "kidney_right")
    traj = run.trajectory
    start = next(a for n, a, _b in traj.phases if n == "insert")
    port = run.geometry.position_m
    best = np.inf
    for i in range(start, len(traj.x) - 1):
        robot.update(traj.x[i])
        verts, _ = robot.tool_polyline()
        # The inside part: from the centre-line point nearest the port to the tip.
        seg_d = []
        for s in range(5):
            a, b = verts[s], verts[s + 1]
            u = np.clip((port - a) @ (b - a) / ((b - a) @ (b - a)), 0, 1)
            seg_d.append((np.linalg.norm(a + u * (b - a) - port), s, a + u * (b - a)))
        _, s0, p0 = min(seg_d, key=lambda t: t[0])
        line = np.vstack([p0, verts[s0 + 1 :]])
        for a, b in zip(line[:-1], line[1:], strict=True):
            u = np.clip((kidney.center_m - a) @ (b - a) / max((b - a) @ (b - a), 1e-18), 0, 1)
            best = min(best, np.linalg.norm(a + u * (b - a) - kidney.center_m))
    kid = next(o for o in oc.organs if o.name == "kidney_right")
    assert kid.clearance_m == pytest.approx(best - kidney.radius_m - TOOL_RADIUS_M, abs=1e-9)
    assert kid.through_m > 0.0
    s = summarise(run)
    assert s["errors"]["organ"] == "kidney_right"
    assert s["metrics"]["organ_clearance_m"] == pytest.approx(kid.clearance_m)
    assert s["organs"]["organs"][0]["name"] == "kidney_right"


def test_a_port_that_crosses_nothing_keeps_its_results_bit_for_bit(sim):
    on = sim.run(*CLEAR)
    off = Simulator(sim.scene, ControllerConfig(organ_check=False)).run(*CLEAR)
    assert on.feasible and off.feasible
    assert on.organs is not None and off.organs is None
    assert on.organs.min_m > 0.0
    assert on.metrics.as_tuple() == off.metrics.as_tuple()
    assert (on.rcm_max_m, on.tip_max_m) == (off.rcm_max_m, off.tip_max_m)


def test_the_reference_path_records_the_same_tool(sim):
    ref = Simulator(sim.scene, ControllerConfig(implementation="reference"))
    a, b = sim.run(*CROSSING), ref.run(*CROSSING)
    assert [o.name for o in a.organs.organs] == [o.name for o in b.organs.organs]
    for x, y in zip(a.organs.organs, b.organs.organs, strict=True):
        assert x.clearance_m == pytest.approx(y.clearance_m, abs=1e-7)
        assert abs(x.step - y.step) <= 1


def _with_kidney(scene, **changes):
    organs = tuple(
        dataclasses.replace(o, **changes) if o.name == "kidney_right" else o for o in scene.organs
    )
    return dataclasses.replace(scene, organs=organs)


def test_a_displaceable_organ_crossed_is_a_warning_not_infeasible(sim):
    scene = _with_kidney(sim.scene, displaceable=True)
    run = Simulator(scene).run(*CROSSING)
    assert run.feasible, run.reason
    assert len(run.warnings) == 1
    assert "kidney_right (displaceable)" in run.warnings[0]
    assert summarise(run)["warnings"] == run.warnings


def test_the_tolerance_is_the_scenes(sim):
    depth = -sim.run(*CROSSING).organs.min_m
    loose = dataclasses.replace(sim.scene, safety=Safety(organ_tolerance_m=min(0.05, depth + 1e-3)))
    assert Simulator(loose).run(*CROSSING).feasible
    strict = dataclasses.replace(sim.scene, safety=Safety(organ_tolerance_m=depth - 1e-3))
    assert not Simulator(strict).run(*CROSSING).feasible


def test_the_tumours_host_is_not_checked(sim):
    scene = _with_kidney(sim.scene, hosts_tumor=True)
    run = Simulator(scene).run(*CROSSING)
    assert "kidney_right" not in [o.name for o in run.organs.organs]


def test_scene_fields_validate_and_round_trip():
    doc = default_scene().to_dict()
    assert "organ_tolerance_m" not in str(doc)  # the default is not written: same hash
    assert default_scene().hash() == "164ed628fdaf9510"
    doc["organs"][0]["displaceable"] = True
    with pytest.raises(SceneError, match="portopt.scene/2 field"):
        scene_from_dict(doc)
    doc["schema"] = "portopt.scene/2"
    scene = scene_from_dict(doc)
    assert scene.organs[0].displaceable and not scene.organs[1].displaceable
    assert scene_from_dict(scene.to_dict()) == scene
    doc["organs"][0]["displaceable"] = "yes"
    with pytest.raises(SceneError, match=r"organs\[0\]\.displaceable"):
        scene_from_dict(doc)
    with pytest.raises(SceneError, match="displaceable must be true or false"):
        Organ("k", [0, 0, 0], 0.05, "organs[0]", False, 1)
    for bad, words in ((-0.001, ">= 0"), (0.2, "<= 0.05")):
        with pytest.raises(SceneError, match=f"safety.organ_tolerance_m must be {words}"):
            Safety(organ_tolerance_m=bad)


# ------------------------------------------------------------ the page's and report's words
def _organ_port(feasible: bool, clearance: float, displaceable: bool = False) -> dict:
    return {
        "z_m": -0.1, "alpha_deg": 130.0, "feasible": feasible,
        "reason": "" if feasible else "tool tip passes 4.2 cm through the kidney_right (…)",
        "metrics": {"F": -5.0, "organ_clearance_m": clearance},
        "errors": {"rcm_max_m": 1e-4, "tip_max_m": 1e-3, "organ": "kidney_right"},
        "position_m": [0.4, -0.1, 0.1], "direction": [0.6, 0.2, -0.7],
        "organs": {
            "min_m": clearance, "organ": "kidney_right", "tolerance_m": 0.002,
            "organs": [{"name": "kidney_right", "displaceable": displaceable,
                        "clearance_m": clearance, "step": 700, "phase": "cut",
                        "part": "tool tip", "point_m": [0.5, 0, 0.1], "through_m": 0.04}],
        },
    }  # fmt: skip


def test_organ_crossing_ports_have_their_own_colour_map_value_and_panel_row():
    import re

    from portopt_app.port_panel import port_html

    from portopt_core.clearance.summary import organ_infeasible
    from portopt_core.outputs.colours import (
        BY_KEY,
        COLLISION_RGB,
        NO_VALUE_RGB,
        ORGAN_RGB,
        colormap,
        port_colours,
    )
    from portopt_core.outputs.figures import grid_map
    from portopt_core.search import key

    crossing, clear = _organ_port(False, -0.022), _organ_port(True, 0.015)
    warned = _organ_port(True, -0.01, displaceable=True)
    assert organ_infeasible(crossing) and not organ_infeasible(clear)
    assert not organ_infeasible(_organ_port(False, -0.001))  # within the tolerance
    cols, _ = port_colours([crossing, clear], BY_KEY["F"])
    assert tuple(cols[0]) == ORGAN_RGB
    viridis = colormap(np.linspace(0.0, 1.0, 201)).astype(float)
    assert np.min(np.linalg.norm(viridis - np.array(ORGAN_RGB, float), axis=1)) > 80
    for other in (COLLISION_RGB, NO_VALUE_RGB):
        assert np.linalg.norm(np.subtract(other, ORGAN_RGB)) > 80
    fig = grid_map([-0.1], [130.0], {key(-0.1, 130.0): crossing}, BY_KEY["F"], None, None,
                   None, None)  # fmt: skip
    assert np.array(fig.data[-1].z, dtype=float)[0, 0] == 3.0
    args = dict(rank=(None, 4), is_best=False, is_best_plain=False, resilience=False)
    text = re.sub(r"<[^>]+>", "", port_html(key(-0.1, 130.0), crossing, source="search", **args))
    assert "Organ clearance: −2.2 cm (tool tip inside the kidney_right)" in text
    warned["warnings"] = ["tool tip passes 1.0 cm through the kidney_right (displaceable) …"]
    text = re.sub(r"<[^>]+>", "", port_html(key(-0.1, 130.0), warned, source="search", **args))
    assert "⚠ tool tip passes 1.0 cm through the kidney_right (displaceable)" in text
