"""portopt_core.case.meshes: organ and skin mesh files read, checked, repaired or refused.

Every file is a real one written to tmp_path, in the format's own bytes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh

from portopt_core.case.meshes import (
    MAX_MESH_BYTES,
    MAX_MESH_FACES,
    MeshData,
    check_rigid,
    read_mesh,
)
from portopt_core.errors import SceneError

WHERE = "organs[2].mesh"
EXTENTS = np.array([0.1, 0.2, 0.3])  # [m]
CENTRE = np.array([0.01, -0.02, 0.03])  # [m]


def _box(extents=EXTENTS, centre=CENTRE) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=extents, transform=trimesh.transformations.translation_matrix(centre)
    )


def _write(path: Path, mesh: trimesh.Trimesh | trimesh.Scene, file_type: str) -> Path:
    data = mesh.export(file_type=file_type)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def _binary_stl(path: Path, triangles: np.ndarray) -> Path:
    """A binary STL written byte by byte (header, count, 50 bytes a triangle)."""
    rec = np.zeros(len(triangles), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = triangles
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(triangles)) + rec.tobytes())
    return path


def _obj(path: Path, vertices, faces, extra: str = "") -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in vertices]
    lines += ["f " + " ".join(str(i + 1) for i in f) for f in faces]
    path.write_text(extra + "\n".join(lines) + "\n")
    return path


def _glb(gltf: dict, binary: bytes = b"") -> bytes:
    """A GLB container around a glTF JSON document and its binary chunk."""
    text = json.dumps(gltf).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), 0x4E4F534A) + text
    if binary:
        binary += b"\0" * (-len(binary) % 4)
        body += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body


def _triangle_gltf(buffer: dict, mode: int = 4) -> dict:
    return {
        "asset": {"version": "2.0"},
        "buffers": [buffer],
        "bufferViews": [{"buffer": 0, "byteLength": 36}],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": 3,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 1],
            }
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": mode}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
    }


def _refused(path: Path | str, **kw) -> str:
    """The one-line message of the SceneError that reading ``path`` raises."""
    with pytest.raises(SceneError) as info:
        read_mesh(path, where=kw.pop("where", WHERE), **kw)
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg, msg
    return msg


# --------------------------------------------------------------------------------------
# Round trips.


@pytest.mark.parametrize("file_type", ["stl", "stl_ascii", "obj", "ply", "glb"])
def test_each_format_reads_back_the_box(tmp_path, file_type):
    suffix = "stl" if file_type == "stl_ascii" else file_type
    path = _write(tmp_path / f"box.{suffix}", _box(), file_type)
    got = read_mesh(path, where=WHERE)
    assert got.volume_m3 == pytest.approx(float(np.prod(EXTENTS)), rel=1e-6)
    expected = np.array([CENTRE - EXTENTS / 2, CENTRE + EXTENTS / 2])
    np.testing.assert_allclose(got.bounds_m, expected, atol=1e-7)  # STL/PLY store float32
    np.testing.assert_allclose(got.centroid_m, CENTRE, atol=1e-7)
    assert got.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert got.path == path.resolve()
    assert got.warnings == ()
    assert got.vertices.dtype == np.float64 and got.faces.dtype == np.int64
    assert len(got.vertices) == 8 and len(got.faces) == 12  # STL's soup merged
    assert not got.vertices.flags.writeable and not got.faces.flags.writeable
    mesh = got.to_trimesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_units_mm_scales_coordinates_by_a_thousandth(tmp_path):
    path = _write(tmp_path / "box_mm.stl", _box(EXTENTS * 1e3, CENTRE * 1e3), "stl")
    got = read_mesh(path, units="mm", where=WHERE)
    assert got.volume_m3 == pytest.approx(float(np.prod(EXTENTS)), rel=1e-6)
    np.testing.assert_allclose(got.bounds_m[1], CENTRE + EXTENTS / 2, atol=1e-7)


def test_to_base_moves_a_known_vertex_to_its_base_frame_point(tmp_path):
    # A tetrahedron in mm with a vertex at (10, 20, 30) mm; the frame: 90 deg about z,
    # then 0.5 m along x, -0.2 m along y, 0.1 m along z. p_base = R p + t.
    verts = np.array([[10.0, 20.0, 30.0], [60.0, 20.0, 30.0], [10.0, 70.0, 30.0], [10, 20, 80]])
    faces = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    path = _obj(tmp_path / "tet.obj", verts, faces)
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.5, -0.2, 0.1]
    got = read_mesh(path, units="mm", to_base=T.tolist(), where=WHERE)
    expected = np.array([0.5 - 0.020, -0.2 + 0.010, 0.1 + 0.030])
    assert np.min(np.linalg.norm(got.vertices - expected, axis=1)) < 1e-12
    assert got.volume_m3 == pytest.approx(0.05**3 / 6, rel=1e-9)
    assert got.warnings == ()


def test_a_glb_with_two_nodes_joins_them_with_their_transforms(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(_box(), node_name="a")
    shift = trimesh.transformations.translation_matrix([0.4, 0.0, 0.0])
    turn = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    scene.add_geometry(_box(), node_name="b", transform=shift @ turn)
    got = read_mesh(_write(tmp_path / "two.glb", scene, "glb"), where=WHERE)
    assert got.volume_m3 == pytest.approx(2 * float(np.prod(EXTENTS)), rel=1e-6)
    # Box b: centre turned to (0.02, 0.01, 0.03) then shifted, its x extent now 0.2 m.
    assert got.bounds_m[1, 0] == pytest.approx(0.4 + 0.02 + 0.1, abs=1e-6)


def test_an_obj_with_two_objects_joins_them(tmp_path):
    a, b = _box(), _box(centre=CENTRE + [0.0, 0.5, 0.0])
    text = "o first\n" + "\n".join(f"v {x} {y} {z}" for x, y, z in a.vertices)
    text += "\n" + "\n".join(f"f {i + 1} {j + 1} {k + 1}" for i, j, k in a.faces)
    text += "\no second\n" + "\n".join(f"v {x} {y} {z}" for x, y, z in b.vertices)
    text += "\n" + "\n".join(f"f {i + 9} {j + 9} {k + 9}" for i, j, k in b.faces) + "\n"
    (tmp_path / "two.obj").write_text(text)
    got = read_mesh(tmp_path / "two.obj", where=WHERE)
    assert got.volume_m3 == pytest.approx(2 * float(np.prod(EXTENTS)), rel=1e-9)
    assert got.bounds_m[1, 1] == pytest.approx(CENTRE[1] + 0.5 + 0.1, abs=1e-12)


def test_translated_moves_the_mesh_and_keeps_the_file_hash(tmp_path):
    got = read_mesh(_write(tmp_path / "box.obj", _box(), "obj"), where=WHERE)
    moved = got.translated([0.1, 0.0, -0.2])
    np.testing.assert_allclose(moved.centroid_m, CENTRE + [0.1, 0.0, -0.2], atol=1e-12)
    assert moved.sha256 == got.sha256 and moved.volume_m3 == pytest.approx(got.volume_m3)
    np.testing.assert_array_equal(moved.faces, got.faces)


# --------------------------------------------------------------------------------------
# check_rigid.


def _rigid() -> np.ndarray:
    T = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 3.0])
    T[:3, 3] = [0.3, -1.0, 2.0]
    return T


def test_check_rigid_accepts_a_rotation_and_translation_as_lists():
    T = check_rigid(_rigid().tolist(), "frame.to_base")
    assert T.dtype == np.float64
    np.testing.assert_array_equal(T, _rigid())


@pytest.mark.parametrize(
    ("change", "words"),
    [
        ("shear", "orthonormal"),
        ("scale", "orthonormal"),
        ("reflection", "reflection"),
        ("last_row", "last row"),
        ("nan", "finite"),
        ("shape", "4x4"),
        ("far", "at most 5 m"),
        ("text", "4x4"),
        ("huge", "beyond"),
    ],
)
def test_check_rigid_refuses_what_is_not_a_rigid_motion(change, words):
    T = _rigid()
    if change == "shear":
        T[0, 1] += 0.01
    elif change == "scale":
        T[:3, :3] *= 1.001
    elif change == "reflection":
        T[:3, 0] *= -1.0
    elif change == "last_row":
        T[3] = [0.0, 0.0, 0.1, 1.0]
    elif change == "nan":
        T[1, 3] = np.nan
    elif change == "far":
        T[:3, 3] = [4.0, 3.0, 1.0]
    if change == "shape":
        value = T[:3].tolist()
    elif change == "text":
        value = [["a", 0, 0, 0]] * 4
    elif change == "huge":  # a JSON integer no float64 holds (found by test_scene_v2)
        value = T.tolist()
        value[3] = [0, 0, 0, -(10**400)]
    else:
        value = T.tolist()
    with pytest.raises(SceneError, match=r"^frame\.to_base ") as info:
        check_rigid(value, "frame.to_base")
    assert words in str(info.value) and "\n" not in str(info.value)


def test_read_mesh_refuses_a_mirroring_to_base(tmp_path):
    path = _write(tmp_path / "box.stl", _box(), "stl")
    assert "reflection" in _refused(path, to_base=np.diag([1.0, 1.0, -1.0, 1.0]))


# --------------------------------------------------------------------------------------
# Hostile files: one line naming the field and the file.


def _make_hostile(tmp_path: Path, case: str) -> tuple[Path, str]:
    """(file, words the message must hold) for each kind of file that must be refused."""
    p = tmp_path
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    if case == "missing":
        return p / "liver.stl", "no such file"
    if case == "folder":
        (p / "liver.stl").mkdir()
        return p / "liver.stl", "folder"
    if case == "fifo":
        os.mkfifo(p / "liver.stl")
        return p / "liver.stl", "not a regular file"
    if case == "empty":
        (p / "liver.stl").write_bytes(b"")
        return p / "liver.stl", "empty"
    if case == "suffix":
        _write(p / "liver.stp", _box(), "stl")
        return p / "liver.stp", ".stl, .obj, .ply, .glb"
    if case.startswith("random"):
        suffix = case.split("_")[1]
        rng = np.random.default_rng(10)  # seed 10
        (p / f"liver.{suffix}").write_bytes(rng.bytes(4000))
        return p / f"liver.{suffix}", "not a"
    if case == "truncated_stl":
        data = _write(p / "full.stl", sphere, "stl").read_bytes()
        (p / "liver.stl").write_bytes(data[: len(data) - 123])
        return p / "liver.stl", "truncated"
    if case == "text_as_stl":
        (p / "liver.stl").write_text("Patient notes\n" + "kidney left 12 cm, right 11 cm\n" * 9)
        return p / "liver.stl", "text, but not an ASCII STL"
    if case == "point_cloud_ply":
        cloud = trimesh.PointCloud(np.random.default_rng(11).random((50, 3)))  # seed 11
        _write(p / "liver.ply", cloud, "ply")
        return p / "liver.ply", "point cloud"
    if case == "glb_points":
        pts = np.eye(3, dtype=np.float32).tobytes()
        (p / "liver.glb").write_bytes(_glb(_triangle_gltf({"byteLength": 36}, mode=0), pts))
        return p / "liver.glb", "no triangles"
    if case == "glb_empty":
        gltf = {"asset": {"version": "2.0"}, "scenes": [{"nodes": []}], "scene": 0}
        (p / "liver.glb").write_bytes(_glb(gltf))
        return p / "liver.glb", "not a mesh file"
    if case == "glb_external_buffer":
        # The buffer is a real file beside it: reading it would give a valid triangle.
        (p / "secret.bin").write_bytes(np.eye(3, dtype=np.float32).tobytes())
        gltf = _triangle_gltf({"uri": "secret.bin", "byteLength": 36})
        (p / "liver.glb").write_bytes(_glb(gltf))
        return p / "liver.glb", "not a valid GLB"
    if case == "obj_bad_index":
        _obj(p / "liver.obj", [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], [[0, 1, 8]])
        return p / "liver.obj", "not a valid OBJ"
    if case in ("nan", "inf"):
        v = sphere.vertices.copy()
        v[3, 1] = np.nan if case == "nan" else np.inf
        _obj(p / "liver.obj", v, sphere.faces)
        return p / "liver.obj", "NaN or infinite"
    if case == "degenerate_only":
        v = [[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]]
        _obj(p / "liver.obj", v, [[0, 1, 2], [1, 2, 3], [0, 2, 3]])
        return p / "liver.obj", "degenerate"
    if case == "flat_closed":
        # A square both ways round (the back split along the other diagonal): closed,
        # each edge in two triangles, consistently wound, but no volume.
        v = [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]]
        _obj(p / "liver.obj", v, [[0, 1, 2], [0, 2, 3], [1, 0, 3], [1, 3, 2]])
        return p / "liver.obj", "flat"
    if case == "thin":
        _write(p / "liver.stl", _box([0.01, 0.01, 0.00005], [0, 0, 0]), "stl")
        return p / "liver.stl", "flat: 0.05 mm thick"
    if case == "tiny_volume":
        _write(p / "liver.stl", _box([0.001, 0.001, 0.0005], [0, 0, 0]), "stl")
        return p / "liver.stl", "less than 1 mm³"
    if case == "mm_read_as_m":
        _write(p / "liver.stl", _box(EXTENTS * 1e3, [0, 0, 0]), "stl")
        return p / "liver.stl", 'set "units": "mm"'
    if case == "m_read_as_mm":
        _write(p / "liver.stl", _box(), "stl")
        return p / "liver.stl", 'coordinates in m? then set "units": "m"'
    if case == "open_sheet":
        # A curved open sheet (a spherical cap): filling its rim would invent a solid.
        cap = sphere.faces[sphere.triangles_center[:, 2] > 0.01]
        _write(p / "liver.stl", trimesh.Trimesh(sphere.vertices, cap), "stl")
        return p / "liver.stl", "too large to fill"
    if case == "flat_sheet":
        v = [[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]]
        _obj(p / "liver.obj", v, [[0, 1, 2], [0, 2, 3]])
        return p / "liver.obj", "is open"
    if case == "non_manifold":
        box = _box()
        fin = np.vstack([box.vertices, [[0.5, 0.5, 0.5]]])
        edge = box.edges_unique[0]
        faces = np.vstack([box.faces, [[edge[0], edge[1], len(fin) - 1]]])
        _write(p / "liver.stl", trimesh.Trimesh(fin, faces, process=False), "stl")
        return p / "liver.stl", "more than two triangles"
    if case == "too_many_faces":
        big = trimesh.creation.icosphere(subdivisions=7, radius=0.1)
        assert len(big.faces) > MAX_MESH_FACES
        _binary_stl(p / "liver.stl", big.triangles)
        return p / "liver.stl", "Decimation"
    if case == "units":
        _write(p / "liver.stl", _box(), "stl")
        return p / "liver.stl", "'m', 'mm'"
    raise AssertionError(case)


HOSTILE = [
    "missing",
    "folder",
    pytest.param("fifo", marks=pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="POSIX")),
    "empty",
    "suffix",
    "random_stl",
    "random_obj",
    "random_ply",
    "random_glb",
    "truncated_stl",
    "text_as_stl",
    "point_cloud_ply",
    "glb_points",
    "glb_empty",
    "glb_external_buffer",
    "obj_bad_index",
    "nan",
    "inf",
    "degenerate_only",
    "flat_closed",
    "thin",
    "tiny_volume",
    "mm_read_as_m",
    "m_read_as_mm",
    "open_sheet",
    "flat_sheet",
    "non_manifold",
    "too_many_faces",
    "units",
]


@pytest.mark.parametrize("case", HOSTILE)
def test_a_hostile_file_is_refused_in_one_line_naming_field_and_file(tmp_path, case):
    path, words = _make_hostile(tmp_path, case)
    units = {"units": "cm", "m_read_as_mm": "mm"}.get(case, "m")
    msg = _refused(path, units=units)
    assert msg.startswith(f"{WHERE} {path.name}: "), msg
    assert words in msg, msg
    assert msg.endswith(")"), msg  # ... (what to do)


def test_a_file_name_with_a_newline_stays_on_one_line(tmp_path):
    path = tmp_path / "liver\nleft.stl"
    path.write_bytes(b"")
    msg = _refused(path)
    assert msg.startswith(f"{WHERE} liver\\nleft.stl: the file is empty")


def test_a_sparse_51_mib_file_is_refused_without_being_read(tmp_path):
    path = tmp_path / "skin.stl"
    with open(path, "wb") as fh:
        fh.truncate(51 * 2**20)  # a hole: no data block is written (nor read back)
    assert path.stat().st_size > MAX_MESH_BYTES
    start = time.perf_counter()
    msg = _refused(path, where="skin.mesh")
    elapsed = time.perf_counter() - start
    assert elapsed < 0.5, elapsed
    assert msg.startswith("skin.mesh skin.stl: is 51.0 MiB, more than 50 MiB"), msg


# --------------------------------------------------------------------------------------
# Repairs: accepted with one warning line each.


def test_a_mesh_with_a_small_hole_is_closed_with_exactly_one_warning(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    around = sphere.vertex_faces[7][sphere.vertex_faces[7] >= 0]  # the 5-6 faces of a vertex
    holed = trimesh.Trimesh(sphere.vertices, np.delete(sphere.faces, around, axis=0))
    assert not holed.is_watertight
    path = _write(tmp_path / "liver.stl", holed, "stl")
    got = read_mesh(path, where=WHERE)
    assert len(got.warnings) == 1, got.warnings
    assert got.warnings[0].startswith(f"{WHERE} liver.stl was not closed (1 hole, ")
    assert got.warnings[0].endswith("repaired with trimesh")
    mesh = got.to_trimesh()
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert got.volume_m3 == pytest.approx(sphere.volume, rel=1e-4)


def test_an_inside_out_mesh_is_turned_outwards_with_a_warning(tmp_path):
    box = _box()
    box.invert()
    assert box.volume < 0
    got = read_mesh(_write(tmp_path / "kidney.obj", box, "obj"), where=WHERE)
    assert got.warnings == (
        f"{WHERE} kidney.obj was inside out (negative volume): "
        "its triangles were turned to face outwards",
    )
    assert got.volume_m3 == pytest.approx(float(np.prod(EXTENTS)), rel=1e-9)


def test_triangles_wound_against_their_neighbours_are_reoriented(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    faces = sphere.faces.copy()
    faces[::4] = faces[::4, ::-1]
    got = read_mesh(_obj(tmp_path / "kidney.obj", sphere.vertices, faces), where=WHERE)
    assert len(got.warnings) == 1 and "reoriented" in got.warnings[0]
    assert got.to_trimesh().is_winding_consistent
    assert got.volume_m3 == pytest.approx(sphere.volume, rel=1e-9)


def test_reading_prints_and_logs_nothing(tmp_path, capfd, caplog):
    # A repair and a refusal: both make trimesh talk (log records, numpy warnings).
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    path = _write(tmp_path / "a.stl", trimesh.Trimesh(sphere.vertices, sphere.faces[1:]), "stl")
    (tmp_path / "b.stl").write_text("solid x\nnot really\nendsolid\n")
    level = logging.getLogger("trimesh").level
    caplog.set_level(logging.DEBUG)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert len(read_mesh(path, where=WHERE).warnings) == 1
        with pytest.raises(SceneError):
            read_mesh(tmp_path / "b.stl", where=WHERE)
    assert caught == []
    assert [r for r in caplog.records if r.name.startswith(("trimesh", "charset"))] == []
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert logging.getLogger("trimesh").level == level


def test_mesh_data_is_frozen_and_copies_its_input():
    v = np.array(_box().vertices)
    data = MeshData(v, _box().faces, "0" * 64, Path("box.stl"))
    v[0] = 99.0
    assert data.vertices[0, 0] != 99.0
    with pytest.raises(ValueError):
        data.vertices[0, 0] = 1.0
    with pytest.raises(AttributeError):
        data.sha256 = "x"  # type: ignore[misc]
