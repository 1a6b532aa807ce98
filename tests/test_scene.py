"""Scene model: strict validation (message text), grids, port geometry, round trip."""

from __future__ import annotations

import copy
import json
import math
import os
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from portopt_core.case.io import default_scene, default_scene_path, load_scene, scene_from_json
from portopt_core.case.scene import (
    MAX_JSON_DEPTH,
    MAX_PORTS,
    MAX_SCENE_BYTES,
    SCHEMA,
    Organ,
    Region,
    RobotPlacement,
    Scene,
    TaskTiming,
    Torso,
    Tumor,
    scene_from_dict,
)
from portopt_core.errors import SceneError

Doc = dict[str, Any]


@pytest.fixture(scope="module")
def default_doc() -> Doc:
    return json.loads(default_scene_path().read_text(encoding="utf-8"))


def _set(path: str, value: Any) -> Callable[[Doc], None]:
    """A mutation that sets ``doc[a][b]...`` (path 'a.b.0') to ``value``."""

    def mutate(doc: Doc) -> None:
        keys: list[str | int] = [int(k) if k.isdigit() else k for k in path.split(".")]
        node: Any = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return mutate


def _delete(path: str) -> Callable[[Doc], None]:
    def mutate(doc: Doc) -> None:
        keys: list[str | int] = [int(k) if k.isdigit() else k for k in path.split(".")]
        node: Any = doc
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return mutate


def _both(*mutations: Callable[[Doc], None]) -> Callable[[Doc], None]:
    def mutate(doc: Doc) -> None:
        for m in mutations:
            m(doc)

    return mutate


def _rename(path: str, old: str, new: str) -> Callable[[Doc], None]:
    def mutate(doc: Doc) -> None:
        node: Any = doc
        for k in [k for k in path.split(".") if k]:
            node = node[int(k) if k.isdigit() else k]
        node[new] = node.pop(old)

    return mutate


BAD_INPUTS: list[tuple[str, Callable[[Doc], None], str]] = [
    ("negative radius", _set("torso.radius_m", -0.1), "torso.radius_m must be > 0, got -0.1"),
    (
        "string for a number",
        _set("torso.radius_m", "abc"),
        "torso.radius_m must be a number, got 'abc'",
    ),
    (
        "boolean for a number",
        _set("torso.radius_m", True),
        "torso.radius_m must be a number, got true",
    ),
    (
        "radius in centimetres",
        _set("torso.radius_m", 11),
        "torso.radius_m must be <= 1, got 11 (units: metres)",
    ),
    ("zero z step", _set("region.z_step_m", 0), "region.z_step_m must be > 0, got 0"),
    (
        "negative alpha step",
        _set("region.alpha_step_deg", -5),
        "region.alpha_step_deg must be > 0, got -5",
    ),
    (
        "empty z range",
        _both(_set("region.z_min_m", 0.1), _set("region.z_max_m", -0.1)),
        "region: z_min_m (0.1) must be <= z_max_m (-0.1)",
    ),
    (
        "empty alpha range",
        _both(_set("region.alpha_min_deg", 210), _set("region.alpha_max_deg", 90)),
        "region: alpha_min_deg (210) must be <= alpha_max_deg (90)",
    ),
    (
        "NaN in an organ centre",
        _set("organs.1.center_m.2", float("nan")),
        "organs[1].center_m must be a finite number, got NaN",
    ),
    (
        "Infinity for a length",
        _set("torso.length_m", float("inf")),
        "torso.length_m must be a finite number, got Infinity",
    ),
    (
        "-Infinity in the region",
        _set("region.z_min_m", float("-inf")),
        "region.z_min_m must be a finite number, got -Infinity",
    ),
    ("unknown key in torso", _set("torso.colour", "red"), "unknown key 'colour' in torso"),
    ("unknown key at top level", _set("foo", 1), "unknown key 'foo' at top level"),
    (
        "unknown key in an organ",
        _set("organs.0.mass_kg", 0.15),
        "unknown key 'mass_kg' in organs[0]",
    ),
    (
        "typo in a key",
        _rename("torso", "radius_m", "radius"),
        "unknown key 'radius' in torso (did you mean 'radius_m'?)",
    ),
    (
        "wrong schema version",
        _set("schema", "portopt.scene/3"),
        "schema must be 'portopt.scene/1' or 'portopt.scene/2', got 'portopt.scene/3'",
    ),
    ("missing schema", _delete("schema"), "missing key 'schema' at top level"),
    ("missing torso radius", _delete("torso.radius_m"), "missing key 'radius_m' in torso"),
    ("missing region", _delete("region"), "missing key 'region' at top level"),
    (
        "tumour outside the torso",
        _set("tumor.center_m", [0.9, 0.025, 0.12]),
        "tumor.center_m (0.9, 0.025, 0.12) must lie inside the torso cylinder",
    ),
    (
        "tumour beyond the torso's end",
        _set("tumor.center_m", [0.515, 0.30, 0.12]),
        "tumor.center_m (0.515, 0.3, 0.12) must lie inside the torso cylinder",
    ),
    (
        "tumour contour leaving the torso",
        _set("tumor.contour_radius_m", 0.1),
        "tumor.contour_radius_m (0.1): the contour must lie inside the torso cylinder",
    ),
    (
        "organ outside the torso",
        _set("organs.0.center_m", [0.50, -0.005, -0.5]),
        "organs[0].center_m (0.5, -0.005, -0.5) must lie inside the torso cylinder",
    ),
    (
        "region beyond the torso's half length",
        _set("region.z_max_m", 0.3),
        "region.z_max_m (0.3) must be within the torso's half length 0.25",
    ),
    (
        "region below the torso's half length",
        _set("region.z_min_m", -0.26),
        "region.z_min_m (-0.26) must be within the torso's half length 0.25",
    ),
    (
        "alpha span of a full turn",
        _both(_set("region.alpha_min_deg", 0), _set("region.alpha_max_deg", 360)),
        "region: alpha span alpha_max_deg - alpha_min_deg (360) must be < 360 degrees",
    ),
    (
        "z step larger than the span",
        _set("region.z_step_m", 0.5),
        "region.z_step_m (0.5) must not be larger than the span z_max_m - z_min_m (0.3)",
    ),
    (
        "alpha step larger than the span",
        _set("region.alpha_step_deg", 180),
        "region.alpha_step_deg (180) must not be larger than the span",
    ),
    (
        "too many ports",
        _set("region.alpha_step_deg", 0.001),
        "region: 840007 ports is too many (limit 20000)",
    ),
    (
        "two-value centre",
        _set("torso.center_m", [0.55, 0.0]),
        "torso.center_m must have 3 values, got 2",
    ),
    (
        "four-value normal",
        _set("tumor.plane_normal", [0, 0, 1, 0]),
        "tumor.plane_normal must have 3 values, got 4",
    ),
    (
        "string inside a vector",
        _set("torso.center_m", [0.55, "x", 0.1]),
        "torso.center_m must be a list of 3 numbers, got [0.55, 'x', 0.1]",
    ),
    (
        "number for a vector",
        _set("torso.axis", 1.0),
        "torso.axis must be a list of 3 numbers, got 1.0",
    ),
    ("zero axis", _set("torso.axis", [0, 0, 0]), "torso.axis must not be the zero vector"),
    (
        "zero plane normal",
        _set("tumor.plane_normal", [0.0, 0.0, 0.0]),
        "tumor.plane_normal must not be the zero vector",
    ),
    (
        "alpha zero not perpendicular to the axis",
        _set("torso.alpha_zero_direction", [1, 1, 0]),
        "torso.alpha_zero_direction must be perpendicular to torso.axis",
    ),
    ("no organs", _set("organs", []), "organs must hold at least 1 organ, got 0"),
    ("organs not a list", _set("organs", {"a": 1}), "organs must be a list, got {'a': 1}"),
    (
        "duplicate organ names",
        _set("organs.1.name", "kidney_right"),
        "organs[1].name 'kidney_right' is already used by organs[0]",
    ),
    ("empty organ name", _set("organs.0.name", ""), "organs[0].name must not be empty"),
    ("blank organ name", _set("organs.0.name", "  "), "organs[0].name must not be empty"),
    ("organ radius zero", _set("organs.0.radius_m", 0), "organs[0].radius_m must be > 0, got 0"),
    ("empty scene name", _set("name", ""), "name must not be empty"),
    ("description not text", _set("description", 5), "description must be a string, got 5"),
    ("zero dt", _set("task.dt_s", 0), "task.dt_s must be > 0, got 0"),
    ("negative duration", _set("task.cut_s", -1), "task.cut_s must be > 0, got -1"),
    (
        "duration not a whole number of steps",
        _set("task.insert_s", 2.005),
        "task.insert_s (2.005) must be a whole number of dt_s (0.01) steps",
    ),
    (
        "too many steps",
        _set("task.dt_s", 1e-5),
        "task: insert_s / dt_s = 200000 steps is too many (limit 100000 per phase)",
    ),
    ("unknown key in task", _set("task.speed", 2), "unknown key 'speed' in task"),
    (
        "robot rpy with two values",
        _set("robot.base_rpy_deg", [0, 0]),
        "robot.base_rpy_deg must have 3 values, got 2",
    ),
    ("empty robot name", _set("robot.name", ""), "robot.name must not be empty"),
    # ---- physical ranges: every number has a finite, sensible range
    (
        "torso centre in centimetres",
        _set("torso.center_m", [55, 0, 10]),
        "torso.center_m[0] must be <= 5, got 55 (units: metres)",
    ),
    (
        "robot base far below",
        _set("robot.base_xyz_m", [0, 0, -7]),
        "robot.base_xyz_m[2] must be >= -5, got -7 (units: metres)",
    ),
    (
        "robot yaw of two turns",
        _set("robot.base_rpy_deg", [0, 0, 720]),
        "robot.base_rpy_deg[2] must be <= 360, got 720 (units: degrees)",
    ),
    (
        "alpha beyond a turn",
        _set("region.alpha_min_deg", -400),
        "region.alpha_min_deg must be >= -360, got -400 (units: degrees)",
    ),
    (
        "region z in centimetres",
        _set("region.z_max_m", 15),
        "region.z_max_m must be <= 1.5, got 15 (units: metres)",
    ),
    (
        "integer too large for a float",
        _set("region.z_min_m", -(10**400)),
        "region.z_min_m must be >= -1.5, got -<integer of about 401 digits>",
    ),
    (
        "subnormal z step",
        _set("region.z_step_m", 5e-324),
        "region: inf ports is too many (limit 20000)",
    ),
    (
        "subnormal control period",
        _set("task.dt_s", 5e-324),
        "task: insert_s / dt_s = inf steps is too many (limit 100000 per phase)",
    ),
    # ---- geometry sanity
    (
        "robot base inside the torso",
        _set("robot.base_xyz_m", [0.55, 0.1, 0.1]),
        "robot.base_xyz_m (0.55, 0.1, 0.1) must lie outside the torso cylinder",
    ),
    # ---- sizes and text
    (
        "too many organs",
        _set(
            "organs",
            [{"name": f"o{i}", "center_m": [0.55, 0, 0.1], "radius_m": 0.01} for i in range(33)],
        ),
        "organs must hold at most 32 organs, got 33",
    ),
    (
        "a huge list",
        _set("torso.center_m", [0.0] * 100),
        "torso.center_m must be a short list (at most 32 organs, 3 values per vector), got 100",
    ),
    ("name too long", _set("name", "x" * 201), "name must be at most 200 characters, got 201"),
    (
        "description too long",
        _set("description", "x" * 10_001),
        "description must be at most 10000 characters, got 10001",
    ),
    (
        "line break in the name",
        _set("name", "a\nb"),
        "name must not contain control characters, got 'a\\nb' (character U+000A)",
    ),
    (
        "NUL in an organ name",
        _set("organs.0.name", "kid\x00ney"),
        "organs[0].name must not contain control characters",
    ),
    ("NaN for a name", _set("name", float("nan")), "name must be a string, got NaN"),
    (
        "NaN under an unknown key is an unknown key",
        _set("torso.colour", float("nan")),
        "unknown key 'colour' in torso",
    ),
    (
        "unknown key with a line break",
        _set("torso.col\nour", 1),
        "unknown key 'col\\nour' in torso",
    ),
]


@pytest.mark.parametrize(
    ("mutation", "expected"),
    [pytest.param(m, e, id=i) for i, m, e in BAD_INPUTS],
)
def test_bad_input_is_refused_with_a_message_naming_the_field(
    default_doc: Doc, mutation: Callable[[Doc], None], expected: str
) -> None:
    doc = copy.deepcopy(default_doc)
    mutation(doc)
    with pytest.raises(SceneError) as info:
        scene_from_dict(doc)
    message = str(info.value)
    assert expected in message
    assert "\n" not in message


def test_document_that_is_not_an_object_is_refused() -> None:
    with pytest.raises(SceneError, match="scene document must be a JSON object, got"):
        scene_from_dict([1, 2, 3])  # type: ignore[arg-type]


def test_validation_does_not_modify_the_document(default_doc: Doc) -> None:
    doc = copy.deepcopy(default_doc)
    doc["torso"]["axis"] = [0, 2, 0]
    before = copy.deepcopy(doc)
    scene_from_dict(doc)
    assert doc == before


def test_single_row_region_is_allowed(default_doc: Doc) -> None:
    doc = copy.deepcopy(default_doc)
    doc["region"].update(z_min_m=0.05, z_max_m=0.05, alpha_min_deg=120, alpha_max_deg=120)
    region = scene_from_dict(doc).region
    assert region.ports() == [(0.05, 120.0)]


def test_region_of_exactly_the_port_limit_is_allowed(default_doc: Doc) -> None:
    doc = copy.deepcopy(default_doc)
    # 1 z value x 20000 alpha values: 0, 0.01, ..., 199.99.
    doc["region"].update(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=0, alpha_max_deg=199.99, alpha_step_deg=0.01
    )
    assert scene_from_dict(doc).region.size == MAX_PORTS


# ---- the default scene ----------------------------------------------------------------


def test_default_scene_has_175_ports_7_z_by_25_alpha() -> None:
    region = default_scene().region
    assert region.n_z == 7 and region.n_alpha == 25
    assert len(region.ports()) == 175


def test_default_scene_is_the_papers_case() -> None:
    s = default_scene()
    assert s.tumor.contour_radius_m == pytest.approx(0.012)
    assert [o.name for o in s.organs] == ["kidney_right", "kidney_left"]
    right, left = s.organs
    # Head towards +y, supine: the patient's right is -x (towards the robot) and the right
    # kidney sits lower (towards the feet, -y) than the left one.
    assert right.center_m[0] < left.center_m[0]
    assert right.center_m[1] < left.center_m[1]
    assert 0.09 <= np.linalg.norm(right.center_m - left.center_m) <= 0.105
    for organ in s.organs:  # posterior: below the torso axis, towards the table
        assert organ.center_m[2] < s.torso.center_m[2]
        assert organ.radius_m == pytest.approx(0.05)
    # The tumour is near the right kidney but outside its bounding sphere.
    d = np.linalg.norm(s.tumor.center_m - right.center_m)
    assert right.radius_m < d < 2 * right.radius_m
    assert s.task.insert_steps == 200 and s.task.orient_steps == 150 and s.task.cut_steps == 300
    assert s.robot.name == "kuka_iiwa14_iges"


def test_default_scene_path_is_in_assets() -> None:
    path = default_scene_path()
    assert path.is_file()
    assert path.parts[-3:] == ("assets", "scenes", "default.json")


# ---- grids ----------------------------------------------------------------------------


def test_grid_is_inclusive_and_robust_to_round_off() -> None:
    r = Region(-0.15, 0.15, 0.05, 90, 210, 5)
    z = r.z_values()
    assert len(z) == 7
    assert z.tolist() == [-0.15, -0.1, -0.05, 0.0, 0.05, 0.1, 0.15]
    assert r.alpha_values().tolist() == [float(a) for a in range(90, 211, 5)]
    # 0.3 / 0.1 is 2.9999999999999996 in floating point: the end point stays in.
    assert Region(0.0, 0.3, 0.1, 0, 0, 1).z_values().tolist() == [0.0, 0.1, 0.2, 0.3]


def test_grid_without_the_end_point_on_it_stops_below_the_end() -> None:
    assert Region(0.0, 0.1, 0.03, 0, 0, 1).z_values().tolist() == [0.0, 0.03, 0.06, 0.09]


def test_ports_are_row_major_z_outer_alpha_inner() -> None:
    ports = Region(-0.05, 0.05, 0.05, 90, 100, 5).ports()
    assert ports[:4] == [(-0.05, 90.0), (-0.05, 95.0), (-0.05, 100.0), (0.0, 90.0)]
    assert len(ports) == 9
    assert all(isinstance(z, float) and isinstance(a, float) for z, a in ports)


# ---- torso geometry -------------------------------------------------------------------


def test_alpha_90_is_the_top_of_the_torso() -> None:
    t = default_scene().torso  # axis +y, e0 = +x
    top = t.port(0.0, 90.0)
    np.testing.assert_allclose(top, t.center_m + [0.0, 0.0, t.radius_m], atol=1e-12)
    assert top[2] == pytest.approx(t.center_m[2] + t.radius_m)


def test_alpha_180_is_the_flank_facing_the_robot_and_z_runs_along_the_axis() -> None:
    t = default_scene().torso
    np.testing.assert_allclose(t.port(0.1, 180.0), [0.55 - 0.11, 0.1, 0.10], atol=1e-12)
    np.testing.assert_allclose(t.port(-0.15, 0.0), [0.55 + 0.11, -0.15, 0.10], atol=1e-12)


def test_frame_is_a_right_handed_rotation_with_e1_equal_e0_cross_axis() -> None:
    axis = np.array([0.0, 0.6, 0.8])
    e0 = np.array([1.0, 0.0, 0.0])
    t = Torso([0.1, 0.2, 0.3], axis, e0, 0.1, 0.4)
    R = t.frame()
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 0], e0)
    np.testing.assert_allclose(R[:, 1], axis)
    np.testing.assert_allclose(R[:, 2], np.cross(e0, axis), atol=1e-12)


@pytest.mark.parametrize("alpha", [0.0, 37.5, 90.0, 200.0, -45.0])
def test_normal_is_unit_perpendicular_to_axis_and_port_is_on_the_surface(alpha: float) -> None:
    t = default_scene().torso
    n = t.normal(alpha)
    assert np.linalg.norm(n) == pytest.approx(1.0)
    assert abs(n @ t.axis) < 1e-12
    a = math.radians(alpha)
    np.testing.assert_allclose(n, [math.cos(a), 0.0, math.sin(a)], atol=1e-12)
    z, radial = t.axial_radial(t.port(0.07, alpha))
    assert z == pytest.approx(0.07) and radial == pytest.approx(t.radius_m)


def test_contains_respects_radius_length_and_margin() -> None:
    t = default_scene().torso
    c = t.center_m
    assert t.contains(c)
    assert t.contains(c + [0.0, 0.0, 0.109])
    assert not t.contains(c + [0.0, 0.0, 0.111])
    assert not t.contains(c + [0.0, 0.26, 0.0])
    assert not t.contains(c + [0.0, 0.0, 0.105], margin_m=0.01)
    assert t.contains(c + [0.0, 0.0, 0.115], margin_m=-0.01)
    mask = t.contains_many(np.array([c, c + [1.0, 0.0, 0.0]]))
    assert mask.tolist() == [True, False]


def test_directions_are_normalised_on_load(default_doc: Doc) -> None:
    doc = copy.deepcopy(default_doc)
    doc["torso"]["axis"] = [0, 2, 0]
    doc["torso"]["alpha_zero_direction"] = [3, 0, 0]
    s = scene_from_dict(doc)
    assert s.torso.axis.tolist() == [0.0, 1.0, 0.0]
    assert s.torso.alpha_zero_direction.tolist() == [1.0, 0.0, 0.0]
    assert np.linalg.norm(s.tumor.plane_normal) == pytest.approx(1.0, abs=1e-15)


def test_arrays_of_a_scene_are_read_only() -> None:
    s = default_scene()
    with pytest.raises(ValueError):
        s.torso.center_m[0] = 1.0


# ---- tumour ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "normal", [[0.218, 0.436, 0.873], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.95, 0.3, 0.0]]
)
def test_plane_basis_is_orthonormal_in_plane_and_right_handed(normal: list[float]) -> None:
    tumor = Tumor([0.5, 0.0, 0.1], 0.012, normal)
    u, v = tumor.plane_basis()
    n = tumor.plane_normal
    assert np.linalg.norm(u) == pytest.approx(1.0) and np.linalg.norm(v) == pytest.approx(1.0)
    assert abs(u @ n) < 1e-12 and abs(v @ n) < 1e-12 and abs(u @ v) < 1e-12
    np.testing.assert_allclose(np.cross(u, v), n, atol=1e-12)
    u2, v2 = Tumor([0.5, 0.0, 0.1], 0.012, normal).plane_basis()
    assert u.tolist() == u2.tolist() and v.tolist() == v2.tolist()


def test_plane_basis_u_is_world_x_projected_on_the_plane() -> None:
    tumor = Tumor([0.0, 0.0, 0.0], 0.01, [0.0, 0.0, 1.0])
    u, v = tumor.plane_basis()
    np.testing.assert_allclose(u, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(v, [0.0, 1.0, 0.0])


def test_contour_is_a_closed_circle_in_the_plane_starting_along_u() -> None:
    tumor = default_scene().tumor
    u, v = tumor.plane_basis()
    pts = tumor.contour(41)
    assert pts.shape == (41, 3)
    np.testing.assert_allclose(pts[0], tumor.center_m + tumor.contour_radius_m * u, atol=1e-15)
    np.testing.assert_array_equal(pts[-1], pts[0])
    d = pts - tumor.center_m
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), tumor.contour_radius_m, atol=1e-15)
    np.testing.assert_allclose(d @ tumor.plane_normal, 0.0, atol=1e-15)
    # A quarter of the way round it points along v.
    np.testing.assert_allclose(pts[10], tumor.center_m + tumor.contour_radius_m * v, atol=1e-15)
    open_pts = tumor.contour(40, closed=False)
    np.testing.assert_allclose(open_pts, pts[:40], atol=1e-15)


def test_contour_needs_at_least_two_points() -> None:
    with pytest.raises(SceneError, match="n >= 2"):
        default_scene().tumor.contour(1)


# ---- robot and task -------------------------------------------------------------------


def test_base_transform_uses_urdf_rpy_and_metres() -> None:
    T = RobotPlacement(base_xyz_m=[0.1, -0.2, 0.3], base_rpy_deg=[0.0, 0.0, 90.0]).base_transform()
    np.testing.assert_allclose(T[:3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(T[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    R = RobotPlacement(base_rpy_deg=[30.0, 20.0, 10.0]).base_rotation()
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(RobotPlacement().base_transform(), np.eye(4))


def test_task_steps_are_whole_numbers() -> None:
    task = TaskTiming(dt_s=0.02, insert_s=1.0, orient_s=0.5, cut_s=2.0)
    assert (task.insert_steps, task.orient_steps, task.cut_steps) == (50, 25, 100)


# ---- programmatic construction is validated too ----------------------------------------


def test_dataclasses_validate_on_construction() -> None:
    with pytest.raises(SceneError, match=r"torso.radius_m must be > 0, got -1"):
        Torso([0, 0, 0], [0, 1, 0], [1, 0, 0], -1, 0.5)
    with pytest.raises(SceneError, match=r"organ.radius_m must be > 0, got 0"):
        Organ("k", [0, 0, 0], 0)
    with pytest.raises(SceneError, match=r"region.z_step_m must be a number, got 'a'"):
        Region(0, 0, "a", 0, 0, 1)  # type: ignore[arg-type]
    s = default_scene()
    with pytest.raises(SceneError, match="organs must hold at least 1 organ, got 0"):
        Scene(s.name, s.torso, (), s.tumor, s.region, s.robot, s.task)


# ---- with_region ----------------------------------------------------------------------


def test_angles_within_one_turn_are_taken_as_given_and_beyond_it_refused() -> None:
    from portopt_core.case.scene import ALPHA_LIMIT_DEG, check_alpha_deg
    from portopt_core.errors import InputError

    for a in (-360.0, -90.0, 0.0, 280.0, 360.0):
        assert check_alpha_deg(a, "--alpha") == a
    for a in (-360.5, 1000.0, float("nan"), float("inf")):
        with pytest.raises(InputError, match=r"^--alpha must be within -360\.\.360 degrees"):
            check_alpha_deg(a, "--alpha")
    # The scene's own schema uses the same limit.
    from portopt_core.case.scene import SCHEMA_JSON

    reg = SCHEMA_JSON["properties"]["region"]["properties"]
    assert reg["alpha_min_deg"]["minimum"] == -ALPHA_LIMIT_DEG
    assert reg["alpha_max_deg"]["maximum"] == ALPHA_LIMIT_DEG


def test_with_region_overrides_and_revalidates() -> None:
    s = default_scene()
    t = s.with_region(z_min_m=-0.05, alpha_step_deg=10, z_max_m=None)
    assert t.region.z_min_m == -0.05 and t.region.z_max_m == 0.15
    assert t.region.size == 5 * 13
    assert s.region.size == 175  # unchanged
    assert t.torso == s.torso and t.organs == s.organs


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        ({"z_step_m": 0}, "region.z_step_m must be > 0, got 0"),
        ({"z_max_m": 0.3}, "region.z_max_m (0.3) must be within the torso's half length 0.25"),
        ({"z_min_m": 0.2, "z_max_m": 0.1}, "region: z_min_m (0.2) must be <= z_max_m (0.1)"),
        ({"alpha_min_deg": "x"}, "region.alpha_min_deg must be a number, got 'x'"),
        ({"alpha_min_deg": float("nan")}, "region.alpha_min_deg must be a finite number, got NaN"),
        ({"z_stp_m": 0.1}, "unknown key 'z_stp_m' in region (did you mean 'z_step_m'?)"),
        # One angle rule everywhere (issue 9.4): beyond one turn is refused, not wrapped.
        (
            {"alpha_min_deg": 1000, "alpha_max_deg": 1000},
            "region.alpha_min_deg must be within -360..360 degrees, got 1000",
        ),
        ({"alpha_min_deg": -400}, "region.alpha_min_deg must be within -360..360 degrees"),
    ],
)
def test_with_region_errors_name_the_region_field(overrides: dict[str, Any], expected: str) -> None:
    with pytest.raises(SceneError) as info:
        default_scene().with_region(**overrides)
    assert expected in str(info.value)


# ---- serialisation --------------------------------------------------------------------


def test_round_trip_through_to_dict_and_json_is_exact() -> None:
    s = default_scene()
    doc = s.to_dict()
    assert doc["schema"] == SCHEMA
    back = scene_from_dict(json.loads(json.dumps(doc)))
    assert back == s
    assert back.to_dict() == doc
    assert back.hash() == s.hash()
    assert hash(back) == hash(s)


def test_optional_sections_default_and_round_trip(default_doc: Doc) -> None:
    doc = copy.deepcopy(default_doc)
    for key in ("robot", "task", "description"):
        del doc[key]
    s = scene_from_dict(doc)
    assert s.robot == RobotPlacement() and s.task == TaskTiming() and s.description == ""
    assert scene_from_dict(s.to_dict()) == s


def test_hash_is_16_hex_digits_and_tracks_content() -> None:
    s = default_scene()
    h = s.hash()
    assert len(h) == 16 and int(h, 16) >= 0
    assert s.with_region(z_step_m=0.1).hash() != h
    assert s.with_region().hash() == h


# ---- files ----------------------------------------------------------------------------


def test_missing_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    with pytest.raises(SceneError, match="scene file not found: .*x.json"):
        load_scene(path)


def test_invalid_json_names_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "x.json"
    path.write_text('{\n  "schema": "portopt.scene/1",\n    oops\n}\n', encoding="utf-8")
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert f"scene file {path} is not valid JSON: line 3 column 5: " in str(info.value)


def test_an_unterminated_string_is_said_whole_with_where_it_starts(tmp_path: Path) -> None:
    # Python says "Unterminated string starting at": after "line L column C:" that read as
    # if the message were cut off (issue 9.6.9).
    path = tmp_path / "x.json"
    path.write_text('{"schema": "portopt.scene/1", "name": "abc', encoding="utf-8")
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value).endswith("line 1 column 39: Unterminated string (it starts there)")


def test_duplicate_keys_in_a_file_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "dup.json"
    path.write_text('{"schema": "portopt.scene/1", "schema": "portopt.scene/1"}', encoding="utf-8")
    with pytest.raises(SceneError, match="duplicate key 'schema'"):
        load_scene(path)


def test_nan_literal_in_a_file_is_refused(tmp_path: Path) -> None:
    text = (
        default_scene_path()
        .read_text(encoding="utf-8")
        .replace('"radius_m": 0.11', '"radius_m": NaN')
    )
    path = tmp_path / "nan.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SceneError, match="torso.radius_m must be a finite number, got NaN"):
        load_scene(path)


def test_saved_scene_loads_back(tmp_path: Path) -> None:
    s = default_scene().with_region(alpha_min_deg=120)
    path = tmp_path / "s.json"
    path.write_text(s.to_json(), encoding="utf-8")
    assert load_scene(path) == s


def test_scene_pickles_for_worker_processes() -> None:
    s = default_scene()
    assert pickle.loads(pickle.dumps(s)) == s


# ---- directions -----------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1e300, 1e-300, 5e-324, 3.0])
def test_any_finite_non_zero_direction_is_normalised_exactly(
    default_doc: Doc, scale: float
) -> None:
    doc = copy.deepcopy(default_doc)
    doc["torso"]["axis"] = [0.0, scale, 0.0]
    doc["tumor"]["plane_normal"] = [scale, scale, 0.0]
    s = scene_from_dict(doc)
    assert s.torso.axis.tolist() == [0.0, 1.0, 0.0]
    assert np.linalg.norm(s.tumor.plane_normal) == pytest.approx(1.0, abs=1e-15)
    assert s.tumor.plane_normal[0] == pytest.approx(math.sqrt(0.5), abs=1e-15)


# ---- scene_from_json: the reader of files and uploads ---------------------------------


def test_scene_from_json_reads_text_and_bytes_and_a_byte_order_mark() -> None:
    s = default_scene()
    text = s.to_json()
    assert scene_from_json(text) == s
    assert scene_from_json(text.encode("utf-8")) == s
    assert scene_from_json(b"\xef\xbb\xbf" + text.encode("utf-8")) == s
    assert scene_from_json("\ufeff" + text) == s


def _padded(size: int, char: str = " ") -> str:
    """The default scene's JSON padded with whitespace (or a long description) to size bytes."""
    text = default_scene().to_json()
    return text + char * (size - len(text.encode("utf-8")))


def test_size_limit_is_inclusive_and_counts_utf8_bytes() -> None:
    assert len(_padded(MAX_SCENE_BYTES).encode()) == MAX_SCENE_BYTES
    assert scene_from_json(_padded(MAX_SCENE_BYTES)) == default_scene()
    for payload in (_padded(MAX_SCENE_BYTES + 1), _padded(MAX_SCENE_BYTES + 1).encode()):
        with pytest.raises(
            SceneError, match=r"<upload> is too large: 1048577 bytes \(limit 1048576"
        ):
            scene_from_json(payload)
    # 2-byte characters: fewer characters than the limit, more bytes.
    doc = default_scene().to_dict()
    doc["description"] = "é" * (MAX_SCENE_BYTES // 2)
    text = json.dumps(doc, ensure_ascii=False)
    assert len(text) < MAX_SCENE_BYTES < len(text.encode("utf-8"))
    with pytest.raises(SceneError, match="is too large"):
        scene_from_json(text)


def _nested_description(depth: int) -> str:
    """The default scene with its description replaced by lists nested ``depth`` deep."""
    doc = default_scene().to_dict()
    text = json.dumps(doc)
    return text.replace(json.dumps(doc["description"]), "[" * depth + "]" * depth)


def test_nesting_deeper_than_the_limit_is_refused_before_parsing() -> None:
    # The whole document is one level; the description adds `depth` more.
    ok = _nested_description(MAX_JSON_DEPTH - 1)
    with pytest.raises(SceneError, match="description must be a string, got"):
        scene_from_json(ok)
    for depth in (MAX_JSON_DEPTH, 10_000, 400_000):
        with pytest.raises(SceneError) as info:
            scene_from_json(_nested_description(depth))
        assert str(info.value) == (
            f"<upload> is nested too deeply: {depth + 1} levels of lists/objects "
            f"(limit {MAX_JSON_DEPTH}; a scene nests 4 deep)"
        )
    with pytest.raises(SceneError, match="nested too deeply: 500000 levels"):
        scene_from_json("[" * 500_000)  # never closed


@pytest.mark.parametrize(
    "description",
    [
        "[" * 5000,
        "{[" * 2000,
        'say \\"[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[\\" twice',
        "ends with a backslash \\\\",
    ],
    ids=["brackets", "braces", "escaped quotes", "trailing backslash"],
)
def test_brackets_inside_strings_do_not_count_as_nesting(description: str) -> None:
    doc = default_scene().to_dict()
    doc["description"] = json.loads(f'"{description}"')
    text = json.dumps(doc)
    if "backslash" in description:
        text = text.replace('"name"', '"[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[": 1, "name"')
        with pytest.raises(SceneError, match="unknown key"):
            scene_from_json(text)
    else:
        assert scene_from_json(text).description == doc["description"]


def test_a_parser_recursion_error_is_reported_as_a_depth_error() -> None:
    # Within the limit for the scan, but the interpreter's stack is nearly used up (as in
    # a deep call chain of a host application): the parser stops, the message says why.
    import inspect
    import sys

    text = _nested_description(MAX_JSON_DEPTH - 2)
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(len(inspect.stack(0)) + 20)
    try:
        with pytest.raises(SceneError) as info:
            scene_from_json(text)
    finally:
        sys.setrecursionlimit(old)
    assert str(info.value) == "<upload> is nested too deeply (limit 32 levels of lists/objects)"


@pytest.mark.parametrize(
    ("payload", "expected"),
    [
        (b"\xff{}", "<upload> is not valid JSON: not UTF-8 text (invalid start byte at byte 0)"),
        (b"", "<upload> is not valid JSON: line 1 column 1: Expecting value"),
        ('{"a": 1, "a": 2}', "<upload> is not valid JSON: duplicate key 'a'"),
        ('{"schema": NaN}', "schema must be 'portopt.scene/1' or 'portopt.scene/2', got NaN"),
        (42, "<upload>: a scene must be JSON text, got int"),
    ],
)
def test_scene_from_json_refuses_bad_text_with_one_line(payload: Any, expected: str) -> None:
    with pytest.raises(SceneError) as info:
        scene_from_json(payload)
    assert str(info.value) == expected


@pytest.mark.parametrize(
    ("literal", "expected"),
    [
        ("NaN", "torso.radius_m must be a finite number, got NaN"),
        ("-Infinity", "torso.radius_m must be a finite number, got -Infinity"),
        ("1e999", "torso.radius_m must be a finite number, got 1e999 (too large for a float)"),
        ("9" * 5000, "torso.radius_m must be a finite number, got 9999999999"),
    ],
)
def test_number_literals_no_float_holds_are_refused_naming_the_field(
    literal: str, expected: str
) -> None:
    text = default_scene().to_json().replace('"radius_m": 0.11', f'"radius_m": {literal}')
    with pytest.raises(SceneError) as info:
        scene_from_json(text)
    assert str(info.value).startswith(expected)


def test_source_names_with_control_characters_stay_on_one_line() -> None:
    with pytest.raises(SceneError) as info:
        scene_from_json(b"{", source="evil\nname\x1b[31m.json")
    message = str(info.value)
    assert "\n" not in message and "\x1b" not in message
    assert message.startswith("evil\\nname\\x1b[31m.json is not valid JSON")


# ---- load_scene: files ------------------------------------------------------------------


def test_oversized_file_is_refused_from_its_size_without_reading_it(tmp_path: Path) -> None:
    path = tmp_path / "big.json"
    with open(path, "wb") as f:
        f.truncate(64 * MAX_SCENE_BYTES)  # sparse: 64 MiB that take no disk space
    with pytest.raises(SceneError) as info:
        load_scene(path)
    assert str(info.value) == (
        f"scene file {path} is too large: {64 * MAX_SCENE_BYTES} bytes "
        f"(limit {MAX_SCENE_BYTES} bytes; a scene is a few kilobytes)"
    )


def test_special_files_are_refused_without_blocking(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)  # opening it for reading would block until a writer comes
    with pytest.raises(SceneError, match=f"scene file {fifo} is not a regular file"):
        load_scene(fifo)
    with pytest.raises(SceneError, match="scene file /dev/zero is not a regular file"):
        load_scene("/dev/zero")  # endless: reading it whole would never end
    with pytest.raises(SceneError, match=f"scene file {tmp_path} is a directory, not a file"):
        load_scene(tmp_path)
    with pytest.raises(SceneError, match="cannot read scene file a\\\\x00b.json"):
        load_scene("a\x00b.json")


def test_load_scene_and_scene_from_json_agree(tmp_path: Path) -> None:
    path = tmp_path / "s.json"
    text = default_scene().to_json().replace('"radius_m": 0.11', '"radius_m": -1')
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SceneError) as from_file:
        load_scene(path)
    with pytest.raises(SceneError) as from_text:
        scene_from_json(text, source=f"scene file {path}")
    assert str(from_file.value) == str(from_text.value) == "torso.radius_m must be > 0, got -1"
