"""The robot's base chosen with the port (issue 21): ``robot.base_grid``.

The grid's frames (a base moved and turned puts a known point at a known place), the
reach bound's soundness (no configuration of the arm is ever called out of reach) and
tightness, and real searches over (base, port) pairs on small regions of the default
case: a one-point grid is today's search, locations proven out of reach from a base are
skipped with every answer the exhaustive search's, and the best pair is the best over
the bases.
"""

from __future__ import annotations

import json

import numpy as np
import pinocchio as pin
import pytest

from portopt_core.case.io import default_scene
from portopt_core.case.scene import BaseGrid, SceneError, scene_from_dict
from portopt_core.cli import main
from portopt_core.robot.model import N_ARM, Robot
from portopt_core.search import run_search
from portopt_core.search.bases import PROOF_PREFIX, base_scene
from portopt_core.search.compare import shortcut_differences
from portopt_core.search.ranking import rank_key_resilient
from portopt_core.sim.reach import ReachBound, solve_reach
from portopt_core.sim.simulate import ControllerConfig
from portopt_core.sim.task_plan import port_geometry

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

#: Three ports of the default case: 100° is its optimum, and 90°'s neighbours include
#: (15 cm, 85°), which the default base cannot reach (its IK misses by 42 mm): the
#: proof's first witness.
SMALL = {"z_min_m": 0.1, "z_max_m": 0.1, "alpha_min_deg": 90.0, "alpha_max_deg": 100.0}


def with_grid(scene, **axes):
    return scene.with_base_grid(**axes)


# --------------------------------------------------------------------- the grid
def test_a_base_offset_moves_and_turns_the_robot_about_the_world_vertical():
    """Offset (dx 0.1, dy −0.2 m, dyaw 90°) from a base at (0, 0, 0) turned 30°: the
    base's origin lands at (0.1, −0.2, 0) and a point 1 m along the base's own x at yaw
    120° in the world, so it is at (0.1 + cos 120°, −0.2 + sin 120°, 0)."""
    doc = default_scene().to_dict()
    doc["robot"]["base_rpy_deg"] = [0.0, 0.0, 30.0]
    scene = scene_from_dict(doc)
    moved = scene.robot.at_offset(0.1, -0.2, 90.0)
    T = moved.base_transform()
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.0], atol=1e-15)
    p = T @ np.array([1.0, 0.0, 0.0, 1.0])
    c, s = np.cos(np.radians(120.0)), np.sin(np.radians(120.0))
    np.testing.assert_allclose(p[:3], [0.1 + c, -0.2 + s, 0.0], atol=1e-12)
    # The robot model built there has joint 1 at that pose (the simulator's frame).
    robot = Robot(base_transform=T)
    j1 = robot.model.jointPlacements[1]
    np.testing.assert_allclose(j1.translation[:2], [0.1, -0.2], atol=1e-12)
    # Offset 0 is the base itself, bit for bit.
    same = scene.robot.at_offset(0.0, 0.0, 0.0)
    assert same == scene.robot.at_offset(0.0, 0.0, 0.0) and same.base_grid is None
    assert np.array_equal(same.base_transform(), scene.robot.base_transform())


def test_the_grid_is_inclusive_ordered_and_round_trips_through_the_document():
    scene = with_grid(default_scene(), dx_m=[-0.1, 0.1, 0.1], dyaw_deg=[0, 15, 15])
    g = scene.robot.base_grid
    assert g == BaseGrid((-0.1, 0.1, 0.1), (0.0, 0.0, 0.0), (0.0, 15.0, 15.0))
    assert g.offsets() == [(dx, 0.0, w) for dx in (-0.1, 0.0, 0.1) for w in (0.0, 15.0)]
    doc = scene.to_dict()
    assert doc["schema"] == "portopt.scene/2"
    assert doc["robot"]["base_grid"] == {
        "dx_m": [-0.1, 0.1, 0.1], "dy_m": [0.0, 0.0, 0.0], "dyaw_deg": [0.0, 15.0, 15.0]
    }  # fmt: skip
    assert scene_from_dict(json.loads(json.dumps(doc))) == scene
    # A scene without a grid keeps its document and hash (no key written).
    assert "base_grid" not in default_scene().to_dict()["robot"]
    assert base_scene(scene, (0.0, 0.0, 0.0)).hash() == default_scene().hash()


@pytest.mark.parametrize(
    ("grid", "expected"),
    [
        ({"dx_m": [0.1, -0.1, 0.1]}, "robot.base_grid.dx_m: min (0.1) must be <= max (-0.1)"),
        ({"dy_m": [-0.1, 0.1, 0]}, "robot.base_grid.dy_m: step must be > 0 (or 0 with min"),
        ({"dx_m": [-2, 0, 1]}, "robot.base_grid.dx_m: offsets must be within -1..1 m"),
        ({"dyaw_deg": [0, 10, 20]}, "robot.base_grid.dyaw_deg: step (20) must not be larger"),
        ({"dx_m": [-1, 1, 0.01]}, "robot.base_grid: 201 bases is too many (limit 125)"),
        ({"dq": [0, 0, 0]}, "unknown key 'dq' in robot.base_grid"),
        ({"dx_m": [0.55, 0.55, 0], "dy_m": [0, 0, 0]}, "robot.base_grid: the base at offset"),
    ],
)
def test_a_bad_base_grid_is_refused_naming_the_field(grid, expected):
    doc = default_scene().to_dict()
    doc["schema"] = "portopt.scene/2"
    doc["robot"]["base_grid"] = grid
    if expected.endswith("base at offset"):
        doc["robot"]["base_xyz_m"] = [0.0, 0.0, 0.1]  # dx 0.55: on the torso's axis
    with pytest.raises(SceneError) as err:
        scene_from_dict(doc)
    assert expected in str(err.value)


def test_a_base_grid_in_a_version_1_document_says_which_version_it_needs():
    doc = default_scene().to_dict()
    doc["robot"]["base_grid"] = {"dx_m": [0, 0, 0]}
    with pytest.raises(SceneError, match="robot.base_grid is a portopt.scene/2 field"):
        scene_from_dict(doc)


# ---------------------------------------------------------------- the reach bound
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.2, -0.3, 75.0)])
def test_the_reach_bound_never_calls_a_reachable_pose_out_of_reach(offset):
    """At 3000 random arm configurations (IGES straight) the tool's own tip and axis have
    gap ≤ 0: the proof is never wrong. At q = 0 (the arm stretched upright) the gap is
    exactly minus the tolerances: the bound is tight."""
    placed = default_scene().robot.at_offset(*offset)
    robot = Robot(base_transform=placed.base_transform())
    bound = ReachBound.of(robot, 0.001, 1.0)
    rng = np.random.default_rng(7)
    worst = -np.inf
    for _ in range(3000):
        x = np.zeros(robot.model.nq)
        x[:N_ARM] = rng.uniform(robot.lower[:N_ARM], robot.upper[:N_ARM])
        robot.update(x)
        tip = robot.tip_pose()
        worst = max(worst, bound.gap_m(tip.translation, tip.rotation[:, 2]))
    assert worst <= 0.0, worst
    robot.update(np.zeros(robot.model.nq))
    tip = robot.tip_pose()
    slack = bound.tol_m + abs(bound.axial_m) * bound.tol_rad
    assert bound.gap_m(tip.translation, tip.rotation[:, 2]) == pytest.approx(-slack, abs=1e-9)
    # The shoulder is where the model has joint 2, whatever joint 1 does.
    x = np.zeros(robot.model.nq)
    x[0] = 1.0
    robot.update(x)
    np.testing.assert_allclose(robot.data.oMi[2].translation, bound.shoulder_m, atol=1e-12)


def test_a_port_proven_out_of_reach_is_one_the_reach_ik_misses():
    """From a base 30 cm further from the patient, the ports the bound rules out are the
    ones the IK of every ready posture fails to reach (and at least one is ruled out)."""
    scene = default_scene()
    placed = scene.robot.at_offset(-0.3, 0.0, 0.0)
    robot = Robot(base_transform=placed.base_transform())
    cfg = ControllerConfig()
    bound = ReachBound.of(robot, cfg.reach_tol_m, cfg.reach_axis_tol_deg)
    proven = 0
    for z, a in scene.region.ports()[::7]:
        g = port_geometry(scene, z, a)
        if bound.gap_m(g.position_m, g.direction) > 0:
            proven += 1
            r = solve_reach(robot, g.position_m, g.direction)
            assert r.position_error_m > cfg.reach_tol_m, (z, a)
    assert proven >= 3


# -------------------------------------------------------------------- searches
@pytest.fixture(scope="module")
def small():
    return default_scene().with_region(**SMALL)


def _without_base(p: dict) -> dict:
    return {k: v for k, v in p.items() if k not in ("base", "rank_at_base")}


def test_a_grid_of_one_base_is_todays_search(small):
    today = run_search(small, workers=2).to_dict()
    one = run_search(with_grid(small, dx_m=[0, 0, 0]), workers=2).to_dict()
    assert one["stats"]["bases"] == 1 and one["stats"]["proved"] >= 1
    # Every answer equal; a neighbour proven out of reach is out of reach today too.
    stripped = dict(one, ports=[_without_base(p) for p in one["ports"]])
    del stripped["bases"]
    for k in ("best", "best_plain"):
        stripped[k] = _without_base(one[k]) if one[k] else None
    stripped["scene"], stripped["scene_hash"] = today["scene"], today["scene_hash"]
    assert shortcut_differences(stripped, today) == []
    assert one["best"]["base"]["offset"] == {"dx_m": 0.0, "dy_m": 0.0, "dyaw_deg": 0.0}
    assert one["best"]["base"]["xyz_m"] == [0.0, 0.0, 0.0]
    proved = [
        n for p in one["ports"] for n in p["resilience"]["neighbours"]
        if n["reason"].startswith(PROOF_PREFIX)
    ]  # fmt: skip
    assert proved and all(not n["feasible"] for n in proved)
    assert one["stats"]["simulations"] + one["stats"]["proved"] == today["stats"]["simulations"]


@pytest.fixture(scope="module")
def two_bases(small):
    scene = with_grid(small, dx_m=[-0.3, 0.0, 0.3])
    fast = run_search(scene, workers=2).to_dict()
    full = run_search(scene, workers=2, exhaustive=True).to_dict()
    return fast, full


def test_ports_proven_out_of_reach_are_skipped_with_the_exhaustive_answers(two_bases):
    fast, full = two_bases
    assert shortcut_differences(fast, full) == []
    assert fast["stats"]["proved"] > 0 and full["stats"]["proved"] == 0
    assert fast["stats"]["simulations"] < full["stats"]["simulations"]
    # Every (base, port) pair is there, each naming its base; ranks run over all pairs.
    assert [p["base"]["offset"]["dx_m"] for p in fast["ports"]] == [-0.3] * 3 + [0.0] * 3
    assert sorted(p["rank"] for p in fast["ports"]) == [1, 2, 3, 4, 5, 6]
    far = [p for p in fast["ports"] if p["base"]["offset"]["dx_m"] == -0.3]
    assert [p["base"]["xyz_m"] for p in far] == [[-0.3, 0.0, 0.0]] * 3


def test_the_best_pair_is_the_best_over_the_bases(two_bases, small):
    fast, _full = two_bases
    bases = fast["bases"]
    assert [b["offset"]["dx_m"] for b in bases] == [-0.3, 0.0]
    with_f = [b for b in bases if b["best"] is not None]
    assert with_f, "some base has a resilient port"
    top = min(with_f, key=lambda b: b["best"]["F_star"])
    best = fast["best"]
    assert best["resilience"]["F_star"] == top["best"]["F_star"]
    assert best["base"]["offset"] == top["offset"]
    assert (best["z_m"], best["alpha_deg"]) == (top["best"]["z_m"], top["best"]["alpha_deg"])
    # At least as good as the default base alone (which the grid holds).
    alone = run_search(small, workers=2).to_dict()
    assert rank_key_resilient(best) <= rank_key_resilient(alone["best"])
    # The ranked first pair is best.
    first = min(fast["ports"], key=lambda p: p["rank"])
    assert (first["z_m"], first["alpha_deg"], first["base"]) == (
        best["z_m"], best["alpha_deg"], best["base"]
    )  # fmt: skip


@pytest.fixture(scope="module")
def cli_search(tmp_path_factory):
    """``portopt search`` over two bases (in this process), its file and its stderr."""
    import contextlib
    import io

    out = tmp_path_factory.mktemp("cli") / "s.json"
    argv = ["search", "--z-min", "0.1", "--z-max", "0.1", "--alpha-min", "90", "--alpha-max",
            "100", "--base-dy", "0", "0.1", "0.1", "--quiet", "--out", str(out)]  # fmt: skip
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(argv) == 0
    return out, err.getvalue()


def test_the_cli_searches_bases_and_says_where_the_robot_goes(cli_search, tmp_path, capsys):
    out, err = cli_search
    doc = json.loads(out.read_text())
    assert doc["scene"]["robot"]["base_grid"]["dy_m"] == [0.0, 0.1, 0.1]
    assert len(doc["ports"]) == 6 and len(doc["bases"]) == 2
    b = doc["best"]["base"]["offset"]
    assert f"dy {b['dy_m'] * 100:+.1f} cm" in err and "from the base moved" in err
    assert "over 2 robot bases" in err
    # Bad input: one line, exit 2, nothing written.
    bad = tmp_path / "bad.json"
    assert main(["search", "--base-dyaw", "10", "0", "5", "--out", str(bad)]) == 2
    assert not bad.exists()
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [
        "error: --base-dyaw (robot.base_grid.dyaw_deg): min (10) must be <= max (0)"
    ]


def test_the_moved_base_is_the_robot_the_simulator_uses(small):
    """A pair's base is the simulator's robot: joint 1 of the worker's model stands at the
    base block's xyz (not only a label)."""
    scene = with_grid(small, dy_m=[0.2, 0.2, 0])
    sub = base_scene(scene, (0.0, 0.2, 0.0))
    from portopt_core.sim.simulate import Simulator

    sim = Simulator(sub)
    np.testing.assert_allclose(
        pin.SE3(sim.robot.model.jointPlacements[1]).translation[:2], [0.0, 0.2], atol=1e-12
    )


def test_export_slicer_and_report_carry_the_pairs_base(cli_search, tmp_path):
    """The exported port, the Slicer file and the report name the best pair's base and
    where to dock it; the Slicer point sits at the base's origin (no image frame: LPS mm
    is the world's with x and y negated); the report simulates from that base."""
    from portopt_core.case.scene import scene_from_dict
    from portopt_core.outputs.docking import docking, docking_words

    run, _err = cli_search
    doc = json.loads(run.read_text())
    best = doc["best"] or doc["best_plain"]
    xyz, rpy = best["base"]["xyz_m"], best["base"]["rpy_deg"]
    scene = scene_from_dict(doc["scene"])
    port = tmp_path / "port.json"
    assert main(["export", "--run", str(run), "--out", str(port)]) == 0
    pd = json.loads(port.read_text())
    assert pd["robot"]["base_pose"] == {"xyz_m": xyz, "rpy_deg": rpy}
    assert pd["robot"]["base_offset"] == best["base"]["offset"]
    d = pd["robot"]["docking"]
    assert d == docking(scene, xyz, rpy)
    # A base 10 cm further towards the foot end (world −y) is 10 cm further from the head.
    far = docking(scene, [xyz[0], xyz[1] - 0.1, xyz[2]], rpy)
    assert far["from_head_end_m"] - d["from_head_end_m"] == pytest.approx(0.1, abs=1e-12)
    mrk = tmp_path / "port.mrk.json"
    assert main(["export", "--run", str(run), "--format", "slicer", "--out", str(mrk)]) == 0
    base = json.loads(mrk.read_text())["markups"][3]
    assert base["name"] == "robot base"
    np.testing.assert_allclose(
        base["controlPoints"][0]["position"], [-xyz[0] * 1e3, -xyz[1] * 1e3, xyz[2] * 1e3]
    )
    assert base["description"].startswith(docking_words(d))
    html_out = tmp_path / "r.html"
    assert main(["report", "--run", str(run), "--out", str(html_out)]) == 0
    text = html_out.read_text()
    import html as html_mod

    assert html_mod.escape(docking_words(d)) in text
    assert "Bases searched" in text
    # Simulated from the pair's own base, the report finds the search's numbers (from
    # the scene's base it would not: a stale warning).
    assert "<b>Stale</b>" not in text
    if best["base"]["offset"] != {"dx_m": 0.0, "dy_m": 0.0, "dyaw_deg": 0.0}:
        assert "is <b>incomplete</b>" not in text


def test_on_an_imported_case_a_port_out_of_reach_from_its_base_is_reached_from_another(
    tmp_path,
):
    """An imported segmentation (the phantom of tests/test_imaging.py, with its body mask
    as the skin): a port of its region the reach IK cannot reach from the case's base is
    reached (the IK converges within its tolerances, and the simulation gets past the
    reach) from a candidate base of a grid that moves the robot on the floor."""
    pytest.importorskip("nibabel")
    pytest.importorskip("skimage")
    from test_imaging import _grid, _save_folder

    from portopt_core.case.io import load_scene
    from portopt_core.imaging import ImportOptions, import_segmentation
    from portopt_core.sim.simulate import Simulator

    seg = _save_folder(tmp_path / "ts", *_grid(4.0))
    res = import_segmentation(seg, tmp_path / "case", ImportOptions(tumor_label="tumour"))
    scene = load_scene(res.scene_path)
    cfg = ControllerConfig()

    def reached(placed, g) -> bool:
        r = solve_reach(Robot(base_transform=placed.base_transform()), g.position_m, g.direction)
        return (
            r.position_error_m <= cfg.reach_tol_m
            and np.rad2deg(r.axis_error_rad) <= cfg.reach_axis_tol_deg
        )

    here = scene.robot
    missed = []
    for z, a in scene.region.ports()[::3]:
        g = port_geometry(scene, z, a)
        if not g.off_skin and not reached(here, g):
            missed.append((z, a, g))
    assert missed, "expected ports the case's base cannot reach"
    grid = scene.with_base_grid(dx_m=[-0.2, 0.2, 0.1], dy_m=[-0.2, 0.2, 0.1])
    for z, a, g in missed:
        for off, placed in grid.robot.bases():
            if reached(placed, g):
                # The simulation says so too: from the case's base the reach fails…
                assert Simulator(scene).run(z, a).reason.startswith("reach:")
                # …and from this base it gets past the reach.
                run = Simulator(base_scene(grid, off)).run(z, a)
                assert not run.reason.startswith("reach:"), run.reason
                assert run.steps > 0
                return
    pytest.fail(f"none of the {len(missed)} ports out of reach is reached from another base")
