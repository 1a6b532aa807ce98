"""portopt.scene/2 end to end (issue 10 §1 and §7): real scene and mesh files in tmp_path.

Bad input: every case of §7 through the real command line — ``portopt scene --check`` and
``portopt search --scene`` in-process (``portopt_core.cli.main``), some through a real
``python -m portopt_core.cli`` and the ``portopt`` entry point — exits 2 with exactly one
``error:`` line naming the organ (``organs[i]``) or the skin and the field, no traceback,
before any simulation, and leaves a store holding an earlier search and an earlier
result file as they were.

Valid input: a /2 scene with mesh organs and a skin loads, round-trips, reads relative
paths from the scene file's folder whatever the working directory, is keyed by its
meshes' contents (an edited mesh is a new scene hash and a new store case, a copy
elsewhere the same one), and refuses a mesh edited after the scene named its sha256.

Hostile input (hypothesis, deterministic, the settings of tests/test_hostile.py): damaged
mesh files (truncated binary STL, flipped/inserted/cut bytes, random bytes under every
suffix) and random values in every /2 field give a valid scene or one SceneError line.

The body: the default scene's torso cylinder (axis +y through (0.55, 0, 0.10) m, radius
0.11 m, length 0.5 m), tessellated as the skin; organs are icospheres and boxes inside it.
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import struct
import subprocess
import sys
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from test_hostile import HOSTILE, assert_contract, examples, hang_guard, json_values, numbers

from portopt_core.case.checks import inside_mesh, organ_sdf, surface_clearance
from portopt_core.case.io import default_scene, load_scene, scene_from_json
from portopt_core.case.meshes import MeshData
from portopt_core.case.scene import MeshOrgan, Scene, scene_from_dict
from portopt_core.case.skin import SkinSurface
from portopt_core.cli import main
from portopt_core.errors import SceneError
from portopt_core.search.store import ResultStore, case_key, open_case

V2 = "portopt.scene/2"
TORSO_CENTRE = np.array([0.55, 0.0, 0.10])  # [m], base frame
TORSO_RADIUS = 0.11  # [m]
TORSO_LENGTH = 0.5  # [m]
# trimesh builds cylinders along its z; the torso's axis is the base frame's +y:
# x -> x, y -> -z, z -> y (a rotation, det +1).
Z_TO_Y = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], dtype=float)
#: The organs of the valid scene: kidneys as icospheres at the default spheres' places,
#: a box "spleen" written in millimetres (so the scene says "units": "mm").
KIDNEY_RIGHT = (np.array([0.50, -0.005, 0.06]), 0.05)  # centre [m], radius [m]
KIDNEY_LEFT = (np.array([0.60, 0.015, 0.06]), 0.05)
SPLEEN = (np.array([0.55, -0.15, 0.07]), np.array([0.04, 0.06, 0.03]))  # centre, extents [m]
CONFIG = {"damping_arm": 0.02}  # any controller config: the case key hashes it unchanged


# ------------------------------------------------------------------ files
def torso_skin(sections: int = 64, shift_m: Any = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """The torso cylinder as a closed mesh in the base frame [m] (``sections`` round it)."""
    cyl = trimesh.creation.cylinder(radius=TORSO_RADIUS, height=TORSO_LENGTH, sections=sections)
    cyl.apply_transform(Z_TO_Y)
    cyl.apply_translation(TORSO_CENTRE + np.asarray(shift_m, dtype=float))
    return cyl


def ringed_torso(sections: int = 128, rings: int = 48) -> trimesh.Trimesh:
    """The torso cylinder with ``rings`` bands of ``sections`` quads and fan caps: a skin
    of compact triangles (trimesh's cylinder has side triangles the body's length)."""
    theta = 2 * np.pi * np.arange(sections) / sections
    y = np.linspace(-TORSO_LENGTH / 2, TORSO_LENGTH / 2, rings + 1)
    ring = np.column_stack([TORSO_RADIUS * np.cos(theta), np.zeros(sections),
                            TORSO_RADIUS * np.sin(theta)])  # fmt: skip
    side = (ring[None, :, :] + y[:, None, None] * [0.0, 1.0, 0.0]).reshape(-1, 3)
    caps = np.array([[0.0, y[0], 0.0], [0.0, y[-1], 0.0]])
    vertices = np.vstack([side, caps]) + TORSO_CENTRE
    k, j = np.meshgrid(np.arange(rings), np.arange(sections), indexing="ij")
    a, b = k * sections + j, k * sections + (j + 1) % sections
    c, d = b + sections, a + sections
    quads = np.concatenate([np.stack([a, c, b], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    low, high = len(side), len(side) + 1
    j = np.arange(sections)
    fans = np.concatenate([
        np.column_stack([np.full(sections, low), j, (j + 1) % sections]),
        np.column_stack([np.full(sections, high), rings * sections + (j + 1) % sections,
                         rings * sections + j]),
    ])  # fmt: skip
    mesh = trimesh.Trimesh(vertices, np.vstack([quads, fans]), process=False)
    if mesh.volume < 0:
        mesh.invert()
    assert mesh.is_watertight and mesh.is_winding_consistent
    return mesh


def icosphere(centre: Any, radius: float, subdivisions: int = 3) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    mesh.apply_translation(np.asarray(centre, dtype=float))
    return mesh


def box(centre: Any, extents: Any) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=extents, transform=trimesh.transformations.translation_matrix(centre)
    )


def export(mesh: trimesh.Trimesh, path: Path, file_type: str | None = None) -> str:
    """Write ``mesh`` to ``path`` (format from the suffix); its file name."""
    data = mesh.export(file_type=file_type or path.suffix[1:])
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path.name


def binary_stl(path: Path, triangles: np.ndarray) -> str:
    """A binary STL written byte by byte (80-byte header, count, 50 bytes a triangle)."""
    rec = np.zeros(len(triangles), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = triangles
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(triangles)) + rec.tobytes())
    return path.name


def base_doc(folder: Path, skin_sections: int = 64, subdivisions: int = 3) -> dict[str, Any]:
    """A valid /2 document with its mesh files written to ``folder``; scene.json too."""
    doc = default_scene().to_dict()
    doc["schema"] = V2
    doc["skin"] = {"mesh": export(torso_skin(skin_sections), folder / "skin.stl")}
    kr = export(icosphere(*KIDNEY_RIGHT, subdivisions), folder / "kidney_right.stl")
    kl = export(icosphere(*KIDNEY_LEFT, subdivisions), folder / "kidney_left.obj")
    spleen_mm = box(*SPLEEN)
    spleen_mm.apply_scale(1000.0)  # the file is in millimetres
    sp = export(spleen_mm, folder / "spleen.ply")
    doc["organs"] = [
        {"name": "kidney_right", "mesh": kr},
        {"name": "kidney_left", "mesh": kl, "units": "m", "field_extent_m": 0.04},
        {"name": "spleen", "mesh": sp, "units": "mm"},
    ]
    write_scene(folder, doc)
    return doc


def write_scene(folder: Path, doc: dict[str, Any]) -> Path:
    path = folder / "scene.json"
    path.write_text(json.dumps(doc, indent=1))
    return path


# ------------------------------------------------------------------ the command line
def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    try:
        with hang_guard():
            rc = main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return rc, out, err


def portopt_commands() -> list[list[str]]:
    """The two real ways to start the command line: the module and the entry point."""
    entry = Path(sys.executable).with_name("portopt")
    assert entry.exists(), f"no portopt entry point next to {sys.executable}"
    return [[sys.executable, "-m", "portopt_core.cli"], [str(entry)]]


def assert_one_error(rc: int, err: str, needles: tuple[str, ...]) -> str:
    """Exit 2 and exactly one stderr line, ``error: …``, holding every needle."""
    assert rc == 2, f"exit {rc}: {err!r}"
    assert "Traceback" not in err, err
    assert err.startswith("error: ") and err.endswith("\n") and err.count("\n") == 1, err
    for needle in needles:
        assert needle in err, f"{needle!r} not in {err!r}"
    return err[len("error: ") : -1]


# ------------------------------------------------------------------ §7 cases
Mutate = Callable[[dict[str, Any], Path], None]


def _set_organ(i: int, **fields: Any) -> Mutate:
    def mutate(doc: dict[str, Any], folder: Path) -> None:  # noqa: ARG001
        doc["organs"][i].update(fields)

    return mutate


def _organ_file(i: int, make: Callable[[Path], str]) -> Mutate:
    """organs[i] reads the file ``make(folder)`` writes (returns its name)."""

    def mutate(doc: dict[str, Any], folder: Path) -> None:
        doc["organs"][i]["mesh"] = make(folder)
        doc["organs"][i].pop("units", None)

    return mutate


def _skin_file(make: Callable[[Path], str]) -> Mutate:
    def mutate(doc: dict[str, Any], folder: Path) -> None:
        doc["skin"] = {"mesh": make(folder)}

    return mutate


def _write_bytes(name: str, data: bytes) -> Callable[[Path], str]:
    def make(folder: Path) -> str:
        (folder / name).write_bytes(data)
        return name

    return make


def _write_mesh(name: str, mesh: Callable[[], trimesh.Trimesh]) -> Callable[[Path], str]:
    return lambda folder: export(mesh(), folder / name)


def _sparse(name: str, size: int) -> Callable[[Path], str]:
    """A file of ``size`` bytes that takes no disk (its size is all the reader sees first)."""

    def make(folder: Path) -> str:
        with open(folder / name, "wb") as fh:
            fh.truncate(size)
        return name

    return make


def _open_cap() -> trimesh.Trimesh:
    """An icosphere with its top third cut away: a hole far too large to fill."""
    mesh = icosphere(*KIDNEY_LEFT)
    mesh.update_faces(mesh.triangles_center[:, 2] < KIDNEY_LEFT[0][2] + 0.02)
    return mesh


def _pierced() -> trimesh.Trimesh:
    """An icosphere with one triangle removed: a small hole trimesh closes."""
    mesh = icosphere(*KIDNEY_LEFT)
    mesh.update_faces(np.arange(len(mesh.faces)) != 0)
    return mesh


def _two_boxes_on_an_edge() -> trimesh.Trimesh:
    """Two closed boxes sharing one edge: four triangles meet there (non-manifold)."""
    c = KIDNEY_LEFT[0]
    a = box(c + [0.01, 0.0, 0.01], [0.02, 0.02, 0.02])
    b = box(c - [0.01, 0.0, 0.01], [0.02, 0.02, 0.02])
    return trimesh.util.concatenate([a, b])


def _skin_open_at_one_end() -> trimesh.Trimesh:
    """The torso cylinder without its +y cap: a scan cut open at the body's end."""
    skin = torso_skin()
    skin.update_faces(skin.face_normals[:, 1] < 0.5)
    return skin


def _flat_square() -> trimesh.Trimesh:
    return box(KIDNEY_LEFT[0], [0.05, 0.05, 0.0])


def _obj_2d(folder: Path) -> str:
    """An OBJ whose vertices have 2 coordinates (trimesh reads them as 2-D points)."""
    (folder / "flat2d.obj").write_text("v 0 0\nv 1 0\nv 0 1\nv 1 1\nf 1 2 3\nf 2 4 3\n")
    return "flat2d.obj"


def _truncated_stl(folder: Path) -> str:
    data = icosphere(*KIDNEY_LEFT).export(file_type="stl")
    (folder / "cut.stl").write_bytes(data[: len(data) // 2])
    return "cut.stl"


def _too_many_faces(folder: Path) -> str:
    tri = icosphere(*KIDNEY_LEFT, 1).triangles
    return binary_stl(folder / "dense.stl", np.resize(tri, (200_001, 3, 3)))


def _folder_named_stl(folder: Path) -> str:
    (folder / "organ.stl").mkdir()
    return "organ.stl"


def _fifo(folder: Path) -> str:
    os.mkfifo(folder / "pipe.stl")
    return "pipe.stl"


def _frame(matrix: list[list[float]]) -> Mutate:
    def mutate(doc: dict[str, Any], folder: Path) -> None:  # noqa: ARG001
        doc["frame"] = {"to_base": matrix}

    return mutate


def _rot_z(deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.radians(deg), [0, 0, 1])


def _more_organs(total: int) -> Mutate:
    """``total`` organs: the three meshes and small icospheres spaced along the axis."""

    def mutate(doc: dict[str, Any], folder: Path) -> None:
        for k in range(total - len(doc["organs"])):
            centre = TORSO_CENTRE + [0.0, -0.2 + 0.025 * k, -0.07]
            name = export(icosphere(centre, 0.008, 1), folder / f"node_{k}.stl")
            doc["organs"].append({"name": f"node_{k}", "mesh": name})

    return mutate


def _units_m_for_mm_file(doc: dict[str, Any], folder: Path) -> None:  # noqa: ARG001
    doc["organs"][2]["units"] = "m"


def _far_in_the_file(doc: dict[str, Any], folder: Path) -> None:
    doc["organs"][1]["mesh"] = export(
        icosphere(KIDNEY_LEFT[0] + [1.0, 0.0, 0.0], 0.05), folder / "far.stl"
    )


def _far_without_skin(doc: dict[str, Any], folder: Path) -> None:
    del doc["skin"]
    _far_in_the_file(doc, folder)


def _tumour_in_organ(doc: dict[str, Any], folder: Path) -> None:
    centre = np.array(doc["tumor"]["center_m"])
    doc["organs"][1]["mesh"] = export(icosphere(centre, 0.03), folder / "swallow.stl")


def _contour_outside(doc: dict[str, Any], folder: Path) -> None:  # noqa: ARG001
    c = np.array(doc["tumor"]["center_m"])
    del doc["tumor"]["contour_radius_m"]
    theta = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = c + 0.15 * np.column_stack([np.cos(theta), np.zeros(12), np.sin(theta)])
    doc["tumor"]["contour_m"] = ring.tolist()


BAD: dict[str, tuple[Mutate, tuple[str, ...]]] = {
    # A missing, empty or non-mesh file.
    "missing_file": (
        _set_organ(1, mesh="no_such.stl"),
        ("organs[1].mesh", "no_such.stl", "no such file"),
    ),
    "empty_file": (
        _organ_file(1, _write_bytes("empty.stl", b"")),
        ("organs[1].mesh", "empty.stl", "empty"),
    ),
    "text_as_stl": (
        _organ_file(1, _write_bytes("notes.stl", b"kidney notes\n" * 20)),
        ("organs[1].mesh", "notes.stl", "not a mesh"),
    ),
    "random_bytes_as_glb": (
        _organ_file(1, _write_bytes("k.glb", np.random.default_rng(7).bytes(4000))),
        ("organs[1].mesh", "k.glb", "GLB"),
    ),
    "truncated_binary_stl": (
        _organ_file(1, _truncated_stl),
        ("organs[1].mesh", "cut.stl", "truncated"),
    ),
    "obj_with_2d_vertices": (
        _organ_file(1, _obj_2d),
        ("organs[1].mesh", "flat2d.obj", "3 coordinates"),
    ),
    "unknown_suffix": (
        _organ_file(1, _write_bytes("kidney.png", b"\x89PNG")),
        ("organs[1].mesh", "kidney.png", "unknown mesh file type"),
    ),
    "a_folder": (_organ_file(1, _folder_named_stl), ("organs[1].mesh", "organ.stl", "folder")),
    "a_fifo": (_organ_file(1, _fifo), ("organs[1].mesh", "pipe.stl", "pipe")),
    "nul_in_path": (_set_organ(1, mesh="kid\x00ney.stl"), ("organs[1].mesh", "NUL")),
    "lone_surrogate_in_path": (
        _set_organ(1, mesh="kid\ud800ney.stl"),
        ("organs[1].mesh", "file name"),
    ),
    "skin_missing": (
        _skin_file(lambda f: "nobody.stl"),
        ("skin.mesh", "nobody.stl", "no such file"),
    ),
    "skin_not_a_mesh": (
        _skin_file(_write_bytes("skin.obj", b"\x00\x01" * 500)),
        ("skin.mesh", "skin.obj"),
    ),
    # A flat or zero-volume mesh.
    "flat_mesh": (
        _organ_file(1, _write_mesh("sheet.stl", _flat_square)),
        ("organs[1].mesh", "sheet.stl", "flat"),
    ),
    "tiny_volume": (
        _organ_file(1, _write_mesh("speck.stl", lambda: icosphere(KIDNEY_LEFT[0], 5e-4))),
        ("organs[1].mesh", "speck.stl", "mm³"),
    ),
    # A mesh that is not closed and cannot be repaired (a repairable one: see below).
    "open_mesh": (
        _organ_file(1, _write_mesh("bowl.stl", _open_cap)),
        ("organs[1].mesh", "bowl.stl", "open"),
    ),
    "non_manifold": (
        _organ_file(1, _write_mesh("pair.stl", _two_boxes_on_an_edge)),
        ("organs[1].mesh", "pair.stl", "not closed"),
    ),
    "open_skin": (
        _skin_file(_write_mesh("tube.stl", _skin_open_at_one_end)),
        ("skin.mesh", "tube.stl", "open"),
    ),
    # Over 200k faces or 50 MiB.
    "too_many_faces": (_organ_file(1, _too_many_faces), ("organs[1].mesh", "dense.stl", "200,000")),
    "too_many_bytes": (
        _organ_file(1, _sparse("huge.stl", 50 * 2**20 + 1)),
        ("organs[1].mesh", "huge.stl", "50 MiB"),
    ),
    "skin_too_many_bytes": (
        _skin_file(_sparse("huge_skin.ply", 60 * 2**20)),
        ("skin.mesh", "huge_skin.ply", "MiB"),
    ),
    # Units other than m or mm.
    "units_cm": (_set_organ(1, units="cm"), ("organs[1].units", "'cm'")),
    "units_upper_case": (_set_organ(2, units="MM"), ("organs[2].units", "'MM'")),
    "units_number": (_set_organ(1, units=1000), ("organs[1].units", "1000")),
    "skin_units_inch": (lambda d, f: d["skin"].update(units="inch"), ("skin.units", "'inch'")),
    # A negative or zero field_extent_m.
    "field_extent_zero": (_set_organ(1, field_extent_m=0), ("organs[1].field_extent_m", "> 0")),
    "field_extent_negative": (
        _set_organ(1, field_extent_m=-0.02),
        ("organs[1].field_extent_m", "-0.02"),
    ),
    "field_extent_text": (
        _set_organ(0, field_extent_m="5cm"),
        ("organs[0].field_extent_m", "number"),
    ),
    # A to_base that is not rigid.
    "to_base_scaled": (
        _frame((np.diag([1.001, 1, 1, 1])).tolist()),
        ("frame.to_base", "orthonormal"),
    ),
    "to_base_sheared": (
        _frame([[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        ("frame.to_base", "orthonormal"),
    ),
    "to_base_mirrored": (
        _frame(np.diag([-1.0, 1, 1, 1]).tolist()),
        ("frame.to_base", "reflection"),
    ),
    "to_base_projective": (
        _frame([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]),
        ("frame.to_base", "last row"),
    ),
    "to_base_3x3": (_frame(np.eye(3).tolist()), ("frame.to_base", "4")),
    "to_base_in_mm": (
        _frame([[1, 0, 0, 550], [0, 1, 0, 0], [0, 0, 1, 100], [0, 0, 0, 1]]),
        ("frame.to_base", "mm"),
    ),
    # More than 16 organs.
    "seventeen_organs": (_more_organs(17), ("organs", "at most 16", "17")),
    # An organ far outside the body.
    "mm_file_declared_m": (_units_m_for_mm_file, ("organs[2].mesh", "spleen.ply", '"units": "mm"')),
    "organ_1m_away_in_its_file": (
        _far_in_the_file,
        ("organs[1].mesh", "far.stl", "outside the skin"),
    ),
    "organ_1m_away_by_offset": (
        _set_organ(1, offset_m=[0.0, 0.0, 1.0]),
        ("organs[1].offset_m", "kidney_left", "outside the skin"),
    ),
    "organ_1m_away_no_skin": (_far_without_skin, ("organs[1].mesh", "far.stl", "torso cylinder")),
    "organ_moved_out_by_to_base": (_frame(_rot_z(90).tolist()), ("skin.mesh", "torso axis")),
    # The tumour's centre deep inside an organ that does not host it.
    "tumour_inside_non_host": (
        _tumour_in_organ,
        ("tumor.center_m", "organs[1]", "kidney_left", "does not host"),
    ),
    "host_far_from_tumour": (
        _set_organ(1, hosts_tumor=True),
        ("organs[1].hosts_tumor", "kidney_left"),
    ),
    "tumour_outside_skin": (
        lambda d, f: d["tumor"].update(center_m=[0.55, 0.0, 0.25]),
        ("tumor.center_m", "skin"),
    ),
    "contour_outside_skin": (_contour_outside, ("tumor.contour_m", "skin")),
    # A skin that does not contain the torso axis.
    "skin_beside_the_axis": (
        _skin_file(_write_mesh("beside.stl", lambda: torso_skin(shift_m=(0.2, 0, 0)))),
        ("skin.mesh", "beside.stl", "torso axis"),
    ),
    "skin_shorter_than_region": (
        _skin_file(_write_mesh("short.stl", lambda: box(TORSO_CENTRE, [0.2, 0.2, 0.2]))),
        ("skin.mesh", "short.stl", "torso axis"),
    ),
}


def _bad_scene(case: str, folder: Path) -> Path:
    doc = base_doc(folder)
    mutate, _ = BAD[case]
    mutate(doc, folder)
    return write_scene(folder, doc)


# ------------------------------------------------------------------ a store with a search
@pytest.fixture(scope="module")
def earlier(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A store and a result file of a real earlier search (1 port of the default case)."""
    folder = tmp_path_factory.mktemp("earlier")
    db, out = folder / "runs.db", folder / "result.json"
    region = ["--z-min", "0", "--z-max", "0", "--z-step", "0.05",
              "--alpha-min", "120", "--alpha-max", "120", "--alpha-step", "5"]  # fmt: skip
    argv = ["search", *region, "--no-resilience", "--workers", "1", "--quiet"]
    r = subprocess.run(
        [*portopt_commands()[0], *argv, "--store", str(db), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    with ResultStore(db) as store:
        cases = {c.case_key: c.n_runs for c in store.cases()}
    assert sum(cases.values()) >= 1
    return {"db": db, "out": out, "cases": cases, "result": out.read_bytes()}


def _copy_earlier(earlier: dict[str, Any], folder: Path) -> tuple[Path, Path]:
    db, out = folder / "runs.db", folder / "result.json"
    shutil.copy(earlier["db"], db)
    out.write_bytes(earlier["result"])
    return db, out


def _assert_nothing_lost(earlier: dict[str, Any], db: Path, out: Path) -> None:
    """The store still opens and holds the earlier runs; the result file is unchanged."""
    assert out.read_bytes() == earlier["result"]
    with ResultStore(db) as store:
        assert {c.case_key: c.n_runs for c in store.cases()} == earlier["cases"]
    for key in earlier["cases"]:
        _, runs = open_case(db, key)
        assert len(runs) == earlier["cases"][key]


class _NoSearch:
    """Stands in for run_search: reaching it means a bad scene got past validation."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise AssertionError("a search started for a scene that should have been refused")


# ------------------------------------------------------------------ §7 through the CLI
@pytest.mark.parametrize("case", sorted(BAD))
def test_scene_check_of_a_bad_v2_scene_is_one_error_line_naming_the_field(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = _bad_scene(case, tmp_path)
    rc, out, err = cli(["scene", "--check", str(scene)], capsys)
    message = assert_one_error(rc, err, BAD[case][1])
    assert out == ""
    # The command line prints the reader's own message (control characters escaped).
    with pytest.raises(SceneError) as got:
        load_scene(scene)
    assert "\n" not in str(got.value)
    assert message == "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(got.value))


@pytest.mark.parametrize("case", sorted(BAD))
def test_search_of_a_bad_v2_scene_stops_before_searching_and_keeps_the_store(
    case: str,
    tmp_path: Path,
    earlier: dict[str, Any],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scene = _bad_scene(case, tmp_path)
    db, out = _copy_earlier(earlier, tmp_path)
    monkeypatch.setattr("portopt_core.search.run_search", _NoSearch)
    argv = ["search", "--scene", str(scene), "--store", str(db), "--out", str(out), "--quiet"]
    rc, stdout, err = cli(argv, capsys)
    assert_one_error(rc, err, BAD[case][1])
    assert stdout == ""
    _assert_nothing_lost(earlier, db, out)


@pytest.mark.parametrize(
    "case",
    ["missing_file", "to_base_sheared", "tumour_inside_non_host", "nul_in_path"],
)  # fmt: skip
def test_a_bad_v2_scene_through_a_real_process_is_one_error_line_and_keeps_the_store(
    case: str, tmp_path: Path, earlier: dict[str, Any]
) -> None:
    scene = _bad_scene(case, tmp_path)
    db, out = _copy_earlier(earlier, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for command in portopt_commands():
        for argv in (
            ["scene", "--check", str(scene)],
            ["search", "--scene", str(scene), "--store", str(db), "--out", str(out), "--quiet"],
        ):
            r = subprocess.run(
                [*command, *argv], capture_output=True, text=True, timeout=120, cwd=elsewhere
            )
            assert_one_error(r.returncode, r.stderr, BAD[case][1])
            assert r.stdout == ""
    _assert_nothing_lost(earlier, db, out)


def test_an_open_mesh_trimesh_can_close_is_repaired_with_one_warning_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = base_doc(tmp_path)
    doc["organs"][1]["mesh"] = export(_pierced(), tmp_path / "pierced.stl")
    scene = write_scene(tmp_path, doc)
    rc, out, err = cli(["scene", "--check", str(scene)], capsys)
    assert rc == 0, err
    assert out.startswith(f"ok: {scene} is a valid {V2} scene")
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("warning: organs[1].mesh pierced.stl was not closed (1 hole")
    assert "repaired with trimesh" in lines[0]
    # The same through a real process.
    r = subprocess.run(
        [*portopt_commands()[1], "scene", "--check", str(scene)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and r.stderr == err and r.stdout == out, r.stderr
    # And the repaired organ is closed, of about the sphere's volume.
    organ = load_scene(scene).organs[1]
    assert organ.data.to_trimesh().is_watertight
    assert organ.data.volume_m3 == pytest.approx(4 / 3 * np.pi * 0.05**3, rel=0.02)


def test_exactly_sixteen_organs_are_allowed_in_v2_and_thirty_two_spheres_in_v1(
    tmp_path: Path,
) -> None:
    doc = base_doc(tmp_path)
    _more_organs(16)(doc, tmp_path)
    assert len(load_scene(write_scene(tmp_path, doc)).organs) == 16
    v1 = default_scene().to_dict()
    v1["organs"] = [
        {"name": f"s{k}", "center_m": (TORSO_CENTRE + [0, -0.2 + 0.0125 * k, 0]).tolist(),
         "radius_m": 0.01}
        for k in range(32)
    ]  # fmt: skip
    assert len(scene_from_dict(v1).organs) == 32


# ------------------------------------------------------------------ valid /2 scenes
def test_a_v2_scene_with_mesh_organs_and_a_skin_loads_with_its_parts_in_the_base_frame(
    tmp_path: Path,
) -> None:
    scene = load_scene(write_scene(tmp_path, base_doc(tmp_path)))
    assert scene.schema == V2 and scene.uses_v2
    assert all(isinstance(o, MeshOrgan) for o in scene.organs)
    kr, kl, spleen = scene.organs
    assert kr.field_extent_m == 0.05 and kl.field_extent_m == 0.04  # default and given
    # Icospheres' volume centroids are their centres; the mm box is read in metres.
    np.testing.assert_allclose(kr.center_m, KIDNEY_RIGHT[0], atol=1e-12)
    np.testing.assert_allclose(spleen.center_m, SPLEEN[0], atol=1e-9)
    np.testing.assert_allclose(spleen.bounds_m[1] - spleen.bounds_m[0], SPLEEN[1], atol=1e-9)
    assert scene.skin is not None and scene.skin.data.to_trimesh().is_watertight
    assert scene.warnings() == []


def test_a_v2_scene_round_trips_with_the_same_hash(tmp_path: Path) -> None:
    doc = base_doc(tmp_path)
    doc["frame"] = {"to_base": np.eye(4).tolist()}
    doc["organs"][0]["hosts_tumor"] = True
    doc["organs"][2]["offset_m"] = [0.0, 0.01, 0.0]
    scene = load_scene(write_scene(tmp_path, doc))
    again = scene_from_dict(scene.to_dict())
    assert again == scene and again.hash() == scene.hash()
    assert scene_from_json(scene.to_json()) == scene
    # As written (paths relative to the scene file), read from its folder: the same.
    written = scene.to_dict(mesh_paths="as_written")
    assert written["organs"][0]["mesh"] == "kidney_right.stl"
    assert scene_from_dict(written, base_dir=tmp_path) == scene
    # Every mesh entry names its file's content.
    entries = [*scene.to_dict()["organs"], scene.to_dict()["skin"]]
    assert all(len(e["sha256"]) == 64 for e in entries)


def test_relative_mesh_paths_are_read_from_the_scene_files_folder_not_the_working_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    case = tmp_path / "case"
    case.mkdir()
    scene_file = write_scene(case, base_doc(case))
    reference = load_scene(scene_file)
    # A decoy: the working directory has other files of the same names.
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    export(icosphere(KIDNEY_RIGHT[0], 0.02), cwd / "kidney_right.stl")
    shutil.copy(case / "skin.stl", cwd / "skin.stl")
    monkeypatch.chdir(cwd)
    got = load_scene(Path("..") / "case" / "scene.json")
    assert got == reference and got.hash() == reference.hash()
    assert got.organs[0].data.path == (case / "kidney_right.stl").resolve()
    r = subprocess.run(
        [*portopt_commands()[0], "scene", "--check", "../case/scene.json"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )
    assert r.returncode == 0, r.stderr
    assert f"hash {reference.hash()}" in r.stdout


def test_a_mesh_edited_after_the_scene_named_its_sha256_is_refused_by_name(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scene = load_scene(write_scene(tmp_path, base_doc(tmp_path)))
    pinned = write_scene(tmp_path, scene.to_dict(mesh_paths="as_written"))
    assert load_scene(pinned) == scene  # the sha256 entries match the files
    export(icosphere(KIDNEY_LEFT[0], 0.049), tmp_path / "kidney_left.obj")
    rc, _, err = cli(["scene", "--check", str(pinned)], capsys)
    assert_one_error(rc, err, ("organs[1].mesh", "kidney_left.obj", "has changed", "sha256"))
    (tmp_path / "skin.stl").write_bytes(torso_skin(65).export(file_type="stl"))
    export(icosphere(KIDNEY_LEFT[0], 0.05), tmp_path / "kidney_left.obj")  # restored
    rc, _, err = cli(["scene", "--check", str(pinned)], capsys)
    assert_one_error(rc, err, ("skin.mesh", "skin.stl", "has changed"))


def test_an_edited_mesh_makes_a_new_scene_hash_and_a_new_store_case(tmp_path: Path) -> None:
    scene_file = write_scene(tmp_path, base_doc(tmp_path))
    before = load_scene(scene_file)
    key_before = case_key(before.to_dict(), CONFIG)
    export(icosphere(KIDNEY_RIGHT[0], 0.048), tmp_path / "kidney_right.stl")
    after = load_scene(scene_file)
    assert after != before
    assert after.hash() != before.hash()
    assert case_key(after.to_dict(), CONFIG) != key_before
    # Only the edited organ's hash changed.
    assert after.organs[0].data.sha256 != before.organs[0].data.sha256
    assert [o.data.sha256 for o in after.organs[1:]] == [o.data.sha256 for o in before.organs[1:]]
    # The store keeps the two apart.
    with ResultStore(tmp_path / "runs.db") as store:
        for scene in (before, after):
            store.put_case(case_key(scene.to_dict(), CONFIG), scene.to_dict(), CONFIG)
        assert len(store.cases()) == 2


def test_the_same_meshes_in_another_folder_are_the_same_scene_and_case(tmp_path: Path) -> None:
    first = tmp_path / "first"
    first.mkdir()
    write_scene(first, base_doc(first))
    second = tmp_path / "moved" / "elsewhere"
    shutil.copytree(first, second)
    a, b = load_scene(first / "scene.json"), load_scene(second / "scene.json")
    assert a.to_dict()["organs"][0]["mesh"] != b.to_dict()["organs"][0]["mesh"]
    assert a == b and a.hash() == b.hash()
    assert case_key(a.to_dict(), CONFIG) == case_key(b.to_dict(), CONFIG)


@pytest.mark.parametrize(
    ("field", "mutate"),
    [
        ("skin", lambda d: None),
        ("organs[0].mesh", lambda d: d.pop("skin")),
        ("organs[1].hosts_tumor",
         lambda d: (d.pop("skin"), d.update(organs=[*default_scene().to_dict()["organs"]]),
                    d["organs"][1].update(hosts_tumor=True))),
        ("frame", lambda d: (d.pop("skin"), d.update(frame={"to_base": np.eye(4).tolist()}))),
        ("tumor.contour_m",
         lambda d: (d.pop("skin"), d.update(organs=default_scene().to_dict()["organs"]),
                    d["tumor"].update(contour_m=[[0.5, 0, 0]] * 8))),
    ],
)  # fmt: skip
def test_v2_fields_in_a_document_tagged_v1_are_refused_naming_the_schema(
    field: str, mutate: Callable[[dict], Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc = base_doc(tmp_path)
    doc["schema"] = "portopt.scene/1"
    mutate(doc)
    rc, _, err = cli(["scene", "--check", str(write_scene(tmp_path, doc))], capsys)
    assert_one_error(rc, err, (field, V2, '"schema": "portopt.scene/1"'))


def test_sphere_only_documents_mean_what_they_meant(tmp_path: Path) -> None:
    v1 = default_scene()
    doc = v1.to_dict()
    assert doc["schema"] == "portopt.scene/1" and not v1.uses_v2
    # A /1 document with an unknown key keeps its /1 message.
    bad = copy.deepcopy(doc)
    bad["organs"][0]["colour"] = "red"
    with pytest.raises(SceneError, match=r"^unknown key 'colour' in organs\[0\] \(allowed: "):
        scene_from_dict(bad)
    # Tagged /2 but holding only spheres and a cylinder: the same case, written as /1.
    doc2 = copy.deepcopy(doc)
    doc2["schema"] = V2
    same = scene_from_dict(doc2)
    assert same == v1 and same.hash() == v1.hash() and same.to_dict() == doc
    assert case_key(same.to_dict(), CONFIG) == case_key(doc, CONFIG)


# ------------------------------------------------------------------ the cheaper checks
def _torus(major: float = 0.08, minor: float = 0.03) -> trimesh.Trimesh:
    mesh = trimesh.creation.torus(major_radius=major, minor_radius=minor)
    mesh.apply_translation(TORSO_CENTRE)
    return mesh


@pytest.mark.parametrize("shape", ["ringed_torso", "long_triangles", "torus", "far_from_origin"])
def test_inside_mesh_decides_every_point_as_the_winding_number_does(shape: str) -> None:
    """inside_mesh certifies most points through surface-free balls; on points near and
    far from the surface, on both sides, it agrees with the winding number of each."""
    rng = np.random.default_rng(20261215)
    print(f"seed 20261215, shape {shape}")
    mesh = {"ringed_torso": ringed_torso(), "long_triangles": torso_skin(64),
            "torus": _torus(), "far_from_origin": ringed_torso(64, 24)}[shape]  # fmt: skip
    if shape == "far_from_origin":
        mesh.apply_translation([4.0, -3.0, 2.5])
    data = mesh_data(mesh)
    surface = SkinSurface(data)
    lo, hi = mesh.bounds
    span = hi - lo
    box_points = rng.uniform(lo - 0.1 * span, hi + 0.1 * span, (300, 3))
    # Points within 1 µm to 1 cm of the surface, either side.
    on, face = trimesh.sample.sample_surface(mesh, 300, seed=1)
    step = rng.choice([-1.0, 1.0], 300) * 10.0 ** rng.uniform(-6, -2, 300)
    near = on + step[:, None] * mesh.face_normals[face]
    # A line of points 1 mm apart through the wall: the verdict flips where it crosses.
    ray = np.array([1.0, 0.0, 0.1]) / np.linalg.norm([1.0, 0.0, 0.1])
    line = data.centroid_m + np.linspace(0, span.max(), 400)[:, None] * ray
    points = np.vstack([box_points, near, line])
    want = surface.contains(points)
    got = inside_mesh(data, points)
    assert np.array_equal(got, want), np.flatnonzero(got != want)
    assert 0 < want.sum() < len(want)
    flips = np.flatnonzero(np.diff(want[-400:].astype(int)))
    assert len(flips) >= 1


def mesh_data(mesh: trimesh.Trimesh) -> MeshData:
    """The triangles of ``mesh`` as read_mesh returns them (no file behind them)."""
    return MeshData(mesh.vertices, mesh.faces, "0" * 64, Path("test.stl"))


def test_surface_clearance_is_within_a_triangles_size_below_the_exact_distance() -> None:
    """exact − ρ_max <= bound <= exact, ρ_max the largest triangle's bounding radius
    (every centroid is at least the exact distance away, and at most ρ_max is taken off)."""
    rng = np.random.default_rng(11)
    print("seed 11")
    for name, mesh in (
        ("ringed torso", ringed_torso()),
        ("torus", _torus()),
        ("icosphere", icosphere(TORSO_CENTRE, 0.05, 2)),
        ("long triangles", torso_skin(64)),
    ):
        data = mesh_data(mesh)
        points = rng.uniform(mesh.bounds[0] - 0.05, mesh.bounds[1] + 0.05, (400, 3))
        exact = np.abs(trimesh.proximity.signed_distance(mesh, points))
        tri = mesh.triangles
        rho = np.linalg.norm(tri - tri.mean(axis=1, keepdims=True), axis=2).max()
        bound = surface_clearance(data, points)
        assert np.all(bound <= exact + 1e-12), name
        assert np.all(bound >= np.maximum(exact - rho, 0.0) - 1e-12), name
        if name != "long triangles":  # there ρ_max (0.25 m) exceeds every distance
            assert np.count_nonzero(bound > 0) > 200, name


def test_organ_sdf_matches_trimesh_exact_signed_distance(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    print("seed 5")
    doc = base_doc(tmp_path)
    doc["organs"][1]["mesh"] = export(_torus(0.04, 0.015), tmp_path / "torus.stl")
    scene = load_scene(write_scene(tmp_path, doc))
    for organ in scene.organs:
        mesh = organ.data.to_trimesh()
        points = rng.uniform(organ.bounds_m[0] - 0.03, organ.bounds_m[1] + 0.03, (60, 3))
        want = -trimesh.proximity.signed_distance(mesh, points)
        np.testing.assert_allclose(organ_sdf(organ, points), want, atol=1e-9)


# ------------------------------------------------------------------ hostile input
@pytest.fixture(scope="module")
def hostile_case(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A small valid /2 case (coarse meshes: many examples per second) and its files."""
    folder = tmp_path_factory.mktemp("hostile_v2")
    doc = base_doc(folder, skin_sections=32, subdivisions=2)
    mesh = icosphere(*KIDNEY_LEFT, 2)
    sources = {
        "binary.stl": mesh.export(file_type="stl"),
        "ascii.stl": trimesh.exchange.stl.export_stl_ascii(mesh).encode(),
        "text.obj": mesh.export(file_type="obj").encode(),
        "binary.ply": mesh.export(file_type="ply"),
        "ascii.ply": trimesh.exchange.ply.export_ply(mesh, encoding="ascii"),
        "scene.glb": mesh.export(file_type="glb"),
    }
    skin = torso_skin(32)
    skins = {"binary.stl": skin.export(file_type="stl"), "scene.glb": skin.export(file_type="glb")}
    return {"folder": folder, "doc": doc, "organ": sources, "skin": skins}


@st.composite
def damaged_mesh_bytes(draw: st.DrawFn, sources: dict[str, bytes]) -> tuple[bytes, str]:
    """A valid mesh file's bytes, damaged, and the suffix it is given."""
    name = draw(st.sampled_from(sorted(sources)))
    data = bytearray(sources[name])
    suffix = draw(st.sampled_from([Path(name).suffix] * 3 + [".stl", ".obj", ".ply", ".glb"]))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "cut", "random", "count"]))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "truncate":
            data = data[:i]
        elif op == "flip" and data:
            data[i] ^= draw(st.integers(1, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "cut":
            del data[i : i + draw(st.integers(1, 400))]
        elif op == "random":
            data = bytearray(draw(st.binary(min_size=0, max_size=3000)))
        elif op == "count" and len(data) >= 84:  # a binary STL's triangle count, lied about
            data[80:84] = struct.pack("<I", draw(st.sampled_from([0, 1, 2**31, 2**32 - 1])))
    return bytes(data), suffix


TRIED: Counter[str] = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report(request: pytest.FixtureRequest) -> Iterator[None]:
    """How many hostile examples ran and how they ended, printed past pytest's capture."""
    yield
    if not TRIED:
        return
    lines = ["hostile /2 input: outcomes"] + [f"  {k}: {v}" for k, v in sorted(TRIED.items())]
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print("\n" + "\n".join(lines))


def _outcome(test: str, verdict: str | None) -> None:
    """Count an example: valid, or refused by the check its message names first."""
    if verdict is None:
        TRIED[f"{test}: valid"] += 1
        return
    head = verdict.split(" ")[0].split(":")[0]
    field = "organs[i]" + head[head.index("]") + 1 :] if head.startswith("organs[") else head
    TRIED[f"{test}: refused at {field}"] += 1


def _library_verdict(doc: dict[str, Any], folder: Path) -> str | None:
    """None if the /2 document is accepted (then it round-trips), else its message."""
    try:
        with hang_guard():
            scene = scene_from_dict(doc, base_dir=folder)
    except SceneError as err:
        message = str(err)
        assert message and "\n" not in message and "Traceback" not in message
        return message
    _check_accepted(scene)
    return None


def _check_accepted(scene: Scene) -> None:
    """What an accepted /2 scene guarantees: a closed organ or sphere inside the body,
    the axis inside the skin, and a document that reads back as the same scene."""
    for organ in scene.organs:
        if isinstance(organ, MeshOrgan):
            assert np.isfinite(organ.vertices_m).all() and organ.data.volume_m3 > 0
    if scene.skin is not None:
        z = np.linspace(scene.region.z_min_m, scene.region.z_max_m, 7)
        axis = scene.torso.center_m + z[:, None] * scene.torso.axis
        assert scene.skin.surface().contains(axis).all()
    again = scene_from_dict(scene.to_dict())
    assert again == scene and again.hash() == scene.hash()


@settings(HOSTILE, max_examples=examples(400))
@given(data=st.data())
def test_a_damaged_organ_or_skin_file_gives_a_scene_or_one_line_naming_it(
    data: st.DataObject, hostile_case: dict[str, Any]
) -> None:
    folder = hostile_case["folder"]
    part = data.draw(st.sampled_from(["organ", "organ", "skin"]))
    raw, suffix = data.draw(damaged_mesh_bytes(hostile_case[part]))
    name = f"damaged_{part}{suffix}"
    (folder / name).write_bytes(raw)
    doc = copy.deepcopy(hostile_case["doc"])
    if part == "organ":
        doc["organs"][1] = {"name": "kidney_left", "mesh": name}
    else:
        doc["skin"] = {"mesh": name}
    verdict = _library_verdict(doc, folder)
    _outcome(f"damaged {part} file", verdict)
    if verdict is not None:
        assert ("organs[1]" if part == "organ" else "skin") in verdict, verdict


@settings(HOSTILE, max_examples=examples(150))
@given(data=st.data())
def test_scene_check_of_a_scene_with_a_damaged_mesh_exits_0_or_2_with_one_line(
    data: st.DataObject, hostile_case: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    folder = hostile_case["folder"]
    raw, suffix = data.draw(damaged_mesh_bytes(hostile_case["organ"]))
    name = f"cli_damaged{suffix}"
    (folder / name).write_bytes(raw)
    doc = copy.deepcopy(hostile_case["doc"])
    doc["organs"][1] = {"name": "kidney_left", "mesh": name}
    scene = folder / "cli_scene.json"
    scene.write_text(json.dumps(doc))
    rc, out, err = cli(["scene", "--check", str(scene)], capsys)
    assert rc in (0, 2), f"exit {rc}: {err!r}"
    assert "Traceback" not in out + err
    lines = err.splitlines()
    if rc == 2:
        assert len(lines) == 1 and lines[0].startswith("error: ") and "organs[1]" in err, err
    else:  # at most the one line of a repair
        assert out.startswith("ok: ") and len(lines) <= 1, err
        assert all(line.startswith("warning: organs[1].mesh ") for line in lines), err


# Values of the /2 fields: plausible ones (to reach the geometry checks) and hostile ones.
mesh_names = st.sampled_from(
    ["kidney_right.stl", "kidney_left.obj", "spleen.ply", "skin.stl", "KIDNEY_RIGHT.STL",
     "./kidney_right.stl", "../kidney_right.stl", "/", "", " ", ".", "..", "scene.json",
     "a\x00b.stl", "\ud800.stl", "x" * 300 + ".stl", "/dev/null", "/dev/zero.stl",
     "nested/" * 40 + "k.stl", "k.STL", "k.stl\n"]
)  # fmt: skip
units = st.sampled_from(["m", "mm", "M", "MM", "cm", "", " m", "mm ", "µm", "metre"])
extents = st.one_of(numbers, st.floats(-0.1, 0.6))
vectors = st.lists(st.one_of(st.floats(-0.3, 0.3), numbers), min_size=0, max_size=4)
shas = st.one_of(st.text(max_size=70), st.text("0123456789abcdefABCDEF", min_size=64, max_size=64))


@st.composite
def rigid_ish(draw: st.DrawFn) -> Any:
    """A rotation and translation, maybe spoiled (scaled, sheared, mirrored, reshaped)."""
    about = draw(st.sampled_from(["origin", "torso_axis", "torso_axis", "identity"]))
    if about == "origin":
        q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
        if np.linalg.norm(q) < 1e-3:
            q = np.array([1.0, 0, 0, 0])
        T = trimesh.transformations.quaternion_matrix(q / np.linalg.norm(q))
        T[:3, 3] = draw(st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3))
    elif about == "torso_axis":  # the skin cylinder maps onto itself: often still valid
        angle = np.radians(draw(st.floats(-30, 30)))
        T = trimesh.transformations.rotation_matrix(angle, [0, 1, 0], point=TORSO_CENTRE)
    else:
        T = np.eye(4)
    spoil = draw(st.sampled_from(["none", "none", "scale", "noise", "mirror", "row", "shape"]))
    if spoil == "scale":
        T[:3, :3] *= draw(st.sampled_from([0.0, 1e-3, 0.999999, 1.000001, 1.1, 1000.0]))
    elif spoil == "noise":
        T[:3, :3] += 10.0 ** draw(st.integers(-12, 0)) * np.array(
            draw(st.lists(st.floats(-1, 1), min_size=9, max_size=9))
        ).reshape(3, 3)
    elif spoil == "mirror":
        T[:, 0] *= -1.0
    matrix = T.tolist()
    if spoil == "row":  # in the JSON list: a number numpy cannot hold (10**400) is JSON
        matrix[3] = draw(st.lists(numbers, min_size=4, max_size=4))
    if spoil == "shape":
        matrix = [row[: draw(st.integers(0, 5))] for row in matrix[: draw(st.integers(0, 5))]]
    return matrix


@st.composite
def polylines(draw: st.DrawFn, centre: np.ndarray) -> Any:
    n = draw(st.sampled_from([0, 1, 3, 7, 8, 9, 16, 64, 512, 513, 600]))
    radius = draw(st.sampled_from([0.0, 1e-7, 1e-4, 0.005, 0.012, 0.05, 0.3]))
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = centre + radius * np.column_stack([np.cos(theta), np.sin(theta), 0.2 * np.cos(theta)])
    shape = draw(st.sampled_from(["ring", "line", "repeat", "noise", "closed"]))
    if shape == "line" and n:
        ring = centre + np.linspace(0, radius, n)[:, None] * [1.0, 0, 0]
    elif shape == "repeat" and n > 2:
        ring[1] = ring[0]
    elif shape == "noise":
        ring = ring + np.random.default_rng(draw(st.integers(0, 99))).normal(0, 0.003, ring.shape)
    elif shape == "closed" and n:
        ring = np.vstack([ring, ring[:1]])
    return ring.tolist()


@st.composite
def damaged_v2_docs(draw: st.DrawFn, base: dict[str, Any]) -> dict[str, Any]:
    """The valid /2 document with 1-3 mutations of its /2 fields."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["organ", "organ", "organ", "skin", "frame", "contour",
                                   "count", "host", "kind"]))  # fmt: skip
        organs = doc.get("organs")
        if op in ("organ", "host", "kind") and not (isinstance(organs, list) and organs):
            continue
        if op == "organ":
            i = draw(st.integers(0, len(organs) - 1))
            if not isinstance(organs[i], dict):
                continue
            key = draw(st.sampled_from(["mesh", "units", "field_extent_m", "offset_m",
                                        "hosts_tumor", "sha256", "name", "other"]))  # fmt: skip
            value = {
                "mesh": st.one_of(mesh_names, json_values),
                "units": st.one_of(units, json_values),
                "field_extent_m": extents,
                "offset_m": st.one_of(vectors, json_values),
                "hosts_tumor": st.one_of(st.booleans(), json_values),
                "sha256": shas,
                "name": st.one_of(st.sampled_from(["kidney_right", "", "x" * 201]), json_values),
                "other": json_values,
            }[key]
            if draw(st.booleans()) or key == "other":
                organs[i][key if key != "other" else draw(st.text(max_size=8))] = draw(value)
            else:
                organs[i].pop(key, None)
        elif op == "skin":
            choice = draw(st.sampled_from(["delete", "mesh", "units", "sha256", "value"]))
            if choice == "delete":
                doc.pop("skin", None)
            elif choice == "value":
                doc["skin"] = draw(json_values)
            elif isinstance(doc.get("skin"), dict):
                doc["skin"][choice] = draw(
                    {"mesh": mesh_names, "units": units, "sha256": shas}[choice]
                )
        elif op == "frame":
            doc["frame"] = {"to_base": draw(st.one_of(rigid_ish(), json_values))}
        elif op == "contour":
            tumor = doc["tumor"]
            tumor["contour_m"] = draw(polylines(np.array(base["tumor"]["center_m"])))
            if draw(st.booleans()):
                tumor.pop("contour_radius_m", None)
        elif op == "count":
            n = draw(st.integers(0, 20))
            pool = copy.deepcopy(base["organs"])
            doc["organs"] = [dict(pool[k % len(pool)], name=f"o{k}") for k in range(n)]
        elif op == "host":
            doc["organs"][draw(st.integers(0, len(organs) - 1))]["hosts_tumor"] = True
        elif op == "kind":  # a sphere where a mesh was, or both kinds in one entry
            i = draw(st.integers(0, len(organs) - 1))
            sphere = {"center_m": KIDNEY_RIGHT[0].tolist(), "radius_m": 0.05}
            if draw(st.booleans()):
                organs[i] = {"name": f"sphere{i}", **sphere}
            elif isinstance(organs[i], dict):
                organs[i].update(sphere)
    return doc


@settings(HOSTILE, max_examples=examples(500))
@given(data=st.data())
def test_random_values_in_the_v2_fields_give_a_scene_or_one_scene_error_line(
    data: st.DataObject, hostile_case: dict[str, Any]
) -> None:
    doc = data.draw(damaged_v2_docs(hostile_case["doc"]))
    _outcome("random /2 values", _library_verdict(doc, hostile_case["folder"]))


@settings(HOSTILE, max_examples=examples(150))
@given(data=st.data())
def test_scene_check_of_random_v2_values_exits_0_or_2_with_the_readers_message(
    data: st.DataObject, hostile_case: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    doc = data.draw(damaged_v2_docs(hostile_case["doc"]))
    folder = hostile_case["folder"]
    scene = folder / "cli_values.json"
    scene.write_text(json.dumps(doc))
    rc, out, err = cli(["scene", "--check", str(scene)], capsys)
    assert_contract(rc, out, err)
    try:  # the reader the command line uses (its JSON parser keeps 1e999 as written)
        with hang_guard():
            _check_accepted(load_scene(scene))
        verdict = None
    except SceneError as refused:
        verdict = str(refused)
    if rc == 2:
        shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(verdict))
        assert err == f"error: {shown}\n"
    else:
        assert verdict is None and out.startswith("ok: ")
