"""The patient-anatomy parts of a /2 scene: mesh organs, the skin, the mesh frame.

A mesh file's coordinates are taken to the robot base frame in this order (stated once,
used everywhere): ``units`` (mm → m), then ``frame.to_base`` (a rigid 4×4, e.g. a CT's
frame to the base), then, for an organ, its ``offset_m`` (a translation in the base frame:
how the app moves an organ). Every number written in the scene JSON is in the base frame.

The files are read once, when the scene is built (:mod:`.meshes` validates them);
the parts keep the loaded triangles and the files' sha256, which key the case in the
store: a mesh edited on disk makes a new case.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from .meshes import UNITS, MeshData, read_mesh
from .values import _number, _printable, _set, _show, _text, as_positive, as_vector

__all__ = [
    "DEFAULT_FIELD_EXTENT_M",
    "MeshOrgan",
    "Skin",
    "check_mesh_path",
    "check_units",
    "resolve",
]

#: Extent δ [m] of a mesh organ's field when the scene does not give one (the paper's δ).
DEFAULT_FIELD_EXTENT_M = 0.05


def check_units(value: Any, where: str) -> str:
    """``value`` if it is a unit a mesh file may be in (m, mm), else a SceneError."""
    if not isinstance(value, str) or value not in UNITS:
        raise SceneError(
            f"{where} must be one of {', '.join(repr(u) for u in UNITS)}, got {_show(value)}"
        )
    return value


def check_mesh_path(value: Any, where: str) -> str:
    """``value`` if it can name a file on this system, else a SceneError naming ``where``.

    The schema has made it a non-empty string; what it cannot see is a NUL character or a
    lone surrogate (JSON allows ``"\\u0000"`` and ``"\\ud800"``), which no file name holds
    and which the operating system's calls refuse with a ValueError, not an OSError.
    """
    if not isinstance(value, str) or not value:
        raise SceneError(f"{where} must be a file name, got {_show(value)}")
    if "\x00" in value:
        raise SceneError(
            f"{where} {_printable(value, 80)}: a file name cannot hold a NUL character"
        )
    try:
        os.fsencode(value)
    except UnicodeError:
        raise SceneError(
            f"{where} {_printable(value, 80)}: not a valid file name on this system "
            "(it holds characters the file system cannot encode)"
        ) from None
    return value


def resolve(mesh: str, base_dir: Path | None) -> Path:
    """The file a scene's ``mesh`` entry names: relative paths are relative to the scene
    file's folder (``base_dir``; the working directory when the scene has none)."""
    p = Path(mesh)
    if p.is_absolute() or base_dir is None:
        return p
    return base_dir / p


@dataclass(frozen=True, eq=False)
class MeshOrgan:
    """An organ to avoid, given by its closed surface mesh.

    Attributes:
        name: unique, non-empty id.
        mesh: the file as the scene names it (relative to the scene file).
        units: "m" or "mm", the file's coordinates.
        field_extent_m: extent δ [m] of its repulsive field (ρ = sdf + δ).
        hosts_tumor: the tumour sits on this organ: its field fades near the tumour.
        offset_m: translation [m] in the base frame, applied after ``frame.to_base``.
        data: the triangles in the base frame (before ``offset_m``) and the file's hash.
        displaceable: the surgeon may push it aside (bowel): the tool crossing it is a
            warning on the port, not infeasibility (:mod:`portopt_core.sim.organ_check`).
    """

    name: str
    mesh: str
    units: str
    field_extent_m: float
    hosts_tumor: bool
    offset_m: np.ndarray
    data: MeshData = field(repr=False)
    displaceable: bool = False

    @classmethod
    def load(
        cls,
        doc: dict[str, Any],
        where: str,
        base_dir: Path | None,
        to_base: np.ndarray | None,
    ) -> MeshOrgan:
        """Read the organ of scene entry ``doc`` (``where`` names it, e.g. ``organs[2]``)."""
        name = _text(doc["name"], f"{where}.name")
        units = check_units(doc.get("units", "m"), f"{where}.units")
        delta = as_positive(
            doc.get("field_extent_m", DEFAULT_FIELD_EXTENT_M), f"{where}.field_extent_m"
        )
        hosts = doc.get("hosts_tumor", False)
        if not isinstance(hosts, bool):
            raise SceneError(f"{where}.hosts_tumor must be true or false, got {_show(hosts)}")
        movable = doc.get("displaceable", False)
        if not isinstance(movable, bool):
            raise SceneError(f"{where}.displaceable must be true or false, got {_show(movable)}")
        offset = as_vector(doc.get("offset_m", [0.0, 0.0, 0.0]), f"{where}.offset_m")
        mesh = check_mesh_path(doc["mesh"], f"{where}.mesh")
        data = read_mesh(
            resolve(mesh, base_dir), units=units, to_base=to_base, where=f"{where}.mesh"
        )
        return cls(name, mesh, units, delta, hosts, offset, data, movable)

    def __post_init__(self) -> None:
        off = np.asarray(self.offset_m, dtype=float).reshape(3).copy()
        off.setflags(write=False)
        _set(self, "offset_m", off)

    # ---- geometry in the base frame (offset applied)
    @property
    def vertices_m(self) -> np.ndarray:
        """(n, 3) vertices [m], base frame, offset applied."""
        return self.data.vertices + self.offset_m

    @property
    def faces(self) -> np.ndarray:
        """(m, 3) vertex indices of the outward-oriented triangles."""
        return self.data.faces

    @property
    def center_m(self) -> np.ndarray:
        """Volume centroid [m], base frame (where the app puts its drag handle)."""
        return self.data.centroid_m + self.offset_m

    @property
    def bounds_m(self) -> np.ndarray:
        """(2, 3) axis-aligned bounds [m], base frame."""
        return self.data.bounds_m + self.offset_m

    def moved(self, offset_m: np.ndarray) -> MeshOrgan:
        """The same organ translated so that its offset is ``offset_m`` [m] (no re-read)."""
        return MeshOrgan(
            self.name,
            self.mesh,
            self.units,
            self.field_extent_m,
            self.hosts_tumor,
            np.asarray(offset_m, dtype=float),
            self.data,
            self.displaceable,
        )

    def to_dict(self) -> dict[str, Any]:
        """The organ's entry of the scene document."""
        doc: dict[str, Any] = {
            "name": self.name,
            "mesh": self.mesh,
            "units": self.units,
            "field_extent_m": self.field_extent_m,
        }
        if self.hosts_tumor:
            doc["hosts_tumor"] = True
        if self.displaceable:
            doc["displaceable"] = True
        if np.any(self.offset_m != 0.0):
            doc["offset_m"] = self.offset_m.tolist()
        return doc

    def identity(self) -> tuple[Any, ...]:
        """What makes two organs the same: the entry's values and the file's content."""
        # The base-frame triangles follow from these and the scene's frame.to_base.
        return (self.name, self.units, self.field_extent_m, self.hosts_tumor,
                tuple(self.offset_m.tolist()), self.data.sha256, self.displaceable)  # fmt: skip

    def __eq__(self, other: object) -> bool:
        if type(other) is not MeshOrgan:
            return NotImplemented
        return self.identity() == other.identity()

    def __hash__(self) -> int:
        return hash(self.identity())

    def describe(self) -> str:
        """One line for messages: the name and the file."""
        return f"{self.name} ({_printable(self.mesh, 80)})"


@dataclass(frozen=True, eq=False)
class Skin:
    """The patient's body surface: ports lie where the ray from the torso axis leaves it.

    Attributes:
        mesh: the file as the scene names it; units: "m" or "mm".
        data: the triangles in the base frame and the file's hash.
        scanned_z_m: (z_lo, z_hi) [m] along the torso axis from its centre where the skin
            is the scan's own; beyond it, it is extrapolated (a short scan's end
            cross-sections swept along the body axis, :mod:`.imaging.importer`), and a
            port there is ``"extrapolated": true``. None: the whole skin is real.
    """

    mesh: str
    units: str
    data: MeshData = field(repr=False)
    scanned_z_m: tuple[float, float] | None = None

    @classmethod
    def load(cls, doc: dict[str, Any], base_dir: Path | None, to_base: np.ndarray | None) -> Skin:
        """Read the skin of scene entry ``doc``."""
        units = check_units(doc.get("units", "m"), "skin.units")
        mesh = check_mesh_path(doc["mesh"], "skin.mesh")
        scanned = None
        if "scanned_z_m" in doc:
            lo, hi = (
                _number(v, f"skin.scanned_z_m[{i}]") for i, v in enumerate(doc["scanned_z_m"])
            )
            if not lo < hi:
                raise SceneError(
                    f"skin.scanned_z_m must be [z_lo, z_hi] with z_lo < z_hi, got {[lo, hi]}"
                )
            scanned = (lo, hi)
        data = read_mesh(resolve(mesh, base_dir), units=units, to_base=to_base, where="skin.mesh")
        return cls(mesh, units, data, scanned)

    def extrapolated(self, z_m: float) -> bool:
        """Whether the skin at z [m] (along the torso axis) lies beyond the scan."""
        if self.scanned_z_m is None:
            return False
        lo, hi = self.scanned_z_m
        return not (lo - 1e-9 <= z_m <= hi + 1e-9)

    def surface(self):  # -> SkinSurface (imported lazily: ray casting is not always needed)
        """The ray-casting surface of this skin (built once, then cached)."""
        got = self.__dict__.get("_surface")
        if got is None:
            from .skin import SkinSurface

            got = SkinSurface(self.data)
            self.__dict__["_surface"] = got
        return got

    def to_dict(self) -> dict[str, Any]:
        """The skin's entry of the scene document."""
        doc: dict[str, Any] = {"mesh": self.mesh, "units": self.units}
        if self.scanned_z_m is not None:
            doc["scanned_z_m"] = [float(v) for v in self.scanned_z_m]
        return doc

    def identity(self) -> tuple[Any, ...]:
        return (self.units, self.data.sha256, self.scanned_z_m)

    def __eq__(self, other: object) -> bool:
        if type(other) is not Skin:
            return NotImplemented
        return self.identity() == other.identity()

    def __hash__(self) -> int:
        return hash(self.identity())

    def __getstate__(self) -> dict[str, Any]:
        # The ray-casting structure is rebuilt where it is needed, not pickled to workers.
        return {k: v for k, v in self.__dict__.items() if k != "_surface"}
