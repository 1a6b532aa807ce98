"""Surface models exported from 3D Slicer (STL, OBJ, PLY): their coordinate system.

Slicer writes models in millimetres, in **LPS** by default (since 4.11), naming the system
in the file (``"3D Slicer output. SPACE=LPS"`` or ``SPACE=RAS``: STL header, OBJ comment,
PLY ``comment``); untagged files from before 4.11 are RAS. portopt reads the tag; without
one the file is taken as ``mesh_space`` (``--mesh-space``, default LPS), with a warning;
``--mesh-space`` given explicitly overrides the tag (warning when they disagree). LPS → RAS
negates x and y (a rotation by 180° about S: triangles keep their orientation).
What Slicer does, from its source: docs/method.md, ``imaging/models.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..case.meshes import read_mesh
from ..errors import InputError, SceneError
from .labels import canonical
from .surfaces import MAX_FACES, Surface, decimate

__all__ = ["MODEL_SUFFIXES", "read_model", "space_tag"]

#: File endings read as models.
MODEL_SUFFIXES = (".stl", ".obj", ".ply")
_TAGS = (b"SPACE=RAS", b"SPACE=LPS")


def space_tag(path: Path) -> str | None:
    """ "RAS" or "LPS" when the file's header names it (as Slicer writes it), else None.

    Looked for only where Slicer writes it: a binary STL's 80-byte header or an ASCII
    STL's ``solid`` line; an OBJ's ``#`` comment lines before the first vertex; a PLY's
    header (before ``end_header``).
    """
    with open(path, "rb") as fh:
        head = fh.read(65536)
    suffix = path.suffix.lower()
    if suffix == ".stl":
        text = head.split(b"\n", 1)[0] if head[:5].lower() == b"solid" else head[:80]
    elif suffix == ".ply":
        text = head.split(b"end_header", 1)[0]
    else:
        lines = []
        for line in head.splitlines():
            s = line.strip()
            if s.startswith(b"#"):
                lines.append(s)
            elif s.startswith(b"v"):
                break
        text = b"\n".join(lines)
    for tag in _TAGS:
        if tag in text:
            return tag.decode()[-3:]
    return None


def read_model(path: Path, mesh_space: str | None) -> tuple[Surface, list[str]]:
    """One Slicer model file → a closed surface in RAS [m] (read and checked by
    :func:`~portopt_core.case.meshes.read_mesh`, in mm, then LPS → RAS if need be)."""
    notes: list[str] = []
    tag = space_tag(path)
    if mesh_space is not None:
        space = mesh_space
        if tag is not None and tag != mesh_space:
            notes.append(
                f"{path.name}: the file says SPACE={tag}; read as {mesh_space} (--mesh-space)"
            )
    elif tag is not None:
        space = tag
    else:
        space = "LPS"
        notes.append(
            f"{path.name}: no SPACE=LPS/RAS tag in its header: read as LPS, 3D Slicer's "
            "default (files from Slicer before 4.11 are RAS: then give --mesh-space RAS)"
        )
    try:
        data = read_mesh(path, units="mm", where="model file")
    except SceneError as err:
        raise InputError(str(err)) from None
    notes.extend(data.warnings)
    v = np.array(data.vertices)
    if space == "LPS":
        v = v * np.array([-1.0, -1.0, 1.0])  # LPS → RAS (a turn about S: winding kept)
    mesh = Surface(canonical(_stem(path)), v, np.array(data.faces), str(path), len(data.faces))
    if len(mesh.faces) > MAX_FACES:
        small = decimate(mesh.mesh(), MAX_FACES)
        mesh = Surface(mesh.name, np.asarray(small.vertices), np.asarray(small.faces),
                       mesh.source, mesh.faces_before)  # fmt: skip
    return mesh, notes


def _stem(path: Path) -> str:
    return path.name[: -len(path.suffix)] if path.suffix else path.name


def check_mesh_space(value: str | None) -> str | None:
    """``--mesh-space``: None, "RAS" or "LPS" (any case)."""
    if value is None:
        return None
    v = value.strip().upper()
    if v not in ("RAS", "LPS"):
        raise InputError(f"--mesh-space must be RAS or LPS, got {value!r}")
    return v
