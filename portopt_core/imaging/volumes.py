"""Label volumes read from NIfTI and 3D Slicer ``.seg.nrrd`` files: masks and their frame.

Every volume has a :class:`Grid`: its shape and the 4×4 affine from a voxel's index (i, j,
k), its centre, to patient **RAS+ millimetres** (+x the patient's right, +y anterior, +z
superior; DICOM/ITK's LPS+ negates x and y). NIfTI: nibabel's ``img.affine`` (sform, else
qform, else the spacing, warned); ``.seg.nrrd``: slicerio's ``ijkToLPS``, RAS = diag(−1, −1,
1) · LPS. Rigid grids only (perpendicular voxel axes to :data:`SHEAR_TOL`, spacings in
[:data:`MIN_SPACING_MM`, :data:`MAX_SPACING_MM`]); at most :data:`MAX_VOXELS` voxels and
:data:`MAX_DATA_BYTES` of data, checked from the header. Details: docs/method.md,
``imaging/volumes.py``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

__all__ = [
    "MAX_DATA_BYTES",
    "MAX_SPACING_MM",
    "MAX_VOXELS",
    "MIN_SPACING_MM",
    "NIFTI_SUFFIXES",
    "SHEAR_TOL",
    "Grid",
    "Mask",
    "check_affine",
    "is_nifti",
    "masks_from_labels",
    "read_label_nifti",
    "read_mask_nifti",
    "read_nifti_header",
    "read_seg_nrrd",
]

#: Most voxels a volume may hold (a 512 × 512 × 760 CT; TotalSegmentator's own
#: resampling to 1.5 mm gives far fewer).
MAX_VOXELS = 200_000_000
#: Most uncompressed voxel data a volume may hold [bytes] (1 GiB).
MAX_DATA_BYTES = 2**30
#: Largest cosine between two voxel axes of an accepted grid (see the module).
SHEAR_TOL = 1e-4
#: Voxel spacing limits [mm].
MIN_SPACING_MM = 0.01
MAX_SPACING_MM = 50.0
#: File name endings of NIfTI files.
NIFTI_SUFFIXES = (".nii.gz", ".nii")
#: LPS ↔ RAS (both ways): x and y negated.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])


def is_nifti(path: Path) -> bool:
    """Whether ``path``'s name ends like a NIfTI file."""
    return path.name.lower().endswith(NIFTI_SUFFIXES)


def nifti_stem(path: Path) -> str:
    """The file name without ``.nii.gz`` / ``.nii`` (TotalSegmentator's structure name)."""
    name = path.name
    for s in NIFTI_SUFFIXES:
        if name.lower().endswith(s):
            return name[: -len(s)]
    return path.stem


@dataclass(frozen=True, eq=False)
class Grid:
    """A voxel grid: its shape and the affine voxel index → RAS+ [mm].

    Attributes:
        shape: (ni, nj, nk) voxels.
        affine: 4×4, p_RAS_mm = A @ [i, j, k, 1] (the voxel's centre).
    """

    shape: tuple[int, int, int]
    affine: np.ndarray

    @property
    def spacing_mm(self) -> np.ndarray:
        """(3,) voxel size along i, j, k [mm]."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def to_ras_mm(self, ijk: np.ndarray) -> np.ndarray:
        """(n, 3) voxel indices (fractional allowed) → (n, 3) RAS+ [mm]."""
        p = np.atleast_2d(np.asarray(ijk, dtype=float))
        return p @ self.affine[:3, :3].T + self.affine[:3, 3]

    def same_as(self, other: Grid) -> bool:
        """Same shape and (to 1e-6 mm) the same affine: masks can be combined voxel-wise."""
        return self.shape == other.shape and bool(
            np.allclose(self.affine, other.affine, rtol=0.0, atol=1e-6)
        )


@dataclass(frozen=True, eq=False)
class Mask:
    """One structure's voxels, cropped to its bounding box.

    Attributes:
        name: the structure (canonical name).
        voxels: bool array of the box.
        offset: (3,) index of the box's first voxel in the grid.
        grid: the volume's grid.
        source: the file it came from (for messages).
    """

    name: str
    voxels: np.ndarray
    offset: tuple[int, int, int]
    grid: Grid
    source: str

    @property
    def count(self) -> int:
        """Voxels inside."""
        return int(np.count_nonzero(self.voxels))

    def centroid_ras_mm(self) -> np.ndarray:
        """(3,) mean of the inside voxels' centres, RAS+ [mm]."""
        ijk = np.argwhere(self.voxels).mean(axis=0) + np.asarray(self.offset)
        return self.grid.to_ras_mm(ijk)[0]

    def union(self, other: Mask, name: str) -> Mask:
        """The voxel-wise union with another mask on the same grid."""
        lo = np.minimum(self.offset, other.offset)
        hi = np.maximum(
            np.add(self.offset, self.voxels.shape), np.add(other.offset, other.voxels.shape)
        )
        out = np.zeros(tuple(hi - lo), dtype=bool)
        for m in (self, other):
            o = np.subtract(m.offset, lo)
            sl = tuple(slice(o[d], o[d] + m.voxels.shape[d]) for d in range(3))
            out[sl] |= m.voxels
        return Mask(name, out, tuple(int(v) for v in lo), self.grid, self.source)


def check_affine(affine: Any, where: str) -> np.ndarray:
    """The voxel → RAS mm affine as float64, refused unless rigid up to the spacing.

    See the module: finite, last row [0, 0, 0, 1], perpendicular voxel axes (|cos| ≤
    :data:`SHEAR_TOL`), spacing within [:data:`MIN_SPACING_MM`, :data:`MAX_SPACING_MM`].
    Flips (det < 0) are allowed: they only say in which order the voxels are stored.
    """
    A = np.asarray(affine, dtype=np.float64)
    if A.shape != (4, 4) or not np.all(np.isfinite(A)):
        raise InputError(f"{where}: the voxel-to-world affine is not 4x4 finite numbers")
    if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{where}: the affine's last row is {A[3].tolist()}, not [0, 0, 0, 1]")
    M = A[:3, :3]
    spacing = np.linalg.norm(M, axis=0)
    if np.any(spacing < MIN_SPACING_MM) or np.any(spacing > MAX_SPACING_MM):
        raise InputError(
            f"{where}: voxel spacing {np.round(spacing, 6).tolist()} mm is outside "
            f"{MIN_SPACING_MM:g}..{MAX_SPACING_MM:g} mm"
        )
    D = M / spacing
    cos = float(np.abs(D.T @ D - np.eye(3)).max())
    if cos > SHEAR_TOL:
        angle = float(np.degrees(np.arcsin(min(1.0, cos))))
        raise InputError(
            f"{where}: the voxel grid is sheared (its axes are {angle:.3g} deg from "
            f"perpendicular, cosine {cos:.3g} > {SHEAR_TOL:g}); only rigid grids with a "
            "voxel spacing are accepted (resample the volume, e.g. in 3D Slicer)"
        )
    return A


def _check_size(shape: tuple[int, ...], itemsize: int, where: str) -> None:
    n = int(np.prod(np.asarray(shape, dtype=np.int64)))
    if n == 0:
        raise InputError(f"{where}: the volume is empty (shape {list(shape)})")
    if n > MAX_VOXELS:
        raise InputError(
            f"{where}: {n:,} voxels ({' x '.join(map(str, shape))}) is more than the "
            f"limit {MAX_VOXELS:,} (resample the volume, e.g. to 1.5 mm as TotalSegmentator does)"
        )
    if n * itemsize > MAX_DATA_BYTES:
        raise InputError(
            f"{where}: {n * itemsize / 2**20:,.0f} MiB of voxel data is more than the limit "
            f"{MAX_DATA_BYTES // 2**20} MiB (store the mask as 8-bit integers, or resample it)"
        )


def _nib():
    try:
        import nibabel
    except ImportError as err:  # the caller turns this into the pip hint
        raise ImportError("nibabel") from err
    return nibabel


def read_nifti_header(path: Path) -> tuple[Any, Grid, list[str]]:
    """Open a NIfTI file lazily and check it before reading voxels.

    Returns (the nibabel image, its grid, warnings). Refused: not a NIfTI file, more than
    3 dimensions (a 4th of size 1 is dropped), over the size limits, a non-rigid affine.
    """
    nib = _nib()
    where = str(path)
    try:
        img = nib.load(str(path))
    except FileNotFoundError:
        raise InputError(f"{where}: file not found") from None
    except Exception as err:  # nibabel raises ImageFileError, ValueError, EOFError, ...
        raise InputError(f"{where}: not a readable NIfTI file ({_one(err)})") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise InputError(f"{where}: not a NIfTI image (nibabel reads it as {type(img).__name__})")
    shape = tuple(int(s) for s in img.shape)
    if len(shape) == 4 and shape[3] == 1:
        shape = shape[:3]
    if len(shape) != 3:
        raise InputError(
            f"{where}: a {len(shape)}-D image (shape {list(img.shape)}); a mask or label map "
            "is 3-D (one value per voxel)"
        )
    dtype = img.get_data_dtype()
    _check_size(shape, max(int(dtype.itemsize), 1), where)
    notes = []
    hdr = img.header
    if int(hdr["sform_code"]) == 0 and int(hdr["qform_code"]) == 0:
        notes.append(
            f"{path.name}: neither sform nor qform is set: its voxels are placed by their "
            "spacing alone (no world position); check the result's placement"
        )
    affine = check_affine(img.affine, where)
    return img, Grid(shape, affine), notes  # type: ignore[arg-type]


def _integer_data(img: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """The voxels as integers; refused when they are not whole numbers (a CT, a map)."""
    try:
        data = np.asanyarray(img.dataobj)
    except Exception as err:  # truncated or corrupt data
        raise InputError(f"{where}: cannot read its voxels ({_one(err)})") from None
    data = data.reshape(shape)
    if data.dtype.kind in "iub":
        return data
    if data.dtype.kind != "f":
        raise InputError(f"{where}: voxels of type {data.dtype} are not a mask")
    bad = ~np.isfinite(data) | (data != np.round(data))
    if np.any(bad):
        v = float(data[bad].flat[0])
        raise InputError(
            f"{where}: not an integer mask: it holds fractional values such as {v:.4g} "
            "(an image or a probability map? give the segmentation's label file)"
        )
    if data.size and (data.min() < -(2**31) or data.max() >= 2**31):
        raise InputError(f"{where}: label values beyond 32-bit integers")
    return data.astype(np.int32)


def read_mask_nifti(path: Path, name: str) -> tuple[Mask, list[str]]:
    """One binary mask file (TotalSegmentator: one structure per file): nonzero = inside."""
    img, grid, notes = read_nifti_header(path)
    data = _integer_data(img, grid.shape, str(path))
    mask = _crop(data != 0, name, grid, str(path))
    if mask is None:
        raise InputError(f"{path}: the mask of {name!r} is empty (no voxel set)")
    return mask, notes


def read_label_nifti(path: Path) -> tuple[np.ndarray, Grid, list[str]]:
    """A multi-label NIfTI: (integer labels, grid, warnings)."""
    img, grid, notes = read_nifti_header(path)
    data = _integer_data(img, grid.shape, str(path))
    if data.size and data.min() < 0:
        raise InputError(f"{path}: negative label {int(data.min())} (labels are 0..65535)")
    return data, grid, notes


def read_seg_nrrd(path: Path) -> tuple[dict[str, Mask], Grid, list[str]]:
    """A 3D Slicer segmentation (``.seg.nrrd``): one mask per segment, by segment name.

    The header is checked first (pynrrd: sizes and type, the size limits); slicerio then
    gives the voxels, ``ijkToLPS`` and the segments (name, label value, layer). RAS =
    diag(−1, −1, 1) · LPS. Segments on several layers (overlapping segments) are read
    from their own layer.
    """
    from .labels import canonical

    try:
        import nrrd
        import slicerio
    except ImportError as err:
        raise ImportError("slicerio") from err
    where = str(path)
    if not path.is_file():
        raise InputError(f"{where}: file not found")
    try:
        header = nrrd.read_header(str(path))
    except Exception as err:
        raise InputError(f"{where}: not a readable NRRD file ({_one(err)})") from None
    sizes = [int(s) for s in header.get("sizes", [])]
    kinds = list(header.get("kinds", ["domain"] * len(sizes)))
    if len(sizes) not in (3, 4) or (len(sizes) == 4 and kinds[0] == "domain"):
        raise InputError(f"{where}: a {len(sizes)}-D volume; a segmentation is 3-D (+ layers)")
    try:
        itemsize = int(np.dtype(nrrd.reader._determine_datatype(header)).itemsize)
    except Exception:
        itemsize = 8  # unknown: assume the widest
    _check_size(tuple(sizes), itemsize, where)
    try:
        seg = slicerio.read_segmentation(str(path))
    except Exception as err:
        raise InputError(f"{where}: not a readable 3D Slicer segmentation ({_one(err)})") from None
    voxels = np.asarray(seg["voxels"])
    if voxels.dtype.kind not in "iub":
        raise InputError(f"{where}: not an integer label map (voxels of type {voxels.dtype})")
    affine = check_affine(LPS_TO_RAS @ np.asarray(seg["ijkToLPS"], dtype=float), where)
    layers = voxels[None] if voxels.ndim == 3 else voxels
    grid = Grid(tuple(int(s) for s in layers.shape[1:]), affine)  # type: ignore[arg-type]
    masks: dict[str, Mask] = {}
    notes: list[str] = []
    for s in seg.get("segments", []):
        raw = s.get("name") or s.get("id") or f"segment_{s.get('labelValue')}"
        name = canonical(raw)
        layer = int(s.get("layer", 0))
        value = s.get("labelValue")
        if value is None or not 0 <= layer < len(layers):
            raise InputError(f"{where}: segment {raw!r} has no label value or layer")
        if name in masks:
            raise InputError(f"{where}: two segments are named {raw!r}")
        mask = _crop(layers[layer] == int(value), name, grid, where)
        if mask is None:
            notes.append(f"{path.name}: segment {raw!r} is empty; left out")
            continue
        masks[name] = mask
    if not masks and not notes:
        raise InputError(f"{where}: the segmentation has no segments")
    return masks, grid, notes


def masks_from_labels(
    labels: np.ndarray, grid: Grid, table: dict[int, str], source: str
) -> tuple[dict[str, Mask], list[int]]:
    """One mask per label value present (one pass, scipy's ``find_objects``).

    Returns (masks by name, label values present that the table does not name).
    """
    from scipy import ndimage

    top = int(labels.max()) if labels.size else 0
    boxes = ndimage.find_objects(labels.astype(np.int32, copy=False), max_label=top)
    masks: dict[str, Mask] = {}
    unknown: list[int] = []
    for value, box in enumerate(boxes, start=1):
        if box is None:
            continue
        if value not in table:
            unknown.append(value)
            continue
        vox = labels[box] == value
        masks[table[value]] = Mask(
            table[value], vox, tuple(int(b.start) for b in box), grid, source
        )  # type: ignore[arg-type]
    return masks, unknown


def _crop(inside: np.ndarray, name: str, grid: Grid, source: str) -> Mask | None:
    """The mask cropped to its bounding box, or None when no voxel is set."""
    idx = [np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != d))) for d in range(3)]
    if any(len(i) == 0 for i in idx):
        return None
    lo = [int(i[0]) for i in idx]
    hi = [int(i[-1]) + 1 for i in idx]
    box = inside[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]].copy()
    return Mask(name, box, (lo[0], lo[1], lo[2]), grid, source)


def file_size(path: Path) -> int:
    """Bytes of a file (0 when it cannot be stat'ed)."""
    try:
        return os.stat(path).st_size
    except OSError:
        return 0


def _one(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) <= 160 else text[:159] + "…"
