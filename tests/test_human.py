"""The display body: posed supine, fitted to the scene's torso cylinder, on the table.

Measured on the default scene (example-robot-data 6.0 human, q = neutral): fitted model
radius 0.1051 m (scale 1.046 to the scene's 0.11 m), skin RMS 1.1 cm; median
|distance to axis − radius| of the posed torso+abdomen vertices 0.0095 m, 65 % of them
within 2 cm; the back 9.2 mm below the cylinder's bottom.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from portopt_core.case.body import (
    MAX_FACES,
    RENAL_LEVEL_M,
    TORSO_PARTS,
    BodyPart,
    body_pose,
    fit_torso_cylinder,
    patient_body,
    points_inside,
    posed_torso_mesh,
    table_mesh,
    table_top_m,
)
from portopt_core.case.io import default_scene
from portopt_core.case.scene import Scene, Torso


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene()


@pytest.fixture(scope="module")
def body(scene: Scene) -> dict[str, trimesh.Trimesh]:
    return {p.name: p.mesh for p in patient_body(scene)}


def _centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.asarray(mesh.vertices).mean(axis=0)


def test_body_parts_are_named_coloured_world_meshes_of_browser_size(scene: Scene) -> None:
    parts = patient_body(scene)
    assert all(isinstance(p, BodyPart) for p in parts)
    assert len({p.name for p in parts}) == len(parts)
    assert set(TORSO_PARTS) <= {p.name for p in parts}
    assert all(len(p.color) == 3 and all(0 <= c <= 255 for c in p.color) for p in parts)
    assert all(np.isfinite(p.mesh.vertices).all() for p in parts)
    assert sum(len(p.mesh.faces) for p in parts) <= MAX_FACES


def test_posed_torso_lies_in_the_cylinders_radius_band(scene: Scene) -> None:
    # Measured: median 0.0095 m, 65 % within 2 cm (the caps and the flat chest are off it).
    torso = posed_torso_mesh(scene)
    _, radial = scene.torso.axial_radial(torso.vertices)
    off = np.abs(radial - scene.torso.radius_m)
    assert np.median(off) < 0.02
    assert np.mean(off < 0.02) > 0.6


def test_refitting_the_posed_torso_gives_back_the_scene_cylinder(
    scene: Scene, body: dict[str, trimesh.Trimesh]
) -> None:
    fit = fit_torso_cylinder([body[n] for n in TORSO_PARTS])  # axis from PCA this time
    assert fit.radius_m == pytest.approx(scene.torso.radius_m, abs=5e-4)
    assert abs(fit.axis @ scene.torso.axis) > 0.999
    _, off_axis = scene.torso.axial_radial(fit.center_m)
    assert off_axis < 5e-3
    assert fit.rms_m < 0.015  # measured 1.1 cm


def test_back_rests_on_the_table_at_the_cylinders_bottom(scene: Scene) -> None:
    torso = posed_torso_mesh(scene)
    top = table_top_m(scene)
    assert torso.vertices[:, 2].min() == pytest.approx(top, abs=1e-9)
    bottom = scene.torso.center_m[2] - scene.torso.radius_m
    assert abs(top - bottom) < 0.01  # measured 9.2 mm
    table = table_mesh(scene)
    assert table.bounds[1, 2] == pytest.approx(top, abs=1e-9)
    assert table.is_watertight


def test_table_is_under_the_whole_body(scene: Scene, body: dict[str, trimesh.Trimesh]) -> None:
    lo, hi = table_mesh(scene).bounds
    verts = np.vstack([m.vertices for m in body.values()])
    assert (verts[:, :2] >= lo[:2]).all() and (verts[:, :2] <= hi[:2]).all()
    # The table top is under the trunk; nothing of the trunk goes through it.
    assert (posed_torso_mesh(scene).vertices[:, 2] >= hi[2] - 1e-9).all()


def test_head_and_feet_are_beyond_the_torso_ends(
    scene: Scene, body: dict[str, trimesh.Trimesh]
) -> None:
    half = scene.torso.half_length_m
    head_z, _ = scene.torso.axial_radial(body["middle_head_0"].vertices)
    assert head_z.min() > half  # head towards +axis
    for foot in ("left_foot_0", "right_foot_0"):
        foot_z, _ = scene.torso.axial_radial(body[foot].vertices)
        assert foot_z.max() < -half


def test_patient_lies_on_the_back_face_and_toes_up(
    scene: Scene, body: dict[str, trimesh.Trimesh]
) -> None:
    pose = body_pose(scene)
    np.testing.assert_allclose(pose.rotation[:, 0], [0.0, 0.0, 1.0], atol=1e-12)  # anterior
    foot = body["right_foot_0"].vertices
    ankle_height = np.median(body["right_lowerleg_0"].vertices[:, 2])
    assert foot[:, 2].max() > ankle_height + 0.1  # toes point up


def test_kidney_names_match_the_patients_sides(
    scene: Scene, body: dict[str, trimesh.Trimesh]
) -> None:
    """Supine, head towards +y: the patient's right is −x. The right kidney is on the
    side of the right hand, and sits lower (towards the feet) than the left one."""
    cx = scene.torso.center_m[0]
    right_hand, left_hand = _centroid(body["right_hand_0"]), _centroid(body["left_hand_0"])
    right, left = scene.organ("kidney_right"), scene.organ("kidney_left")
    assert np.sign(right.center_m[0] - cx) == np.sign(right_hand[0] - cx) == -1
    assert np.sign(left.center_m[0] - cx) == np.sign(left_hand[0] - cx) == 1
    assert right.center_m @ scene.torso.axis < left.center_m @ scene.torso.axis


def test_kidneys_and_tumour_are_inside_the_posed_torso(
    scene: Scene, body: dict[str, trimesh.Trimesh]
) -> None:
    meshes = [body[n] for n in TORSO_PARTS]
    assert all(m.is_watertight for m in meshes)
    points = np.array([o.center_m for o in scene.organs] + [scene.tumor.center_m])
    assert points_inside(meshes, points).all()
    assert points_inside(meshes, scene.tumor.contour(16)).all()


def test_kidneys_sit_at_the_renal_level_of_the_body(scene: Scene) -> None:
    pose = body_pose(scene)
    for organ in scene.organs:
        model = pose.rotation.T @ (organ.center_m - pose.translation_m) / pose.scale
        assert model[1] == pytest.approx(RENAL_LEVEL_M, abs=0.02)


def _with_torso(scene: Scene, torso: Torso) -> Scene:
    """The scene with another torso; organs and tumour carried along rigidly."""
    rot = torso.frame() @ scene.torso.frame().T

    def move(p: np.ndarray) -> np.ndarray:
        return torso.center_m + rot @ (p - scene.torso.center_m)

    organs = tuple(dataclasses.replace(o, center_m=move(o.center_m)) for o in scene.organs)
    tumor = dataclasses.replace(
        scene.tumor,
        center_m=move(scene.tumor.center_m),
        plane_normal=rot @ scene.tumor.plane_normal,
    )
    return dataclasses.replace(scene, torso=torso, organs=organs, tumor=tumor)


@pytest.mark.parametrize(
    ("center_shift", "axis", "alpha_zero", "radius"),
    [
        ([0.1, -0.2, 0.05], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], 0.12),  # moved and wider
        ([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.11),  # head towards +x
        ([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], 0.11),  # alpha = 0 on top
    ],
)
def test_body_follows_the_torso(
    scene: Scene,
    center_shift: list[float],
    axis: list[float],
    alpha_zero: list[float],
    radius: float,
) -> None:
    torso = Torso(scene.torso.center_m + center_shift, axis, alpha_zero, radius, 0.5)
    parts = {p.name: p.mesh for p in patient_body(_with_torso(scene, torso))}
    fit = fit_torso_cylinder([parts[n] for n in TORSO_PARTS], axis=torso.axis)
    assert fit.radius_m == pytest.approx(radius, abs=1e-9)
    _, off_axis = torso.axial_radial(fit.center_m)
    assert off_axis < 1e-9
    head_z, _ = torso.axial_radial(parts["middle_head_0"].vertices)
    assert head_z.min() > torso.half_length_m
    # Still on the back: the face (head's anterior side) is up.
    assert np.mean(parts["right_foot_0"].vertices[:, 2]) > torso.center_m[2]


def test_align_torso_centres_the_fitted_trunk_on_the_torso_centre(scene: Scene) -> None:
    torso = posed_torso_mesh(scene, align="torso")
    z, _ = scene.torso.axial_radial(torso.vertices)
    assert 0.5 * (z.min() + z.max()) == pytest.approx(0.0, abs=1e-9)


def test_fit_recovers_a_known_cylinder() -> None:
    rng = np.random.default_rng(7)
    print("seed 7")
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis)
    T[:3, 3] = [0.3, -0.1, 0.2]
    cyl = trimesh.creation.cylinder(radius=0.1, height=0.5, sections=128, transform=T)
    fit = fit_torso_cylinder([cyl])
    assert abs(fit.axis @ axis) == pytest.approx(1.0, abs=1e-9)
    assert fit.radius_m == pytest.approx(0.1, rel=1e-3)  # face centroids sit at r·cos(π/128)
    assert fit.length_m == pytest.approx(0.5, abs=1e-9)
    np.testing.assert_allclose(fit.center_m, [0.3, -0.1, 0.2], atol=1e-9)


def test_points_inside_uses_the_winding_number() -> None:
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    pts = np.array([[0.0, 0.0, 0.0], [0.09, 0.0, 0.0], [0.11, 0.0, 0.0], [1.0, 1.0, 1.0]])
    assert points_inside(sphere, pts).tolist() == [True, True, False, False]


def test_the_torso_fit_from_the_disk_cache_is_the_computed_one_bit_for_bit(tmp_path, monkeypatch):
    """The fit is cached across processes (it costs ~2 s a worker); a corrupt cache file
    is recomputed, not trusted."""
    from portopt_core.case import body as human

    monkeypatch.setenv("PORTOPT_CACHE_DIR", str(tmp_path))
    human._model_fit.cache_clear()
    try:
        first = human._model_fit()  # computed and written
        files = list((tmp_path / "human").glob("torso-fit-*.json"))
        assert len(files) == 1
        human._model_fit.cache_clear()
        again = human._model_fit()  # read back
        fresh = human.fit_torso_cylinder()
        for a, b, c in zip(first, again, fresh, strict=True):
            assert np.array_equal(a, b) and np.array_equal(b, c)
        files[0].write_text("{not json")
        human._model_fit.cache_clear()
        assert np.array_equal(human._model_fit().center_m, fresh.center_m)
    finally:
        human._model_fit.cache_clear()
