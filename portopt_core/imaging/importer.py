"""``portopt import segmentation``: a segmentation → a ``portopt.scene/2`` case folder.

:func:`import_segmentation` reads one of four inputs (:func:`input_kind`), turns the
chosen structures into surfaces (:mod:`.surfaces`), places the patient in the robot base
frame (:mod:`.registration`), makes the tumour (:mod:`.tumor`) and writes
``DIR/scene.json`` with one STL per structure (skin + organs), in **patient RAS metres**,
the scene's ``frame.to_base`` taking them to the base frame. The JSON's own numbers
(torso, tumour, contour) are in the base frame, as every scene's are.

Nothing half-written: the files go to a temporary folder beside ``DIR``, the scene is
loaded back with :func:`~portopt_core.case.io.load_scene` (every check a scene gets), and
only then is the folder renamed to ``DIR``. ``DIR`` must not exist or be empty.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError, SceneError
from . import labels as lb
from .ct_body import CTVolume, check_covers, ct_body_mask, read_ct
from .models import MODEL_SUFFIXES, read_model
from .registration import (
    AXIS_MARGIN_M,
    RAS_S,
    fit_body_axis,
    renal_level,
    supine_to_base,
    torso_entry,
)
from .surfaces import MAX_FACES, Surface, mask_surface, merge_surfaces, write_stl
from .tumor import (
    HOST_REACH_M,
    RESECTION_MARGIN_M,
    check_radius_mm,
    host_organ,
    tumor_from_sphere,
    tumor_from_surface,
)
from .volumes import (
    Grid,
    Mask,
    is_nifti,
    masks_from_labels,
    nifti_stem,
    read_label_nifti,
    read_mask_nifti,
    read_seg_nrrd,
)

if TYPE_CHECKING:
    from ..case.scene import Scene

__all__ = ["ImportOptions", "ImportResult", "StructureInfo", "import_segmentation", "input_kind"]

#: The paper's region (the default scene's): z [m] and α [deg] ranges and steps.
DEFAULT_REGION = {
    "z_min_m": -0.15, "z_max_m": 0.15, "z_step_m": 0.05,
    "alpha_min_deg": 90.0, "alpha_max_deg": 210.0, "alpha_step_deg": 5.0,
}  # fmt: skip
#: Most organs of a /2 scene.
MAX_ORGANS = 16
#: Field extent δ [m] of every imported organ (the paper's).
FIELD_EXTENT_M = 0.05


@dataclass(frozen=True)
class ImportOptions:
    """What to import and how (every length in the units its name says; each field's
    meaning in its comment)."""

    #: Structures to avoid (canonical names or groups, e.g. "vertebrae"); None:
    #: :data:`~.labels.DEFAULT_ORGANS` (missing ones are warnings).
    organs: Sequence[str] | None = None
    #: The structure that is the tumour (then not also an organ).
    tumor_label: str | None = None
    #: The tumour as a circle instead of ``tumor_label``: centre (RAS mm), radius (mm),
    #: normal (a RAS direction).
    tumor_center_ras_mm: Sequence[float] | None = None
    tumor_radius_mm: float | None = None
    tumor_normal_ras: Sequence[float] | None = None
    #: Resection margin round a tumour structure [m].
    tumor_margin_m: float = RESECTION_MARGIN_M
    #: RAS [m] → base 4×4 (None: the supine default placement).
    to_base: np.ndarray | None = None
    #: Where ``to_base`` came from (for the scene's description).
    to_base_file: str | None = None
    #: Label value → name for a multi-label NIfTI (None: TotalSegmentator's).
    label_table: dict[int, str] | None = None
    #: "RAS"/"LPS" for model files (None: their SPACE tag, else LPS).
    mesh_space: str | None = None
    #: The scene's name (None: from the input's file name).
    name: str | None = None
    #: The CT (NIfTI, HU) the segmentation was made from: the skin is its body when the
    #: segmentation has no body mask (:mod:`.ct_body`), and the scene's ``table.top_m`` is
    #: the skin's most posterior point (None: neither).
    ct: Path | None = None

    def __post_init__(self) -> None:
        if self.tumor_label is not None and self.tumor_center_ras_mm is not None:
            raise InputError("give the tumour as --tumor LABEL or as --tumor-center, not both")
        if self.tumor_label is None and self.tumor_center_ras_mm is None:
            raise InputError(
                "the scene needs a tumour: --tumor LABEL (a structure of the segmentation) "
                "or --tumor-center X Y Z --tumor-radius R (RAS mm)"
            )
        if self.tumor_center_ras_mm is not None and self.tumor_radius_mm is None:
            raise InputError("--tumor-center needs --tumor-radius R (mm)")
        if self.tumor_radius_mm is not None:
            check_radius_mm(float(self.tumor_radius_mm))  # before any heavy work
        if self.tumor_center_ras_mm is None and (
            self.tumor_radius_mm is not None or self.tumor_normal_ras is not None
        ):
            raise InputError("--tumor-radius and --tumor-normal go with --tumor-center")
        if not 0.0 <= self.tumor_margin_m <= 0.05:
            raise InputError(
                f"--tumor-margin must be within 0..50 mm, got {self.tumor_margin_m * 1e3:g} mm"
            )


@dataclass(frozen=True)
class StructureInfo:
    """One structure written: its role ("skin", "organ"; the tumour is not written),
    name, mesh file, triangles (after / before decimation) and source file."""

    name: str
    role: str
    mesh: str
    faces: int
    faces_before: int
    source: str


@dataclass(frozen=True)
class ImportResult:
    """What an import wrote.

    Attributes:
        scene_path: DIR/scene.json.
        kind: the input kind (see :func:`input_kind`).
        structures: the skin and the organs written.
        to_base: the 4×4 RAS [m] → base.
        warnings: one line each (missing default organs, fallbacks, repairs).
        tumor_host: the organ marked ``hosts_tumor`` (None: none near).
        wall_s: time taken [s].
    """

    scene_path: Path
    kind: str
    structures: tuple[StructureInfo, ...]
    to_base: np.ndarray
    warnings: tuple[str, ...] = ()
    tumor_host: str | None = None
    wall_s: float = 0.0


# --------------------------------------------------------------------------------------
# Inputs.

KINDS = ("totalsegmentator-folder", "multilabel-nifti", "slicer-seg-nrrd", "model-folder")


def input_kind(path: Path) -> str:
    """Which of :data:`KINDS` ``path`` is; an InputError naming it when none."""
    if path.is_dir():
        files = [p for p in path.iterdir() if p.is_file()]
        if any(is_nifti(p) for p in files):
            return "totalsegmentator-folder"
        if any(p.suffix.lower() in MODEL_SUFFIXES for p in files):
            return "model-folder"
        raise InputError(
            f"{path}: a folder with no masks (no .nii.gz / .nii files) and no models "
            "(.stl, .obj, .ply)"
        )
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.name.lower().endswith(".nrrd"):
        return "slicer-seg-nrrd"
    if is_nifti(path):
        return "multilabel-nifti"
    raise InputError(
        f"{path}: not a segmentation portopt reads (a TotalSegmentator folder, a .nii.gz "
        "label map, a .seg.nrrd, or a folder of .stl/.obj/.ply models)"
    )


class _Source:
    """The structures of one input: names, and each one's surface on demand."""

    def __init__(self, path: Path, kind: str, options: ImportOptions) -> None:
        self.path, self.kind, self.options = path, kind, options
        self.notes: list[str] = []
        self._masks: dict[str, Mask] = {}
        self._files: dict[str, Path] = {}
        self._surfaces: dict[str, Surface] = {}
        self.grid: Grid | None = None
        if kind == "totalsegmentator-folder":
            for p in sorted(path.iterdir()):
                if p.is_file() and is_nifti(p):
                    self._files[lb.canonical(nifti_stem(p))] = p
        elif kind == "model-folder":
            for p in sorted(path.iterdir()):
                if p.is_file() and p.suffix.lower() in MODEL_SUFFIXES:
                    name = lb.canonical(p.name[: -len(p.suffix)])
                    if name in self._files:
                        raise InputError(f"{path}: two models are named {name!r}")
                    self._files[name] = p
        elif kind == "multilabel-nifti":
            labels, grid, notes = read_label_nifti(path)
            self.notes += notes
            table = options.label_table or lb.TOTAL_CLASSES
            self._masks, unknown = masks_from_labels(labels, grid, table, str(path))
            if unknown:
                shown = ", ".join(map(str, unknown[:8])) + (" ..." if len(unknown) > 8 else "")
                self.notes.append(
                    f"{path.name}: {len(unknown)} label values not in the label table, "
                    f"ignored: {shown}"
                )
            if not self._masks:
                raise InputError(f"{path}: no voxel holds a label of the label table")
            self.grid = grid
        else:
            self._masks, self.grid, notes = read_seg_nrrd(path)
            self.notes += notes
            if not self._masks:
                raise InputError(f"{path}: every segment is empty")

    @property
    def names(self) -> list[str]:
        return sorted(set(self._files) | set(self._masks))

    def where(self, name: str) -> str:
        return str(self._files.get(name, self.path))

    def mask(self, name: str) -> Mask:
        """The structure's mask (volumes only); InputError if it is empty."""
        if name not in self._masks:
            mask, notes = read_mask_nifti(self._files[name], name)
            self.notes += notes
            self._masks[name] = mask
        return self._masks[name]

    def is_empty(self, name: str) -> bool:
        """Whether a folder's mask file holds no voxel (TotalSegmentator writes a file
        for every class, empty for those outside the scan)."""
        if self.kind != "totalsegmentator-folder" or name in self._masks:
            return False
        try:
            self.mask(name)
        except InputError as err:
            if "is empty" in str(err):
                return True
            raise
        return False

    def surface(self, name: str) -> Surface:
        if name not in self._surfaces:
            if self.kind == "model-folder":
                s, notes = read_model(self._files[name], self.options.mesh_space)
                self.notes += notes
            else:
                s = mask_surface(self.mask(name))
            self._surfaces[name] = s
        return self._surfaces[name]

    def centroid_m(self, name: str) -> np.ndarray:
        """(3,) RAS [m]: the voxels' mean, or a model's volume centroid."""
        if self.kind == "model-folder":
            return self.surface(name).centroid_m()
        return self.mask(name).centroid_ras_mm() / 1000.0

    def group(self, name: str, members: list[str]) -> Surface:
        """One surface of several structures: masks joined voxel-wise when they share a
        grid (touching vertebrae then make one surface), else the surfaces joined."""
        if self.kind != "model-folder":
            masks = [self.mask(m) for m in members]
            if all(m.grid.same_as(masks[0].grid) for m in masks):
                joined = masks[0]
                for m in masks[1:]:
                    joined = joined.union(m, name)
                return mask_surface(Mask(name, joined.voxels, joined.offset, joined.grid,
                                         f"{len(members)} structures"))  # fmt: skip
        return merge_surfaces(name, [self.surface(m) for m in members], MAX_FACES)

    def body(
        self, ct: CTVolume | None = None, renal_s_mm: float | None = None
    ) -> tuple[Surface, tuple[float, float] | None]:
        """The skin: the first body structure present (:data:`~.labels.BODY_NAMES`), its
        holes filled slice by slice and only its largest part kept (it wins over ``ct``);
        else the CT's body (:func:`~.ct_body.ct_body_mask`); else the convex hull, slice
        by slice, of every structure of the volume (a warning).

        A volume's body is then extended beyond a scan too short for the region round
        ``renal_s_mm`` (:func:`_extend_short_scan`); returns the surface and the scanned
        S range [mm] when it was extended (else None)."""
        mask: Mask | None = None
        for name in lb.BODY_NAMES:
            if name in self.names:
                if ct is not None:
                    self.notes.append(
                        f"--ct {ct.path.name}: the skin is the segmentation's body mask "
                        f"({name}), which wins over the CT's threshold; the CT poses the table"
                    )
                if self.kind == "model-folder":
                    return self.surface(name).renamed("skin"), None
                mask = _solid_body(self.mask(name), self.notes)
                break
        if mask is None and ct is not None:
            mask = ct_body_mask(ct, self.notes)
        if mask is None and self.kind == "model-folder":
            raise InputError(
                f"{self.path}: no body model ({', '.join(n + '.stl' for n in lb.BODY_NAMES)}); "
                "export the body (skin) segment too"
            )
        if mask is None:
            mask = self._hull_body()
        mask, scanned = _extend_short_scan(mask, renal_s_mm, self.notes, ct is None)
        return mask_surface(mask).renamed("skin"), scanned

    def _hull_body(self) -> Mask:
        from skimage.morphology import convex_hull_image

        masks = [self.mask(n) for n in self.names if not self.is_empty(n)]
        grid = masks[0].grid
        masks = [m for m in masks if m.grid.same_as(grid)]
        union = masks[0]
        for m in masks[1:]:
            union = union.union(m, "body")
        k = _slice_axis(grid)
        vox = np.moveaxis(union.voxels, k, 0).copy()
        for i in range(vox.shape[0]):
            if vox[i].any():
                vox[i] = convex_hull_image(vox[i])
        self.notes.append(
            "no body mask (body_trunc, body or skin): the skin is the convex hull, slice by "
            f"slice, of the {len(masks)} segmented structures; it lies inside the real skin "
            "(no fat or muscle outside them): run TotalSegmentator --task body for the body"
        )
        return Mask("body", np.moveaxis(vox, 0, k), union.offset, grid, "hull of all structures")


def _slice_axis(grid: Grid) -> int:
    """The voxel axis closest to the patient's S (axial slices are across it)."""
    D = grid.affine[:3, :3] / grid.spacing_mm
    return int(np.argmax(np.abs(D[2])))


#: A short scan's skin is extended until it covers the paper's region (±15 cm round the
#: renal level) plus the neighbours' ±5 cm and this much more [m] …
SCAN_NEED_M = 0.21
#: … by at most this much at each end [m] (the end cross-section swept along the body
#: axis): beyond it the body is too far from what was scanned to be guessed.
MAX_EXTENSION_M = 0.15


def _slices_s_mm(mask: Mask, k: int) -> np.ndarray:
    """S [mm] of each slice (along voxel axis k) of the mask's box, at the box's centre."""
    n = mask.voxels.shape[k]
    ijk = np.tile(np.asarray(mask.offset, dtype=float) + 0.5 * (np.array(mask.voxels.shape) - 1),
                  (n, 1))  # fmt: skip
    ijk[:, k] = mask.offset[k] + np.arange(n)
    return mask.grid.to_ras_mm(ijk)[:, 2]


def _extend_short_scan(
    mask: Mask, renal_s_mm: float | None, notes: list[str], say_reach: bool = True
) -> tuple[Mask, tuple[float, float] | None]:
    """A body mask extended beyond a scan that is too short (see SCAN_NEED_M), and the
    scanned S range [mm] (None: not extended).

    The rule: along the voxel axis nearest the patient's S (the axial slices'), where
    the scan cut the body (it reaches the grid's first or last slice), that end slice of
    the body is repeated outwards, slice by slice, until the
    body reaches ``renal ± SCAN_NEED_M`` or MAX_EXTENSION_M beyond the scan's end. The
    region's z range then follows the extended body, and the scene's
    ``skin.scanned_z_m`` says where the skin is the scan's own: ports and neighbours
    beyond it are ``"extrapolated": true``. Organs beyond the scan are not known.
    ``say_reach``: say how far the scan reaches (False when the CT's note says it).
    """
    k = _slice_axis(mask.grid)
    s = _slices_s_mm(mask, k)
    half = 0.5 * abs(float(s[1] - s[0])) if len(s) > 1 else 0.5 * float(mask.grid.spacing_mm[k])
    lo_s, hi_s = float(min(s[0], s[-1])) - half, float(max(s[0], s[-1])) + half
    renal = 0.5 * (lo_s + hi_s) if renal_s_mm is None else float(renal_s_mm)
    need, cap = SCAN_NEED_M * 1000.0, MAX_EXTENSION_M * 1000.0
    # Only an end the scan cut (the body reaches the grid's first or last slice) is
    # extended: a body that ends inside the scan (the hull of organs that end) is whole.
    up = len(s) < 2 or s[-1] >= s[0]
    cut_first = mask.offset[k] == 0
    cut_last = mask.offset[k] + mask.voxels.shape[k] == mask.grid.shape[k]
    cut_lo, cut_hi = (cut_first, cut_last) if up else (cut_last, cut_first)
    add_lo = min(cap, max(0.0, lo_s - (renal - need))) if cut_lo else 0.0
    add_hi = min(cap, max(0.0, (renal + need) - hi_s)) if cut_hi else 0.0
    if say_reach:
        notes.append(
            f"the scan covers S {lo_s:+.0f} … {hi_s:+.0f} mm ({(hi_s - lo_s) / 10:.1f} cm), "
            f"{(renal - lo_s) / 10:.1f} cm below and {(hi_s - renal) / 10:.1f} cm above the "
            "renal level"
        )
    if add_lo <= 0.0 and add_hi <= 0.0:
        return mask, None
    ds = abs(float(s[1] - s[0])) if len(s) > 1 else float(mask.grid.spacing_mm[k])
    vox = np.moveaxis(mask.voxels, k, 0)
    n_lo, n_hi = int(np.ceil(add_lo / ds)), int(np.ceil(add_hi / ds))
    first, last = (vox[:1], vox[-1:]) if up else (vox[-1:], vox[:1])
    low, high = np.repeat(first, n_lo, axis=0), np.repeat(last, n_hi, axis=0)
    stacked = np.concatenate([low, vox, high] if up else [high, vox, low], axis=0)
    offset = list(mask.offset)
    offset[k] -= n_lo if up else n_hi
    ext = Mask(mask.name, np.ascontiguousarray(np.moveaxis(stacked, 0, k)), tuple(offset),
               mask.grid, mask.source)  # fmt: skip
    notes.append(
        f"short scan: the skin is extended {n_lo * ds / 10:.1f} cm below and "
        f"{n_hi * ds / 10:.1f} cm above it (its end cross-sections swept along S, at most "
        f"{MAX_EXTENSION_M * 100:g} cm): ports and neighbours there are extrapolated; organs "
        "beyond the scan are not known"
    )
    return ext, (lo_s, hi_s)


def _solid_body(mask: Mask, notes: list[str]) -> Mask:
    """The body mask with its holes filled in every axial slice (lungs, bowel gas: the
    skin is one outer surface) and only its largest connected part."""
    from scipy import ndimage

    k = _slice_axis(mask.grid)
    vox = np.moveaxis(mask.voxels, k, 0).copy()
    for i in range(vox.shape[0]):
        if vox[i].any():
            vox[i] = ndimage.binary_fill_holes(vox[i])
    vox = np.moveaxis(vox, 0, k)
    lab, n = ndimage.label(vox)
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        notes.append(
            f"{Path(mask.source).name}: the body mask has {n} separate parts; kept the "
            f"largest ({sizes[keep - 1]:,} of {int(sizes.sum()):,} voxels)"
        )
        vox = lab == keep
    return Mask(mask.name, vox, mask.offset, mask.grid, mask.source)


# --------------------------------------------------------------------------------------
# The import.


def _choose_organs(
    src: _Source, options: ImportOptions
) -> tuple[list[tuple[str, list[str]]], list[str]]:
    """[(scene name, member structures)], warnings. Groups (vertebrae, ribs) merge their
    members; a name given explicitly that is missing or empty is an error."""
    explicit = options.organs is not None
    wanted = [lb.canonical(n) for n in (options.organs or lb.DEFAULT_ORGANS)]
    wanted = [n for n in dict.fromkeys(wanted) if n]
    if explicit and not wanted:
        raise InputError("--organs names no structure")
    tumor = lb.canonical(options.tumor_label) if options.tumor_label else None
    names = src.names
    chosen: list[tuple[str, list[str]]] = []
    notes: list[str] = []
    for n in wanted:
        if n == tumor:
            notes.append(f"{n} is the tumour (--tumor), so it is not also an organ to avoid")
            continue
        if n in lb.BODY_NAMES:
            raise InputError(f"--organs: {n!r} is the body (the skin), not an organ to avoid")
        if n in names:
            members = [n]
        elif n in lb.GROUPS:
            members = [m for m in lb.group_members(n, names) if m != tumor]
        else:
            members = []
        present = [m for m in members if not src.is_empty(m)]
        if not present:
            what = "is empty" if members else "does not exist"
            if explicit:
                raise InputError(
                    f"--organs: structure {n!r} {what} in {src.path} (it has: {_listing(names)})"
                )
            notes.append(f"default organ {n!r} {what} in {src.path.name}; left out")
            continue
        if len(present) < len(members):
            notes.append(f"{n}: {len(members) - len(present)} empty members left out")
        chosen.append((n, present))
    if not chosen:
        raise InputError(
            f"{src.path}: none of the organs to avoid is there ({', '.join(wanted)}); "
            f"choose some with --organs (it has: {_listing(names)})"
        )
    if len(chosen) > MAX_ORGANS:
        raise InputError(
            f"--organs: {len(chosen)} organs, more than a scene holds ({MAX_ORGANS}); "
            "merge or drop some"
        )
    return chosen, notes


def _listing(names: list[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"--out: {out} is a file, expected a folder for the case")
    if out.is_dir() and any(out.iterdir()):
        raise InputError(f"--out: {out} already holds files; choose a new or empty folder")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"--out: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise InputError(f"--out: folder {parent} is not writable")


def _region(axis_extent: tuple[float, float], notes: list[str]) -> dict[str, float]:
    """The default region, its z range clipped (on its own grid) to the body's extent."""
    region = dict(DEFAULT_REGION)
    lo, hi = axis_extent[0] + AXIS_MARGIN_M, axis_extent[1] - AXIS_MARGIN_M
    step = region["z_step_m"]
    z_min = max(region["z_min_m"], np.ceil(round(lo / step, 9)) * step)
    z_max = min(region["z_max_m"], np.floor(round(hi / step, 9)) * step)
    if z_min > z_max:
        raise InputError(
            f"the body reaches only {-axis_extent[0] * 100:.1f} cm below and "
            f"{axis_extent[1] * 100:.1f} cm above the renal level: no room for ports"
        )
    if z_min > region["z_min_m"] or z_max < region["z_max_m"]:
        notes.append(
            f"region z clipped to [{z_min:+.2f}, {z_max:+.2f}] m: the body mask covers "
            f"{axis_extent[0]:+.3f} .. {axis_extent[1]:+.3f} m round the renal level"
        )
    region["z_min_m"], region["z_max_m"] = round(float(z_min), 9), round(float(z_max), 9)
    return region


def _middle_port(torso: dict, region: dict) -> np.ndarray:
    """The region's middle port (z = 0 clipped to the region, the middle α) on the
    torso cylinder [m, base]: the side the tool comes from."""
    from ..case.scene import Torso

    t = Torso(torso["center_m"], torso["axis"], torso["alpha_zero_direction"],
              torso["radius_m"], torso["length_m"])  # fmt: skip
    z = min(max(0.0, region["z_min_m"]), region["z_max_m"])
    return t.port(z, 0.5 * (region["alpha_min_deg"] + region["alpha_max_deg"]))


def import_segmentation(path: Path, out_dir: Path, options: ImportOptions) -> ImportResult:
    """Import the segmentation at ``path`` into the case folder ``out_dir`` (see the module).

    Raises:
        InputError: bad input; one line naming the file, label or flag. Nothing is
            left in ``out_dir``.
        ImportError: the imaging extra is not installed.
    """
    t0 = time.perf_counter()
    path, out_dir = Path(path), Path(out_dir)
    _check_out(out_dir)
    kind = input_kind(path)
    src = _Source(path, kind, options)
    organs, notes = _choose_organs(src, options)

    tumor_name = lb.canonical(options.tumor_label) if options.tumor_label else None
    if tumor_name is not None:
        if tumor_name not in src.names:
            raise InputError(
                f"--tumor: structure {tumor_name!r} does not exist in {path} "
                f"(it has: {_listing(src.names)})"
            )
        if src.is_empty(tumor_name):
            raise InputError(
                f"--tumor: the mask of {tumor_name!r} in {src.where(tumor_name)} is empty"
            )

    ct = None
    if options.ct is not None:
        ct = read_ct(Path(options.ct))  # refused before the heavy work
        src.notes.extend(ct.notes)
        surfaces = _organ_surfaces(src, organs)
        held = {n: s.vertices * 1000.0 for n, s in surfaces.items()}
        if tumor_name is not None:
            held[tumor_name] = src.surface(tumor_name).vertices * 1000.0
        else:
            held["tumour centre (--tumor-center)"] = np.asarray(options.tumor_center_ras_mm)
        check_covers(ct, held)
    centroids = {
        k: src.centroid_m(k)
        for k in ("kidney_right", "kidney_left", "vertebrae_L1", "vertebrae_L2")
        if k in src.names and not src.is_empty(k)
    }
    # The renal level (for a short scan's extension) before the body: from the kidneys
    # or L1/L2; without them the body's middle (renal_level's own fallback).
    early = [centroids[k] for k in ("kidney_right", "kidney_left") if k in centroids] or [
        centroids[k] for k in ("vertebrae_L1", "vertebrae_L2") if k in centroids
    ]
    body, scanned_s_mm = src.body(
        ct, float(np.mean(early, axis=0) @ RAS_S) * 1000.0 if early else None
    )
    if ct is None:
        surfaces = _organ_surfaces(src, organs)
    renal, renal_rule = renal_level(centroids, body)
    axis = fit_body_axis(body, renal)
    if options.to_base is not None:
        to_base = np.asarray(options.to_base, dtype=float)
        placed = f"frame.to_base from {options.to_base_file or 'the caller'}"
    else:
        to_base = supine_to_base(body, axis)
        placed = (
            "frame.to_base: supine on the table as in the default case (superior along the "
            "default torso axis, the most posterior skin on the default table top, the renal "
            f"level at the default torso centre; renal level = {renal_rule})"
        )
    torso = torso_entry(axis, to_base)
    skin_entry: dict[str, object] = {"mesh": "skin.stl", "units": "m"}
    if scanned_s_mm is not None:
        # Where the skin is the scan's own, as z along the torso axis from its centre
        # (the renal level on the body's axis, which runs along RAS S): RAS S [mm] → m,
        # minus the centre's S.
        s_r = float(axis.point_m @ RAS_S)
        skin_entry["scanned_z_m"] = [round(v / 1000.0 - s_r, 6) for v in scanned_s_mm]
    region = _region(axis.extent_m, notes)
    port_mid = _middle_port(torso, region)

    if tumor_name is not None:
        tumour_s = src.surface(tumor_name)
        tumor, rule = tumor_from_surface(tumour_s, to_base, port_mid, options.tumor_margin_m)
        tumour_ras = tumour_s.centroid_m()
        tumor_words = (
            f"tumour: structure {tumor_name} (centroid; contour = its outline in {rule}, "
            f"+{options.tumor_margin_m * 1e3:g} mm margin)"
        )
    else:
        tumor = tumor_from_sphere(
            np.asarray(options.tumor_center_ras_mm, dtype=float),
            float(options.tumor_radius_mm),  # type: ignore[arg-type]
            None if options.tumor_normal_ras is None else np.asarray(options.tumor_normal_ras),
            to_base, port_mid,
        )  # fmt: skip
        tumour_ras = np.asarray(options.tumor_center_ras_mm, dtype=float) / 1000.0
        tumor_words = (
            f"tumour: centre {list(options.tumor_center_ras_mm)} mm RAS, contour radius "
            f"{options.tumor_radius_mm:g} mm"
        )
    host, host_d = host_organ(tumour_ras, surfaces)
    if host is None and tumor_name is None:
        # A point given by hand that lies on no organ is a mistake (a click beside the
        # organ, a typo in a coordinate): a tumour sits on or in an organ.
        c = ", ".join(f"{v:g}" for v in options.tumor_center_ras_mm)  # type: ignore[union-attr]
        raise InputError(
            f"--tumor-center ({c}) mm RAS lies on no organ: no organ surface is within "
            f"{HOST_REACH_M * 100:g} cm of it (give a point on or in the organ that carries "
            "the tumour)"
        )
    if host is None:
        notes.append("no organ surface within 3 cm of the tumour: no organ hosts it")

    structures = [StructureInfo("skin", "skin", "skin.stl", len(body.faces),
                                body.faces_before or len(body.faces), body.source)]  # fmt: skip
    organ_docs = []
    for name, s in surfaces.items():
        file = f"{name}.stl"
        structures.append(StructureInfo(name, "organ", file, len(s.faces),
                                         s.faces_before or len(s.faces), s.source))  # fmt: skip
        entry: dict[str, object] = {"name": name, "mesh": file, "units": "m",
                                    "field_extent_m": FIELD_EXTENT_M}  # fmt: skip
        if name == host:
            entry["hosts_tumor"] = True
        elif name in lb.DISPLACEABLE_ORGANS:
            entry["displaceable"] = True
        organ_docs.append(entry)

    name = options.name or f"import of {path.name}"
    doc = {
        "schema": "portopt.scene/2",
        "name": name[:200],
        "description": (
            f"Imported by portopt import segmentation from {path.name} ({kind}). Meshes in "
            f"patient RAS metres; {placed}. {tumor_words}. Organs: "
            f"{', '.join(surfaces)}. Region: the paper's (z clipped to the body). "
            "See docs/imaging.md."
        ),
        "torso": torso,
        "frame": {"to_base": [[float(x) for x in row] for row in to_base]},
        "skin": skin_entry,
        "organs": organ_docs,
        "tumor": tumor,
        "region": region,
    }
    if ct is not None:
        # The operating table's top at the skin's most posterior point (docs/imaging.md).
        doc["table"] = {"top_m": _skin_back_m(body, to_base, torso)}
        doc["description"] = str(doc["description"]).replace(
            " See docs/imaging.md.",
            f" CT: {Path(options.ct).name} (the skin from {Path(body.source).name}; the "
            "table top at the skin's most posterior point). See docs/imaging.md.",
        )
    notes = src.notes + notes
    scene_path, scene = _write_case(out_dir, doc, body, surfaces, notes)
    if ct is None:
        _table_gap(scene, body, to_base, notes)
    return ImportResult(
        scene_path=scene_path,
        kind=kind,
        structures=tuple(structures),
        to_base=to_base,
        warnings=tuple(notes),
        tumor_host=host,
        wall_s=time.perf_counter() - t0,
    )


def _write_case(
    out_dir: Path, doc: dict, body: Surface, organs: dict[str, Surface], notes: list[str]
) -> tuple[Path, Scene]:
    """Write the files in a temporary sibling folder, load the scene back (its checks),
    then rename the folder to ``out_dir``."""
    from ..case.io import load_scene

    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=".portopt-import-", dir=parent))
    try:
        write_stl(body, tmp / "skin.stl")
        for name, s in organs.items():
            write_stl(s, tmp / f"{name}.stl")
        (tmp / "scene.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        try:
            scene = load_scene(tmp / "scene.json")
        except SceneError as err:
            raise InputError(f"the imported scene is not valid: {err}") from None
        notes.extend(scene.warnings())
        # Pin the meshes: the scene names the exact files it was made from.
        final = scene.to_dict(mesh_paths="as_written")
        (tmp / "scene.json").write_text(json.dumps(final, indent=1) + "\n", encoding="utf-8")
        if out_dir.is_dir():
            out_dir.rmdir()  # empty (checked): replaced by the finished folder
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / "scene.json", scene


def _organ_surfaces(src: _Source, organs: list[tuple[str, list[str]]]) -> dict[str, Surface]:
    """Each organ's surface (a group's members joined)."""
    return {
        name: src.surface(members[0]).renamed(name) if members == [name]
        else src.group(name, members)
        for name, members in organs
    }  # fmt: skip


def _skin_back_m(body: Surface, to_base: np.ndarray, torso: dict) -> float:
    """The skin's most posterior point's height [m] along the body's anterior direction
    (``human.anterior_direction`` of the scene's torso): the scene's ``table.top_m``."""
    from ..case.body import anterior_direction
    from ..case.scene import Torso

    t = Torso(torso["center_m"], torso["axis"], torso["alpha_zero_direction"],
              torso["radius_m"], torso["length_m"])  # fmt: skip
    base = body.vertices @ to_base[:3, :3].T + to_base[:3, 3]
    return round(float((base @ anterior_direction(t)).min()), 9)


def _table_gap(scene: Scene, body: Surface, to_base: np.ndarray, notes: list[str]) -> None:
    """Warn when the clearance check's table (posed from the torso cylinder,
    ``human.table_top_m``; an import without ``--ct``) is more than 1 cm from the
    imported body's back."""
    from ..case.body import table_top_m

    up = np.array([0.0, 0.0, 1.0])
    low = float(((body.vertices @ to_base[:3, :3].T + to_base[:3, 3]) @ up).min())
    gap = float(table_top_m(scene)) - low
    if abs(gap) > 0.01:
        where = "above" if gap > 0 else "below"
        notes.append(
            f"the clearance check's table top (posed from the torso cylinder) is "
            f"{abs(gap) * 100:.1f} cm {where} the imported body's back (give --ct CT.nii.gz "
            "to pose it at the body's back)"
        )
