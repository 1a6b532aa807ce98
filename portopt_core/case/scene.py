"""The scene: the patient's torso cylinder, the organs to avoid, the tumour, the permitted region.

A scene is a plain, versioned JSON document (``"schema": "portopt.scene/1"``, see
``docs/scene.md``). :func:`scene_from_dict` checks it strictly — first its structure with
a JSON Schema (Draft 2020-12, no unknown keys anywhere), then the meaning of the values —
and refuses any bad value with one :class:`~portopt_core.errors.SceneError` whose message
names the field, shows the value seen and says what would be right. Nothing is clamped.

All positions are in metres in the world frame, which is the KUKA base frame (z up);
angles are in degrees in files and at the API edges, radians inside.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import InitVar, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from .anatomy import MeshOrgan, Skin, resolve
from .checks import check_anatomy
from .meshes import MeshData, check_rigid
from .schema import SCHEMA_JSON, SCHEMA_JSON_V2, _check_document
from .values import (
    _COUNT_TOL,
    _GRID_DECIMALS,
    ALPHA_LIMIT_DEG,
    CLEARANCE_DEFAULT_M,
    CLEARANCE_MAX_M,
    INFLUENCE_DEFAULT_MARGIN_M,
    INFLUENCE_MAX_M,
    MAX_CONTOUR_POINTS,
    MAX_JSON_DEPTH,
    MAX_NAME_CHARS,
    MAX_ORGANS,
    MAX_ORGANS_V2,
    MAX_PHASE_STEPS,
    MAX_PORTS,
    MAX_POSITION_M,
    MAX_SCENE_BYTES,
    MIN_CONTOUR_POINTS,
    ORGAN_TOLERANCE_DEFAULT_M,
    ORGAN_TOLERANCE_MAX_M,
    ORTHOGONALITY_TOL,
    SCHEMA,
    SCHEMA_V2,
    _direction,
    _fmt_vec,
    _number,
    _printable,
    _set,
    _show,
    _text,
    _unit_hint,
    as_positive,
    as_vector,
    check_alpha_deg,  # noqa: F401  (re-exported: app and CLI import it from here)
    json_error_text,  # noqa: F401
)

__all__ = [
    "BaseGrid",
    "MAX_BASES",
    "CLEARANCE_DEFAULT_M",
    "CLEARANCE_MAX_M",
    "INFLUENCE_DEFAULT_MARGIN_M",
    "INFLUENCE_MAX_M",
    "SCHEMA_JSON_V2",
    "SCHEMA_V2",
    "MeshOrgan",
    "Skin",
    "identity_doc",
    "MAX_JSON_DEPTH",
    "MAX_NAME_CHARS",
    "MAX_ORGANS",
    "MAX_PHASE_STEPS",
    "MAX_PORTS",
    "MAX_POSITION_M",
    "MAX_SCENE_BYTES",
    "ORTHOGONALITY_TOL",
    "SCHEMA",
    "SCHEMA_JSON",
    "Organ",
    "Region",
    "RobotPlacement",
    "Safety",
    "Scene",
    "Table",
    "TaskTiming",
    "Torso",
    "Tumor",
    "scene_from_dict",
]


def _grid_count(lo: float, hi: float, step: float) -> int:
    """Number of values lo, lo+step, ... <= hi (tolerant to round-off)."""
    return int(math.floor((hi - lo) / step + _COUNT_TOL)) + 1


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    n = _grid_count(lo, hi, step)
    values = np.round(lo + step * np.arange(n), _GRID_DECIMALS)
    values.setflags(write=False)
    return values


#: Fields that say where a scene came from, not what it is (left out of equality).
_NOT_COMPARED = frozenset({"base_dir"})


class _ValueEq:
    """Equality and hashing by field values (numpy arrays compared element-wise)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
            if f.name in _NOT_COMPARED:
                continue
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def __hash__(self) -> int:
        items = []
        for f in fields(self):  # type: ignore[arg-type]
            if f.name in _NOT_COMPARED:
                continue
            v = getattr(self, f.name)
            items.append(tuple(v.tolist()) if isinstance(v, np.ndarray) else v)
        return hash((type(self).__name__, *items))


# --------------------------------------------------------------------------------------
# The scene's parts.


@dataclass(frozen=True, eq=False)
class Torso(_ValueEq):
    """The torso as a finite cylinder.

    Attributes:
        center_m: centre of the cylinder [m], world frame; z = 0 of the ports.
        axis: unit direction of the cylinder's axis; z grows along it.
        alpha_zero_direction: unit radial direction of α = 0, perpendicular to ``axis``.
        radius_m: radius [m].
        length_m: length [m]; the cylinder spans z ∈ [−length/2, length/2].
    """

    center_m: np.ndarray
    axis: np.ndarray
    alpha_zero_direction: np.ndarray
    radius_m: float
    length_m: float

    def __post_init__(self) -> None:
        _set(self, "center_m", as_vector(self.center_m, "torso.center_m"))
        axis = _direction(self.axis, "torso.axis")
        e0 = _direction(self.alpha_zero_direction, "torso.alpha_zero_direction")
        dot = float(axis @ e0)
        if abs(dot) >= ORTHOGONALITY_TOL:
            raise SceneError(
                f"torso.alpha_zero_direction must be perpendicular to torso.axis "
                f"(|dot| < {ORTHOGONALITY_TOL:g} after normalising), got dot = {dot:.6g}"
            )
        _set(self, "axis", axis)
        _set(self, "alpha_zero_direction", e0)
        _set(self, "radius_m", as_positive(self.radius_m, "torso.radius_m"))
        _set(self, "length_m", as_positive(self.length_m, "torso.length_m"))

    @property
    def half_length_m(self) -> float:
        """Half the cylinder's length [m]."""
        return 0.5 * self.length_m

    def frame(self) -> np.ndarray:
        """3×3 rotation whose columns are [e0, axis, e1]: e0 = α-zero direction, e1 = e0 × axis."""
        e0 = self.alpha_zero_direction
        e1 = np.cross(e0, self.axis)
        e1 /= np.linalg.norm(e1)
        return np.column_stack([e0, self.axis, e1])

    def normal(self, alpha_deg: float) -> np.ndarray:
        """Outward unit normal at angle α [deg]: n(α) = cos α·e0 + sin α·e1."""
        R = self.frame()
        a = math.radians(alpha_deg)
        return math.cos(a) * R[:, 0] + math.sin(a) * R[:, 2]

    def port(self, z_m: float, alpha_deg: float) -> np.ndarray:
        """Point of the cylinder's surface [m] at axial offset z [m] and angle α [deg]."""
        return self.center_m + z_m * self.axis + self.radius_m * self.normal(alpha_deg)

    def axial_radial(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axial coordinate z [m] and distance to the axis [m] of points (…, 3) [m]."""
        d = np.asarray(points, dtype=float) - self.center_m
        z = d @ self.axis
        radial = np.linalg.norm(d - z[..., None] * self.axis, axis=-1)
        return z, radial

    def contains_many(self, points: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Boolean mask of points (n, 3) [m] inside the finite cylinder shrunk by ``margin_m``."""
        z, radial = self.axial_radial(np.atleast_2d(points))
        return (radial <= self.radius_m - margin_m) & (np.abs(z) <= self.half_length_m - margin_m)

    def contains(self, p: np.ndarray, margin_m: float = 0.0) -> bool:
        """True if point p (3,) [m] lies inside the finite cylinder, at least ``margin_m`` [m]
        from its surface (a negative margin grows the cylinder)."""
        return bool(self.contains_many(np.asarray(p, dtype=float).reshape(1, 3), margin_m)[0])


@dataclass(frozen=True, eq=False)
class Organ(_ValueEq):
    """An organ to avoid, bounded by a sphere.

    Attributes:
        name: unique, non-empty id (e.g. ``kidney_right``).
        center_m: centre of the bounding sphere [m], world frame.
        radius_m: radius δ of the bounding sphere [m] (the repulsive field's scale).
        where: (init only) how error messages name this organ, e.g. ``organs[1]``.
        hosts_tumor: the tumour sits on this organ: its field fades near the tumour (see
            :mod:`portopt_core.sim.organ_fields`); a /2 field, false in every /1 scene.
        displaceable: the surgeon may push this organ aside (bowel): the tool crossing it
            is a warning on the port, not infeasibility (:mod:`portopt_core.sim.organ_check`); /2.
    """

    name: str
    center_m: np.ndarray
    radius_m: float
    where: InitVar[str] = "organ"
    hosts_tumor: bool = False
    displaceable: bool = False

    def __post_init__(self, where: str) -> None:
        _text(self.name, f"{where}.name")
        _set(self, "center_m", as_vector(self.center_m, f"{where}.center_m"))
        _set(self, "radius_m", as_positive(self.radius_m, f"{where}.radius_m"))
        for flag in ("hosts_tumor", "displaceable"):
            if not isinstance(getattr(self, flag), bool):
                raise SceneError(
                    f"{where}.{flag} must be true or false, got {_show(getattr(self, flag))}"
                )

    @property
    def field_extent_m(self) -> float:
        """Extent δ of the repulsive field [m]: the sphere's radius (the paper's field)."""
        return self.radius_m

    def to_dict(self) -> dict[str, Any]:
        """The organ's entry of the scene document."""
        doc: dict[str, Any] = {
            "name": self.name,
            "center_m": self.center_m.tolist(),
            "radius_m": self.radius_m,
        }
        if self.hosts_tumor:
            doc["hosts_tumor"] = True
        if self.displaceable:
            doc["displaceable"] = True
        return doc


@dataclass(frozen=True, eq=False)
class Tumor(_ValueEq):
    """The tumour: a target point and the contour to cut round it.

    The contour is a circle (``contour_radius_m``, the paper's) in the plane of
    ``plane_normal``, or a closed polyline (``contour_m``, /2) in its least-squares plane,
    whose fitted normal is flipped to agree with ``plane_normal`` and stored so
    (docs/method.md, ``case/scene.py``).

    Attributes:
        center_m: target point [m], world frame; where the insertion ends.
        contour_radius_m: radius of a circular contour [m]; None for a polyline.
        plane_normal: unit normal of the contour's plane; the tool points along −normal.
        contour_m: (n, 3) points [m] of a closed polyline (last joins first); None: a circle.
    """

    center_m: np.ndarray
    contour_radius_m: float | None
    plane_normal: np.ndarray
    contour_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        _set(self, "center_m", as_vector(self.center_m, "tumor.center_m"))
        hint = _direction(self.plane_normal, "tumor.plane_normal")
        if self.contour_m is None:
            if self.contour_radius_m is None:
                raise SceneError("tumor needs contour_radius_m or contour_m (a closed polyline)")
            _set(
                self,
                "contour_radius_m",
                as_positive(self.contour_radius_m, "tumor.contour_radius_m"),
            )
            _set(self, "plane_normal", hint)
            return
        if self.contour_radius_m is not None:
            raise SceneError(
                "tumor gives both contour_radius_m and contour_m: give one (a circle's "
                "radius or the polyline)"
            )
        pts = _polyline(self.contour_m, "tumor.contour_m")
        _set(self, "contour_m", pts)
        _set(self, "plane_normal", _fitted_normal(pts, hint))

    def plane_basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Two unit in-plane vectors (u, v) with u × v = normal.

        u is the world +x axis projected onto the plane; when the normal is within ~26° of
        ±x (|n_x| > 0.9) the world +y axis is projected instead. v = normal × u.
        """
        n = self.plane_normal
        ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) <= 0.9 else np.array([0.0, 1.0, 0.0])
        u = ref - (ref @ n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        v /= np.linalg.norm(v)
        return u, v

    @property
    def size_m(self) -> float:
        """Largest distance [m] from the centre to the contour (the circle's radius)."""
        if self.contour_m is None:
            return float(self.contour_radius_m)  # type: ignore[arg-type]
        return float(np.max(np.linalg.norm(self.contour_m - self.center_m, axis=1)))

    def contour_at(self, theta_rad: float | np.ndarray) -> np.ndarray:
        """Contour point(s) [m] at angle θ [rad] from u towards v: c + r(cos θ·u + sin θ·v).

        For a polyline θ/2π is the fraction of its length from its first point (in the
        order given), so θ = 0 and 2π both give the first point.
        """
        th = np.asarray(theta_rad, dtype=float)
        if self.contour_m is not None:
            frac = np.mod(th / (2 * np.pi), 1.0)  # θ = 2π is the first point again
            pts, _ = along_polyline(self.contour_m, frac.reshape(-1))
            return pts.reshape(*th.shape, 3)
        u, v = self.plane_basis()
        th = th[..., None]
        return self.center_m + self.contour_radius_m * (np.cos(th) * u + np.sin(th) * v)

    def contour(self, n: int, closed: bool = True) -> np.ndarray:
        """(n, 3) points [m] of the contour, starting at c + r·u and turning towards v
        (a polyline: from its first point, equally spaced along its length).

        With ``closed`` (the default) θ runs over [0, 2π] inclusive, so the last point
        equals the first (a full cut); otherwise n distinct points θ_k = 2πk/n.
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise SceneError(f"tumor contour needs an integer n >= 2 points, got {_show(n)}")
        theta = np.linspace(0.0, 2 * np.pi, n) if closed else 2 * np.pi * np.arange(n) / n
        pts = self.contour_at(theta)
        if closed:
            pts[-1] = pts[0]
        return pts

    def to_dict(self) -> dict[str, Any]:
        """The tumour's entry of the scene document."""
        doc: dict[str, Any] = {"center_m": self.center_m.tolist()}
        if self.contour_m is None:
            doc["contour_radius_m"] = self.contour_radius_m
        else:
            doc["contour_m"] = self.contour_m.tolist()
        doc["plane_normal"] = self.plane_normal.tolist()
        return doc


def _polyline(value: Any, name: str) -> np.ndarray:
    """A closed polyline: (n, 3) finite points [m], n in 8..512, no zero-length side.

    A last point equal to the first is dropped (the polyline is closed either way).
    """
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (Sequence, np.ndarray)):
        raise SceneError(f"{name} must be a list of points, got {_show(value)}")
    pts = np.array([as_vector(p, f"{name}[{i}]") for i, p in enumerate(value)]).reshape(-1, 3)
    if len(pts) > 1 and np.array_equal(pts[0], pts[-1]):
        pts = pts[:-1]
    if not MIN_CONTOUR_POINTS <= len(pts) <= MAX_CONTOUR_POINTS:
        raise SceneError(
            f"{name} must hold {MIN_CONTOUR_POINTS} to {MAX_CONTOUR_POINTS} distinct points "
            f"(a closed polyline), got {len(pts)}"
        )
    sides = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    if np.min(sides) <= 1e-6:
        i = int(np.argmin(sides))
        raise SceneError(
            f"{name}[{i}] and the next point coincide (sides must be longer than 1 µm)"
        )
    size = float(np.max(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    _, sv, _ = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
    if sv[1] <= 1e-3 * sv[0] * np.sqrt(len(pts)) or size <= 1e-4:
        raise SceneError(f"{name} must enclose an area: its points lie on a line or a point")
    pts.setflags(write=False)
    return pts


def _fitted_normal(pts: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Unit normal of the least-squares plane of ``pts`` (n, 3), on the side of ``side``."""
    _, _, vt = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)
    n = vt[2] / np.linalg.norm(vt[2])
    if n @ side < 0:
        n = -n
    n.setflags(write=False)
    return n


def along_polyline(
    pts: np.ndarray, frac: np.ndarray, dfrac: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Points [m] along the closed polyline ``pts`` (n, 3) at fractions ``frac`` (k,) of its
    length from its first point (clipped to [0, 1]), and, given the fractions' rates
    ``dfrac`` (k,) [1/s], the velocities [m/s] (along the side each point is on).

    The one arc-length parametrisation of a contour polyline: the tumour's contour points
    and the cut's reference (:mod:`portopt_core.sim.task_plan`) both use it."""
    ring = np.vstack([pts, pts[:1]])
    sides = np.diff(ring, axis=0)
    lengths = np.linalg.norm(sides, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    arc = np.clip(frac, 0.0, 1.0) * cum[-1]
    k = np.clip(np.searchsorted(cum, arc, side="right") - 1, 0, len(sides) - 1)
    t = (arc - cum[k]) / lengths[k]
    p = ring[k] + t[:, None] * sides[k]
    if dfrac is None:
        return p, None
    v = (sides[k] / lengths[k][:, None]) * (cum[-1] * dfrac)[:, None]
    return p, v


@dataclass(frozen=True, eq=False)
class Region(_ValueEq):
    """The permitted region of insertion points and its grid.

    z [m] is the displacement along the torso axis from its centre, α [deg] the angle
    round it. Grids are inclusive: lo, lo+step, … up to hi (hi included when it lies on
    the grid within 1e-9 steps), values rounded to 1e-9.
    """

    z_min_m: float
    z_max_m: float
    z_step_m: float
    alpha_min_deg: float
    alpha_max_deg: float
    alpha_step_deg: float

    def __post_init__(self) -> None:
        raw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name, value in raw.items():
            _set(self, name, _number(value, f"region.{name}"))
        for step in ("z_step_m", "alpha_step_deg"):
            if not getattr(self, step) > 0:
                raise SceneError(f"region.{step} must be > 0, got {_show(raw[step])}")
        # The same angle rule as the schema's and the CLI's --alpha (ALPHA_LIMIT_DEG), here
        # too because the CLI's region flags and the page build a Region without the schema.
        for name in ("alpha_min_deg", "alpha_max_deg"):
            if abs(getattr(self, name)) > ALPHA_LIMIT_DEG:
                raise SceneError(
                    f"region.{name} must be within -{ALPHA_LIMIT_DEG:g}..{ALPHA_LIMIT_DEG:g} "
                    f"degrees, got {_show(raw[name])}"
                )
        for axis, unit in (("z", "m"), ("alpha", "deg")):
            lo_key, hi_key, step_key = (f"{axis}_{k}_{unit}" for k in ("min", "max", "step"))
            lo, hi, step = getattr(self, lo_key), getattr(self, hi_key), getattr(self, step_key)
            if lo > hi:
                raise SceneError(
                    f"region: {lo_key} ({_show(raw[lo_key])}) must be <= "
                    f"{hi_key} ({_show(raw[hi_key])})"
                )
            span = hi - lo
            if span > 0 and step > span * (1 + _COUNT_TOL):
                raise SceneError(
                    f"region.{step_key} ({_show(raw[step_key])}) must not be larger than the "
                    f"span {hi_key} - {lo_key} ({span:.6g}) unless the span is 0"
                    f"{_unit_hint(step_key)}"
                )
        span_alpha = self.alpha_max_deg - self.alpha_min_deg
        if span_alpha >= 360.0:
            raise SceneError(
                f"region: alpha span alpha_max_deg - alpha_min_deg ({span_alpha:.6g}) "
                f"must be < 360 degrees"
            )
        # Count in floats first: a tiny step (5e-324) makes span/step infinite, and
        # floor(inf) would raise OverflowError instead of this message.
        n_z = (self.z_max_m - self.z_min_m) / self.z_step_m + 1
        n_alpha = (self.alpha_max_deg - self.alpha_min_deg) / self.alpha_step_deg + 1
        if not n_z * n_alpha <= 1e15:
            raise SceneError(
                f"region: {n_z * n_alpha:.4g} ports is too many (limit {MAX_PORTS}): "
                f"{n_z:.4g} z values x {n_alpha:.4g} alpha values"
            )
        n = self.size
        if n > MAX_PORTS:
            raise SceneError(
                f"region: {n} ports is too many (limit {MAX_PORTS}): "
                f"{self.n_z} z values x {self.n_alpha} alpha values"
            )

    @property
    def n_z(self) -> int:
        """Number of z values of the grid."""
        return _grid_count(self.z_min_m, self.z_max_m, self.z_step_m)

    @property
    def n_alpha(self) -> int:
        """Number of α values of the grid."""
        return _grid_count(self.alpha_min_deg, self.alpha_max_deg, self.alpha_step_deg)

    @property
    def size(self) -> int:
        """Number of candidate ports, n_z · n_α."""
        return self.n_z * self.n_alpha

    def z_values(self) -> np.ndarray:
        """Inclusive grid of z [m], ascending."""
        return _grid(self.z_min_m, self.z_max_m, self.z_step_m)

    def alpha_values(self) -> np.ndarray:
        """Inclusive grid of α [deg], ascending."""
        return _grid(self.alpha_min_deg, self.alpha_max_deg, self.alpha_step_deg)

    def ports(self) -> list[tuple[float, float]]:
        """All (z [m], α [deg]) of the grid, row-major: z outer, α inner."""
        alphas = [float(a) for a in self.alpha_values()]
        return [(float(z), a) for z in self.z_values() for a in alphas]

    def to_dict(self) -> dict[str, float]:
        """The ``region`` object of the scene document."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: The most candidate bases a ``robot.base_grid`` may hold.
MAX_BASES = 125
#: The largest base offset on the floor [m] (each of dx, dy) and in yaw [deg].
BASE_OFFSET_MAX_M = 1.0
BASE_YAW_MAX_DEG = 180.0
#: The axes of a base grid: name, unit, bound.
_BASE_AXES = (("dx_m", "m", BASE_OFFSET_MAX_M), ("dy_m", "m", BASE_OFFSET_MAX_M),
              ("dyaw_deg", "deg", BASE_YAW_MAX_DEG))  # fmt: skip


@dataclass(frozen=True, eq=False)
class BaseGrid(_ValueEq):
    """Candidate robot bases: offsets on the floor from the scene's base.

    Each axis is ``(min, max, step)``, inclusive like :class:`Region` (a step of 0 only
    with min = max). dx, dy [m] move the base along the world's x and y (the floor; the
    height stays); dyaw [deg] turns it about the world's vertical through its own origin,
    so a base at offset (dx, dy, dyaw) stands at ``base_xyz_m + (dx, dy, 0)`` with
    ``base_rpy_deg + (0, 0, dyaw)`` (R = Rz(yaw + dyaw)·Ry·Rx = Rz(dyaw)·R).
    """

    dx_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dy_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dyaw_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name, unit, bound in _BASE_AXES:
            where = f"robot.base_grid.{name}"
            raw = getattr(self, name)
            if isinstance(raw, (str, bytes, Mapping)) or not isinstance(
                raw, (Sequence, np.ndarray)
            ):
                raise SceneError(f"{where} must be [min, max, step], got {_show(raw)}")
            items = list(raw)
            if len(items) != 3:
                raise SceneError(f"{where} must be [min, max, step], got {_show(raw)}")
            lo, hi, step = (_number(v, where) for v in items)
            for v in (lo, hi):
                if abs(v) > bound:
                    raise SceneError(
                        f"{where}: offsets must be within -{bound:g}..{bound:g} {unit}, "
                        f"got {_show(raw)}"
                    )
            if lo > hi:
                raise SceneError(f"{where}: min ({lo:g}) must be <= max ({hi:g})")
            if step < 0 or (step == 0 and hi > lo):
                raise SceneError(
                    f"{where}: step must be > 0 (or 0 with min = max), got {_show(items[2])}"
                )
            if step > 0 and hi > lo and step > (hi - lo) * (1 + _COUNT_TOL):
                raise SceneError(
                    f"{where}: step ({step:g}) must not be larger than max - min "
                    f"({hi - lo:.6g}) unless they are equal"
                )
            _set(self, name, (lo, hi, step))
        n = math.prod(len(self.values(name)) for name, _u, _b in _BASE_AXES)
        if n > MAX_BASES:
            raise SceneError(f"robot.base_grid: {n} bases is too many (limit {MAX_BASES})")

    def values(self, axis: str) -> np.ndarray:
        """The offsets of one axis (``dx_m``, ``dy_m`` or ``dyaw_deg``), ascending."""
        lo, hi, step = getattr(self, axis)
        return np.array([lo]) if step == 0 or hi == lo else _grid(lo, hi, step)

    def offsets(self) -> list[tuple[float, float, float]]:
        """Every (dx [m], dy [m], dyaw [deg]): dx outer, dyaw inner."""
        return [
            (float(x), float(y), float(w))
            for x in self.values("dx_m")
            for y in self.values("dy_m")
            for w in self.values("dyaw_deg")
        ]

    def to_dict(self) -> dict[str, list[float]]:
        """The ``robot.base_grid`` object of the scene document."""
        return {name: list(getattr(self, name)) for name, _u, _b in _BASE_AXES}


@dataclass(frozen=True, eq=False)
class RobotPlacement(_ValueEq):
    """Which robot, and where its base stands in the world.

    Attributes:
        name: robot id (``kuka_iiwa14_iges`` is the default and the reference).
        base_xyz_m: base position [m] in the world frame.
        base_rpy_deg: base roll, pitch, yaw [deg], URDF convention (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
        base_grid: candidate bases searched with the ports (offsets from this base), or
            None: this base alone.
    """

    name: str = "kuka_iiwa14_iges"
    base_xyz_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_rpy_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_grid: BaseGrid | None = None

    def __post_init__(self) -> None:
        _text(self.name, "robot.name")
        _set(self, "base_xyz_m", as_vector(self.base_xyz_m, "robot.base_xyz_m"))
        _set(self, "base_rpy_deg", as_vector(self.base_rpy_deg, "robot.base_rpy_deg"))
        g = self.base_grid
        if g is not None and not isinstance(g, BaseGrid):
            if not isinstance(g, Mapping):
                raise SceneError(f"robot.base_grid must be an object, got {_show(g)}")
            unknown = sorted(set(g) - {name for name, _u, _b in _BASE_AXES})
            if unknown:
                raise SceneError(f"robot.base_grid: unknown key {unknown[0]!r}")
            _set(self, "base_grid", BaseGrid(**g))

    def bases(self) -> list[tuple[tuple[float, float, float], RobotPlacement]]:
        """Each candidate base: its offset (dx [m], dy [m], dyaw [deg]) and the placement
        there (no grid of its own); the placement itself alone when there is no grid."""
        if self.base_grid is None:
            return [((0.0, 0.0, 0.0), self)]
        return [(o, self.at_offset(*o)) for o in self.base_grid.offsets()]

    def at_offset(self, dx_m: float, dy_m: float, dyaw_deg: float) -> RobotPlacement:
        """This robot with its base moved on the floor by (dx, dy) [m] and turned by dyaw
        [deg] about the world's vertical (no grid). Offset 0 is this base exactly."""
        xyz = np.array(self.base_xyz_m, dtype=float)
        rpy = np.array(self.base_rpy_deg, dtype=float)
        # Adding 0.0 leaves every value's bits as they are: the zero offset is this base.
        xyz[0] += dx_m
        xyz[1] += dy_m
        rpy[2] += dyaw_deg
        return RobotPlacement(self.name, xyz, rpy)

    def base_rotation(self) -> np.ndarray:
        """3×3 rotation of the base in the world, Rz(yaw)·Ry(pitch)·Rx(roll)."""
        r, p, y = np.radians(self.base_rpy_deg)
        cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
        rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return rz @ ry @ rx

    def base_transform(self) -> np.ndarray:
        """4×4 homogeneous transform world ← robot base (translation in metres)."""
        T = np.eye(4)
        T[:3, :3] = self.base_rotation()
        T[:3, 3] = self.base_xyz_m
        return T


@dataclass(frozen=True, eq=False)
class Safety(_ValueEq):
    """How close the robot may come to the operating table and the patient's body.

    Attributes:
        clearance_m: the whole-robot clearance margin [m], 0 to ``CLEARANCE_MAX_M``
            (0.2): the arm links and the IGES motor pack must stay at least this far from
            the table and the body in every phase, else the port is infeasible. 0 allows
            touching. The tool shaft is judged by contact (margin 0): it must pass
            through the port, so it is meant to come close to the skin.
        organ_tolerance_m: how deep [m] the tool may go into an organ that is not
            displaceable before the port is infeasible, 0 to ``ORGAN_TOLERANCE_MAX_M``
            (default 2 mm; :mod:`portopt_core.sim.organ_check`).
        influence_m: the avoidance rows' influence distance d_i [m]: > ``clearance_m``
            and ≤ ``INFLUENCE_MAX_M`` (0.3); None (not written): ``clearance_m`` +
            ``INFLUENCE_DEFAULT_MARGIN_M`` (:attr:`influence_distance_m`).
    """

    clearance_m: float = CLEARANCE_DEFAULT_M
    organ_tolerance_m: float = ORGAN_TOLERANCE_DEFAULT_M
    influence_m: float | None = None

    def __post_init__(self) -> None:
        raw = self.clearance_m
        x = _number(raw, "safety.clearance_m")
        # The same messages as the schema's (minimum 0, maximum CLEARANCE_MAX_M).
        if not x >= 0.0:
            raise SceneError(f"safety.clearance_m must be >= 0, got {_show(raw)} (units: metres)")
        if not x <= CLEARANCE_MAX_M:
            raise SceneError(
                f"safety.clearance_m must be <= {CLEARANCE_MAX_M:g}, got {_show(raw)} "
                "(units: metres)"
            )
        _set(self, "clearance_m", x)
        raw = self.organ_tolerance_m
        x = _number(raw, "safety.organ_tolerance_m")
        if not x >= 0.0:
            raise SceneError(
                f"safety.organ_tolerance_m must be >= 0, got {_show(raw)} (units: metres)"
            )
        if not x <= ORGAN_TOLERANCE_MAX_M:
            raise SceneError(
                f"safety.organ_tolerance_m must be <= {ORGAN_TOLERANCE_MAX_M:g}, got "
                f"{_show(raw)} (units: metres)"
            )
        _set(self, "organ_tolerance_m", x)
        if self.influence_m is not None:
            raw = self.influence_m
            x = _number(raw, "safety.influence_m")
            if not x <= INFLUENCE_MAX_M:
                raise SceneError(
                    f"safety.influence_m must be <= {INFLUENCE_MAX_M:g}, got {_show(raw)} "
                    "(units: metres)"
                )
            if not x > self.clearance_m:
                raise SceneError(
                    f"safety.influence_m must be > safety.clearance_m ({self.clearance_m:g}), "
                    f"got {_show(raw)} (units: metres)"
                )
            _set(self, "influence_m", x)

    @property
    def influence_distance_m(self) -> float:
        """d_i [m]: ``influence_m``, or ``clearance_m`` + ``INFLUENCE_DEFAULT_MARGIN_M``."""
        if self.influence_m is not None:
            return self.influence_m
        return self.clearance_m + INFLUENCE_DEFAULT_MARGIN_M

    def to_dict(self) -> dict[str, float]:
        """The ``safety`` object of the scene document (the organ tolerance and the
        influence distance only when not the default: a scene written before they existed
        keeps its document)."""
        doc = {"clearance_m": self.clearance_m}
        if self.organ_tolerance_m != ORGAN_TOLERANCE_DEFAULT_M:
            doc["organ_tolerance_m"] = self.organ_tolerance_m
        if self.influence_m is not None:
            doc["influence_m"] = self.influence_m
        return doc


@dataclass(frozen=True, eq=False)
class Table(_ValueEq):
    """Where the operating table's top is (optional, /2; written by ``portopt import
    segmentation --ct``): the clearance check's table is posed there instead of from the
    human model fitted to the torso (``human.table_top_m``).

    Attributes:
        top_m: the table top's height [m] along the body's anterior direction from the
            world origin (the measure ``human.table_top_m`` returns), finite, within
            ±``MAX_POSITION_M``.
    """

    top_m: float

    def __post_init__(self) -> None:
        x = _number(self.top_m, "table.top_m")
        if not abs(x) <= MAX_POSITION_M:
            raise SceneError(
                f"table.top_m must be within ±{MAX_POSITION_M:g}, got {_show(self.top_m)} "
                "(units: metres)"
            )
        _set(self, "top_m", x)

    def to_dict(self) -> dict[str, float]:
        """The ``table`` object of the scene document."""
        return {"top_m": self.top_m}


@dataclass(frozen=True, eq=False)
class TaskTiming(_ValueEq):
    """Timing of the surgical task; every duration is a whole number of control periods.

    Attributes:
        dt_s: control period [s].
        insert_s: insertion phase [s]; orient_s: orientation phase [s]; cut_s: cutting [s].
    """

    dt_s: float = 0.01
    insert_s: float = 2.0
    orient_s: float = 1.5
    cut_s: float = 3.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _set(self, f.name, as_positive(getattr(self, f.name), f"task.{f.name}"))
        for name in ("insert_s", "orient_s", "cut_s"):
            ratio = getattr(self, name) / self.dt_s
            # The step limit first: a tiny dt makes the ratio inf and round(inf) raises.
            if not ratio < MAX_PHASE_STEPS + 0.5:
                raise SceneError(
                    f"task: {name} / dt_s = {ratio:.6g} steps is too many "
                    f"(limit {MAX_PHASE_STEPS} per phase)"
                )
            if abs(ratio - round(ratio)) > _COUNT_TOL:
                raise SceneError(
                    f"task.{name} ({_show(getattr(self, name))}) must be a whole number of "
                    f"dt_s ({_show(self.dt_s)}) steps, got {ratio:.9g} steps"
                )

    def steps(self, phase: str) -> int:
        """Number of control steps of ``phase`` (``insert``, ``orient`` or ``cut``)."""
        if phase not in ("insert", "orient", "cut"):
            raise ValueError(f"unknown phase {phase!r}; expected insert, orient or cut")
        return int(round(getattr(self, f"{phase}_s") / self.dt_s))

    @property
    def insert_steps(self) -> int:
        """Control steps of the insertion."""
        return self.steps("insert")

    @property
    def orient_steps(self) -> int:
        """Control steps of the orientation."""
        return self.steps("orient")

    @property
    def cut_steps(self) -> int:
        """Control steps of the cut."""
        return self.steps("cut")


@dataclass(frozen=True, eq=False)
class Scene(_ValueEq):
    """A complete, validated scene. Build one with :func:`scene_from_dict` or :func:`load_scene`.

    At least one organ; each adds one row block (its nearest tool point) to the obstacle level.

    Attributes beyond the /1 document's (all optional, /2):
        skin: the body surface; ports lie on it (else on the torso cylinder).
        frame_to_base: rigid 4×4 taking mesh-file coordinates (after units) to the base.
        base_dir: the scene file's folder (relative mesh paths); not part of equality.

    ``safety`` (/1 and /2: the whole-robot clearance margin) is written only when not the
    default, so a scene without it keeps its hash; ``table`` (/2: the table's top,
    :class:`Table`) only when given.
    """

    name: str
    torso: Torso
    organs: tuple[Organ | MeshOrgan, ...]
    tumor: Tumor
    region: Region
    robot: RobotPlacement = field(default_factory=RobotPlacement)
    task: TaskTiming = field(default_factory=TaskTiming)
    description: str = ""
    skin: Skin | None = None
    frame_to_base: np.ndarray | None = None
    base_dir: Path | None = None
    safety: Safety = field(default_factory=Safety)
    table: Table | None = None

    def __post_init__(self) -> None:
        _text(self.name, "name")
        _text(self.description, "description", free_text=True)
        for attr, cls in (
            ("torso", Torso),
            ("tumor", Tumor),
            ("region", Region),
            ("robot", RobotPlacement),
            ("task", TaskTiming),
            ("safety", Safety),
        ):
            if not isinstance(getattr(self, attr), cls):
                raise SceneError(
                    f"{attr} must be a {cls.__name__}, got {type(getattr(self, attr)).__name__}"
                )
        organs = tuple(self.organs) if isinstance(self.organs, (list, tuple)) else None
        if organs is None or not all(isinstance(o, (Organ, MeshOrgan)) for o in organs):
            raise SceneError(f"organs must be a sequence of Organ, got {_show(self.organs)}")
        if not organs:
            raise SceneError("organs must hold at least 1 organ, got 0")
        if self.uses_v2 and len(organs) > MAX_ORGANS_V2:
            raise SceneError(f"organs must hold at most {MAX_ORGANS_V2} organs, got {len(organs)}")
        _set(self, "organs", organs)
        if self.skin is not None and not isinstance(self.skin, Skin):
            raise SceneError(f"skin must be a Skin, got {type(self.skin).__name__}")
        if self.table is not None and not isinstance(self.table, Table):
            raise SceneError(f"table must be a Table, got {type(self.table).__name__}")
        self._check_geometry()
        if self.uses_v2:
            check_anatomy(self)

    @property
    def uses_v2(self) -> bool:
        """Whether any /2 field is used (then the document is written as /2)."""
        return (
            self.skin is not None
            or self.frame_to_base is not None
            or self.table is not None
            or self.tumor.contour_m is not None
            or self.robot.base_grid is not None
            or any(isinstance(o, MeshOrgan) or o.hosts_tumor or o.displaceable for o in self.organs)
        )

    @property
    def schema(self) -> str:
        """The version tag the scene is written with: /1 unless it uses a /2 field."""
        return SCHEMA_V2 if self.uses_v2 else SCHEMA

    def meshes(self) -> list[tuple[str, MeshData]]:
        """(where, data) of every mesh file of the scene (``organs[2].mesh``, ``skin.mesh``)."""
        out = [(f"organs[{i}].mesh", o.data) for i, o in enumerate(self.organs)
               if isinstance(o, MeshOrgan)]  # fmt: skip
        if self.skin is not None:
            out.append(("skin.mesh", self.skin.data))
        return out

    def warnings(self) -> list[str]:
        """One line per thing repaired while reading the meshes (printed by the CLI)."""
        return [w for _, data in self.meshes() for w in data.warnings]

    def _check_geometry(self) -> None:
        torso = self.torso
        seen: dict[str, int] = {}
        for i, organ in enumerate(self.organs):
            if organ.name in seen:
                raise SceneError(
                    f"organs[{i}].name {organ.name!r} is already used by organs[{seen[organ.name]}]"
                    " (organ names must be unique)"
                )
            seen[organ.name] = i
            if isinstance(organ, MeshOrgan):
                continue  # its place is checked against the body in case.checks
            if not torso.contains(organ.center_m):
                raise SceneError(
                    f"organs[{i}].center_m {_fmt_vec(organ.center_m)} must lie inside the "
                    f"torso cylinder{self._outside_detail(organ.center_m)}"
                )
        c = self.tumor.center_m
        # With a skin the tumour is checked against the skin (case.checks): a real body
        # is not its fitted cylinder.
        if self.skin is None and not torso.contains(c):
            raise SceneError(
                f"tumor.center_m {_fmt_vec(c)} must lie inside the torso cylinder"
                f"{self._outside_detail(c)}"
            )
        if self.skin is None and not torso.contains_many(self.tumor.contour(64)).all():
            if self.tumor.contour_m is not None:
                raise SceneError("tumor.contour_m: the contour must lie inside the torso cylinder")
            raise SceneError(
                f"tumor.contour_radius_m ({_show(self.tumor.contour_radius_m)}): the contour "
                "must lie inside the torso cylinder"
            )
        base = self.robot.base_xyz_m
        if torso.contains(base):
            raise SceneError(
                f"robot.base_xyz_m {_fmt_vec(base)} must lie outside the torso cylinder "
                f"(the robot stands beside the patient){self._outside_detail(base)}"
            )
        for (dx, dy, _w), placed in self.robot.bases():
            if torso.contains(placed.base_xyz_m):
                raise SceneError(
                    f"robot.base_grid: the base at offset dx {dx:g} m, dy {dy:g} m "
                    f"({_fmt_vec(placed.base_xyz_m)}) lies inside the torso cylinder (the "
                    f"robot stands beside the patient){self._outside_detail(placed.base_xyz_m)}"
                )
        half = torso.half_length_m
        tol = 1e-12
        r = self.region
        if r.z_min_m < -half - tol:
            raise SceneError(
                f"region.z_min_m ({_show(r.z_min_m)}) must be within the torso's half length "
                f"{half:.6g} (ports lie on the cylinder)"
            )
        if r.z_max_m > half + tol:
            raise SceneError(
                f"region.z_max_m ({_show(r.z_max_m)}) must be within the torso's half length "
                f"{half:.6g} (ports lie on the cylinder)"
            )

    def _outside_detail(self, p: np.ndarray) -> str:
        z, radial = self.torso.axial_radial(np.asarray(p).reshape(1, 3))
        return (
            f" (it is {radial[0]:.4g} m from the axis, radius {self.torso.radius_m:.4g} m; "
            f"{z[0]:.4g} m along the axis, half length {self.torso.half_length_m:.4g} m)"
        )

    # ---- derived scenes and serialisation ----

    def with_region(self, **overrides: float | None) -> Scene:
        """A copy with some region fields replaced (``None`` leaves a field as it is).

        Re-validated; errors name the field as ``region.<field>``.
        """
        names = {f.name for f in fields(Region)}
        for key in overrides:
            if key not in names:
                hint = difflib.get_close_matches(key, sorted(names), n=1)
                extra = f" (did you mean {hint[0]!r}?)" if hint else ""
                raise SceneError(f"unknown key {key!r} in region{extra}")
        given = {k: v for k, v in overrides.items() if v is not None}
        return dataclasses.replace(self, region=dataclasses.replace(self.region, **given))

    def with_base_grid(self, **axes: Sequence[float] | None) -> Scene:
        """A copy whose ``robot.base_grid`` has some axes replaced (``dx_m``, ``dy_m``,
        ``dyaw_deg``: [min, max, step]; ``None`` leaves an axis as it is, an axis never
        given is [0, 0, 0]). Re-validated; errors name ``robot.base_grid.<axis>``."""
        given = {k: tuple(v) for k, v in axes.items() if v is not None}
        if not given:
            return self
        old = self.robot.base_grid or BaseGrid()
        grid = dataclasses.replace(old, **given)
        return dataclasses.replace(self, robot=dataclasses.replace(self.robot, base_grid=grid))

    def to_dict(self, mesh_paths: str = "absolute") -> dict[str, Any]:
        """The scene as its JSON document; ``scene_from_dict(s.to_dict()) == s``.

        A /1 scene gives exactly the /1 document. A /2 scene's mesh entries carry the
        file's ``sha256`` (checked when read back: a plan names the exact meshes) and, with
        ``mesh_paths="absolute"`` (the default: a document any process can rebuild, as the
        search's workers and the store do), the resolved path; ``"as_written"`` keeps the
        paths as the scene file gave them (relative to ``base_dir``).
        """
        t, tu, rb, tk = self.torso, self.tumor, self.robot, self.task
        doc: dict[str, Any] = {"schema": self.schema, "name": self.name}
        if self.description:
            doc["description"] = self.description
        doc["torso"] = {
            "center_m": t.center_m.tolist(),
            "axis": t.axis.tolist(),
            "alpha_zero_direction": t.alpha_zero_direction.tolist(),
            "radius_m": t.radius_m,
            "length_m": t.length_m,
        }
        if self.frame_to_base is not None:
            doc["frame"] = {"to_base": self.frame_to_base.tolist()}
        if self.skin is not None:
            doc["skin"] = self._mesh_entry(self.skin.to_dict(), self.skin.data, mesh_paths)
        doc["organs"] = [
            self._mesh_entry(o.to_dict(), o.data, mesh_paths)
            if isinstance(o, MeshOrgan)
            else o.to_dict()
            for o in self.organs
        ]
        doc["tumor"] = tu.to_dict()
        doc["region"] = self.region.to_dict()
        doc["robot"] = {
            "name": rb.name,
            "base_xyz_m": rb.base_xyz_m.tolist(),
            "base_rpy_deg": rb.base_rpy_deg.tolist(),
        }
        if rb.base_grid is not None:
            # Only when given (a /2 field): a scene without one keeps its document and hash.
            doc["robot"]["base_grid"] = rb.base_grid.to_dict()
        doc["task"] = {f.name: getattr(tk, f.name) for f in fields(tk)}
        if self.safety != Safety():
            # Only when not the default: a scene without a margin of its own keeps the
            # document, the hash and the store's case key it had before the field existed.
            doc["safety"] = self.safety.to_dict()
        if self.table is not None:
            # Only when given (a /2 field): every scene without one keeps its document.
            doc["table"] = self.table.to_dict()
        return doc

    def _mesh_entry(self, entry: dict[str, Any], data: MeshData, mesh_paths: str) -> dict[str, Any]:
        if mesh_paths == "absolute":
            entry["mesh"] = str(resolve(entry["mesh"], self.base_dir).resolve())
        elif mesh_paths != "as_written":
            raise ValueError(f"mesh_paths must be 'absolute' or 'as_written', got {mesh_paths!r}")
        entry["sha256"] = data.sha256
        return entry

    def to_json(self, indent: int | None = 2) -> str:
        """The scene document as JSON text."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    def hash(self) -> str:
        """First 16 hex digits of the sha256 of the canonical JSON (sorted keys, compact).

        A mesh counts by its content (``sha256``), not by where its file is: the same
        meshes in another folder are the same scene.
        """
        blob = json.dumps(
            identity_doc(self.to_dict()), sort_keys=True, separators=(",", ":"), allow_nan=False
        )
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]

    def organ(self, name: str) -> Organ | MeshOrgan:
        """The organ called ``name``."""
        for o in self.organs:
            if o.name == name:
                return o
        raise KeyError(name)


def identity_doc(doc: Mapping[str, Any]) -> dict[str, Any]:
    """``doc`` without what names where its mesh files are (their ``mesh`` path when a
    ``sha256`` says what they hold): what the scene's hash and the store's case key see.
    A /1 document is returned unchanged (a copy)."""
    out = dict(doc)
    if "skin" in out and isinstance(out["skin"], Mapping) and "sha256" in out["skin"]:
        out["skin"] = {k: v for k, v in out["skin"].items() if k != "mesh"}
    if isinstance(out.get("organs"), list):
        out["organs"] = [
            {k: v for k, v in o.items() if k != "mesh"}
            if isinstance(o, Mapping) and "sha256" in o
            else o
            for o in out["organs"]
        ]
    return out


def scene_from_dict(doc: Mapping[str, Any], base_dir: str | Path | None = None) -> Scene:
    """Build and validate a :class:`Scene` from its JSON document (not modified).

    Args:
        doc: the document (/1 or /2).
        base_dir: the folder relative mesh paths are read from (the scene file's); None:
            the working directory.

    Raises:
        SceneError: the document is invalid; the message names the field.
    """
    _check_document(doc)
    t, tu, rg = doc["torso"], doc["tumor"], doc["region"]
    robot = doc.get("robot", {})
    task = doc.get("task", {})
    safety = doc.get("safety", {})
    folder = Path(base_dir) if base_dir is not None else None
    torso = Torso(t["center_m"], t["axis"], t["alpha_zero_direction"], t["radius_m"], t["length_m"])
    to_base = None
    if "frame" in doc:
        to_base = check_rigid(doc["frame"]["to_base"], "frame.to_base")
    skin = None
    if "skin" in doc:
        skin = Skin.load(dict(doc["skin"]), folder, to_base)
        _check_sha(doc["skin"], skin.data, "skin")
    organs: list[Organ | MeshOrgan] = []
    for i, o in enumerate(doc["organs"]):
        organs.append(_organ(o, f"organs[{i}]", folder, to_base))
    return Scene(
        name=doc["name"],
        description=doc.get("description", ""),
        torso=torso,
        organs=tuple(organs),
        tumor=_tumor(tu, torso),
        region=Region(**rg),
        robot=RobotPlacement(**robot),
        task=TaskTiming(**task),
        safety=Safety(**safety),
        table=Table(**doc["table"]) if "table" in doc else None,
        skin=skin,
        frame_to_base=to_base,
        base_dir=folder,
    )


_SPHERE_KEYS = ("center_m", "radius_m")
_MESH_KEYS = ("mesh", "units", "field_extent_m", "offset_m", "sha256")


def _organ(
    o: Mapping[str, Any], where: str, folder: Path | None, to_base: np.ndarray | None
) -> Organ | MeshOrgan:
    """One organ entry: a sphere (center_m, radius_m) or a mesh (mesh, …), not both."""
    if "mesh" in o:
        both = [k for k in _SPHERE_KEYS if k in o]
        if both:
            raise SceneError(
                f"{where} gives both a mesh and {both[0]}: a mesh organ has no {both[0]} "
                "(give a sphere's center_m and radius_m, or a mesh)"
            )
        organ = MeshOrgan.load(dict(o), where, folder, to_base)
        _check_sha(o, organ.data, where)
        return organ
    extra = [k for k in _MESH_KEYS if k in o]
    if extra:
        raise SceneError(f"{where}.{extra[0]} needs {where}.mesh (it belongs to a mesh organ)")
    missing = [k for k in _SPHERE_KEYS if k not in o]
    if missing:
        raise SceneError(
            f"missing key {missing[0]!r} in {where} (a sphere organ needs center_m and "
            "radius_m; a mesh organ needs mesh)"
        )
    return Organ(
        o["name"], o["center_m"], o["radius_m"], where, o.get("hosts_tumor", False),
        o.get("displaceable", False),
    )  # fmt: skip


def _check_sha(entry: Mapping[str, Any], data: MeshData, where: str) -> None:
    want = entry.get("sha256")
    if want is not None and want != data.sha256:
        raise SceneError(
            f"{where}.mesh {_printable(data.path.name, 80)} has changed since the scene was "
            f"written (sha256 {data.sha256[:12]}…, the scene says {str(want)[:12]}…; restore "
            'the file, or remove its "sha256" to plan on the new one)'
        )


def _tumor(tu: Mapping[str, Any], torso: Torso) -> Tumor:
    """The tumour entry: a circle (contour_radius_m + plane_normal) or a polyline."""
    if "contour_m" not in tu:
        for k in ("contour_radius_m", "plane_normal"):
            if k not in tu:
                raise SceneError(f"missing key {k!r} in tumor")
        return Tumor(tu["center_m"], tu["contour_radius_m"], tu["plane_normal"])
    side = tu.get("plane_normal")
    if side is None:
        # No side given: the fitted plane's normal points away from the torso axis, out of
        # the body, where the tool comes from.
        c = np.asarray(as_vector(tu["center_m"], "tumor.center_m")) - torso.center_m
        radial = c - (c @ torso.axis) * torso.axis
        side = radial if np.linalg.norm(radial) > 1e-9 else torso.frame()[:, 2]
    # Tumor itself refuses a radius given with the polyline (one message for both ways in).
    return Tumor(tu["center_m"], tu.get("contour_radius_m"), side, tu["contour_m"])
