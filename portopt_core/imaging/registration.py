"""Where the imaged patient lies in the robot base frame, and the torso fitted to the body.

The patient (image) frame is **RAS+ in metres** (NIfTI/Slicer mm / 1000). ``to_base``
(4×4, rigid): p_base = R · p_RAS + t, read from ``--to-base FILE.json``
(:func:`read_to_base`) or made by :func:`supine_to_base` (the default case's lying: +S
along the torso axis towards +axis, +A up, the renal level onto the torso centre, the
back on the table top z = −0.019 m). :func:`torso_entry`: the torso cylinder along S,
fitted over renal level ± 15 cm, ``alpha_zero_direction`` the patient's left (S × A: α =
90° anterior, 180° the patient's right). The rules and why S, not the principal axis:
docs/method.md, ``imaging/registration.py``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from ..case.meshes import check_rigid
from ..errors import InputError, SceneError
from .surfaces import Surface

__all__ = [
    "AXIS_MARGIN_M",
    "BodyAxis",
    "RAS_A",
    "RAS_R",
    "RAS_S",
    "fit_body_axis",
    "read_to_base",
    "renal_level",
    "supine_to_base",
    "torso_entry",
]

#: Patient axes in the RAS frame.
RAS_R = np.array([1.0, 0.0, 0.0])
RAS_A = np.array([0.0, 1.0, 0.0])
RAS_S = np.array([0.0, 0.0, 1.0])
#: Half length [m] of the slab round the renal level the torso cylinder is fitted to
#: (the default region's z range).
FIT_HALF_M = 0.15
#: Ports stay this far [m] from the body mask's ends along the axis.
AXIS_MARGIN_M = 0.02
#: Faces whose normal is within 60° of the axis are end caps, left out of the fit.
_CAP_COS = 0.5


@dataclass(frozen=True)
class BodyAxis:
    """The body's long axis in the patient frame (RAS [m]).

    Attributes:
        point_m: the axis point at the renal level [m].
        direction: unit, the patient's superior (RAS +S).
        radius_m: radius of the fitted circle [m].
        rms_m: RMS of (distance to the axis − radius) over the fitted skin [m].
        extent_m: (lo, hi) of the body along the axis, relative to ``point_m`` [m].
    """

    point_m: np.ndarray
    direction: np.ndarray
    radius_m: float
    rms_m: float
    extent_m: tuple[float, float]


def read_to_base(path: Path) -> np.ndarray:
    """``--to-base FILE.json``: ``{"to_base": 4×4}`` (RAS metres → base), checked rigid."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"--to-base: file not found: {path}") from None
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise InputError(f"--to-base {path} is not a readable JSON file: {err}") from None
    if not isinstance(doc, dict) or "to_base" not in doc:
        raise InputError(f'--to-base {path} must hold {{"to_base": [[4 numbers] x 4]}}')
    try:
        return check_rigid(doc["to_base"], f"--to-base {path}: to_base")
    except SceneError as err:
        raise InputError(str(err)) from None


def renal_level(centroids_m: dict[str, np.ndarray], body: Surface) -> tuple[np.ndarray, str]:
    """The point [m, RAS] whose level along S goes to the torso centre, and the rule used."""
    kidneys = [centroids_m[k] for k in ("kidney_right", "kidney_left") if k in centroids_m]
    if len(kidneys) == 2:
        return np.mean(kidneys, axis=0), "mean of the kidneys' centroids"
    if kidneys:
        which = "kidney_right" if "kidney_right" in centroids_m else "kidney_left"
        return kidneys[0], f"centroid of {which} (the other kidney is missing)"
    spine = [centroids_m[k] for k in ("vertebrae_L1", "vertebrae_L2") if k in centroids_m]
    if spine:
        return np.mean(spine, axis=0), "vertebrae L1/L2 (no kidney found)"
    v = body.vertices
    mid = 0.5 * (v.min(axis=0) + v.max(axis=0))
    return mid, "the middle of the body mask (no kidney nor L1/L2 found)"


def fit_body_axis(body: Surface, renal_m: np.ndarray) -> BodyAxis:
    """The body's axis along S through the centre of the circle fitted to its skin."""
    from ..case.body import fit_torso_cylinder

    v, f = body.vertices, body.faces
    s = v @ RAS_S
    s_r = float(renal_m @ RAS_S)
    lo, hi = float(s.min()), float(s.max())
    centre_s = (v[f] @ RAS_S).mean(axis=1)
    slab = (centre_s >= max(lo, s_r - FIT_HALF_M)) & (centre_s <= min(hi, s_r + FIT_HALF_M))
    if np.count_nonzero(slab) < 20:
        slab = np.ones(len(f), dtype=bool)
    part = trimesh.Trimesh(v, f[slab], process=False)
    part.remove_unreferenced_vertices()
    fit = fit_torso_cylinder([part], axis=RAS_S)
    c = np.asarray(fit.center_m, dtype=float)
    point = c + (s_r - c @ RAS_S) * RAS_S
    return BodyAxis(point, RAS_S.copy(), float(fit.radius_m), float(fit.rms_m),
                    (lo - s_r, hi - s_r))  # fmt: skip


def _default_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The default case's torso: (centre, axis, up, right) in the base frame and the
    table top's height along ``up`` [m]."""
    from ..case.body import table_top_m
    from ..case.io import default_scene

    scene = default_scene()
    axis = scene.torso.axis
    up = np.array([0.0, 0.0, 1.0])
    up = up - (up @ axis) * axis
    up /= np.linalg.norm(up)
    right = np.cross(up, axis)
    return scene.torso.center_m, axis, up, right, float(table_top_m(scene))


def supine_to_base(body: Surface, axis: BodyAxis) -> np.ndarray:
    """The default placement (see the module): 4×4 RAS [m] → base [m]."""
    centre, a, up, right, top = _default_frame()
    R = np.column_stack([right, up, a])  # RAS R, A, S → base
    c = R @ axis.point_m
    low = float((body.vertices @ R.T @ up).min())  # the most posterior skin, along up
    t = right * (right @ (centre - c)) + a * (a @ (centre - c)) + up * (top - low)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def torso_entry(axis: BodyAxis, to_base: np.ndarray) -> dict[str, object]:
    """The scene's ``torso`` (base frame): centre at the renal level on the fitted axis,
    axis the patient's S, α = 0 towards the patient's left, the fitted radius, and a
    length covering the body on both sides of the centre."""
    R, t = to_base[:3, :3], to_base[:3, 3]
    a = R @ axis.direction
    a /= np.linalg.norm(a)
    anterior = R @ RAS_A
    e0 = np.cross(a, anterior)  # the patient's left; e0 × a = anterior (α = 90°)
    e0 -= (e0 @ a) * a
    e0 /= np.linalg.norm(e0)
    lo, hi = axis.extent_m
    length = 2.0 * max(-lo, hi)
    return {
        "center_m": _rounded(R @ axis.point_m + t),
        "axis": _rounded(a, 12),
        "alpha_zero_direction": _rounded(e0, 12),
        "radius_m": round(axis.radius_m, 6),
        "length_m": round(min(length, 3.0), 6),
    }


def _rounded(v: np.ndarray, digits: int = 9) -> list[float]:
    return [round(float(x), digits) + 0.0 for x in v]
