"""The body (the skin) from the CT itself: ``portopt import segmentation … --ct CT.nii.gz``.

On the CT's own voxel grid: threshold at :data:`HU_BODY_MIN` (−300 HU), an axial opening
by :data:`OPENING_RADIUS_MM` (10 mm disks, in millimetres whatever the voxel size), the
largest 3-D component, reconstruction within 10 mm + :data:`RESTORE_MM`, the couch removed
with :data:`COUCH_MARGIN_MM`, holes filled (docs/imaging.md, "The skin from the CT: --ct").
The CT must be a 3-D NIfTI in Hounsfield units on a rigid grid (``--ct`` named in the
messages); its grid may differ from the segmentation's (both RAS mm) but must cover every
structure imported (:func:`check_covers`). Each step, and what it was measured to keep:
docs/method.md, ``imaging/ct_body.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from .volumes import Grid, Mask, read_nifti_header

__all__ = [
    "COUCH_MARGIN_MM",
    "HU_BODY_MIN",
    "OPENING_RADIUS_MM",
    "RESTORE_MM",
    "CTVolume",
    "check_covers",
    "ct_body_mask",
    "read_ct",
    "s_extent_mm",
]

#: Voxels above this [HU] are the body (fat is about −100 HU, lung −800…−500, air −1000).
HU_BODY_MIN = -300.0
#: Radius [mm] of the per-slice opening that separates the couch (and anything thinner
#: than twice this) from the body.
OPENING_RADIUS_MM = 10.0
#: Distance [mm] within which thresholded voxels are put back round the opened body
#: (at least one in-plane voxel).
RESTORE_MM = 2.0
#: The body's voxels within this [mm] of the couch found are the couch's (what the opening
#: leaves of it where it touched the back).
COUCH_MARGIN_MM = 4.0
#: A CT is in Hounsfield units if air (below this) is present...
_AIR_HU = -500.0
#: ...in at least this fraction of its voxels.
_AIR_MIN_FRACTION = 0.01
#: The couch: a removed part of at least this volume [mm³] (10 cm³) behind the body.
_COUCH_MIN_MM3 = 10_000.0


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A CT read for its body: HU values, grid, file, and warnings about reading it."""

    hu: np.ndarray
    grid: Grid
    path: Path
    notes: tuple[str, ...] = ()

    @property
    def where(self) -> str:
        return f"--ct {self.path}"


def read_ct(path: Path) -> CTVolume:
    """Read ``--ct``: a 3-D NIfTI in HU on a rigid grid; an InputError naming ``--ct``
    and the file otherwise (not readable, 4-D, sheared, too large, not in HU)."""
    path = Path(path)
    where = f"--ct {path}"
    if not path.is_file():
        raise InputError(f"{where}: file not found")
    try:
        img, grid, notes = read_nifti_header(path)
    except InputError as err:
        text = str(err)
        if text.startswith(str(path)):
            text = text[len(str(path)) :].lstrip(": ")
        if "-D image" in text:
            text = text.split(";")[0] + "; a CT is one 3-D volume (one value per voxel)"
        raise InputError(f"{where}: {text}") from None
    try:
        hu = np.asarray(img.get_fdata(dtype=np.float32)).reshape(grid.shape)
    except Exception as err:  # truncated or corrupt data
        raise InputError(f"{where}: cannot read its voxels ({type(err).__name__})") from None
    finite = np.isfinite(hu)
    if not finite.all():
        hu = np.where(finite, hu, -1000.0).astype(np.float32)
    air = float(np.count_nonzero(hu < _AIR_HU)) / hu.size
    if air < _AIR_MIN_FRACTION or not (hu > HU_BODY_MIN).any():
        raise InputError(
            f"{where}: does not look like a CT in Hounsfield units (values "
            f"{float(hu.min()):.6g} .. {float(hu.max()):.6g}; {air * 100:.2g} % of the voxels "
            f"below {_AIR_HU:g} HU: the air round the body should be near -1000)"
        )
    return CTVolume(hu, grid, path, tuple(notes))


def _slice_axis(grid: Grid) -> int:
    """The voxel axis closest to the patient's S (axial slices are across it)."""
    D = grid.affine[:3, :3] / grid.spacing_mm
    return int(np.argmax(np.abs(D[2])))


def s_extent_mm(grid: Grid) -> tuple[float, float]:
    """(lo, hi) [mm] of the grid's voxels (their outer faces) along the patient's S."""
    n = np.asarray(grid.shape, dtype=float)
    corners = np.array(np.meshgrid(*[[-0.5, m - 0.5] for m in n], indexing="ij")).reshape(3, -1)
    s = grid.to_ras_mm(corners.T)[:, 2]
    return float(s.min()), float(s.max())


def check_covers(ct: CTVolume, structures: dict[str, np.ndarray]) -> None:
    """Refuse a CT that does not hold every structure: each (n, 3) RAS [mm] point set
    must lie inside the CT's voxel box (one voxel of slack)."""
    inv = np.linalg.inv(ct.grid.affine)
    n = np.asarray(ct.grid.shape, dtype=float)
    for name, pts in structures.items():
        p = np.atleast_2d(np.asarray(pts, dtype=float))
        ijk = p @ inv[:3, :3].T + inv[:3, 3]
        out = (ijk < -1.5).any(axis=1) | (ijk > n - 0.5 + 1.0).any(axis=1)
        if out.any():
            lo, hi = s_extent_mm(ct.grid)
            q = p[int(np.argmax(out))]
            raise InputError(
                f"{ct.where}: the CT does not cover the segmentation's {name} (its point "
                f"R {q[0]:.1f}, A {q[1]:.1f}, S {q[2]:.1f} mm is outside the CT's grid, which "
                f"reaches S {lo:.1f} .. {hi:.1f} mm); give the CT the segmentation was made from"
            )


def _per_slice(vox: np.ndarray, k: int, fn) -> np.ndarray:
    out = np.zeros_like(vox)
    a, b = np.moveaxis(vox, k, 0), np.moveaxis(out, k, 0)
    for i in range(a.shape[0]):
        if a[i].any():
            b[i] = fn(a[i])
    return out


def _distance_to(inside: np.ndarray, k: int, sampling: tuple[float, ...]) -> np.ndarray:
    """Per axial slice, each voxel's distance [mm] to the nearest voxel set (inf in a
    slice with none), float32."""
    from scipy import ndimage

    out = np.full(inside.shape, np.inf, dtype=np.float32)
    a, b = np.moveaxis(inside, k, 0), np.moveaxis(out, k, 0)
    for i in range(a.shape[0]):
        if a[i].any():
            b[i] = ndimage.distance_transform_edt(~a[i], sampling=sampling)
    return out


def ct_body_mask(ct: CTVolume, notes: list[str]) -> Mask:
    """The body of the CT (the module's rule), a :class:`Mask` on the CT's grid; the couch
    (if one is found) and the scan's reach along S are described in ``notes``."""
    from scipy import ndimage

    grid, where = ct.grid, ct.where
    k = _slice_axis(grid)
    plane = [d for d in range(3) if d != k]
    sampling = tuple(float(grid.spacing_mm[d]) for d in plane)
    r, rho = OPENING_RADIUS_MM, RESTORE_MM
    full = ct.hu > HU_BODY_MIN
    # Work in the box of what is above the threshold, padded by one voxel of air (the
    # distance transforms then see the edge of the field of view as air).
    box = _box(full)
    thr = np.pad(full[box], 1)
    del full
    origin = np.array([b.start - 1 for b in box], dtype=float)

    def erode(sl: np.ndarray) -> np.ndarray:  # the centres of the disks that fit
        return ndimage.distance_transform_edt(sl, sampling=sampling) > r

    lab, n = ndimage.label(_per_slice(thr, k, erode))
    if n == 0:
        raise InputError(
            f"{where}: no body: nothing above {HU_BODY_MIN:g} HU is thicker than "
            f"{2 * OPENING_RADIUS_MM:g} mm"
        )
    sizes = np.bincount(lab.ravel())[1:]
    core = lab == int(np.argmax(sizes)) + 1  # the largest part's disk centres
    del lab

    # Distance [mm] to the largest part's disk centres: <= r is its opening.
    to_core = _distance_to(core, k, sampling)
    del core
    body = thr & (to_core <= r + rho)
    # The couch: the largest removed part behind the body. Where it touched the body the
    # disks fit partly into the contact: the body's voxels within COUCH_MARGIN_MM of the
    # couch are the couch's.
    couch = _couch(thr & ~body, body, grid, origin)
    if couch is not None:
        body &= _distance_to(couch[0], k, sampling) > COUCH_MARGIN_MM
    del to_core
    body = _per_slice(body, k, ndimage.binary_fill_holes)
    lab, n = ndimage.label(body)  # the restored rim may not join: keep one part
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        body = lab == int(np.argmax(sizes)) + 1
    del lab

    voxel_mm3 = float(np.prod(grid.spacing_mm))
    inner = _box(body)
    offset = tuple(int(b.start + o) for b, o in zip(inner, origin, strict=True))
    mask = Mask("body", body[inner].copy(), offset, grid, str(ct.path))  # type: ignore[arg-type]
    lo, hi = s_extent_mm(grid)
    notes.append(
        f"--ct {ct.path.name}: the scan covers S {lo:+.0f} … {hi:+.0f} mm "
        f"({(hi - lo) / 10:.1f} cm); organs beyond it are unknown"
    )
    words = (
        f"--ct {ct.path.name}: the skin is the CT's body (above {HU_BODY_MIN:g} HU, "
        f"{OPENING_RADIUS_MM:g} mm opening per slice, the largest part, holes filled): "
        f"{mask.count * voxel_mm3 / 1e6:.2f} L"
    )
    if couch is not None:
        _, vol, top = couch
        top_gap = max(0.0, _a_stats(body, grid, origin)[0] - top)
        where_top = (
            f"its top {top_gap:.0f} mm below the body's back"
            if top_gap > COUCH_MARGIN_MM + 0.5 * max(sampling)
            else "touching the body's back"
        )
        words += f"; removed the couch ({vol / 1e3:.0f} cm³, {where_top})"
    notes.append(words)
    return mask


def _couch(
    rest: np.ndarray, body: np.ndarray, grid: Grid, origin: np.ndarray
) -> tuple[np.ndarray, float, float] | None:
    """(mask, volume [mm³], top's A [mm]) of the largest removed part (of 10 cm³ or
    more, among the five largest) lying behind the body (the couch), or None."""
    from scipy import ndimage

    lab, n = ndimage.label(rest)
    if n == 0:
        return None
    voxel_mm3 = float(np.prod(grid.spacing_mm))
    sizes = np.bincount(lab.ravel())[1:]
    back, _, centre = _a_stats(body, grid, origin)
    half = 0.5 * float(np.abs(grid.affine[1, :3]).max())
    for i in np.argsort(sizes)[::-1][:5]:
        if sizes[i] * voxel_mm3 < _COUCH_MIN_MM3:
            break
        _, top, mean = _a_stats(lab == i + 1, grid, origin)
        if mean < centre and top <= back + half:
            return lab == i + 1, float(sizes[i] * voxel_mm3), top
    return None


def _a_stats(inside: np.ndarray, grid: Grid, origin: np.ndarray) -> tuple[float, float, float]:
    """(min, max, mean) of the A coordinate [mm] of the voxels inside (a box of the grid
    starting at voxel ``origin``), slice by slice along the first axis (little memory)."""
    a = grid.affine[1, :3]
    c = float(grid.affine[1, 3] + a @ origin)
    j, k = np.ogrid[: inside.shape[1], : inside.shape[2]]
    plane = (a[1] * j + a[2] * k).astype(np.float64)
    lo, hi, total, count = np.inf, -np.inf, 0.0, 0
    for i in range(inside.shape[0]):
        sl = inside[i]
        if not sl.any():
            continue
        v = plane[sl] + (c + a[0] * i)
        lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
        total, count = total + float(v.sum()), count + v.size
    return lo, hi, total / max(count, 1)


def _box(inside: np.ndarray) -> tuple[slice, slice, slice]:
    """The bounding box of the voxels set (the whole array when none is)."""
    idx = [np.flatnonzero(inside.any(axis=tuple(a for a in range(3) if a != d))) for d in range(3)]
    if any(len(i) == 0 for i in idx):
        return (slice(0, inside.shape[0]), slice(0, inside.shape[1]), slice(0, inside.shape[2]))
    return tuple(slice(int(i[0]), int(i[-1]) + 1) for i in idx)  # type: ignore[return-value]
