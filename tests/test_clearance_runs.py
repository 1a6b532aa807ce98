"""The whole-robot clearance in simulations and searches (issue 11): the replayed reach,
the check of every phase, infeasibility with a reason, posture retries, and that a case
where nothing comes close gives today's results exactly.

Independent references: the table's signed distance in closed form (a box), and the
clearance evaluated at every step of a run (the sweep checks only some)."""

from __future__ import annotations

import numpy as np
import pytest

from portopt_core.case.io import default_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.clearance.check import SWEEP_TOL_M, collides, link_margins
from portopt_core.clearance.collision import OBSTACLE_TABLE, CollisionModel
from portopt_core.clearance.geometry import table_box
from portopt_core.robot.model import N_ARM
from portopt_core.search import run_search
from portopt_core.sim.reach import READY_POSTURES
from portopt_core.sim.reach_replay import SAFE_READY
from portopt_core.sim.simulate import ControllerConfig, Simulator

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

#: Ports of the default case: clear ones, and ones whose tool or arm is in the table.
CLEAR = ((0.1, 100.0), (0.0, 120.0))
TOOL_IN_TABLE = (0.0, 190.0)  # the IGES motor pack, whatever the arm's posture
ARM_IN_TABLE = (-0.15, 205.0)  # arm link 6


@pytest.fixture(scope="module")
def scene():
    return default_scene()


@pytest.fixture(scope="module")
def sim(scene):
    return Simulator(scene)


def _box_sdf(P: np.ndarray, T: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """Signed distance [m] of points P (n, 3) to the box (pose T, full extents), exact."""
    local = (P - T[:3, 3]) @ T[:3, :3]
    q = np.abs(local) - 0.5 * extents
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(np.max(q, axis=1), 0.0)


def _capsule_table_distance(a, b, r, T, extents) -> float:
    """A capsule's signed distance to the box, by its axis sampled every 0.5 mm."""
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / 5e-4)) + 1)
    P = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    return float(np.min(_box_sdf(P, T, extents))) - r


def test_the_replay_starts_from_a_ready_posture_that_clears_the_patient(sim):
    cm = sim.collision
    x = np.zeros(12)
    x[:N_ARM] = SAFE_READY
    assert cm.closest(x, None).distance_m > 0.1
    # The IK's own first seed parks the tool inside the torso: why the replay does not
    # pass through it.
    x[:N_ARM] = READY_POSTURES[0]
    assert cm.closest(x, None).distance_m < 0


@pytest.mark.parametrize("port", CLEAR)
def test_the_replayed_reach_is_continuous_within_the_velocity_limits(sim, scene, port):
    run = sim.run(*port, record=True)
    tr = run.trajectory
    name, a, b = tr.phases[0]
    assert name == "reach" and a == 0
    xs = tr.x[: b + 1]  # the reach and the first tracked state
    assert np.allclose(xs[0], 0.0)  # from home
    assert np.allclose(xs[-1], run.reach.x)  # to the port's reach solution
    speed = np.abs(np.diff(xs[:, :N_ARM], axis=0)) / tr.dt_s
    assert np.all(speed <= sim.robot.velocity_limit[:N_ARM] * (1 + 1e-9))
    # The tip arrives at the port along the insertion axis: over its last 10 cm it stays
    # within 2 mm of the axis, outside the body.
    g = run.geometry
    rel = tr.tip[: b + 1] - g.position_m
    far = np.flatnonzero(np.linalg.norm(rel, axis=1) > 0.1)
    last = rel[far[-1] + 1 :]
    along = last @ g.direction
    assert np.all(along <= 1e-6)
    off_axis = np.linalg.norm(last - np.outer(along, g.direction), axis=1)
    assert np.max(off_axis) < 2e-3


@pytest.mark.parametrize("port", CLEAR)
def test_a_clear_port_keeps_todays_result_exactly(scene, sim, port):
    off = Simulator(scene, ControllerConfig(clearance=False)).run(*port)
    on = sim.run(*port)
    assert on.feasible and off.feasible
    assert on.metrics == off.metrics
    assert (on.rcm_max_m, on.tip_max_m) == (off.rcm_max_m, off.tip_max_m)
    assert on.clearance is not None and not on.clearance.violated
    assert on.postures_tried == 1


def test_the_sweep_minimum_is_that_of_every_step(sim):
    """Each link's minimum from the sweep (some steps) against every step's exact value."""
    run = sim.run(*CLEAR[0], record=True)
    tr, c = run.trajectory, run.clearance
    cm = sim.collision
    n_free = tr.phases[0][2]
    port = run.geometry.position_m
    D = np.array([cm.per_link(x, None if i < n_free else port) for i, x in enumerate(tr.x)])
    exact = D.min(axis=0)
    margins = link_margins(cm, 0.02)
    for i, lc in enumerate(c.links):
        # Never below the true minimum; above it by at most the documented tolerance.
        assert lc.min_m >= exact[i] - 1e-9
        assert lc.min_m <= exact[i] + SWEEP_TOL_M + 0.25 * max(exact[i] - margins[i], 0) + 1e-9
    assert c.evaluated < len(tr.x) / 5  # and it did check only some steps
    # The recorded curve is the exact one of every step.
    assert np.allclose(tr.clearance, D.min(axis=1))


def test_the_tool_in_the_table_is_infeasible_with_its_reason(sim):
    run = sim.run(*TOOL_IN_TABLE)
    assert not run.feasible
    c = run.clearance
    assert c.violated and c.binding.label == "IGES motor pack" and not c.arm_bound
    assert c.contact.obstacle == OBSTACLE_TABLE
    assert run.reason.startswith(
        f"IGES motor pack comes {-c.min_m * 100:.1f} cm inside the operating table at t = "
    )
    assert f"step {c.binding.step} ({c.binding.phase})" in run.reason
    assert run.postures_tried == 1  # the tool's pose is the port's: no posture can help


def test_an_arm_in_the_table_tries_other_postures(sim):
    run = sim.run(*ARM_IN_TABLE)
    assert not run.feasible
    assert run.clearance.binding.label.startswith("arm link")
    assert run.postures_tried >= 1
    if run.postures_tried > 1:
        assert "other arm postures tried, none clears" in run.reason


@pytest.mark.parametrize("raise_m", [0.3, 0.45])
def test_a_raised_table_names_the_link_that_goes_deepest(scene, raise_m):
    """The table raised into the arm's path: the port is infeasible, and the link named and
    its depth are those of the closed-form box distance over every step of the run."""
    sim = Simulator(scene, ControllerConfig(table_raise_m=raise_m))
    run = sim.run(*CLEAR[1], record=True)
    assert not run.feasible
    c = run.clearance
    assert c.contact.obstacle == OBSTACLE_TABLE
    extents, T = table_box(scene)
    T = T.copy()
    T[:3, 3] += raise_m * T[:3, 0]
    cm: CollisionModel = sim.collision
    tr = run.trajectory
    n_free = tr.phases[0][2]
    port = run.geometry.position_m
    deepest = {}
    for i in range(0, len(tr.x), 5):
        for label, a, b, r in cm.capsules_world(tr.x[i], None if i < n_free else port):
            d = _capsule_table_distance(a, b, r, T, np.asarray(extents))
            deepest[label] = min(deepest.get(label, np.inf), d)
    label = min(deepest, key=deepest.get)
    assert c.binding.label == label, (
        c.binding.label,
        sorted(deepest.items(), key=lambda kv: kv[1])[:3],
    )
    # The sweep's depth is that of every step (to its tolerance); ours samples every 5th.
    assert abs(c.min_m - deepest[label]) < SWEEP_TOL_M + 0.01
    assert run.reason.startswith(f"{label} comes ") and "inside the operating table" in run.reason


def test_the_margin_comes_from_the_scene(scene):
    """A port whose arm flange passes 1.4–2 cm from the body: infeasible at the default
    2 cm, feasible at 1 cm, with the same metrics as without the check."""
    port = (-0.1, 100.0)
    strict = Simulator(scene).run(*port)
    doc = scene.to_dict()
    doc["safety"] = {"clearance_m": 0.01}
    loose_scene = scene_from_dict(doc)
    loose = Simulator(loose_scene).run(*port)
    off = Simulator(scene, ControllerConfig(clearance=False)).run(*port)
    assert not strict.feasible and "margin 2 cm" in strict.reason
    b = strict.clearance.binding
    assert 0.01 <= b.min_m < 0.02
    assert loose.feasible and loose.metrics == off.metrics


@pytest.mark.slow
def test_a_search_where_nothing_comes_close_is_todays_search(scene):
    """Region and neighbours all clear of the table and body: every F, F* and the best are
    those of a search without the check, exactly (the table moved 1 m away too)."""
    doc = scene.to_dict()
    doc["region"].update(
        z_min_m=0.0, z_max_m=0.05, z_step_m=0.05, alpha_min_deg=100.0, alpha_max_deg=110.0,
        alpha_step_deg=5.0,
    )  # fmt: skip
    small = scene_from_dict(doc)
    far = run_search(small, workers=2, config=ControllerConfig(table_raise_m=-1.0)).to_dict()
    off = run_search(small, workers=2, config=ControllerConfig(clearance=False)).to_dict()
    assert all(p["clearance"]["min_m"] >= 0 for p in far["ports"])
    assert not any(collides(p) for p in far["ports"])
    for a, b in zip(far["ports"], off["ports"], strict=True):
        assert (a["z_m"], a["alpha_deg"], a["feasible"]) == (
            b["z_m"],
            b["alpha_deg"],
            b["feasible"],
        )
        ma = {k: v for k, v in a["metrics"].items() if k != "clearance_m"}
        assert ma == b["metrics"]
        assert a["resilience"]["F_star"] == b["resilience"]["F_star"]
    for k in ("best", "best_plain"):
        assert (far[k]["z_m"], far[k]["alpha_deg"]) == (off[k]["z_m"], off[k]["alpha_deg"])


@pytest.mark.slow
def test_a_colliding_port_is_never_best_nor_exported(scene, tmp_path):
    """Flank ports (arm and tool in the table) beside clear ones: the colliding ones are
    infeasible with reasons, never best or best_plain, and export refuses them."""
    import json
    import subprocess
    import sys

    doc = scene.to_dict()
    doc["region"].update(
        z_min_m=0.0, z_max_m=0.1, z_step_m=0.1, alpha_min_deg=150.0, alpha_max_deg=190.0,
        alpha_step_deg=20.0,
    )  # fmt: skip
    res = run_search(scene_from_dict(doc), workers=2, resilience=False).to_dict()
    hit = [p for p in res["ports"] if collides(p)]
    assert hit, "expected colliding ports in this region"
    for p in hit:
        assert not p["feasible"]
        assert p["clearance"]["link"] in p["reason"] and " at t = " in p["reason"]
        assert p["errors"]["clearance_link"] == p["clearance"]["link"]
        for k in ("best", "best_plain"):
            if res[k] is not None:
                assert (res[k]["z_m"], res[k]["alpha_deg"]) != (p["z_m"], p["alpha_deg"])
    run_path = tmp_path / "s.json"
    run_path.write_text(json.dumps(res))
    p = hit[0]
    out = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "export", "--run", str(run_path), "--z",
         str(p["z_m"]), "--alpha", str(p["alpha_deg"]), "--out", str(tmp_path / "p.json")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "collides" in lines[0]
    assert not (tmp_path / "p.json").exists()
