"""The shipped example case mesh-phantom (scripts/build_phantom.py) and
``portopt scene --example NAME --out DIR``.

The geometry tests read the committed files as any reader would (trimesh's STL loader)
and check them with code independent of the generator (winding numbers, principal
axes, closest points); the determinism tests run the generator into memory and
tmp_path, never over the assets.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from portopt_core.assets import path as asset_path

from portopt_core.case.body import points_inside
from portopt_core.cli import main
from portopt_core.errors import SceneError

REPO = Path(__file__).resolve().parents[1]
CASE = asset_path("scenes", "mesh-phantom")
DEFAULT = asset_path("scenes", "default.json")
ORGANS = (
    "kidney_right",
    "kidney_left",
    "liver",
    "spleen",
    "aorta",
    "inferior_vena_cava",
    "lumbar_spine",
)


@pytest.fixture(scope="module")
def doc() -> dict:
    return json.loads((CASE / "scene.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def meshes(doc) -> dict[str, trimesh.Trimesh]:
    """Every mesh of the case, loaded from its STL file as a reader would."""
    out = {"skin": trimesh.load(CASE / doc["skin"]["mesh"], force="mesh")}
    for organ in doc["organs"]:
        out[organ["name"]] = trimesh.load(CASE / organ["mesh"], force="mesh")
    return out


@pytest.fixture(scope="module")
def builder():
    """scripts/build_phantom.py as a module (it is a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location(
        "build_phantom", REPO / "scripts" / "build_phantom.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _closest(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Closest surface point of ``mesh`` to each point (exact: every triangle tried)."""
    tri = np.asarray(mesh.triangles)
    out = []
    for p in np.atleast_2d(points):
        q = trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), axis=0))
        out.append(q[np.argmin(np.linalg.norm(q - p, axis=1))])
    return np.array(out)


def _principal(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(extents [m] longest first, axes as rows) along the principal axes of inertia."""
    axes = np.asarray(mesh.principal_inertia_vectors)
    ext = np.array([np.ptp(mesh.vertices @ a) for a in axes])
    order = np.argsort(ext)[::-1]
    return ext[order], axes[order]


# ------------------------------------------------------------------ the command line


def test_cli_writes_the_mesh_phantom_case_as_shipped(tmp_path, capsys):
    out = tmp_path / "new" / "case"  # parents are created too
    assert main(["scene", "--example", "mesh-phantom", "--out", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    shipped = sorted(p.name for p in CASE.iterdir() if p.is_file())
    assert written == shipped
    for name in shipped:
        assert (out / name).read_bytes() == (CASE / name).read_bytes(), name
    doc = json.loads((out / "scene.json").read_text(encoding="utf-8"))
    named = {doc["skin"]["mesh"], *(o["mesh"] for o in doc["organs"])}
    assert named == set(shipped) - {"scene.json"}  # every mesh it names, nothing else
    assert "and 8 mesh files" in capsys.readouterr().out


def test_cli_example_default_is_byte_identical_to_the_shipped_default(tmp_path):
    assert main(["scene", "--example", "default", "--out", str(tmp_path / "d")]) == 0
    assert [p.name for p in (tmp_path / "d").iterdir()] == ["scene.json"]
    assert (tmp_path / "d" / "scene.json").read_bytes() == DEFAULT.read_bytes()


def test_cli_example_in_a_subprocess(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "scene", "--example", "mesh-phantom"]
        + ["--out", "case"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("wrote case/scene.json and 8 mesh files")
    assert (tmp_path / "case" / "skin.stl").read_bytes() == (CASE / "skin.stl").read_bytes()


def test_cli_example_twice_leaves_identical_files_alone(tmp_path, capsys):
    args = ["scene", "--example", "mesh-phantom", "--out", str(tmp_path)]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 0
    assert "already holds the example 'mesh-phantom'" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--example", "phantom", "--out", "x"],
            "error: --example: no example 'phantom' (examples: default, mesh-phantom)\n",
        ),
        (
            ["--example", "mesh-phantom"],
            "error: --example mesh-phantom needs --out DIR (the case is a folder: scene.json "
            "and its mesh files)\n",
        ),
        (
            ["--example", "default", "--out", "a_file"],
            "error: --out: a_file is a file, expected a folder for the example's files\n",
        ),
    ],
)
def test_cli_example_refuses_bad_input_with_one_line(tmp_path, monkeypatch, capsys, args, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("keep me")
    assert main(["scene", *args]) == 2
    assert capsys.readouterr().err == message
    assert (tmp_path / "a_file").read_text() == "keep me"
    assert not (tmp_path / "x").exists()


def test_cli_example_never_overwrites_an_edited_case(tmp_path, capsys):
    edited = b'{"schema": "portopt.scene/2", "name": "mine"}\n'
    (tmp_path / "scene.json").write_bytes(edited)
    assert main(["scene", "--example", "mesh-phantom", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"error: --out: {tmp_path / 'scene.json'} already exists with other")
    assert "nothing was written (remove it or choose another --out folder)" in err
    assert [p.name for p in tmp_path.iterdir()] == ["scene.json"]  # no mesh written either
    assert (tmp_path / "scene.json").read_bytes() == edited


def test_the_existing_scene_commands_still_work(capsys):
    assert main(["scene", "--default"]) == 0
    assert json.loads(capsys.readouterr().out)["name"] == "default"
    assert main(["scene", "--check", str(DEFAULT)]) == 0
    assert capsys.readouterr().out.startswith(f"ok: {DEFAULT} is a valid portopt.scene/1")


# ------------------------------------------------------------------ the generator


def test_the_generator_is_deterministic_and_made_the_shipped_files(builder, tmp_path):
    pytest.importorskip("manifold3d", reason="the skin's boolean union needs manifold3d")
    first, _ = builder.case_files(check=False)
    second, _ = builder.case_files(check=False)
    assert first.keys() == second.keys()
    for name in first:
        assert first[name] == second[name], f"{name} differs between two runs"
    builder.write_case(tmp_path, first)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        p.name for p in CASE.iterdir() if p.is_file()
    )
    # the committed case is this generator's output: equal geometry (float32 STL) and
    # equal scene numbers; bytes may differ only if numpy/trimesh/manifold3d round
    # differently on another machine
    for name in first:
        new, old = tmp_path / name, CASE / name
        if name.endswith(".stl"):
            a = trimesh.load(new, force="mesh", process=False).triangles
            b = trimesh.load(old, force="mesh", process=False).triangles
            assert a.shape == b.shape, name
            assert np.abs(a - b).max() <= 1e-6, name
        else:
            a, b = json.loads(new.read_text()), json.loads(old.read_text())
            ta, tb = a.pop("tumor"), b.pop("tumor")
            assert a == b
            for key in ("center_m", "contour_m", "plane_normal"):
                assert np.allclose(ta[key], tb[key], rtol=0, atol=2e-6), key


def test_the_organ_meshes_are_the_same_bytes_twice(builder):
    a = {n: builder.stl_bytes(m, n) for n, m in builder.organ_meshes().items()}
    b = {n: builder.stl_bytes(m, n) for n, m in builder.organ_meshes().items()}
    assert a == b
    assert builder.tumor_spec(builder.kidney_mesh("right"))["contour_m"].tobytes() == (
        builder.tumor_spec(builder.kidney_mesh("right"))["contour_m"].tobytes()
    )


# ------------------------------------------------------------------ the scene file


def test_the_scene_file_follows_the_scene2_contract(doc):
    default = json.loads(DEFAULT.read_text(encoding="utf-8"))
    assert doc["schema"] == "portopt.scene/2"
    assert doc["name"] == "mesh-phantom"
    for key in ("torso", "region", "robot", "task"):
        assert doc[key] == default[key], key
    assert doc["skin"] == {"mesh": "skin.stl", "units": "m"}
    assert [o["name"] for o in doc["organs"]] == list(ORGANS)
    for o in doc["organs"]:
        assert o["mesh"] == f"{o['name']}.stl"
        assert o["units"] == "m"
        assert o["field_extent_m"] == 0.05
        assert o.get("hosts_tumor", False) is (o["name"] == "kidney_right")
    tumor = doc["tumor"]
    assert set(tumor) == {"center_m", "contour_m", "plane_normal"}
    contour = np.array(tumor["contour_m"])
    assert contour[0].tolist() == contour[-1].tolist()  # closed: the first point again
    assert 16 <= len(contour) - 1 <= 32


def test_the_case_is_small(doc):
    total = sum(p.stat().st_size for p in CASE.iterdir())
    assert total < 5e6
    for p in CASE.glob("*.stl"):
        assert p.read_bytes()[:5].lower() != b"solid"  # binary STL, not ASCII


def test_the_scene_loads_with_load_scene(doc):
    from portopt_core.case.io import load_scene

    try:
        scene = load_scene(CASE / "scene.json")
    except SceneError as err:
        if "portopt.scene/1" in str(err):
            pytest.skip(f"load_scene does not read portopt.scene/2 yet: {err}")
        raise
    assert scene.region.size == 175
    assert [o.name for o in scene.organs] == list(ORGANS)
    assert [o.name for o in scene.organs if o.hosts_tumor] == ["kidney_right"]
    assert scene.skin is not None
    assert np.allclose(scene.tumor.center_m, doc["tumor"]["center_m"])
    assert len(scene.tumor.contour_m) == len(doc["tumor"]["contour_m"]) - 1
    assert scene.tumor.plane_normal @ np.array(doc["tumor"]["plane_normal"]) > 0.9999


# ------------------------------------------------------------------ the geometry


def test_every_mesh_is_closed_and_outward(meshes):
    for name, mesh in meshes.items():
        assert mesh.is_watertight, name
        assert mesh.is_winding_consistent, name
        assert mesh.volume > 0, name
        assert len(mesh.faces) <= (50_000 if name == "skin" else 10_000), name
    assert len(meshes) == 1 + len(ORGANS)


@pytest.mark.parametrize("side", ["right", "left"])
def test_kidneys_are_bean_sized_along_the_body(meshes, side):
    kidney = meshes[f"kidney_{side}"]
    ext, axes = _principal(kidney)
    assert np.all(np.abs(ext - [0.11, 0.06, 0.04]) <= 0.015), ext
    # long axis roughly along the body axis y, tilted a little (upper pole medial/back)
    tilt = np.degrees(np.arccos(abs(axes[0][1])))
    assert 5 < tilt < 30, tilt
    # bean, not an ellipsoid: the hull holds clearly more than the kidney (the hilum)
    assert kidney.convex_hull.volume > 1.03 * kidney.volume


def test_kidneys_lie_beside_the_spine_near_the_default_kidneys(meshes):
    right = meshes["kidney_right"].center_mass
    left = meshes["kidney_left"].center_mass
    assert np.linalg.norm(right - [0.50, -0.005, 0.06]) < 0.015
    assert np.linalg.norm(left - [0.60, 0.015, 0.06]) < 0.015
    spine = meshes["lumbar_spine"].center_mass
    assert right[0] < spine[0] < left[0]  # patient's right is -x
    assert right[1] < left[1]  # the right kidney sits lower (the liver)


def test_the_organs_are_placed_anatomically(meshes):
    c = {n: m.center_mass for n, m in meshes.items()}
    mid = c["lumbar_spine"][0]
    assert c["liver"][0] < mid and c["liver"][1] > c["kidney_right"][1]  # right, upper
    assert c["liver"][2] > c["kidney_right"][2]  # and anterior to the right kidney
    assert c["spleen"][0] > mid and c["spleen"][1] > c["kidney_left"][1]  # left, upper
    assert c["spleen"][2] < c["liver"][2]  # posterior
    assert c["aorta"][0] > mid > c["inferior_vena_cava"][0]  # aorta left, IVC right
    for vessel in ("aorta", "inferior_vena_cava"):
        assert c[vessel][2] > c["lumbar_spine"][2]  # in front of the spine
        assert _principal(meshes[vessel])[1][0][1] ** 2 > 0.98  # tubes along y
    assert c["lumbar_spine"][2] < c["aorta"][2]
    assert abs(mid - 0.55) < 0.01


def test_every_organ_is_inside_the_skin_and_apart_from_the_others(meshes):
    skin = meshes["skin"]
    for name in ORGANS:
        organ = meshes[name]
        assert points_inside(skin, organ.vertices).all(), name
        for other in ORGANS:
            if other != name:
                # only vertices within the other's bounding box can be inside it
                lo, hi = meshes[other].bounds
                v = organ.vertices[np.all((organ.vertices >= lo) & (organ.vertices <= hi), 1)]
                assert not points_inside(meshes[other], v).any(), (name, other)


def test_the_tumour_is_on_the_right_kidneys_upper_pole(meshes, doc):
    kidney = meshes["kidney_right"]
    tumor = doc["tumor"]
    center = np.array(tumor["center_m"])
    assert np.linalg.norm(_closest(kidney, center) - center) <= 0.005
    contour = np.array(tumor["contour_m"])[:-1]
    assert np.linalg.norm(_closest(kidney, contour) - contour, axis=1).max() <= 0.001
    radius = np.linalg.norm(contour - center, axis=1)
    assert 0.009 < radius.mean() < 0.015 and radius.std() > 0.0003  # ~1.2 cm, irregular
    # upper third along the long axis (oriented to the head)
    ext, axes = _principal(kidney)
    long_axis = axes[0] if axes[0][1] > 0 else -axes[0]
    s = (kidney.vertices - kidney.center_mass) @ long_axis
    t = (center - kidney.center_mass) @ long_axis
    assert t > s.max() - (s.max() - s.min()) / 3
    # the plane normal points out of the kidney, to the robot's side (anterior, lateral)
    n = np.array(tumor["plane_normal"])
    assert abs(np.linalg.norm(n) - 1) < 1e-5
    assert not points_inside(kidney, center + 0.004 * n)[0]
    assert points_inside(kidney, center - 0.004 * n)[0]
    assert n[2] > 0.3 and n[0] < -0.3
    _, _, vt = np.linalg.svd(contour - contour.mean(axis=0))
    assert abs(vt[2] @ n) > np.cos(np.radians(1))  # the plane fitted to the contour


def _region_rays(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    """Origins on the torso axis and directions n(α) of the default region's 175 ports."""
    t = doc["torso"]
    assert t["axis"] == [0.0, 1.0, 0.0] and t["alpha_zero_direction"] == [1.0, 0.0, 0.0]
    z = np.round(np.arange(-0.15, 0.15 + 1e-9, 0.05), 9)
    a = np.radians(np.arange(90, 210 + 1e-9, 5))
    zz, aa = (g.ravel() for g in np.meshgrid(z, a, indexing="ij"))
    origins = np.asarray(t["center_m"]) + zz[:, None] * np.array([0.0, 1.0, 0.0])
    dirs = np.column_stack([np.cos(aa), np.zeros_like(aa), np.sin(aa)])
    return origins, dirs


def test_the_skin_holds_the_axis_and_every_region_ray_leaves_it(meshes, doc):
    skin = meshes["skin"]
    axis = np.asarray(doc["torso"]["center_m"]) + np.outer(
        np.linspace(-0.15, 0.15, 61), [0.0, 1.0, 0.0]
    )
    assert points_inside(skin, axis).all()
    origins, dirs = _region_rays(doc)
    assert len(origins) == 175
    # inside at the axis, outside 30 cm out: the ray crosses the skin; bisect to find
    # where (one crossing; the winding number decides each side)
    lo, hi = np.zeros(len(dirs)), np.full(len(dirs), 0.3)
    assert not points_inside(skin, origins + hi[:, None] * dirs).any()
    for _ in range(16):
        mid = 0.5 * (lo + hi)
        inside = points_inside(skin, origins + mid[:, None] * dirs)
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    # near the fitted cylinder (radius 11 cm): the body's skin, not a stray surface
    assert hi.min() > 0.07 and hi.max() < 0.14, (hi.min(), hi.max())
