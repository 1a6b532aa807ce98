"""Organ and skin meshes read from files, checked, and put in the robot base frame.

:func:`read_mesh` reads one STL, OBJ, PLY or GLB file and returns a :class:`MeshData`: a
closed, outward-oriented triangle mesh in metres in the base frame, the sha256 of the
file's bytes, and one warning line for each repair it made. Anything else is refused with
one :class:`~portopt_core.errors.SceneError` line ``"<where> <file name>: <what is wrong>
(<what to do>)"``. Frames: coordinates × ``UNITS[units]`` (the scene's frame, metres),
then the rigid ``to_base`` (4x4, row-major): ``p_base = R p + t``. Limits:
:data:`MAX_MESH_FACES`, :data:`MAX_HOLE_FRACTION`, :data:`MAX_EXTENT_M`; only the named
file is read. The choices (refuse, repair, drop): docs/method.md, ``case/meshes.py``.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import stat
import struct
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import trimesh
import trimesh.repair
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import SceneError

__all__ = [
    "MAX_EXTENT_M",
    "MAX_HOLE_FRACTION",
    "MAX_MESH_BYTES",
    "MAX_MESH_FACES",
    "MAX_TRANSLATION_M",
    "MESH_SUFFIXES",
    "MIN_EXTENT_M",
    "MIN_VOLUME_M3",
    "UNITS",
    "MeshData",
    "check_rigid",
    "read_mesh",
]

#: Length of one file unit [m].
UNITS: dict[str, float] = {"m": 1.0, "mm": 1e-3}
#: File name endings read (compared in lower case).
MESH_SUFFIXES = (".stl", ".obj", ".ply", ".glb")
#: Most triangles a file may hold (a 3D Slicer organ export is ~10k-100k).
MAX_MESH_FACES = 200_000
#: Largest file read [bytes]; checked with stat before reading.
MAX_MESH_BYTES = 50 * 2**20
#: Smallest enclosed volume accepted [m^3] (1 mm^3).
MIN_VOLUME_M3 = 1e-9
#: Smallest extent accepted along each base-frame axis [m] (0.1 mm).
MIN_EXTENT_M = 1e-4
#: Largest extent accepted along any base-frame axis [m].
MAX_EXTENT_M = 3.0
#: Largest hole filled when closing an open mesh, as a fraction of the diagonal of the
#: mesh's bounds (the hole's size is the diagonal of its boundary's bounds).
MAX_HOLE_FRACTION = 0.25
#: Largest translation of a rigid ``to_base`` [m].
MAX_TRANSLATION_M = 5.0
#: Tolerance on R^T R = I of a rigid transform (each entry).
RIGID_TOL = 1e-6

_FORMATS = {".stl": "STL", ".obj": "OBJ", ".ply": "PLY", ".glb": "GLB"}
_EXPORT_HINT = "export the surface again as a triangle mesh: STL, OBJ, PLY or GLB"
_CLOSE_HINT = (
    "close the surface, e.g. with 3D Slicer's Surface Toolbox 'Fill holes' or MeshLab, "
    "and export it again"
)
# trimesh's loaders and repairs talk through these loggers and through warnings.
_QUIET_LOGGERS = ("trimesh", "charset_normalizer")
_QUIET_LOCK = threading.Lock()
# How the steps of read_mesh refuse a file: fail(what is wrong, what to do).
_Fail = Callable[[str, str], NoReturn]


@dataclass(frozen=True, eq=False)
class MeshData:
    """A closed, outward-oriented triangle mesh in the robot base frame.

    Attributes:
        vertices: (n, 3) float64 vertices [m], base frame (units and ``to_base`` applied),
            read-only.
        faces: (m, 3) int64 vertex indices, counter-clockwise seen from outside, read-only.
        sha256: hex sha256 of the file's bytes (the store keys cases by it).
        path: the file, resolved.
        warnings: one line per repair made while reading (the caller prints them).
    """

    vertices: np.ndarray
    faces: np.ndarray
    sha256: str
    path: Path
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64).reshape(-1, 3)
        f = np.array(self.faces, dtype=np.int64).reshape(-1, 3)
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "path", Path(self.path))
        object.__setattr__(self, "warnings", tuple(self.warnings))

    def to_trimesh(self) -> trimesh.Trimesh:
        """A trimesh copy of the triangles (``process=False``: vertices and faces as they are)."""
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)

    @cached_property
    def _mass(self) -> tuple[float, np.ndarray]:
        # Signed tetrahedra from the bounds' centre (not the origin, which may lie metres
        # away in the base frame and cost digits).
        ref = 0.5 * (self.vertices.min(axis=0) + self.vertices.max(axis=0))
        tri = self.vertices[self.faces] - ref
        six_vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
        volume = float(six_vol.sum() / 6.0)
        centre = (six_vol[:, None] * tri.sum(axis=1)).sum(axis=0) / (24.0 * volume) + ref
        centre.setflags(write=False)
        return volume, centre

    @property
    def volume_m3(self) -> float:
        """Enclosed volume [m^3] (> 0: the mesh is closed and outward-oriented)."""
        return self._mass[0]

    @property
    def centroid_m(self) -> np.ndarray:
        """(3,) centre of the enclosed volume (uniform density) [m], base frame."""
        return self._mass[1]

    @property
    def bounds_m(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds [m], base frame: row 0 the minimum, row 1 the maximum."""
        return np.array([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def translated(self, offset_m: Any) -> MeshData:
        """The same mesh moved by ``offset_m`` (3,) [m] in the base frame.

        The hash, path and warnings stay those of the file (the offset is the scene's).
        """
        off = np.asarray(offset_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(off)):
            raise SceneError(f"offset_m must be 3 finite numbers, got {off.tolist()}")
        return MeshData(self.vertices + off, self.faces, self.sha256, self.path, self.warnings)


def check_rigid(matrix: Any, where: str) -> np.ndarray:
    """A rigid 4x4 transform (list of 4 rows or array) as float64, checked.

    Refused (:class:`SceneError` naming ``where``): not 4x4 finite numbers, last row not
    ``[0, 0, 0, 1]``, rotation part not orthonormal within :data:`RIGID_TOL`, determinant
    -1 (a reflection would turn meshes inside out), translation beyond
    :data:`MAX_TRANSLATION_M`.
    """
    try:
        T = np.array(matrix, dtype=np.float64)
    except OverflowError as err:  # a JSON integer beyond float64 (10**400)
        raise SceneError(f"{where} must hold finite numbers, got one beyond ±1.8e308") from err
    except (TypeError, ValueError) as err:
        raise SceneError(f"{where} must be a 4x4 matrix of numbers (4 rows of 4)") from err
    if T.shape != (4, 4):
        raise SceneError(f"{where} must be a 4x4 matrix (4 rows of 4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise SceneError(f"{where} must hold finite numbers, got NaN or infinity")
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise SceneError(f"{where} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > RIGID_TOL:
        raise SceneError(
            f"{where} rotation part must be orthonormal (rigid: no scale or shear), "
            f"|R^T R - I| = {off:.3g} > {RIGID_TOL:g}"
        )
    if np.linalg.det(R) < 0.0:
        raise SceneError(
            f"{where} is a reflection (det R = -1), not a rigid motion "
            "(a mirrored frame turns the meshes inside out; use a right-handed frame)"
        )
    shift = float(np.linalg.norm(T[:3, 3]))
    if shift > MAX_TRANSLATION_M:
        raise SceneError(
            f"{where} translation must be at most {MAX_TRANSLATION_M:g} m, got {shift:.3g} m "
            "(are its values in mm? the matrix is in metres)"
        )
    return T


def read_mesh(
    path: str | Path, *, units: str = "m", to_base: np.ndarray | None = None, where: str
) -> MeshData:
    """Read, check and repair one mesh file; its triangles in the base frame [m].

    Args:
        path: STL, OBJ, PLY or GLB; several geometries (GLB nodes, OBJ objects) are joined,
            each moved by its scene-graph transform.
        units: the file's length unit, a key of :data:`UNITS`.
        to_base: rigid 4x4, scene frame → base frame (None: identity; checked as ``frame.to_base``).
        where: the field naming the file in messages, e.g. ``organs[2].mesh``.

    Raises ``SceneError`` (one line naming ``where`` and the file) for a file that is not a
    closed, non-flat triangle mesh within the size limits.
    """
    name = _printable(Path(path).name or str(path))

    def fail(what: str, todo: str) -> NoReturn:
        raise SceneError(f"{where} {name}: {what} ({todo})")

    if not isinstance(units, str) or units not in UNITS:
        fail(f"units must be one of {', '.join(map(repr, UNITS))}, got {_printable(str(units))!r}",
             "say in which unit the file's coordinates are")  # fmt: skip
    T = np.eye(4) if to_base is None else check_rigid(to_base, "frame.to_base")
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        fail(f"unknown mesh file type {_printable(Path(path).suffix or '(none)')!r}",
             f"use one of {', '.join(MESH_SUFFIXES)}")  # fmt: skip
    resolved, data = _read_bytes(Path(path), fail)
    digest = hashlib.sha256(data).hexdigest()
    notes: list[str] = []
    with _quiet():
        vertices, faces = _load_triangles(data, suffix, fail)
        vertices = (vertices * UNITS[units]) @ T[:3, :3].T + T[:3, 3]  # p_base = R p + t
        mesh = _closed_outward(vertices, faces, fail, lambda w: notes.append(f"{where} {name} {w}"))
    _check_extent(mesh, units, fail)
    return MeshData(mesh.vertices, mesh.faces, digest, resolved, tuple(notes))


# --------------------------------------------------------------------------------------
# Steps of read_mesh.


def _read_bytes(path: Path, fail: _Fail) -> tuple[Path, bytes]:
    """The file's bytes, after refusing what is not a regular file of a sane size."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        fail("no such file", "check the path; a relative path is from the scene file's folder")
    except OSError as err:
        fail(f"cannot be read: {_oneline(err.strerror or err)}", "check the path and rights")
    _check_stat(st, fail)
    try:
        # O_NONBLOCK: if the path became a FIFO since the stat, opening must not hang.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except OSError as err:
        fail(f"cannot be opened: {_oneline(err.strerror or err)}", "check the file's rights")
    with os.fdopen(fd, "rb") as fh:
        _check_stat(os.fstat(fh.fileno()), fail)  # the file opened, not the one stat'ed
        data = fh.read(MAX_MESH_BYTES + 1)
    if not data:
        fail("the file is empty", _EXPORT_HINT)
    if len(data) > MAX_MESH_BYTES:
        fail(f"is larger than {MAX_MESH_BYTES // 2**20} MiB", "decimate the mesh")
    return path.resolve(), data


def _check_stat(st: os.stat_result, fail: _Fail) -> None:
    if stat.S_ISDIR(st.st_mode):
        fail("is a folder, not a file", "name the mesh file inside it")
    if not stat.S_ISREG(st.st_mode):
        fail("is a device, pipe or socket, not a regular file", "name a mesh file")
    if st.st_size == 0:
        fail("the file is empty", _EXPORT_HINT)
    if st.st_size > MAX_MESH_BYTES:
        fail(
            f"is {st.st_size / 2**20:.1f} MiB, more than {MAX_MESH_BYTES // 2**20} MiB",
            f"decimate it to at most {MAX_MESH_FACES:,} triangles, "
            "e.g. with 3D Slicer's Surface Toolbox 'Decimation'",
        )


def _load_triangles(data: bytes, suffix: str, fail: _Fail) -> tuple[np.ndarray, np.ndarray]:
    """Every triangle of the file, scene-graph transforms applied: (n, 3) float64, (m, 3) int64."""
    kind = _FORMATS[suffix]
    try:
        scene = trimesh.load_scene(
            file_obj=io.BytesIO(data), file_type=suffix[1:], resolver=_NoFiles(), process=False
        )
        geometries = scene.dump()
    except MemoryError:
        fail(f"is not a valid {kind} file: its header asks for more memory than there is",
             _EXPORT_HINT)  # fmt: skip
    except Exception as err:  # trimesh's loaders raise anything from IndexError to KeyError
        fail(f"is not a valid {kind} file: trimesh says {_oneline(err)!r}", _EXPORT_HINT)
    vertices, faces, count, points = [], [], 0, False
    for g in geometries:
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            points = points or len(getattr(g, "vertices", ())) > 0
            continue
        v = np.asarray(g.vertices, dtype=np.float64)
        f = np.asarray(g.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:  # e.g. an OBJ whose 'v' lines hold 2 numbers
            fail(f"is not a valid {kind} file: its vertices do not have 3 coordinates",
                 _EXPORT_HINT)  # fmt: skip
        if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
            fail(f"is not a valid {kind} file: its triangles name vertices it does not have",
                 _EXPORT_HINT)  # fmt: skip
        vertices.append(v)
        faces.append(f + count)
        count += len(v)
    if not faces:
        if points:
            fail("holds points but no triangles: a point cloud, not a surface", _EXPORT_HINT)
        if kind == "STL":
            fail(f"is not a mesh file: {_stl_diagnosis(data)}", _EXPORT_HINT)
        fail(f"is not a mesh file: no triangles found in it as {kind}", _EXPORT_HINT)
    v, f = np.concatenate(vertices), np.concatenate(faces)
    if len(f) > MAX_MESH_FACES:
        fail(
            f"has {len(f):,} triangles, more than {MAX_MESH_FACES:,}",
            "decimate it, e.g. with 3D Slicer's Surface Toolbox 'Decimation' "
            "or MeshLab's 'Quadric Edge Collapse Decimation'",
        )
    bad = int(np.count_nonzero(~np.isfinite(v).all(axis=1)))
    if bad:
        fail(f"has {_count(bad, 'vertex', 'vertices')} with NaN or infinite coordinates",
             _EXPORT_HINT)  # fmt: skip
    return v, f


def _stl_diagnosis(data: bytes) -> str:
    """Why an STL file gave no triangles, in words."""
    head = data[:4096]
    if head[:5].lower() == b"solid" and b"facet" in head.lower():
        return "an ASCII STL whose facets could not be read"
    if all(32 <= c < 127 or c in b"\t\n\r" for c in head):
        return "text, but not an ASCII STL (no 'solid' and 'facet' lines)"
    if len(data) < 84:
        return f"{len(data)} bytes, shorter than a binary STL's header"
    (count,) = struct.unpack_from("<I", data, 80)
    want = 84 + 50 * count
    if want != len(data):
        return (
            f"a binary STL announces {count:,} triangles, {want:,} bytes, "
            f"but the file has {len(data):,}: truncated, or not an STL"
        )
    return "no triangles found in it as STL"


def _closed_outward(
    vertices: np.ndarray, faces: np.ndarray, fail: _Fail, warn: Callable[[str], None]
) -> trimesh.Trimesh:
    """The triangles as one closed, consistently wound, outward mesh (repaired if need be)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    # STL is a triangle soup: vertices shared by triangles must become one index.
    mesh.merge_vertices()
    f = mesh.faces
    distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])
    keep = distinct & _first_of_duplicates(f)
    if not np.any(keep & (mesh.area_faces > 0.0)):
        fail("has only degenerate triangles, of no area", _EXPORT_HINT)
    mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()

    if not mesh.is_watertight:
        holes, shared, size = _open_edges(mesh)
        if shared:
            fail(
                f"is not closed: {_count(shared, 'edge')} in more than two triangles, "
                "a non-manifold surface that trimesh cannot repair",
                _CLOSE_HINT,
            )
        if size > MAX_HOLE_FRACTION * float(np.linalg.norm(mesh.extents)):
            fail(
                f"is open with a hole {size * 1e3:.3g} mm across, more than "
                f"{MAX_HOLE_FRACTION:.0%} of the mesh's size: too large to fill reliably",
                _CLOSE_HINT,
            )
        area = mesh.area
        trimesh.repair.fill_holes(mesh, use_fan=True)
        trimesh.repair.fix_winding(mesh)
        if not mesh.is_watertight:
            fail(f"is not closed ({_count(holes, 'hole')}) and trimesh could not close it",
                 _CLOSE_HINT)  # fmt: skip
        added = (mesh.area - area) / mesh.area
        warn(
            f"was not closed ({_count(holes, 'hole')}, {added:.1%} of its surface added): "
            "repaired with trimesh"
        )
        repaired = True
    elif not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
        warn("had triangles wound against their neighbours: reoriented with trimesh")
        repaired = True
    else:
        repaired = False
    if not mesh.is_winding_consistent:
        fail("cannot be oriented: its surface has no inside and outside", _CLOSE_HINT)
    if mesh.volume < 0.0:
        # After a repair the orientation is trimesh's pick (its warning already stands);
        # only a file that was whole and wound inwards gets this line.
        mesh.invert()
        if not repaired:
            warn("was inside out (negative volume): its triangles were turned to face outwards")
    return mesh


def _first_of_duplicates(faces: np.ndarray) -> np.ndarray:
    """Mask keeping the first of triangles with the same vertices in the same turn.

    Triangles wound the other way round are kept: with their twin they close a
    zero-thickness wall, which the volume check then names for what it is.
    """
    # Rotate each row (which keeps its turn) to start at its smallest index.
    rolled = np.take_along_axis(
        faces, (np.argmin(faces, axis=1)[:, None] + np.arange(3)) % 3, axis=1
    )
    _, first = np.unique(rolled, axis=0, return_index=True)
    mask = np.zeros(len(faces), dtype=bool)
    mask[first] = True
    return mask


def _open_edges(mesh: trimesh.Trimesh) -> tuple[int, int, float]:
    """Holes (loops of boundary edges), edges in > 2 triangles, largest hole's size [m].

    A hole's size is the diagonal of its boundary's axis-aligned bounds.
    """
    edges, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    boundary = edges[counts == 1]
    shared = int(np.count_nonzero(counts > 2))
    if len(boundary) == 0:
        return 0, shared, 0.0
    nodes, local = np.unique(boundary, return_inverse=True)
    local = local.reshape(-1, 2)
    graph = coo_matrix(
        (np.ones(len(local)), (local[:, 0], local[:, 1])), shape=(len(nodes), len(nodes))
    )
    holes, label = connected_components(graph, directed=False)
    pts = mesh.vertices[nodes]
    lo = np.full((holes, 3), np.inf)
    hi = np.full((holes, 3), -np.inf)
    np.minimum.at(lo, label, pts)
    np.maximum.at(hi, label, pts)
    return holes, shared, float(np.linalg.norm(hi - lo, axis=1).max())


def _check_extent(mesh: trimesh.Trimesh, units: str, fail: _Fail) -> None:
    extent = mesh.extents
    volume = mesh.volume
    # Files in mm read as m come out 1000x too large, files in m read as mm 1000x too small.
    small = '; or are its coordinates in m? then set "units": "m"' if units == "mm" else ""
    if extent.max() > MAX_EXTENT_M:
        fail(f"is {extent.max():.3g} m across, more than {MAX_EXTENT_M:g} m for a body part",
             "are its coordinates in mm? then set \"units\": \"mm\"" if units == "m"
             else "check its coordinates")  # fmt: skip
    if extent.min() < MIN_EXTENT_M:
        fail(
            f"is flat: {extent.min() * 1e3:.3g} mm thick, less than {MIN_EXTENT_M * 1e3:g} mm",
            f"the closed surface of a solid is needed{small}",
        )
    if volume < MIN_VOLUME_M3:
        fail(
            f"encloses {volume * 1e9:.3g} mm³, less than {MIN_VOLUME_M3 * 1e9:g} mm³",
            f"the closed surface of a solid is needed{small}",
        )


# --------------------------------------------------------------------------------------
# Helpers.


class _NoFiles(trimesh.resolvers.Resolver):
    """A resolver that opens nothing: references to other files stay unread."""

    def __init__(self) -> None:
        pass

    def get(self, key: str) -> bytes:
        raise FileNotFoundError(f"portopt reads only the named mesh file, not {key!r}")

    def write(self, name: str, data: Any) -> None:
        raise PermissionError("read only")

    def namespaced(self, namespace: str) -> _NoFiles:
        return self

    def keys(self) -> list[str]:
        return []


@contextmanager
def _quiet() -> Iterator[None]:
    """No trimesh log record or Python warning reaches the user (portopt prints its own)."""
    with _QUIET_LOCK:
        loggers = [logging.getLogger(n) for n in _QUIET_LOGGERS]
        levels = [lg.level for lg in loggers]
        for lg in loggers:
            lg.setLevel(logging.CRITICAL + 1)
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore")
                yield
        finally:
            for lg, level in zip(loggers, levels, strict=True):
                lg.setLevel(level)


def _count(n: int, word: str, words: str | None = None) -> str:
    return f"{n:,} {word}" if n == 1 else f"{n:,} {words or word + 's'}"


def _oneline(value: object, limit: int = 120) -> str:
    text = " ".join(str(value).split()) or type(value).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _printable(text: str, limit: int = 80) -> str:
    """A file name fit for a one-line message: control characters escaped, length capped."""
    shown = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))
    return shown if len(shown) <= limit else shown[: limit - 1] + "…"
