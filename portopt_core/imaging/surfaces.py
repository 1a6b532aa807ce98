"""Masks → closed surfaces in patient RAS metres: marching cubes, smoothing, decimation.

:func:`mask_surface`: the cropped mask padded by one empty voxel (the surface closes at the
scan's edges); scikit-image's ``marching_cubes`` at level 0.5 in voxel index space; index →
RAS mm through the box offset and the grid's affine (:class:`~.volumes.Grid`: spacing,
flips, obliques), mm → m; triangles turned outwards (enclosed volume's sign); Taubin
smoothing (λ = 0.5, ν = 0.53, :data:`SMOOTH_ITERATIONS`); decimation to at most
:data:`MAX_FACES` triangles only when there are more. Why that order, and the measured
volume and centre errors: docs/method.md, ``imaging/surfaces.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..errors import InputError
from .volumes import Mask

__all__ = [
    "MAX_FACES",
    "SMOOTH_ITERATIONS",
    "Surface",
    "decimate",
    "mask_surface",
    "merge_surfaces",
    "write_stl",
]

#: Most triangles an imported surface keeps.
MAX_FACES = 50_000
#: Taubin smoothing passes.
SMOOTH_ITERATIONS = 10
#: Taubin's shrink and inflate factors (ν slightly above λ: no net shrinkage).
TAUBIN_LAMBDA = 0.5
TAUBIN_NU = 0.53


@dataclass(frozen=True, eq=False)
class Surface:
    """A closed, outward triangle mesh of one structure in patient coordinates.

    Attributes:
        name: the structure (canonical name).
        vertices: (n, 3) RAS+ [m].
        faces: (m, 3) vertex indices, counter-clockwise seen from outside.
        source: the file it came from.
        faces_before: triangles before decimation (= len(faces) if none).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    source: str
    faces_before: int = 0

    def mesh(self) -> trimesh.Trimesh:
        """A trimesh copy."""
        return trimesh.Trimesh(self.vertices.copy(), self.faces.copy(), process=False)

    def centroid_m(self) -> np.ndarray:
        """(3,) centre of the enclosed volume, RAS [m]."""
        return np.asarray(self.mesh().center_mass, dtype=float)

    def renamed(self, name: str) -> Surface:
        """The same surface under another name."""
        return Surface(name, self.vertices, self.faces, self.source, self.faces_before)


def mask_surface(
    mask: Mask, *, smooth_iterations: int = SMOOTH_ITERATIONS, max_faces: int = MAX_FACES
) -> Surface:
    """The mask's closed surface, RAS [m] (the steps are in the module's docstring)."""
    from skimage import measure

    vol = np.pad(mask.voxels, 1).astype(np.uint8)
    if min(mask.voxels.shape) < 1 or not vol.any():
        raise InputError(f"{mask.source}: the mask of {mask.name!r} is empty (no voxel set)")
    verts, faces, _, _ = measure.marching_cubes(vol, level=0.5)
    ijk = verts.astype(np.float64) + (np.asarray(mask.offset, dtype=float) - 1.0)
    ras_m = mask.grid.to_ras_mm(ijk) / 1000.0  # voxel index → RAS mm → RAS m
    mesh = trimesh.Trimesh(ras_m, faces.astype(np.int64), process=False)
    if mesh.volume < 0.0:  # marching cubes' winding, and a flipping affine, decide this
        mesh.invert()
    if smooth_iterations > 0:
        trimesh.smoothing.filter_taubin(
            mesh, lamb=TAUBIN_LAMBDA, nu=TAUBIN_NU, iterations=smooth_iterations
        )
    before = len(mesh.faces)
    mesh = decimate(mesh, max_faces)
    return Surface(
        mask.name, np.asarray(mesh.vertices), np.asarray(mesh.faces), mask.source, before
    )


def decimate(mesh: trimesh.Trimesh, max_faces: int = MAX_FACES) -> trimesh.Trimesh:
    """``mesh`` with at most ``max_faces`` triangles (quadric decimation), closed.

    fast-simplification aims at the count; if it lands above it, a second pass aims
    lower. A decimation that opens the surface is refused (the caller's mesh is kept
    only when it already has few enough faces).
    """
    if len(mesh.faces) <= max_faces:
        return mesh
    target = max_faces
    for _ in range(3):
        small = mesh.simplify_quadric_decimation(face_count=target)
        if len(small.faces) <= max_faces:
            break
        target = int(target * max_faces / len(small.faces)) - 10
    if len(small.faces) > max_faces:
        raise InputError(f"decimation left {len(small.faces)} faces (> {max_faces})")
    if not small.is_watertight:
        trimesh.repair.fill_holes(small)
    if small.volume < 0.0:
        small.invert()
    return small


def merge_surfaces(name: str, parts: list[Surface], max_faces: int = MAX_FACES) -> Surface:
    """Several closed surfaces as one mesh (disjoint components), decimated as a whole."""
    verts, faces, count = [], [], 0
    for s in parts:
        verts.append(s.vertices)
        faces.append(s.faces + count)
        count += len(s.vertices)
    mesh = trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)
    before = len(mesh.faces)
    mesh = decimate(mesh, max_faces)
    source = parts[0].source if len(parts) == 1 else f"{len(parts)} structures"
    return Surface(name, np.asarray(mesh.vertices), np.asarray(mesh.faces), source, before)


def write_stl(surface: Surface, path: Path) -> None:
    """Binary STL in metres (RAS), the header saying so."""
    mesh = surface.mesh()
    data = trimesh.exchange.stl.export_stl(mesh)
    header = f"portopt import: {surface.name}, RAS metres".encode("ascii", "replace")[:80]
    data = header.ljust(80, b" ") + data[80:]
    Path(path).write_bytes(data)
