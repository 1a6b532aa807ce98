"""The skin from the CT itself (issue 18 §4): ``portopt import segmentation … --ct CT``.

A synthetic CT: HU 40 inside the body ellipse (semi-axes 160 × 110 mm, |S| ≤ 200 mm),
−1000 outside, a "lung" of −800 HU inside the upper body (a hole to fill), and a couch — a
10 mm slab of +200 HU 4 mm below the body's back, joined to it by two pads (10 × 20 mm)
that touch the back. The CT's grid (3 mm, turned 10° about S) is not the segmentation's
(4 mm, axis-aligned, no body mask). The skin must lie on the ellipse within one CT voxel,
no vertex on the couch; the table top at the body's back; bad CTs refused by name.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nibabel")
pytest.importorskip("skimage")
pytest.importorskip("slicerio")
pytest.importorskip("fast_simplification")

import nibabel as nib  # noqa: E402
import trimesh  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

# The phantom of tests/test_imaging.py: the same structures at the same places.
from test_imaging import BLOBS, BODY_SEMI_MM  # noqa: E402

from portopt_core.case.io import default_scene, load_scene
from portopt_core.case.scene import scene_from_dict
from portopt_core.cli import main  # noqa: E402
from portopt_core.errors import SceneError  # noqa: E402
from portopt_core.imaging import ImportOptions, import_segmentation  # noqa: E402
from portopt_core.imaging.ct_body import HU_BODY_MIN  # noqa: E402

COUCH_GAP_MM, COUCH_MM = 5.0, 10.0  # the couch's top 5 mm below the back, 10 mm thick
PADS = ((-60.0, -40.0), (50.0, 70.0))  # S ranges [mm] where a pad (|R| ≤ 5) joins them
CT_MM, SEG_MM = 3.0, 4.0


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _grid(spacing: float, R: np.ndarray | None = None, half=(180.0, 130.0, 215.0)):
    """An affine (voxel → RAS mm) whose grid covers the phantom, with rotation R."""
    R = np.eye(3) if R is None else R
    reach = np.abs(R.T) @ np.asarray(half)
    reach[:2] = max(reach[:2])
    shape = tuple(int(np.ceil(2 * r / spacing)) + 1 for r in reach)
    A = np.eye(4)
    A[:3, :3] = R * spacing
    A[:3, 3] = -(R * spacing) @ ((np.array(shape) - 1) / 2.0)
    return A, shape


def _points(A: np.ndarray, shape) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    return ijk @ A[:3, :3].T + A[:3, 3]


def _body(P: np.ndarray) -> np.ndarray:
    a, b, h = BODY_SEMI_MM
    return ((P[..., 0] / a) ** 2 + (P[..., 1] / b) ** 2 <= 1) & (np.abs(P[..., 2]) <= h)


def _ct(A: np.ndarray, shape) -> np.ndarray:
    P = _points(A, shape)
    hu = np.full(shape, -1000.0, dtype=np.float32)
    hu[_body(P)] = 40.0
    lung = (((P - np.array([-60.0, 0.0, 160.0])) / np.array([50.0, 45.0, 35.0])) ** 2).sum(-1) <= 1
    hu[lung] = -800.0
    top = -BODY_SEMI_MM[1] - COUCH_GAP_MM
    couch = (P[..., 1] <= top) & (P[..., 1] >= top - COUCH_MM)
    for lo, hi in PADS:
        pad = (np.abs(P[..., 0]) <= 5.0) & (P[..., 2] >= lo) & (P[..., 2] <= hi)
        couch |= pad & (P[..., 1] <= -BODY_SEMI_MM[1] + 3.0) & (P[..., 1] >= top - COUCH_MM)
    hu[couch & ~_body(P)] = 200.0
    return hu


def _seg_folder(folder: Path, A: np.ndarray, shape, body: bool = False) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    P = _points(A, shape)
    masks = {name: (((P - np.array(c)) / np.array(r)) ** 2).sum(-1) <= 1.0
             for name, (c, r) in BLOBS.items()}  # fmt: skip
    masks["kidney_right"] &= ~masks["tumour"]
    if body:
        masks["body"] = _body(P)
    for name, m in masks.items():
        nib.save(nib.Nifti1Image(m.astype(np.uint8), A), folder / f"{name}.nii.gz")
    return folder


def _save_ct(path: Path, A: np.ndarray, shape) -> Path:
    nib.save(nib.Nifti1Image(_ct(A, shape).astype(np.int16), A), path)
    return path


def _ellipse_error_mm(v_mm: np.ndarray) -> np.ndarray:
    """Distance [mm] of each point to the body's boundary (elliptic cylinder and caps)."""
    a, b, h = BODY_SEMI_MM
    t = np.linspace(0.0, 2 * np.pi, 40_000, endpoint=False)
    d, _ = cKDTree(np.column_stack([a * np.cos(t), b * np.sin(t)])).query(v_mm[:, :2])
    inside = (v_mm[:, 0] / a) ** 2 + (v_mm[:, 1] / b) ** 2 <= 1
    lateral = np.where(inside, -d, d)
    cap = np.abs(v_mm[:, 2]) - h
    return np.abs(np.maximum(lateral, cap))


@pytest.fixture(scope="module")
def ct_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("ct")
    A_seg, shape_seg = _grid(SEG_MM)
    seg = _seg_folder(root / "ts", A_seg, shape_seg)
    A_ct, shape_ct = _grid(CT_MM, _rot_z(10.0))
    ct = _save_ct(root / "ct.nii.gz", A_ct, shape_ct)
    res = import_segmentation(seg, root / "case", ImportOptions(tumor_label="tumour", ct=ct))
    return res, seg, ct


def test_the_skin_is_the_ct_body_within_one_voxel_and_not_the_couch(ct_case):
    res, _, _ = ct_case
    assert not any("convex hull" in w for w in res.warnings), res.warnings
    reach = [w for w in res.warnings if "the scan covers S" in w]
    assert len(reach) == 1, res.warnings  # said once
    assert any("removed the couch" in w for w in res.warnings), res.warnings
    v = trimesh.load(res.scene_path.parent / "skin.stl").vertices * 1000.0  # RAS mm
    err = _ellipse_error_mm(v)
    print(f"skin vs ellipse: max {err.max():.2f} mm, mean {err.mean():.2f} mm, "
          f"{len(v)} vertices; lowest A {v[:, 1].min():.2f} mm")  # fmt: skip
    pads = np.zeros(len(v), dtype=bool)
    for lo, hi in PADS:
        pads |= (v[:, 2] >= lo) & (v[:, 2] <= hi) & (np.abs(v[:, 0]) <= 15.0)
    print(f"away from the pads: max {err[~pads].max():.2f} mm; at the pads "
          f"{err[pads].max():.2f} mm")  # fmt: skip
    assert err[~pads].max() <= CT_MM
    # Where a pad touches the back, the opening leaves at most one voxel of it (a 3 mm
    # voxel 2.4 mm below the back; the surface half a voxel beyond): 1.5 voxels.
    assert pads.any() and err[pads].max() <= 1.5 * CT_MM
    # Nothing of the couch's slab (its top is at A = -115 mm).
    assert v[:, 1].min() > -BODY_SEMI_MM[1] - COUCH_GAP_MM
    # The lung is filled: no skin vertex deep inside the body.
    assert not (((v - [-60.0, 0.0, 160.0]) / [50.0, 45.0, 35.0]) ** 2).sum(-1).__le__(1.2).any()


def test_ports_lie_on_the_ct_body_surface(ct_case):
    from portopt_core.sim.task_plan import skin_port

    res, _, _ = ct_case
    scene = load_scene(res.scene_path)
    T_inv = np.linalg.inv(res.to_base)
    errs = []
    for z in (scene.region.z_min_m, 0.0, scene.region.z_max_m):
        for alpha in (90.0, 150.0, 210.0):
            hit = skin_port(scene, z, alpha)
            assert hit is not None
            p_ras_mm = (T_inv[:3, :3] @ hit[0] + T_inv[:3, 3]) * 1000.0
            errs.append(float(_ellipse_error_mm(p_ras_mm[None])[0]))
    print(f"ports vs ellipse: max {max(errs):.2f} mm")
    assert max(errs) <= CT_MM


def test_the_table_top_is_at_the_body_back(ct_case):
    from portopt_core.case.body import anterior_direction, table_top_m
    from portopt_core.clearance.geometry import table_box

    res, _, _ = ct_case
    doc = json.loads(res.scene_path.read_text())
    scene = load_scene(res.scene_path)
    assert doc["table"] == {"top_m": scene.table.top_m}
    T = res.to_base
    up = anterior_direction(scene.torso)
    back = float(up @ (T[:3, :3] @ np.array([0.0, -BODY_SEMI_MM[1], 0.0]) / 1000 + T[:3, 3]))
    gap = scene.table.top_m - back
    print(f"table top {scene.table.top_m:.4f} m, body back {back:.4f} m: {gap * 1e3:+.2f} mm")
    assert abs(gap) <= 1.5 * CT_MM / 1000.0  # the lowest skin point: a pad stub (above)
    assert table_top_m(scene) == scene.table.top_m
    extents, pose = table_box(scene)
    box_top = float(up @ pose[:3, 3]) + extents[0] / 2
    assert box_top == pytest.approx(scene.table.top_m, abs=1e-9)
    assert not any("table top (posed from the torso cylinder)" in w for w in res.warnings)


def test_a_body_mask_wins_over_the_ct(tmp_path):
    A, shape = _grid(8.0)
    seg = _seg_folder(tmp_path / "ts", A, shape, body=True)
    ct = _save_ct(tmp_path / "ct.nii.gz", *_grid(8.0))
    res = import_segmentation(seg, tmp_path / "case", ImportOptions(tumor_label="tumour", ct=ct))
    assert any("body mask (body), which wins" in w for w in res.warnings), res.warnings
    assert "table" in json.loads(res.scene_path.read_text())
    # Without --ct: no table (the scene as before), and the gap warning points at --ct.
    res0 = import_segmentation(seg, tmp_path / "case0", ImportOptions(tumor_label="tumour"))
    assert "table" not in json.loads(res0.scene_path.read_text())
    assert load_scene(res0.scene_path).table is None


def test_cli_import_with_ct(tmp_path, capsys):
    A, shape = _grid(8.0)
    seg = _seg_folder(tmp_path / "ts", A, shape)
    ct = _save_ct(tmp_path / "ct.nii.gz", *_grid(6.0))
    out = tmp_path / "case"
    code = main(["import", "segmentation", str(seg), "--tumor", "tumour", "--ct", str(ct),
                 "--out", str(out)])  # fmt: skip
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert captured.err.count("the scan covers S") == 1, captured.err
    doc = json.loads((out / "scene.json").read_text())
    assert doc["schema"] == "portopt.scene/2" and set(doc["table"]) == {"top_m"}
    assert main(["scene", "--check", str(out / "scene.json")]) == 0


def _run(argv, capsys) -> tuple[int, list[str]]:
    code = main(argv)
    return code, capsys.readouterr().err.strip().splitlines()


def test_bad_cts_give_one_error_line_naming_ct(tmp_path, capsys):
    A, shape = _grid(8.0)
    seg = _seg_folder(tmp_path / "ts", A, shape)
    bad = tmp_path / "bad"
    bad.mkdir()
    shear = A.copy()
    shear[0, 1] = 2.0
    nib.save(nib.Nifti1Image(_ct(A, shape).astype(np.int16), shear), bad / "sheared.nii.gz")
    four = np.stack([_ct(A, shape)] * 2, -1).astype(np.int16)
    nib.save(nib.Nifti1Image(four, A), bad / "four.nii.gz")
    (bad / "png.nii.gz").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64)
    # A CT of the lower body only: it misses the liver (S 60..160 mm).
    A_low, shape_low = _grid(8.0, half=(180.0, 130.0, 80.0))
    _save_ct(bad / "short.nii.gz", A_low, shape_low)
    # A label map given as the CT: no air.
    nib.save(nib.Nifti1Image(np.ones(shape, np.uint8), A), bad / "labels.nii.gz")
    cases = [
        ("sheared.nii.gz", "sheared"),
        ("four.nii.gz", "4-D"),
        ("png.nii.gz", "not a readable NIfTI"),
        ("short.nii.gz", "does not cover the segmentation's liver"),
        ("labels.nii.gz", "Hounsfield"),
        ("missing.nii.gz", "file not found"),
    ]
    out = tmp_path / "case"
    for name, words in cases:
        code, err = _run(["import", "segmentation", str(seg), "--tumor", "tumour", "--ct",
                          str(bad / name), "--out", str(out)], capsys)  # fmt: skip
        assert code == 2, (name, err)
        errors = [line for line in err if line.startswith("error:")]
        assert len(errors) == 1 and not any("Traceback" in x for x in err), err
        assert "--ct" in errors[0] and name in errors[0] and words in errors[0], errors[0]
        assert not out.exists() and not list(tmp_path.glob(".portopt-import-*")), name
    assert HU_BODY_MIN == -300.0  # the documented threshold


# ------------------------------------------------------------------ the scene field
def _v2_doc(tmp_path: Path) -> dict:
    A, shape = _grid(8.0)
    seg = _seg_folder(tmp_path / "ts", A, shape, body=True)
    res = import_segmentation(seg, tmp_path / "case", ImportOptions(tumor_label="tumour"))
    return json.loads(res.scene_path.read_text()), res.scene_path.parent


def test_table_top_is_validated_and_written_only_when_given(tmp_path):
    doc, folder = _v2_doc(tmp_path)
    plain = scene_from_dict(doc, folder)
    assert plain.table is None and "table" not in plain.to_dict()
    with_table = scene_from_dict({**doc, "table": {"top_m": -0.02}}, folder)
    assert with_table.table.top_m == -0.02
    assert with_table.to_dict()["table"] == {"top_m": -0.02}
    assert with_table.hash() != plain.hash()
    assert scene_from_dict(with_table.to_dict(), folder) == with_table
    for bad in ({"top_m": float("nan")}, {"top_m": "abc"}, {"top_m": 9.0}, {}, {"top": 0.0}):
        with pytest.raises(SceneError) as err:
            scene_from_dict({**doc, "table": bad}, folder)
        msg = str(err.value)
        assert "\n" not in msg and "table" in msg, msg
        if "top_m" in bad:
            assert "table.top_m" in msg, msg
    # A /1 document: table is a /2 field.
    d1 = default_scene().to_dict()
    assert "table" not in d1
    with pytest.raises(SceneError, match=r"table is a portopt.scene/2 field"):
        scene_from_dict({**d1, "table": {"top_m": 0.0}})
    # The default scene keeps its document and hash.
    assert default_scene().table is None
