"""The robot's clearance in the page (issue 11 §4): collision ports, the closest pair, capsules.

First the pure helpers and the replay's overlay on a real viser server without a browser
(the collision-infeasible rule, the colours, the panel's clearance row, the clearance
curve, the capsules' pose maths, the overlay's handles being reused as the replay
moves), then the page in headless Chromium: a 4-port search of the default case whose
port z 0, α 190° is infeasible by collision (the IGES motor pack goes into the operating
table) and whose port z 10 cm, α 100° is clean. The colliding port's disc is drawn in the
collision colour and its panel gives the reason and the clearance; the clean port's
replay has the clearance curve and the closest pair; *Show collision capsules* draws the
capsules. Any page error or console error fails the test (``no_page_errors``). One app and
one browser serve the browser part (about a minute on two cores).
"""

from __future__ import annotations

import math
import re
import time
from io import BytesIO

import numpy as np
import pytest
import viser
import viser.transforms as tf
from portopt_app.clearance import (
    CLEAR_RGB,
    INSIDE_RGB,
    NEAR_RGB,
    capsule_poses,
    clearance_info,
    clearance_rgb,
    clearance_text,
    collision_infeasible,
    port_link_margins,
    quat_from_z,
    rotate,
    scene_margin,
    step_margins,
)
from portopt_app.clearance_view import CAPSULE_RGB, UNIT_CYLINDER, UNIT_SPHERE
from portopt_app.markers import project
from portopt_app.port_panel import port_html
from portopt_app.replay import Replay

from portopt_core.case.io import default_scene
from portopt_core.outputs.colours import (
    BY_KEY,
    COLLISION_RGB,
    INFEASIBLE_RGB,
    NO_VALUE_RGB,
    PENDING_RGB,
    colormap,
    colour_bar_html,
    port_colours,
)
from portopt_core.outputs.figures import CLEARANCE_LABEL, HELD_LABEL, grid_map, step_curves
from portopt_core.search import key

# ------------------------------------------------------------------ engine-shaped ports
LINKS = [
    ("arm link 4", -0.029, 0.02),
    ("arm link 6", 0.05, 0.02),
    ("IGES motor pack", -0.116, 0.02),
    ("tool shaft", -0.022, 0.0),
]


def _block(min_m: float, link: str, obstacle: str = "operating table", links=LINKS) -> dict:
    return {
        "min_m": min_m,
        "link": link,
        "obstacle": obstacle,
        "part": "table",
        "step": 1208,
        "t_s": 12.08,
        "phase": "orient",
        "robot_point_m": [0.31, -0.05, -0.13],
        "obstacle_point_m": [0.31, -0.05, -0.02],
        "evaluated_steps": 148,
        "links": [
            {"link": lb, "label": lb, "min_m": d, "margin_m": m, "step": 1, "phase": "orient"}
            for lb, d, m in links
        ],
    }


def _port(feasible: bool, block: dict | None, reason: str = "", F: float | None = -5.0) -> dict:
    p = {
        "z_m": 0.0,
        "alpha_deg": 190.0,
        "feasible": feasible,
        "reason": reason,
        "metrics": {"F": F, "c_mean": 0.1} if F is not None else None,
        "errors": {"rcm_max_m": 2e-4, "tip_max_m": 1e-3},
        "position_m": [0.44, 0.0, 0.08],
        "direction": [0.8, 0.3, 0.5],
    }
    if block is not None:
        p["clearance"] = block
        if p["metrics"] is not None:
            p["metrics"]["clearance_m"] = block["min_m"]
        p["errors"]["clearance_link"] = block["link"]
    return p


COLLIDES = _port(
    False,
    _block(-0.116, "IGES motor pack"),
    "IGES motor pack comes 11.6 cm inside the operating table at t = 12.08 s, step 1208 (orient)",
)
CLEAN = _port(
    True,
    _block(
        0.014,
        "tool shaft",
        "patient's body",
        [("arm link 6", 0.099, 0.02), ("IGES motor pack", 0.074, 0.02), ("tool shaft", 0.014, 0.0)],
    ),
)


def _text(html: str) -> str:
    return re.sub(r"<[^>]+>", "", html).replace("&#x27;", "'")


# ------------------------------------------------------------------ the rule
def test_a_port_is_infeasible_by_collision_when_its_binding_link_is_under_its_margin():
    assert collision_infeasible(COLLIDES)
    assert not collision_infeasible(CLEAN)  # feasible: never
    # Infeasible for another reason with the robot clear of everything: not a collision.
    rcm_clear = _port(False, _block(0.05, "arm link 6"), "RCM error 2.1 mm (limit 1 mm)")
    assert not collision_infeasible(rcm_clear)
    # Failed another check *and* the robot is inside the table: it does collide.
    rcm_inside = _port(False, _block(-0.01, "arm link 4"), "RCM error 2.1 mm (limit 1 mm)")
    assert collision_infeasible(rcm_inside)
    # The margin is the binding link's own: the tool shaft's is 0 (judged by contact).
    shaft_clear = _port(False, _block(0.01, "tool shaft"), "QP failed")
    shaft_in = _port(False, _block(-0.001, "tool shaft"), "tool shaft comes 0.1 cm inside …")
    assert not collision_infeasible(shaft_clear) and collision_infeasible(shaft_in)
    # Within 2 cm of the body (an arm link's margin) without touching it: infeasible by
    # collision too (the engine's "comes within 1.7 cm of … (margin 2 cm)").
    near = _port(False, _block(0.017, "arm link 6", "patient's body"), "arm link 6 comes within")
    assert collision_infeasible(near)
    # A link the block does not list takes the default margin (2 cm) …
    unlisted = _port(False, _block(0.015, "arm flange"), "arm flange comes within …")
    assert collision_infeasible(unlisted)
    assert not collision_infeasible(unlisted, default_margin=0.01)
    # … and no block (unreachable, off the skin, a fault, an engine without the check): no.
    for p in (
        _port(False, None, "reach: the arm cannot bring the tool to the port", F=None),
        {"feasible": False, "reason": "skin: no skin here", "metrics": None},
        None,
        {},
        _port(False, {**_block(-0.1, "arm link 4"), "min_m": None}, "x"),
        _port(False, {**_block(-0.1, "arm link 4"), "min_m": float("nan")}, "x"),
    ):
        assert not collision_infeasible(p), p


def test_collision_ports_have_their_own_colour_in_the_markers_the_map_and_the_bar():
    plain_bad = _port(False, None, "reach: no", F=None)
    no_star = {"feasible": True, "metrics": {"F": -5.0}, "resilience": {"F_star": None}}
    good = {"feasible": True, "metrics": {"F": -5.0}, "resilience": {"F_star": -2.0}}
    cols, _ = port_colours([COLLIDES, plain_bad, no_star, good, None], BY_KEY["F_star"])
    assert tuple(cols[0]) == COLLISION_RGB and tuple(cols[1]) == INFEASIBLE_RGB
    assert tuple(cols[2]) == NO_VALUE_RGB and tuple(cols[4]) == PENDING_RGB
    # Distinct from every other marker colour and from the whole colour scale.
    viridis = colormap(np.linspace(0.0, 1.0, 201)).astype(float)
    c = np.array(COLLISION_RGB, dtype=float)
    assert np.min(np.linalg.norm(viridis - c, axis=1)) > 120
    for other in (INFEASIBLE_RGB, NO_VALUE_RGB, PENDING_RGB):
        assert np.linalg.norm(np.subtract(other, c)) > 100, other
    html = colour_bar_html(None, BY_KEY["F"])  # no values yet: no legend line needed
    assert "no values yet" in html
    from portopt_core.outputs.colours import make_scale

    bar = colour_bar_html(make_scale(BY_KEY["F"], [-5.0]), BY_KEY["F"])
    assert "robot collides" in bar
    # The Fig. 6 map: 2 = robot collides, 0 = infeasible otherwise, 1 = no value.
    ports = {key(0.0, 150.0): COLLIDES, key(0.05, 150.0): plain_bad, key(0.0, 155.0): no_star}
    fig = grid_map([0.0, 0.05], [150.0, 155.0], ports, BY_KEY["F"], None, None, None, None)
    bad = np.array(fig.data[-1].z, dtype=float)
    assert bad[0, 0] == 2.0 and bad[1, 0] == 0.0 and bad[0, 1] == 1.0


def test_the_legend_names_the_collision_colour_and_the_replays_clearance_marks():
    from portopt_app.server import legend_html

    html = legend_html(2, default_scene())
    assert "robot collides" in html and "collision capsules" in html
    assert "robot ↔ table/body closest points" in html


# ------------------------------------------------------------------ the panel
def test_the_panel_shows_the_collision_reason_and_the_clearance_numbers():
    args = dict(rank=(None, 4), is_best=False, is_best_plain=False, resilience=False)
    text = _text(port_html(key(0.0, 190.0), COLLIDES, source="search", **args))
    assert "no — IGES motor pack comes 11.6 cm inside the operating table" in text
    assert "Robot clearance: −11.6 cm (IGES motor pack inside the operating table)" in text
    assert "margin 2 cm" in text and "at t = 12.08 s, orient" in text
    # Every part's minimum under Raw values, in cm.
    assert "clearance per part" in text and "tool shaft −2.2" in text
    ok = _text(port_html(key(0.1, 100.0), CLEAN, source="search", **args))
    assert "Robot clearance: 1.4 cm (tool shaft to the patient's body)" in ok
    assert "margin: contact" in ok
    # A port with only the metrics (a neighbour's summary, an older block-less entry).
    bare = {"feasible": True, "metrics": {"F": -1.0, "clearance_m": 0.031}, "errors": {}}
    bare["errors"]["clearance_link"] = "arm flange"
    assert "Robot clearance: 3.1 cm (arm flange)" in _text(
        port_html(key(0.0, 100.0), bare, source="search", **args)
    )
    # No clearance numbers at all (an engine without the check): no row.
    none = {"feasible": True, "metrics": {"F": -1.0}, "errors": {}}
    assert "clearance" not in _text(port_html(key(0.0, 100.0), none, source="search", **args))


def test_clearance_words_colours_and_margins():
    info = clearance_info(COLLIDES)
    assert info["min_m"] == -0.116 and info["margin_m"] == 0.02 and info["violated"]
    assert clearance_text(info) == "−11.6 cm (IGES motor pack inside the operating table)"
    assert clearance_text(clearance_info(CLEAN)) == "1.4 cm (tool shaft to the patient's body)"
    assert clearance_info({"feasible": True, "metrics": {"F": 1.0}}) is None
    assert clearance_rgb(-0.001, 0.02) == INSIDE_RGB
    assert clearance_rgb(0.0, 0.02) == NEAR_RGB and clearance_rgb(0.0199, 0.02) == NEAR_RGB
    assert clearance_rgb(0.02, 0.02) == CLEAR_RGB and clearance_rgb(0.0, 0.0) == CLEAR_RGB
    assert clearance_rgb(float("nan"), 0.02) == INSIDE_RGB
    assert len({INSIDE_RGB, NEAR_RGB, CLEAR_RGB}) == 3
    lm = port_link_margins(COLLIDES)
    assert lm["tool shaft"] == 0.0 and lm["arm link 4"] == 0.02
    assert step_margins(["tool shaft", "arm base", "arm link 4"], lm, 0.03).tolist() == [
        0.0,
        0.03,
        0.02,
    ]
    assert scene_margin(default_scene()) == pytest.approx(0.02)
    assert scene_margin(object()) == 0.02  # a scene without safety: the default


def test_the_step_curves_get_a_clearance_row_with_the_margin_dashed():
    phases = [("reach", 0, 250), ("insert", 250, 450), ("orient", 450, 600), ("cut", 600, 900)]
    n = 901
    traj = {
        "dt_s": 0.01,
        "c": np.linspace(0, 1, n),
        "dex": np.full(n, 0.2),
        "s": np.full(n, 1e-4),
        "phases": phases,
        "clearance": np.linspace(0.3, -0.05, n),
        "closest_link": ["arm base"] * 300 + ["IGES motor pack"] * (n - 300),
    }
    fig = step_curves(traj, "t", margin_m=0.025)
    by_name = {tr.name: tr for tr in fig.data}
    curve = by_name[CLEARANCE_LABEL]
    assert np.allclose(np.asarray(curve.y, float), traj["clearance"] * 100)  # cm
    assert list(curve.customdata[:1]) == ["arm base"]
    margin = by_name["margin 2.5 cm"]
    assert margin.line.dash == "dash" and list(margin.y) == [2.5, 2.5]
    assert list(margin.x) == [0.0, pytest.approx(9.0)]
    assert curve.yaxis == margin.yaxis == "y4"  # the fourth row
    assert fig.layout.yaxis4.title.text == CLEARANCE_LABEL
    # The phases stay the figure's only shapes (the margin is a trace).
    spans = {(round(s.x0, 9), round(s.x1, 9)) for s in fig.layout.shapes}
    assert spans == {(a * 0.01, b * 0.01) for _, a, b in phases}
    # Without the clearance: the three rows as before.
    del traj["clearance"]
    assert CLEARANCE_LABEL not in {tr.name for tr in step_curves(traj, "t").data}


# ------------------------------------------------------------------ capsule maths
def test_a_capsule_from_a_to_b_is_posed_along_b_minus_a_centred_between_them():
    a = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.5], [0.0, 0.0, 0.5], [1.0, -1.0, 0.0]])
    b = np.array([[0.4, -0.2, 0.3], [0.0, 0.0, 0.9], [0.0, 0.0, 0.1], [1.0, -1.0, 0.0]])
    r = np.array([0.05, 0.1, 0.02, 0.03])
    centres, wxyzs, scales = capsule_poses(np.stack([a, b], axis=1), r)
    assert np.allclose(centres, [[0.25, 0.0, 0.3], [0.0, 0.0, 0.7], [0.0, 0.0, 0.3], [1, -1, 0]])
    assert np.allclose(np.linalg.norm(wxyzs, axis=1), 1.0)
    # (0.3, −0.4, 0): length 0.5; +z; −z (half a turn); a point (any axis, length ~0).
    assert np.allclose(scales[:, 2], [0.5, 0.4, 0.4, 1e-6])
    assert np.allclose(scales[:, :2], np.stack([r, r], axis=1))
    z = np.array([0.0, 0.0, 1.0])
    for i in range(3):
        u = (b[i] - a[i]) / np.linalg.norm(b[i] - a[i])
        # The same rotation by our maths and by viser's own quaternion convention.
        assert np.allclose(rotate(wxyzs[i : i + 1], z)[0], u)
        assert np.allclose(tf.SO3(wxyzs[i]).as_matrix() @ z, u)
    # The unit cylinder posed so: its axis ends at a and b, its surface r from the axis.
    R = tf.SO3(wxyzs[0]).as_matrix()
    V = (R @ (UNIT_CYLINDER.vertices * scales[0]).T).T + centres[0]
    u = (b[0] - a[0]) / 0.5
    s = (V - a[0]) @ u
    radial = np.linalg.norm((V - a[0]) - np.outer(s, u), axis=1)
    assert s.min() == pytest.approx(0.0, abs=1e-12) and s.max() == pytest.approx(0.5)
    assert np.all(radial <= r[0] * 1.003) and np.all((radial >= r[0] * 0.999) | (radial < 1e-9))


def test_the_drawn_capsule_facets_lie_outside_the_true_surface():
    side = np.abs(UNIT_CYLINDER.face_normals[:, 2]) < 0.5
    d = np.einsum(
        "ij,ij->i", UNIT_CYLINDER.triangles_center[side], UNIT_CYLINDER.face_normals[side]
    )
    assert d.min() >= 1.0 - 1e-9 and d.max() < 1.003
    d = np.einsum("ij,ij->i", UNIT_SPHERE.triangles_center, UNIT_SPHERE.face_normals)
    assert d.min() >= 1.0 - 1e-9 and d.max() < 1.003


def test_quaternions_from_z_cover_every_direction():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(200, 3)) * rng.uniform(0.01, 5.0, size=(200, 1))
    d = np.vstack([d, [[0, 0, 1.0], [0, 0, -2.0], [1e-13, 0, -1.0]]])
    q = quat_from_z(d)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(rotate(q, [0.0, 0.0, 1.0]), u, atol=1e-9)


# ------------------------------------------------------------------ the replay's overlay
@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def _traj(n: int = 300, dt: float = 0.01) -> dict:
    """A synthetic run: the closest pair sweeps from 10 cm clear to 3 cm inside."""
    z = np.zeros((n, 3))
    d = np.linspace(0.10, -0.03, n)
    robot = np.stack([np.full(n, 0.3), np.zeros(n), d], axis=1)
    closest = np.stack([robot, np.zeros((n, 3))], axis=1)
    ends = np.zeros((n, 3, 2, 3))
    for j in range(3):
        ends[:, j, 0] = [0.0, 0.1 * j, 0.2]
        ends[:, j, 1] = np.stack(
            [np.linspace(0.1, 0.3, n), np.full(n, 0.1 * j), np.full(n, 0.2)], 1
        )
    return {
        "q": np.zeros((n, 12)),
        "dt_s": dt,
        "tip": z + [0.5, 0.0, 0.1],
        "rcm_point": z + [0.45, 0.0, 0.1],
        "rcm_error": np.zeros(n),
        "nearest": np.zeros((n, 1, 3)) + [0.5, 0.0, 0.08],
        "v_rep": np.zeros((n, 1, 3)),
        "phases": [("reach", 0, 100), ("insert", 100, n - 1)],
        "clearance": d,
        "closest": closest,
        "closest_link": ["arm base"] * 100 + ["tool shaft"] * 100 + ["arm link 6"] * (n - 200),
        "capsules": ends.astype(np.float32),
        "capsule_radius": np.array([0.1, 0.05, 0.01]),
        "capsule_labels": ["arm base", "arm link 6", "tool shaft"],
    }


def test_the_replay_colours_the_closest_pair_and_reuses_the_capsule_handles(server):
    rep = Replay(server, lambda q: None, autoplay=False)
    try:
        tr = _traj()
        rep.load(tr, np.zeros((1, 3)), 0.02, {"arm base": 0.02, "tool shaft": 0.0})
        ov = rep.clearance
        st = ov.state()
        assert st["pair_visible"] and st["pair_rgb"] == CLEAR_RGB and not st["capsules_visible"]
        assert np.allclose(np.asarray(ov.line.points)[0], tr["closest"][0])

        def at(i: int) -> None:
            rep.time.value = round(i * tr["dt_s"], 6)

        # Step 190: the tool shaft at 1.7 cm: clear (its margin is 0), not orange.
        at(190)
        assert 0 < tr["clearance"][190] < 0.02 and ov.pair_rgb == CLEAR_RGB
        at(215)  # arm link 6 (the scene's margin, 2 cm) at 0.7 cm: orange
        assert 0 < tr["clearance"][215] < 0.02 and ov.pair_rgb == NEAR_RGB
        at(299)  # 3 cm inside: red
        assert ov.pair_rgb == INSIDE_RGB
        assert "robot clearance" in rep.info.content and "−3.0 cm" in rep.info.content
        assert np.allclose(ov.robot_pt.position, tr["closest"][299, 0], atol=1e-6)
        # Capsules on: two batched nodes, one instance per capsule (and two end caps).
        rep.capsules.value = True
        st = ov.state()
        assert st["capsules_visible"] and st["capsules"] == 3
        bodies, ends = ov.bodies, ov.ends
        assert len(np.asarray(bodies.batched_positions)) == 3
        assert len(np.asarray(ends.batched_positions)) == 6
        # The closest capsule (arm link 6) in the pair's colour, the others plain.
        cols = np.asarray(bodies.batched_colors)
        assert tuple(cols[1]) == INSIDE_RGB and tuple(cols[0]) == tuple(cols[2]) == CAPSULE_RGB
        # Moving the replay moves the same nodes (no new meshes).
        p299 = np.asarray(bodies.batched_positions).copy()
        at(120)
        assert ov.bodies is bodies and ov.ends is ends
        assert not np.allclose(np.asarray(bodies.batched_positions), p299)
        c = np.asarray(bodies.batched_positions)[0]
        assert np.allclose(c, 0.5 * (tr["capsules"][120, 0, 0] + tr["capsules"][120, 0, 1]))
        # A new run keeps the nodes too; clearing the replay hides them.
        rep.load(_traj(200), np.zeros((1, 3)), 0.02, {})
        assert ov.bodies is bodies and ov.capsules_shown
        rep.load(None, np.zeros((0, 3)))
        assert not ov.capsules_shown and not ov.state()["pair_visible"]
        rep.capsules.value = False
        rep.load(tr, np.zeros((1, 3)), 0.02, {})
        assert not ov.capsules_shown and ov.state()["pair_visible"]
        # A run without the clearance (an engine without the check): nothing drawn.
        bare = {k: v for k, v in tr.items() if k not in ("clearance", "closest")}
        rep.load(bare, np.zeros((1, 3)))
        assert not ov.state()["pair_visible"] and "robot clearance" not in rep.info.content
    finally:
        rep.stop()


def test_the_replay_draws_the_part_nearest_its_margin_and_colours_each_capsule(server):
    """With every part's clearance (app.worker.binding_track): the pair drawn is the part
    that decides (the flange 1.6 cm off the body, margin 2 cm: orange), not the nearest
    one (the shaft 1.2 cm off it, judged by contact: fine)."""
    rep = Replay(server, lambda q: None, autoplay=False)
    try:
        tr = _traj(50)
        n = 50
        labels = ["arm flange", "arm link 6", "tool shaft"]
        tr["capsule_labels"] = labels
        tr["link_labels"] = labels
        tr["link_margin"] = np.array([0.02, 0.02, 0.0])
        parts = np.tile([0.016, 0.05, 0.012], (n, 1))
        parts[40:] = [0.03, -0.01, 0.012]  # arm link 6 inside from step 40
        tr["link_clearance"] = parts.astype(np.float32)
        tr["clearance"] = parts.min(axis=1)
        tr["closest_link"] = [labels[int(k)] for k in parts.argmin(axis=1)]
        tr["binding_link"] = np.argmin(parts - tr["link_margin"], axis=1)
        flange = np.array([[0.3, 0.0, 0.2], [0.3, 0.0, 0.184]])
        link6 = np.array([[0.2, 0.0, 0.1], [0.2, 0.0, 0.11]])
        tr["binding_pair"] = np.array([flange if i < 40 else link6 for i in range(n)])
        tr["binding_obstacle"] = ["patient's body"] * 40 + ["operating table"] * 10
        rep.capsules.value = True
        rep.load(tr, np.zeros((1, 3)), 0.02, {})
        ov = rep.clearance
        assert rep.step_pair(0)[3] == "arm flange" and tr["closest_link"][0] == "tool shaft"
        assert np.allclose(np.asarray(ov.line.points)[0], flange) and ov.pair_rgb == NEAR_RGB
        info = _text(rep.info.content)
        assert "robot clearance 1.6 cm (arm flange to the patient's body, margin 2 cm)" in info
        assert "nearest: tool shaft 1.2 cm" in info
        cols = np.asarray(ov.bodies.batched_colors)
        assert tuple(cols[0]) == NEAR_RGB and tuple(cols[1]) == tuple(cols[2]) == CAPSULE_RGB
        rep.time.value = 0.45  # step 45
        assert rep.step_pair(45)[3] == "arm link 6" and ov.pair_rgb == INSIDE_RGB
        cols = np.asarray(ov.bodies.batched_colors)
        assert tuple(cols[1]) == INSIDE_RGB and tuple(cols[0]) == tuple(cols[2]) == CAPSULE_RGB
        assert "−1.0 cm (arm link 6 to the operating table" in _text(rep.info.content)
        # The curve of the parts held to the margin (not the shaft).
        fig = step_curves({**tr, "c": np.zeros(n), "dex": np.zeros(n), "s": np.zeros(n)}, "t", 0.02)
        held = next(t for t in fig.data if t.name == HELD_LABEL)
        assert np.allclose(np.asarray(held.y, float)[:2], [1.6, 1.6], atol=1e-4)
        assert np.allclose(np.asarray(held.y, float)[45], -1.0, atol=1e-4)
    finally:
        rep.stop()


# ================================================================== in the browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    open_ready_tab,
    start_app,
    wait_canvas_settled,
    wait_for,
)

needs_chromium = pytest.mark.skipif(
    not HAVE_CHROMIUM, reason=f"browser tests need Chromium at {CHROMIUM}"
)
ERRORS = PageErrors()

#: Four ports (z 0 and 10 cm, α 100° and 190°), without resilience: 4 simulations.
REGION = (0.0, 0.1, 0.1, 100.0, 190.0, 90.0)
COLLIDING = key(0.0, 190.0)
CLEAN_PORT = key(0.1, 100.0)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=2)
    yield a
    a.stop()


@pytest.fixture(scope="module")
def page(app, browser):
    pg = open_ready_tab(browser, app, ERRORS, 1, 1280, 800)
    yield pg
    pg.context.close()


@pytest.fixture(autouse=True)
def no_page_errors(request):
    yield
    if request.node.get_closest_marker("browser") is not None:
        ERRORS.check()


def client_of(app):
    return next(iter(app.server.get_clients().values()))


def canvas_image(page) -> np.ndarray:
    from PIL import Image

    shot = page.locator("canvas[data-engine]").screenshot()
    return np.asarray(Image.open(BytesIO(shot)).convert("RGB")).astype(int)


def look_at(app, page, target: np.ndarray, eye: np.ndarray) -> None:
    """Point this tab's camera at ``target`` from ``eye`` [m] and wait until the page has
    drawn the view from there."""
    cam = client_of(app).camera
    cam.up_direction = (0.0, 0.0, 1.0)
    cam.position = tuple(eye)
    cam.look_at = tuple(target)
    wait_for(
        lambda: np.allclose(client_of(app).camera.position, eye, atol=2e-3),
        STATE_TIMEOUT_S,
        "camera",
    )
    wait_canvas_settled(page, app)


@pytest.fixture(scope="module")
def searched(app, page):
    assert app.region.set_region(*REGION)
    app.search_panel.resilience.value = False
    t0 = time.monotonic()
    app.run_search(resilience=False)
    wait_for(lambda: app.state.document is not None and not app.state.running, 240, "the search")
    print(f"4-port search: {time.monotonic() - t0:.1f} s")
    return app.state.document


@needs_chromium
@pytest.mark.browser
def test_the_colliding_port_is_drawn_in_the_collision_colour_and_explains_itself(
    app, page, searched
):
    bad, good = app.state.port(COLLIDING), app.state.port(CLEAN_PORT)
    assert collision_infeasible(bad), bad["reason"]
    assert good["feasible"] and not collision_infeasible(good)
    assert "clearance" in bad and bad["clearance"]["obstacle"] == "operating table"
    # The server's marker colours: crimson for the collision, the scale for the clean one.
    wait_for(
        lambda: (
            tuple(app.markers.colours[app.markers.index(COLLIDING)]) == COLLISION_RGB
        ),
        STATE_TIMEOUT_S,
        "the collision colour",
    )
    clean_rgb = tuple(app.markers.colours[app.markers.index(CLEAN_PORT)])
    assert clean_rgb != COLLISION_RGB
    # The colour bar and the legend name it in the page.
    page.get_by_text("robot collides").first.wait_for(timeout=STATE_TIMEOUT_MS)
    # In the drawn canvas (the skin hidden: the patient's arm lies over this flank): look
    # at the colliding disc straight on; its middle is crimson.
    t = app.scene.torso
    p = app.markers.world_point(COLLIDING)
    opacity = app.skin.value
    app.skin.value = 0.0
    look_at(app, page, p, p + 0.15 * t.normal(COLLIDING[1]))
    img = canvas_image(page)
    u, v = project(p, client_of(app).camera)
    h, w = img.shape[:2]
    x, y = int(round(u * w)), int(round(v * h))
    mid = img[y - 5 : y + 6, x - 5 : x + 6].reshape(-1, 3)
    crimson = (mid[:, 0] > 110) & (mid[:, 0] > 2.2 * mid[:, 1]) & (mid[:, 0] > 1.6 * mid[:, 2])
    page.screenshot(path="/tmp/portopt_clearance_marker.png")
    assert crimson.mean() > 0.8, (crimson.mean(), mid.mean(axis=0), (x, y), (w, h))
    # A click on it (the canvas centre) selects it; the panel gives the reason and the
    # clearance numbers in the page's words.
    box = page.locator("canvas[data-engine]").bounding_box()
    page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
    wait_for(lambda: app.selected == COLLIDING, STATE_TIMEOUT_S, "the colliding port selected")
    panel = page.locator(".portopt-selected").first
    want = "Robot clearance: " + clearance_text(clearance_info(bad))
    wait_for(lambda: want in (panel.text_content() or ""), STATE_TIMEOUT_S, f"the panel's {want!r}")
    app.skin.value = opacity
    text = panel.text_content()
    assert bad["reason"] in text and "(not ranked)" in text
    assert re.search(r"IGES motor pack comes \d+\.\d cm inside the operating table", text), text


@needs_chromium
@pytest.mark.browser
def test_the_clean_ports_replay_has_the_clearance_curve_and_the_closest_pair(app, page, searched):
    app.select(CLEAN_PORT)
    wait_for(lambda: app.replay.has_clearance() and app.selected == CLEAN_PORT, 90, "replay")
    tr = app.replay.traj
    assert len(tr["clearance"]) == len(tr["q"]) and np.all(np.isfinite(tr["clearance"]))
    # The curve: its axis title in the page's plot.
    page.locator(".js-plotly-plot text", has_text=CLEARANCE_LABEL).first.wait_for(
        timeout=STATE_TIMEOUT_MS
    )
    # The closest pair at a step of the reach where it is longest: drawn, in the right
    # colour, and seen in the canvas (the view differs with the pair hidden).
    # Every part's clearance agrees with the engine's: the minimum over the parts is the
    # recorded clearance, and at the port's binding step its binding part is the one drawn.
    good = app.state.port(CLEAN_PORT)["clearance"]
    parts = np.asarray(tr["link_clearance"], dtype=float)
    assert np.allclose(parts.min(axis=1), tr["clearance"], atol=1e-6)
    b = good["step"]
    _pair, d_b, m_b, part_b, obstacle_b = app.replay.step_pair(b)
    assert part_b == good["link"] and obstacle_b == good["obstacle"]
    assert d_b == pytest.approx(good["min_m"], abs=1e-6)
    reach_end = tr["phases"][0][2]
    length = np.linalg.norm(tr["binding_pair"][:, 0] - tr["binding_pair"][:, 1], axis=1)
    i = int(np.argmax(length[:reach_end]))
    app.replay.time.value = round(i * tr["dt_s"], 6)
    ov = app.replay.clearance
    wait_for(lambda: app.replay._frame == i, STATE_TIMEOUT_S, f"step {i}")
    pair, d, margin, _part, _obstacle = app.replay.step_pair(i)
    assert ov.state()["pair_visible"]
    assert np.allclose(np.asarray(ov.line.points)[0], pair, atol=1e-6)
    assert ov.pair_rgb == clearance_rgb(d, margin)
    mid, u = pair.mean(axis=0), pair[1] - pair[0]
    side = np.cross(u, [0.0, 0.0, 1.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([1.0, 0, 0])
    if side @ mid < 0:  # from outside the robot's reach, not through it
        side = -side
    look_at(app, page, mid, mid + 0.45 * side + np.array([0.0, 0.0, 0.1]))
    with_pair = canvas_image(page)
    for hnd in (ov.line, ov.robot_pt, ov.obstacle_pt):
        hnd.visible = False
    wait_canvas_settled(page, app)  # the page has hidden them and drawn the view without
    without = canvas_image(page)
    for hnd in (ov.line, ov.robot_pt, ov.obstacle_pt):
        hnd.visible = True
    changed = np.any(np.abs(with_pair - without) > 40, axis=2)
    page.screenshot(path="/tmp/portopt_clearance_pair.png")
    assert changed.sum() > 30, (changed.sum(), i, length[i], _part)
    # The step's clearance is written under the slider.
    info = page.locator(".portopt-step-clearance").first
    wait_for(
        lambda: "robot clearance" in (info.text_content() or ""), STATE_TIMEOUT_S, "the step's line"
    )


@needs_chromium
@pytest.mark.browser
def test_show_collision_capsules_draws_them_and_they_follow_the_replay(app, page, searched):
    assert app.selected == CLEAN_PORT and app.replay.has_clearance()
    tr = app.replay.traj
    i = tr["phases"][1][1] + 50  # in the insertion
    app.replay.time.value = round(i * tr["dt_s"], 6)
    wait_for(lambda: app.replay._frame == i, STATE_TIMEOUT_S, f"step {i}")
    base = np.zeros(3)
    arm = tr["capsules"][i].reshape(-1, 3).mean(axis=0)
    look_at(app, page, 0.5 * (base + arm), 0.5 * (base + arm) + np.array([0.2, -1.5, 0.7]))
    before = canvas_image(page)
    box = page.get_by_label("Show collision capsules", exact=True)
    assert not box.is_checked()
    box.click()
    wait_for(
        lambda: app.replay.capsules.value, STATE_TIMEOUT_S, "the checkbox's value on the server"
    )
    ov = app.replay.clearance
    wait_for(lambda: ov.capsules_shown, STATE_TIMEOUT_S, "the capsules")
    n = len(tr["capsule_labels"])
    assert ov.state()["capsules"] == n and n >= 10
    assert len(np.asarray(ov.bodies.batched_positions)) == n
    wait_canvas_settled(page, app)  # the capsules drawn
    after = canvas_image(page)
    changed = np.any(np.abs(after - before) > 25, axis=2)
    assert changed.mean() > 0.01, changed.mean()  # translucent capsules over the arm
    # The replay moves them: the same nodes, new poses; the shaft's body along its axis.
    bodies = ov.bodies
    p0 = np.asarray(bodies.batched_positions).copy()
    j = tr["phases"][-1][1] + 100  # in the cut
    app.replay.time.value = round(j * tr["dt_s"], 6)
    wait_for(lambda: app.replay._frame == j, STATE_TIMEOUT_S, f"step {j}")
    assert ov.bodies is bodies
    assert not np.allclose(np.asarray(bodies.batched_positions), p0)
    k = tr["capsule_labels"].index("tool shaft")
    a, b = tr["capsules"][j, k]
    q = np.asarray(bodies.batched_wxyzs)[k]
    assert np.allclose(tf.SO3(q).as_matrix()[:, 2], (b - a) / np.linalg.norm(b - a), atol=1e-5)
    wait_canvas_settled(page, app)  # the capsules drawn at their new poses
    page.screenshot(path="/tmp/portopt_clearance_capsules.png")
    box.click()
    wait_for(lambda: not ov.capsules_shown, STATE_TIMEOUT_S, "the capsules hidden")


@needs_chromium
@pytest.mark.browser
def test_screenshot_of_the_collision_replay(app, page, searched):
    """The colliding port replayed at its worst step with the capsules: the picture of
    docs/app_clearance.png (saved to /tmp/portopt_clearance.png)."""
    app.select(COLLIDING)
    wait_for(lambda: app.replay.has_clearance() and app.selected == COLLIDING, 90, "replay")
    tr = app.replay.traj
    i = int(np.argmin(tr["clearance"]))
    app.replay.capsules.value = True
    app.replay.time.value = round(i * tr["dt_s"], 6)
    wait_for(lambda: app.replay._frame == i, STATE_TIMEOUT_S, f"step {i}")
    assert app.replay.clearance.pair_rgb == INSIDE_RGB and app.replay.clearance.capsules_shown
    p = app.scene.torso.port(*COLLIDING)
    target = 0.5 * p + np.array([0.0, 0.0, 0.05])
    look_at(app, page, target, target + np.array([-0.35, -1.25, 0.55]))
    page.get_by_text("Selected port", exact=True).first.scroll_into_view_if_needed()
    wait_canvas_settled(page, app)
    page.screenshot(path="/tmp/portopt_clearance.png")
    assert math.isfinite(tr["clearance"][i]) and tr["clearance"][i] < 0


#: Issue 18 §1: the default case's port whose tool tip dips into kidney_right's sphere
#: in the cut, beside a port that crosses nothing (2 simulations, no resilience).
CROSSING_PORT = key(-0.1, 130.0)
ORGAN_REGION = (-0.1, -0.1, 0.05, 125.0, 130.0, 5.0)


@needs_chromium
@pytest.mark.browser
def test_a_port_whose_tool_crosses_an_organ_has_its_own_colour_and_says_which(app, page, searched):
    """Last in this module: it replaces the module's 4-port search with its own."""
    from portopt_core.clearance.summary import organ_infeasible
    from portopt_core.outputs.colours import ORGAN_RGB

    assert app.region.set_region(*ORGAN_REGION)
    app.run_search(resilience=False)
    wait_for(
        lambda: (
            app.state.document is not None
            and not app.state.running
            and app.state.port(CROSSING_PORT) is not None
        ),
        240,
        "the 2-port search",
    )
    bad = app.state.port(CROSSING_PORT)
    assert organ_infeasible(bad) and not collision_infeasible(bad), bad["reason"]
    assert bad["errors"]["organ"] == "kidney_right"
    assert bad["metrics"]["organ_clearance_m"] < -0.002
    wait_for(
        lambda: (
            tuple(app.markers.colours[app.markers.index(CROSSING_PORT)]) == ORGAN_RGB
        ),
        STATE_TIMEOUT_S,
        "the organ colour",
    )
    page.get_by_text("tool crosses an organ").first.wait_for(timeout=STATE_TIMEOUT_MS)
    app.select(CROSSING_PORT)
    panel = page.locator(".portopt-selected").first
    wait_for(
        lambda: "Organ clearance:" in (panel.text_content() or ""), STATE_TIMEOUT_S, "the organ row"
    )
    text = panel.text_content() or ""
    assert "inside the kidney_right" in text and "passes" in text and "(not ranked)" in text
    page.get_by_text("Selected port", exact=True).first.scroll_into_view_if_needed()
    page.screenshot(path="/tmp/portopt_organ_panel.png")
