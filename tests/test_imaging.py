"""Importing segmentations (issue 12 §1): every input kind, the coordinate chain, the
placement, bad input, and the round trip import → search → Slicer export (§2).

Every file is made here: NIfTI masks with nibabel, a ``.seg.nrrd`` with pynrrd (read back
by slicerio in the code), STL/PLY/OBJ models with trimesh. The synthetic patient is an
elliptic-cylinder body (semi-axes 16 × 11 cm, 40 cm long) with two ellipsoidal kidneys,
a liver and a flattened tumour blob on the right kidney's anterior face, whose centre is
known in RAS: it must land at ``to_base · p`` within one voxel for every input kind.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nibabel")
pytest.importorskip("skimage")
pytest.importorskip("slicerio")
pytest.importorskip("fast_simplification")

import nibabel as nib  # noqa: E402
import nrrd  # noqa: E402
import trimesh  # noqa: E402

from portopt_core.case.io import default_scene, load_scene
from portopt_core.cli import main  # noqa: E402
from portopt_core.imaging import ImportOptions, import_segmentation  # noqa: E402
from portopt_core.imaging.labels import TOTAL_CLASSES  # noqa: E402
from portopt_core.imaging.surfaces import MAX_FACES  # noqa: E402

#: Searches here run on the session's warm worker pool (tests/conftest.py).
SHARED_SEARCH_POOL = True

#: Known RAS [mm] centres of the phantom's structures, and their semi-axes [mm].
BLOBS = {
    "kidney_right": ((55.0, -30.0, 0.0), (25.0, 20.0, 50.0)),
    "kidney_left": ((-55.0, -30.0, 15.0), (25.0, 20.0, 50.0)),
    "liver": ((75.0, 10.0, 110.0), (60.0, 55.0, 50.0)),
    "tumour": ((55.0, -2.0, 25.0), (14.0, 7.0, 14.0)),
}
BODY_SEMI_MM = (160.0, 110.0, 200.0)  # R-L, A-P semi-axes; half length along S
#: RAS metres → base used with --to-base: a turn of 90° about S, then a shift [m].
TO_BASE = np.array(
    [[0.0, -1.0, 0.0, 0.40], [1.0, 0.0, 0.0, -0.20], [0.0, 0.0, 1.0, 0.05], [0, 0, 0, 1.0]]
)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def _grid(spacing: float, R: np.ndarray | None = None) -> tuple[np.ndarray, tuple[int, ...]]:
    """An affine (voxel → RAS mm) whose grid covers the phantom, with rotation/flips R."""
    R = np.eye(3) if R is None else R
    half = np.array([180.0, 130.0, 215.0])  # covers the body in any rotation about S
    reach = np.abs(R.T) @ half  # the box's half extents along the voxel axes [mm]
    reach[:2] = max(reach[:2])
    shape = tuple(int(np.ceil(2 * r / spacing)) + 1 for r in reach)
    A = np.eye(4)
    A[:3, :3] = R * spacing
    A[:3, 3] = -(R * spacing) @ ((np.array(shape) - 1) / 2.0)  # the grid's centre at 0
    return A, shape


def _phantom(A: np.ndarray, shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    P = ijk @ A[:3, :3].T + A[:3, 3]
    a, b, h = BODY_SEMI_MM
    masks = {"body": ((P[..., 0] / a) ** 2 + (P[..., 1] / b) ** 2 <= 1) & (np.abs(P[..., 2]) <= h)}
    for name, (c, r) in BLOBS.items():
        masks[name] = (((P - np.array(c)) / np.array(r)) ** 2).sum(-1) <= 1.0
    masks["kidney_right"] &= ~masks["tumour"]
    return masks


def _save_folder(folder: Path, A: np.ndarray, shape: tuple[int, ...], **extra) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, m in {**_phantom(A, shape), **extra}.items():
        nib.save(nib.Nifti1Image(m.astype(np.uint8), A), folder / f"{name}.nii.gz")
    return folder


def _expect_base(p_ras_mm, to_base: np.ndarray) -> np.ndarray:
    return to_base[:3, :3] @ (np.asarray(p_ras_mm) / 1000.0) + to_base[:3, 3]


def _write_to_base(path: Path, T: np.ndarray) -> Path:
    path.write_text(json.dumps({"to_base": T.tolist()}))
    return path


def _organ_centre(scene, name: str) -> np.ndarray:
    return np.asarray(scene.organ(name).center_m)


def _check_blobs(res, spacing_mm: float, names=("kidney_right", "kidney_left")) -> None:
    """The tumour centre and the organs' centroids land at to_base · p within one voxel."""
    scene = load_scene(res.scene_path)
    T = res.to_base
    got = np.asarray(scene.tumor.center_m)
    err = np.linalg.norm(got - _expect_base(BLOBS["tumour"][0], T))
    print(f"tumour centre error {err * 1e3:.3f} mm (voxel {spacing_mm} mm)")
    assert err < spacing_mm / 1000.0
    for n in names:
        e = np.linalg.norm(_organ_centre(scene, n) - _expect_base(BLOBS[n][0], T))
        print(f"{n} centroid error {e * 1e3:.3f} mm")
        assert e < spacing_mm / 1000.0


# ------------------------------------------------------------------------ the inputs
@pytest.fixture(scope="module")
def supine_case(tmp_path_factory):
    """A TotalSegmentator folder, axis-aligned 4 mm grid, the default (supine) placement."""
    root = tmp_path_factory.mktemp("supine")
    A, shape = _grid(4.0)
    src = _save_folder(root / "ts", A, shape)
    res = import_segmentation(src, root / "case", ImportOptions(tumor_label="tumour"))
    return res


def test_totalsegmentator_folder_imports_with_the_supine_placement(supine_case):
    res = supine_case
    scene = load_scene(res.scene_path)
    assert scene.schema == "portopt.scene/2" and scene.skin is not None
    assert [o.name for o in scene.organs] == ["kidney_right", "kidney_left", "liver"]
    assert res.tumor_host == "kidney_right" and scene.organ("kidney_right").hosts_tumor
    assert any("'spleen' does not exist" in w for w in res.warnings)  # default, missing
    for s in res.structures:
        assert 0 < s.faces <= MAX_FACES
    _check_blobs(res, 4.0)
    T = res.to_base
    # Supine as in the default case: S along the default torso axis (+y), A up (+z), the
    # patient's right towards -x (the robot's side).
    assert np.allclose(T[:3, :3], [[-1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)
    d = default_scene().torso
    renal_ras = (np.array(BLOBS["kidney_right"][0]) + BLOBS["kidney_left"][0]) / 2
    renal = _expect_base(renal_ras, T)
    assert abs(renal[1] - d.center_m[1]) < 0.004  # renal level at the torso centre
    centre = np.asarray(scene.torso.center_m)
    assert abs(centre[0] - d.center_m[0]) < 1e-9 and abs(centre[1] - d.center_m[1]) < 0.004
    # Posterior skin on the default table top (-0.019 m): the body's back is A = -110 mm.
    back = _expect_base((0.0, -BODY_SEMI_MM[1], 0.0), T)[2]
    assert abs(back - (-0.019)) < 0.004
    assert abs(scene.torso.radius_m - 0.135) < 0.01  # the ellipse's circle fit
    # The mesh files are in patient RAS metres: the right kidney's file vertices sit at +R.
    v = trimesh.load(res.scene_path.parent / "kidney_right.stl").vertices
    assert np.allclose(v.mean(axis=0), np.array(BLOBS["kidney_right"][0]) / 1000, atol=0.004)


def test_flipped_oblique_folder_through_a_given_to_base(tmp_path):
    """A grid flipped along i and turned 30° about S and 10° about R; --to-base given."""
    R = _rot("z", 30.0) @ _rot("x", 10.0) @ np.diag([-1.0, 1.0, 1.0])
    A, shape = _grid(4.0, R)
    src = _save_folder(tmp_path / "ts", A, shape)
    opts = ImportOptions(tumor_label="tumour", to_base=TO_BASE)
    res = import_segmentation(src, tmp_path / "case", opts)
    assert np.array_equal(res.to_base, TO_BASE)
    _check_blobs(res, 4.0)


def test_multilabel_nifti_with_a_label_table(tmp_path):
    A, shape = _grid(4.0, _rot("z", -20.0))
    masks = _phantom(A, shape)
    table = {1: "body", 2: "kidney_right", 3: "kidney_left", 4: "liver", 9: "tumour"}
    labels = np.zeros(shape, dtype=np.uint8)
    for value, name in table.items():
        labels[masks[name]] = value
    nib.save(nib.Nifti1Image(labels, A), tmp_path / "seg.nii.gz")
    opts = ImportOptions(tumor_label="tumour", to_base=TO_BASE, label_table=table)
    res = import_segmentation(tmp_path / "seg.nii.gz", tmp_path / "case", opts)
    assert res.kind == "multilabel-nifti"
    _check_blobs(res, 4.0)


def test_multilabel_nifti_with_totalsegmentator_classes_and_no_body(tmp_path):
    """TotalSegmentator's own numbering (kidney_right 2, kidney_left 3, liver 5); no body
    label, so the skin is the hull of the structures (here a costal-cartilage ring, 117,
    stands in for the body wall); the tumour as a centre and radius."""
    assert TOTAL_CLASSES[2] == "kidney_right" and TOTAL_CLASSES[117] == "costal_cartilages"
    A, shape = _grid(4.0)
    m = _phantom(A, shape)
    from scipy import ndimage

    ring = m["body"] & ~ndimage.binary_erosion(m["body"], iterations=2)
    labels = np.zeros(shape, dtype=np.int16)
    for value, name in ((117, ring), (5, "liver"), (2, "kidney_right"), (3, "kidney_left")):
        labels[m[name] if isinstance(name, str) else name] = value
    nib.save(nib.Nifti1Image(labels, A), tmp_path / "total.nii.gz")
    opts = ImportOptions(
        tumor_center_ras_mm=BLOBS["tumour"][0], tumor_radius_mm=12.0, to_base=TO_BASE
    )
    res = import_segmentation(tmp_path / "total.nii.gz", tmp_path / "case", opts)
    assert any("convex hull" in w for w in res.warnings)
    scene = load_scene(res.scene_path)
    assert np.allclose(scene.tumor.center_m, _expect_base(BLOBS["tumour"][0], TO_BASE), atol=1e-9)
    assert scene.tumor.contour_radius_m == pytest.approx(0.012)
    _check_blobs(res, 4.0)


def _write_seg_nrrd(path: Path, A_ras: np.ndarray, shape, masks: dict[str, np.ndarray]) -> None:
    """A 3D Slicer segmentation as Slicer writes it: LPS space, one label per segment."""
    A_lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ A_ras
    labels = np.zeros(shape, dtype=np.uint8)
    header = {
        "type": "unsigned char",
        "dimension": 3,
        "space": "left-posterior-superior",
        "space directions": A_lps[:3, :3].T,  # one row per voxel axis
        "space origin": A_lps[:3, 3],
        "kinds": ["domain", "domain", "domain"],
        "encoding": "gzip",
    }
    for k, (name, m) in enumerate(masks.items()):
        labels[m] = k + 1
        header[f"Segment{k}_ID"] = f"Segment_{k + 1}"
        header[f"Segment{k}_Name"] = name
        header[f"Segment{k}_LabelValue"] = str(k + 1)
        header[f"Segment{k}_Layer"] = "0"
    nrrd.write(str(path), labels, header)


def test_lps_seg_nrrd_with_an_oblique_direction_matrix(tmp_path):
    A, shape = _grid(4.0, _rot("z", 25.0) @ _rot("y", 8.0))
    m = _phantom(A, shape)
    named = {
        "Skin": m["body"],
        "Kidney right": m["kidney_right"],
        "Kidney left": m["kidney_left"],
        "Liver": m["liver"],
        "Tumour": m["tumour"],
    }
    _write_seg_nrrd(tmp_path / "case.seg.nrrd", A, shape, named)
    opts = ImportOptions(tumor_label="Tumour", to_base=TO_BASE)
    res = import_segmentation(tmp_path / "case.seg.nrrd", tmp_path / "case", opts)
    assert res.kind == "slicer-seg-nrrd"
    _check_blobs(res, 4.0)


def _ellipsoid_mm(centre, semi) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.apply_scale(semi)
    mesh.apply_translation(centre)
    return mesh


def test_slicer_model_folder_stl_ply_obj_in_lps_and_ras(tmp_path):
    """Models in mm: STL tagged SPACE=LPS, PLY tagged SPACE=RAS, OBJ untagged (read as
    LPS, Slicer's default, with a warning)."""
    folder = tmp_path / "models"
    folder.mkdir()
    lps = np.array([-1.0, -1.0, 1.0])
    a, b, h = BODY_SEMI_MM
    body = trimesh.creation.cylinder(radius=1.0, height=2 * h, sections=96)
    body.apply_scale([a, b, 1.0])
    body.vertices = body.vertices * lps  # LPS
    stl = trimesh.exchange.stl.export_stl(body)
    (folder / "skin.stl").write_bytes(b"3D Slicer output. SPACE=LPS".ljust(80) + stl[80:])
    for name in ("kidney_right", "kidney_left", "liver"):
        data = trimesh.exchange.ply.export_ply(_ellipsoid_mm(*BLOBS[name]))  # RAS
        tagged = data.replace(b"\nelement vertex", b"\ncomment SPACE=RAS\nelement vertex", 1)
        assert tagged != data
        (folder / f"{name}.ply").write_bytes(tagged)
    tumour = _ellipsoid_mm(*BLOBS["tumour"])
    tumour.vertices = tumour.vertices * lps
    (folder / "tumour.obj").write_text(trimesh.exchange.obj.export_obj(tumour))
    opts = ImportOptions(tumor_label="tumour", to_base=TO_BASE)
    res = import_segmentation(folder, tmp_path / "case", opts)
    assert res.kind == "model-folder"
    assert any("tumour.obj: no SPACE=LPS/RAS tag" in w for w in res.warnings)
    _check_blobs(res, 1.0)


def test_total_classes_match_the_published_map():
    """A sample of TotalSegmentator's class_map['total'] (map_to_binary.py)."""
    sample = {1: "spleen", 7: "pancreas", 19: "duodenum", 20: "colon", 26: "vertebrae_S1",
              31: "vertebrae_L1", 43: "vertebrae_T1", 50: "vertebrae_C1", 52: "aorta",
              63: "inferior_vena_cava", 92: "rib_left_1", 103: "rib_left_12",
              104: "rib_right_1", 115: "rib_right_12", 116: "sternum"}  # fmt: skip
    assert len(TOTAL_CLASSES) == 117 and sorted(TOTAL_CLASSES) == list(range(1, 118))
    for k, v in sample.items():
        assert TOTAL_CLASSES[k] == v


def test_a_blob_surface_keeps_its_volume_and_centre():
    """Marching cubes + Taubin smoothing on a 10 mm ball at 2 mm voxels (oblique grid)."""
    from portopt_core.imaging.surfaces import mask_surface
    from portopt_core.imaging.volumes import Grid, Mask

    R = _rot("z", 35.0) @ np.diag([1.0, -1.0, 1.0])
    A = np.eye(4)
    A[:3, :3] = R * 2.0
    A[:3, 3] = [12.0, -7.0, 30.0]
    shape = (21, 21, 21)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    P = ijk @ A[:3, :3].T + A[:3, 3]
    c = A[:3, :3] @ np.array([10.0, 10.0, 10.0]) + A[:3, 3]
    vox = np.linalg.norm(P - c, axis=-1) <= 10.0
    mask = Mask("ball", vox, (0, 0, 0), Grid(shape, A), "test")
    mesh = mask_surface(mask).mesh()
    raw = mask_surface(mask, smooth_iterations=0).mesh()
    assert mesh.is_watertight and mesh.volume > 0
    voxels_m3 = vox.sum() * 8e-9
    vs_voxels = mesh.volume / voxels_m3 - 1
    by_smoothing = mesh.volume / raw.volume - 1
    centre_err = np.linalg.norm(mesh.center_mass - c / 1000)
    print(f"ball: volume {vs_voxels:+.2%} vs its voxels, {by_smoothing:+.2%} by smoothing, "
          f"centre {centre_err * 1e3:.4f} mm")  # fmt: skip
    assert abs(vs_voxels) < 0.06 and abs(by_smoothing) < 0.02 and centre_err < 5e-4


# ---------------------------------------------------------------------- bad input
def _run(argv, capsys) -> tuple[int, list[str]]:
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _one_error(code: int, err: list[str], *words: str) -> None:
    assert code == 2, err
    errors = [line for line in err if line.startswith("error:")]
    assert len(errors) == 1 and not any("Traceback" in line for line in err), err
    for w in words:
        assert w in errors[0], errors[0]


@pytest.fixture(scope="module")
def small_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    A, shape = _grid(8.0)
    return _save_folder(root / "ts", A, shape, liver_empty=np.zeros(shape, dtype=bool))


def test_bad_inputs_give_one_error_line_and_write_nothing(tmp_path, small_folder, capsys):
    out = tmp_path / "case"
    base = ["import", "segmentation"]
    cases = [
        ([str(small_folder), "--organs", "liver,pancreas"], ("'pancreas'", "does not exist")),
        ([str(small_folder), "--organs", "liver_empty"], ("'liver_empty'", "is empty")),
        ([str(small_folder), "--tumor", "tumor_x"], ("--tumor", "'tumor_x'")),
        ([str(tmp_path)], ("a folder with no masks",)),
    ]
    bad = tmp_path / "bad"
    bad.mkdir()
    A, shape = _grid(8.0)
    shear = A.copy()
    shear[0, 1] = 2.0
    nib.save(nib.Nifti1Image(np.ones((4, 4, 4), np.uint8), shear), bad / "sheared.nii.gz")
    cases.append(([str(bad / "sheared.nii.gz")], ("sheared.nii.gz", "sheared")))
    nib.save(nib.Nifti1Image(np.ones((4, 4, 4, 3), np.uint8), A), bad / "four.nii.gz")
    cases.append(([str(bad / "four.nii.gz")], ("four.nii.gz", "4-D")))
    frac = np.full((4, 4, 4), 0.37, dtype=np.float32)
    nib.save(nib.Nifti1Image(frac, A), bad / "ct.nii.gz")
    cases.append(([str(bad / "ct.nii.gz")], ("ct.nii.gz", "not an integer mask")))
    # A header announcing 3000^3 voxels: refused before any voxel is read.
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((3000, 3000, 3000))
    hdr.set_data_dtype(np.uint8)
    (bad / "huge.nii").write_bytes(hdr.binaryblock + b"\x00" * 4)
    cases.append(([str(bad / "huge.nii")], ("huge.nii", "more than the limit")))
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    to_base = _write_to_base(tmp_path / "scaled.json", scaled)
    cases.append(([str(small_folder), "--to-base", str(to_base)], ("--to-base", "orthonormal")))
    for argv, words in cases:
        tumour = [] if "--tumor" in argv else ["--tumor", "tumour"]
        code, err = _run(base + argv + tumour + ["--out", str(out)], capsys)
        _one_error(code, err, *words)
        assert not out.exists(), argv
        assert not list(tmp_path.glob(".portopt-import-*")), argv


def test_missing_imaging_extra_names_the_pip_command(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "slicerio", None)  # import slicerio -> ImportError
    code, err = _run(["import", "segmentation", str(tmp_path), "--tumor", "t", "--out",
                      str(tmp_path / "o")], capsys)  # fmt: skip
    _one_error(code, err, "pip install 'portopt[imaging]'", "slicerio")


def test_cli_import_writes_a_scene_that_scene_check_accepts(tmp_path, small_folder, capsys):
    out = tmp_path / "case"
    code = main(["import", "segmentation", str(small_folder), "--tumor", "tumour",
                 "--organs", "kidney_right,kidney_left", "--out", str(out)])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "wrote" in captured.out and (out / "scene.json").is_file()
    assert sorted(p.name for p in out.iterdir()) == [
        "kidney_left.stl", "kidney_right.stl", "scene.json", "skin.stl"]  # fmt: skip
    assert main(["scene", "--check", str(out / "scene.json")]) == 0
    assert "valid portopt.scene/2" in capsys.readouterr().out
    # A second import into the same (now full) folder is refused, the case untouched.
    code, err = _run(["import", "segmentation", str(small_folder), "--tumor", "tumour",
                      "--out", str(out)], capsys)  # fmt: skip
    _one_error(code, err, "already holds files")


# ---------------------------------------------------------------------- round trip
@pytest.mark.slow
def test_round_trip_import_search_export_slicer_maps_back_to_the_port(supine_case, tmp_path):
    """Import → a 1-port search → ``portopt export --format slicer`` → LPS mm back through
    to_base (lps_mm_to_base) equals the search's port within 1e-6 m."""
    from portopt_core.outputs.slicer import lps_mm_to_base
    from portopt_core.search import run_search

    scene = load_scene(supine_case.scene_path).with_region(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=110.0, alpha_max_deg=110.0
    )
    res = run_search(scene, workers=1, resilience=False).to_dict()
    port = res["best"] or res["best_plain"]
    assert port is not None and port["feasible"], port  # the synthetic case simulates
    run_path = tmp_path / "s.json"
    run_path.write_text(json.dumps(res))
    out = tmp_path / "port.mrk.json"
    r = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "export", "--run", str(run_path),
         "--format", "slicer", "--out", str(out)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    lps_mm = np.array(doc["markups"][0]["controlPoints"][0]["position"])
    back = lps_mm_to_base(lps_mm, scene)[0]
    err = np.linalg.norm(back - np.array(port["position_m"]))
    print(f"round trip error {err:.3g} m")
    assert err < 1e-6
    # And by hand: LPS mm → RAS m → to_base.
    ras = lps_mm * np.array([-1.0, -1.0, 1.0]) / 1000.0
    T = supine_case.to_base
    assert np.linalg.norm(T[:3, :3] @ ras + T[:3, 3] - np.array(port["position_m"])) < 1e-6


def test_bowel_is_displaceable_and_solid_organs_are_not(tmp_path):
    """The import sets ``displaceable`` on colon, small bowel, duodenum and stomach only
    (issue 18 §1): the tool crossing bowel is a warning, crossing the liver is not allowed."""
    A, shape = _grid(6.0)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    P = ijk @ A[:3, :3].T + A[:3, 3]
    colon = ((((P - np.array([-40.0, 60.0, -60.0])) / np.array([30.0, 20.0, 40.0])) ** 2).sum(-1)
             <= 1.0)  # fmt: skip
    src = _save_folder(tmp_path / "ts", A, shape, colon=colon)
    res = import_segmentation(src, tmp_path / "case", ImportOptions(tumor_label="tumour"))
    scene = load_scene(res.scene_path)
    flags = {o.name: o.displaceable for o in scene.organs}
    assert flags == {"kidney_right": False, "kidney_left": False, "liver": False, "colon": True}
    doc = json.loads(res.scene_path.read_text())
    assert [o.get("displaceable", False) for o in doc["organs"]] == list(flags.values())


def test_a_tumour_given_by_hand_must_be_on_an_organ_inside_the_body(tmp_path, small_folder, capsys):
    """--tumor-center/--tumor-radius bad input (issue 18 §2, as the page's tumour step
    refuses it): a radius <= 0 or > 5 cm, a centre on no organ, a centre outside the body.
    One error line each, exit 2, nothing written."""
    out = tmp_path / "case"
    kidney = [f"{v:g}" for v in BLOBS["kidney_right"][0]]
    cases = [
        ([*kidney, "--tumor-radius", "0"], ("--tumor-radius must be > 0 and <= 50 mm", "got 0")),
        ([*kidney, "--tumor-radius", "60"], ("--tumor-radius must be > 0 and <= 50 mm",)),
        # Below the kidneys and the liver, more than 3 cm from every organ's surface.
        (["0", "60", "-150", "--tumor-radius", "10"], ("--tumor-center", "lies on no organ")),
        # Far outside the body.
        (["400", "0", "0", "--tumor-radius", "10"], ("--tumor-center", "lies on no organ")),
    ]
    for argv, words in cases:
        code, err = _run(
            ["import", "segmentation", str(small_folder), "--tumor-center", *argv, "--out",
             str(out)], capsys,
        )  # fmt: skip
        _one_error(code, err, *words)
        assert not out.exists(), argv
    # On the kidney: imported, the kidney its host.
    code, err = _run(
        ["import", "segmentation", str(small_folder), "--tumor-center", *kidney,
         "--tumor-radius", "12", "--out", str(out)], capsys,
    )  # fmt: skip
    assert code == 0, err
    assert load_scene(out / "scene.json").organ("kidney_right").hosts_tumor


def test_a_short_scan_is_extended_and_its_ports_are_extrapolated(tmp_path):
    """A 9 cm scan (issue 18 §3): the skin is extended beyond both ends (the end slices
    swept along S, at most 15 cm), the region is the paper's whole z range, the scene says
    where the skin is the scan's own, and ports beyond it are extrapolated."""
    from portopt_core.imaging.importer import MAX_EXTENSION_M
    from portopt_core.sim.task_plan import port_geometry

    A, shape = _grid(6.0)
    masks = _phantom(A, shape)
    s = (A[:3, :3] @ np.stack([np.zeros(shape[2]), np.zeros(shape[2]), np.arange(shape[2])]))[2]
    s += A[2, 3]
    keep = np.flatnonzero(np.abs(s) <= 45.0)  # S −45 … +45 mm: 9 cm round the kidneys
    k0, k1 = int(keep[0]), int(keep[-1]) + 1
    A2 = A.copy()
    A2[:3, 3] = A[:3, :3] @ np.array([0.0, 0.0, k0]) + A[:3, 3]
    folder = tmp_path / "ts"
    folder.mkdir()
    for name, m in masks.items():
        if name == "liver":
            continue  # above the scan
        nib.save(nib.Nifti1Image(m[:, :, k0:k1].astype(np.uint8), A2), folder / f"{name}.nii.gz")
    res = import_segmentation(folder, tmp_path / "case", ImportOptions(tumor_label="tumour"))
    notes = " | ".join(res.warnings)
    assert "the scan covers S -45 … +45 mm (9.0 cm)" in notes, notes
    assert "short scan: the skin is extended 15.0 cm below and 15.0 cm above it" in notes, notes
    scene = load_scene(res.scene_path)
    assert scene.region.z_min_m == -0.15 and scene.region.z_max_m == 0.15  # not clipped
    lo, hi = scene.skin.scanned_z_m
    renal_s = np.mean([BLOBS["kidney_right"][0][2], BLOBS["kidney_left"][0][2]])
    assert (
        abs(lo - (-0.048 - renal_s / 1000)) < 0.006 and abs(hi - (0.048 - renal_s / 1000)) < 0.006
    )
    # The extended skin reaches (scan end ± 15 cm) along the torso axis.
    z = (scene.skin.data.vertices - scene.torso.center_m) @ scene.torso.axis
    assert z.min() < lo - MAX_EXTENSION_M + 0.01 and z.max() > hi + MAX_EXTENSION_M - 0.01
    inside, outside = port_geometry(scene, 0.0, 150.0), port_geometry(scene, 0.15, 150.0)
    assert not inside.extrapolated and outside.extrapolated
    assert not outside.off_skin and outside.on_skin  # a port there, on the swept skin
    # Beyond the scan's end plus the 15 cm cap (+4 cm + 15 cm < 20 cm): no skin, as said.
    far = port_geometry(scene, 0.20, 150.0)
    assert far.extrapolated and "no skin there" in far.off_skin
    # The search output and the page say so.
    from portopt_app.scene_view import extrapolated_faces

    from portopt_core.search.summary import summarise
    from portopt_core.sim.simulate import Simulator

    sim = Simulator(scene)
    assert summarise(sim.run(0.15, 150.0)).get("extrapolated") is True
    assert "extrapolated" not in summarise(sim.run(0.0, 150.0))
    ext = extrapolated_faces(scene)
    assert 0 < len(ext) < len(scene.skin.data.faces)
