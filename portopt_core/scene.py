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
import os
import re
import stat
import unicodedata
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import InitVar, dataclass, field, fields
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np

from .errors import InputError, SceneError

__all__ = [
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
    "Scene",
    "TaskTiming",
    "Torso",
    "Tumor",
    "default_scene",
    "default_scene_path",
    "load_scene",
    "scene_from_dict",
    "scene_from_json",
]

#: Version tag of the scene document.
SCHEMA = "portopt.scene/1"
#: Largest number of candidate ports a region may hold.
MAX_PORTS = 20_000
#: Largest number of control steps one phase of the task may take.
MAX_PHASE_STEPS = 100_000
#: Largest scene document accepted [bytes of UTF-8 text], checked before parsing (for a
#: file: its size is read with stat, and at most this many bytes + 1 are ever read).
#: The default scene is about 1.5 kB; 1 MiB leaves room for long descriptions.
MAX_SCENE_BYTES = 1 << 20
#: Deepest nesting of JSON objects and lists accepted, checked before parsing. A valid
#: scene nests 4 deep (document > organs > organ > center_m); Python's json module would
#: otherwise recurse until RecursionError (about 1000 levels).
MAX_JSON_DEPTH = 32
#: Largest number of organs (each adds a row block to the obstacle-avoidance level).
MAX_ORGANS = 32
#: Longest list of any kind accepted before the JSON Schema runs (which would otherwise
#: build one error per item of a huge list).
_MAX_LIST_ITEMS = 64
#: Longest ``name`` / organ name / robot name [characters].
MAX_NAME_CHARS = 200
#: Longest ``description`` [characters].
MAX_DESCRIPTION_CHARS = 10_000
#: Largest |coordinate| of a position [m] (torso centre, robot base): the iiwa reaches
#: 0.82 m, so anything beyond a few metres is a unit mistake (centimetres as metres).
MAX_POSITION_M = 5.0
#: The range of every port angle α [deg], wherever it is read (the scene's region, the
#: CLI's --alpha flags, the page): one turn either way. Within it any value means what it
#: says (280 is 280°, -90 is -90°); beyond it a value is a typo (1000 for 100), refused,
#: never wrapped round the axis.
ALPHA_LIMIT_DEG = 360.0
#: |axis · alpha_zero_direction| allowed after normalising both.
ORTHOGONALITY_TOL = 1e-6
#: Grid values are rounded to this many decimals (1e-9 m, 1e-9 deg).
_GRID_DECIMALS = 9
#: Tolerance of "a whole number of steps" and of grid end points.
_COUNT_TOL = 1e-9

# --------------------------------------------------------------------------------------
# JSON Schema (structure, single-field bounds). Upper bounds catch unit mistakes
# (centimetres typed where metres are expected): a 1 m torso radius is no patient.


def _num(description: str, **bounds: float) -> dict[str, Any]:
    return {"type": "number", "description": description, **bounds}


def _vec3(description: str, bound: float | None = None) -> dict[str, Any]:
    """A list of 3 numbers, each within ±``bound`` when given."""
    items: dict[str, Any] = {"type": "number"}
    if bound is not None:
        items.update(minimum=-bound, maximum=bound)
    return {
        "type": "array",
        "description": description,
        "items": items,
        "minItems": 3,
        "maxItems": 3,
    }


def _name(description: str) -> dict[str, Any]:
    return {
        "type": "string",
        "minLength": 1,
        "maxLength": MAX_NAME_CHARS,
        "description": description,
    }


def _obj(properties: dict[str, Any], required: Sequence[str], description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "description": description,
        "properties": properties,
        "required": list(required),
        "additionalProperties": False,
    }


SCHEMA_JSON: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://portopt.invalid/schemas/portopt.scene-1.json",
    "title": "portopt scene",
    **_obj(
        {
            "schema": {"const": SCHEMA, "description": "document version tag"},
            "name": _name("scene id"),
            "description": {
                "type": "string",
                "maxLength": MAX_DESCRIPTION_CHARS,
                "description": "free text",
            },
            "torso": _obj(
                {
                    "center_m": _vec3("centre of the cylinder [m], world frame", MAX_POSITION_M),
                    "axis": _vec3("direction of the cylinder axis (normalised on load)"),
                    "alpha_zero_direction": _vec3("radial direction of alpha = 0, ⟂ axis"),
                    "radius_m": _num("cylinder radius [m]", exclusiveMinimum=0, maximum=1.0),
                    "length_m": _num("cylinder length [m]", exclusiveMinimum=0, maximum=3.0),
                },
                ["center_m", "axis", "alpha_zero_direction", "radius_m", "length_m"],
                "the torso approximated as a finite cylinder",
            ),
            "organs": {
                "type": "array",
                "description": "organs to avoid, each a spherical bounding volume",
                "minItems": 1,
                "maxItems": MAX_ORGANS,
                "items": _obj(
                    {
                        "name": _name("unique organ id"),
                        "center_m": _vec3("centre of the bounding sphere [m]", MAX_POSITION_M),
                        "radius_m": _num(
                            "radius of the bounding sphere [m]", exclusiveMinimum=0, maximum=0.5
                        ),
                    },
                    ["name", "center_m", "radius_m"],
                    "one organ",
                ),
            },
            "tumor": _obj(
                {
                    "center_m": _vec3("target point [m]", MAX_POSITION_M),
                    "contour_radius_m": _num(
                        "radius of the circular contour to cut [m]",
                        exclusiveMinimum=0,
                        maximum=0.2,
                    ),
                    "plane_normal": _vec3("normal of the contour's plane (normalised on load)"),
                },
                ["center_m", "contour_radius_m", "plane_normal"],
                "the tumour and its contour",
            ),
            "region": _obj(
                {
                    # z within the longest torso's half length (and the torso's own,
                    # checked with the geometry); alpha within one turn either way.
                    "z_min_m": _num("lowest z along the torso axis [m]", minimum=-1.5, maximum=1.5),
                    "z_max_m": _num(
                        "highest z along the torso axis [m]", minimum=-1.5, maximum=1.5
                    ),
                    "z_step_m": _num("grid step in z [m]", exclusiveMinimum=0, maximum=3.0),
                    "alpha_min_deg": _num(
                        "lowest alpha [deg]", minimum=-ALPHA_LIMIT_DEG, maximum=ALPHA_LIMIT_DEG
                    ),
                    "alpha_max_deg": _num(
                        "highest alpha [deg]", minimum=-ALPHA_LIMIT_DEG, maximum=ALPHA_LIMIT_DEG
                    ),
                    "alpha_step_deg": _num(
                        "grid step in alpha [deg]", exclusiveMinimum=0, maximum=360.0
                    ),
                },
                [
                    "z_min_m",
                    "z_max_m",
                    "z_step_m",
                    "alpha_min_deg",
                    "alpha_max_deg",
                    "alpha_step_deg",
                ],
                "the permitted region of insertion points and its grid",
            ),
            "robot": _obj(
                {
                    "name": _name("robot id"),
                    "base_xyz_m": _vec3("base position [m], world frame", MAX_POSITION_M),
                    "base_rpy_deg": _vec3("base roll, pitch, yaw [deg] (URDF convention)", 360.0),
                },
                [],
                "where the robot stands",
            ),
            "task": _obj(
                {
                    "dt_s": _num("control period [s]", exclusiveMinimum=0, maximum=1.0),
                    "insert_s": _num("insertion duration [s]", exclusiveMinimum=0, maximum=600),
                    "orient_s": _num("orientation duration [s]", exclusiveMinimum=0, maximum=600),
                    "cut_s": _num("cutting duration [s]", exclusiveMinimum=0, maximum=600),
                },
                [],
                "timing of the surgical task",
            ),
        },
        ["schema", "name", "torso", "organs", "tumor", "region"],
        "a portopt scene",
    ),
}

_VALIDATOR = jsonschema.Draft202012Validator(SCHEMA_JSON)
jsonschema.Draft202012Validator.check_schema(SCHEMA_JSON)

# --------------------------------------------------------------------------------------
# Small helpers: value display, paths, type coercion.


_SHOW_CHARS = 80


def _show_int(value: int) -> str:
    # str() of an int over 4300 digits raises ValueError (CPython's guard); say its size.
    if abs(value) < 10**18:
        return str(value)
    digits = int(abs(value).bit_length() * math.log10(2)) + 1
    return f"{'-' if value < 0 else ''}<integer of about {digits} digits>"


def _show_scalar(value: Any) -> str:
    if isinstance(value, _BadNumber):
        return str(value)[:40] + ("..." if len(value) > 40 else "")
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, str):
        return repr(value[: _SHOW_CHARS + 1])
    if isinstance(value, (float, np.floating)):
        x = float(value)
        if math.isnan(x):
            return "NaN"
        if math.isinf(x):
            return "Infinity" if x > 0 else "-Infinity"
        return repr(x)
    if isinstance(value, (int, np.integer)):
        return _show_int(int(value))
    return repr(value)[: _SHOW_CHARS + 1]


def _show(value: Any) -> str:
    """A value as a user wrote it (JSON spelling), shortened to 80 characters.

    Walks only as much of a nested value as it shows (no recursion, no full rendering
    of a huge list).
    """
    out: list[str] = []
    size = 0
    # A stack of pending pieces: either a value to render or a literal text.
    stack: list[tuple[bool, Any]] = [(True, value)]
    while stack and size <= _SHOW_CHARS:
        is_value, item = stack.pop()
        if not is_value:
            piece = item
        elif isinstance(item, Mapping):
            parts: list[tuple[bool, Any]] = [(False, "{")]
            for i, (k, v) in enumerate(item.items()):
                if i:
                    parts.append((False, ", "))
                parts += [(False, _show_scalar(str(k)) + ": "), (True, v)]
                if i > _SHOW_CHARS:
                    break
            parts.append((False, "}"))
            stack.extend(reversed(parts))
            continue
        elif isinstance(item, (list, tuple, np.ndarray)):
            parts = [(False, "[")]
            for i, v in enumerate(item):
                if i:
                    parts.append((False, ", "))
                parts.append((True, v))
                if i > _SHOW_CHARS:
                    break
            parts.append((False, "]"))
            stack.extend(reversed(parts))
            continue
        else:
            piece = _show_scalar(item)
        out.append(piece)
        size += len(piece)
    text = "".join(out)
    return text if len(text) <= _SHOW_CHARS and not stack else text[: _SHOW_CHARS - 3] + "..."


def _printable(text: str, limit: int = 200) -> str:
    """``text`` with control and format characters escaped (one line), shortened."""
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text[: limit + 1])
    return out if len(out) <= limit else out[: limit - 3] + "..."


def _fmt_vec(v: Iterable[float]) -> str:
    return "(" + ", ".join(f"{float(x):.6g}" for x in v) + ")"


def _unit_hint(name: str) -> str:
    for suffix, unit in (("_m", "metres"), ("_deg", "degrees"), ("_s", "seconds")):
        if name.endswith(suffix):
            return f" (units: {unit})"
    return ""


_PLAIN_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")


def _path(parts: Iterable[str | int]) -> str:
    """``['organs', 1, 'center_m']`` → ``organs[1].center_m``; an odd key is quoted."""
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        elif _PLAIN_KEY.fullmatch(p):
            out += ("." if out else "") + p
        else:
            out += f"[{_show_scalar(p)}]"
    return out


def _where(parts: Sequence[str | int]) -> str:
    return "at top level" if not parts else f"in {_path(parts)}"


def _is_vec_item(parts: Sequence[str | int]) -> bool:
    """True for a path to one component of a 3-vector field (``torso.center_m[1]``)."""
    return len(parts) >= 2 and isinstance(parts[-1], int) and isinstance(parts[-2], str)


def _field_of(parts: Sequence[str | int]) -> str:
    """Name of the field a path points into: a vector's component names the vector."""
    return _path(parts[:-1]) if _is_vec_item(parts) else _path(parts)


def _as_float(value: Any) -> float:
    """``float(value)``, with an int too large for a float given as ±inf (not OverflowError)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _number(value: Any, name: str) -> float:
    """``value`` as a finite float, or a SceneError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SceneError(f"{name} must be a number, got {_show(value)}")
    x = _as_float(value)
    if not math.isfinite(x):
        raise SceneError(f"{name} must be a finite number, got {_show(value)}")
    return x


def _positive(value: Any, name: str) -> float:
    x = _number(value, name)
    if not x > 0:
        raise SceneError(f"{name} must be > 0, got {_show(value)}")
    return x


def _vector(value: Any, name: str) -> np.ndarray:
    """``value`` as a read-only finite float array of shape (3,)."""
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (Sequence, np.ndarray)):
        raise SceneError(f"{name} must be a list of 3 numbers, got {_show(value)}")
    items = list(value)
    if len(items) != 3:
        raise SceneError(f"{name} must have 3 values, got {len(items)}")
    for x in items:
        if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
            raise SceneError(f"{name} must be a list of 3 numbers, got {_show(value)}")
        if not math.isfinite(_as_float(x)):
            raise SceneError(f"{name} must be a finite number, got {_show(x)}")
    arr = np.array([_as_float(x) for x in items], dtype=float)
    arr.setflags(write=False)
    return arr


def _direction(value: Any, name: str) -> np.ndarray:
    """A unit vector; normalising an already unit vector leaves it bit-for-bit unchanged.

    Any finite non-zero vector is a direction: it is scaled by its largest component
    first, so neither 1e200 (whose square overflows) nor 1e-200 (whose square
    underflows to 0) breaks the norm.
    """
    v = _vector(value, name)
    scale = float(np.max(np.abs(v)))
    if scale == 0.0:
        raise SceneError(f"{name} must not be the zero vector, got {_show(list(v))}")
    norm = float(np.linalg.norm(v / scale)) * scale
    if abs(norm - 1.0) > 4 * np.finfo(float).eps:
        w = v / scale
        v = w / np.linalg.norm(w)
        v.setflags(write=False)
    return v


def _text(value: Any, name: str, *, free_text: bool = False) -> str:
    """A name (not blank, at most MAX_NAME_CHARS, no control characters) or free text."""
    if not isinstance(value, str):
        raise SceneError(f"{name} must be a string, got {_show(value)}")
    limit = MAX_DESCRIPTION_CHARS if free_text else MAX_NAME_CHARS
    if len(value) > limit:
        raise SceneError(f"{name} must be at most {limit} characters, got {len(value)}")
    if free_text:
        return value
    if not value.strip():
        raise SceneError(f"{name} must not be empty, got {_show(value)}")
    # Names end up in labels, messages and file names: no line breaks, NUL, escapes.
    bad = next((c for c in value if unicodedata.category(c) in ("Cc", "Cs")), None)
    if bad is not None:
        raise SceneError(
            f"{name} must not contain control characters, got {_show(value)} "
            f"(character U+{ord(bad):04X})"
        )
    return value


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def json_error_text(msg: str) -> str:
    """Python's JSON parser message ``msg`` as a whole sentence: "Unterminated string
    starting at" names its position after the words, so with the position put first
    (``line L column C: …``) it reads as if it were cut off."""
    if msg.endswith(" starting at"):
        return msg.removesuffix(" starting at") + " (it starts there)"
    return msg


def check_alpha_deg(value: float, what: str) -> float:
    """``value`` [deg] if it is a port angle the region could hold, else an InputError
    naming ``what`` (a flag such as ``--alpha``, or a field) with the range."""
    if not math.isfinite(value) or abs(value) > ALPHA_LIMIT_DEG:
        raise InputError(
            f"{what} must be within -{ALPHA_LIMIT_DEG:g}..{ALPHA_LIMIT_DEG:g} degrees "
            f"(the range a scene's region accepts), got {value:g}"
        )
    return float(value)


def _grid_count(lo: float, hi: float, step: float) -> int:
    """Number of values lo, lo+step, ... <= hi (tolerant to round-off)."""
    return int(math.floor((hi - lo) / step + _COUNT_TOL)) + 1


def _grid(lo: float, hi: float, step: float) -> np.ndarray:
    n = _grid_count(lo, hi, step)
    values = np.round(lo + step * np.arange(n), _GRID_DECIMALS)
    values.setflags(write=False)
    return values


class _ValueEq:
    """Equality and hashing by field values (numpy arrays compared element-wise)."""

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in fields(self):  # type: ignore[arg-type]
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
        _set(self, "center_m", _vector(self.center_m, "torso.center_m"))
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
        _set(self, "radius_m", _positive(self.radius_m, "torso.radius_m"))
        _set(self, "length_m", _positive(self.length_m, "torso.length_m"))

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
    """

    name: str
    center_m: np.ndarray
    radius_m: float
    where: InitVar[str] = "organ"

    def __post_init__(self, where: str) -> None:
        _text(self.name, f"{where}.name")
        _set(self, "center_m", _vector(self.center_m, f"{where}.center_m"))
        _set(self, "radius_m", _positive(self.radius_m, f"{where}.radius_m"))


@dataclass(frozen=True, eq=False)
class Tumor(_ValueEq):
    """The tumour: a target point and a circular contour to cut in a plane.

    Attributes:
        center_m: target point [m], world frame; centre of the contour.
        contour_radius_m: radius of the contour [m].
        plane_normal: unit normal of the contour's plane; the cutting orientation is
            perpendicular to the plane (the tool points along −normal).
    """

    center_m: np.ndarray
    contour_radius_m: float
    plane_normal: np.ndarray

    def __post_init__(self) -> None:
        _set(self, "center_m", _vector(self.center_m, "tumor.center_m"))
        _set(
            self,
            "contour_radius_m",
            _positive(self.contour_radius_m, "tumor.contour_radius_m"),
        )
        _set(self, "plane_normal", _direction(self.plane_normal, "tumor.plane_normal"))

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

    def contour_at(self, theta_rad: float | np.ndarray) -> np.ndarray:
        """Contour point(s) [m] at angle θ [rad] from u towards v: c + r(cos θ·u + sin θ·v)."""
        u, v = self.plane_basis()
        th = np.asarray(theta_rad, dtype=float)[..., None]
        return self.center_m + self.contour_radius_m * (np.cos(th) * u + np.sin(th) * v)

    def contour(self, n: int, closed: bool = True) -> np.ndarray:
        """(n, 3) points [m] of the contour, starting at c + r·u and turning towards v.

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


@dataclass(frozen=True, eq=False)
class RobotPlacement(_ValueEq):
    """Which robot, and where its base stands in the world.

    Attributes:
        name: robot id (``kuka_iiwa14_iges`` is the default and the reference).
        base_xyz_m: base position [m] in the world frame.
        base_rpy_deg: base roll, pitch, yaw [deg], URDF convention (R = Rz(yaw)·Ry(pitch)·Rx(roll)).
    """

    name: str = "kuka_iiwa14_iges"
    base_xyz_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    base_rpy_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        _text(self.name, "robot.name")
        _set(self, "base_xyz_m", _vector(self.base_xyz_m, "robot.base_xyz_m"))
        _set(self, "base_rpy_deg", _vector(self.base_rpy_deg, "robot.base_rpy_deg"))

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
            _set(self, f.name, _positive(getattr(self, f.name), f"task.{f.name}"))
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

    The controller uses one nearest tool point per organ, so each organ adds one row
    block to the obstacle-avoidance level; at least one organ is required.
    """

    name: str
    torso: Torso
    organs: tuple[Organ, ...]
    tumor: Tumor
    region: Region
    robot: RobotPlacement = field(default_factory=RobotPlacement)
    task: TaskTiming = field(default_factory=TaskTiming)
    description: str = ""

    def __post_init__(self) -> None:
        _text(self.name, "name")
        _text(self.description, "description", free_text=True)
        for attr, cls in (
            ("torso", Torso),
            ("tumor", Tumor),
            ("region", Region),
            ("robot", RobotPlacement),
            ("task", TaskTiming),
        ):
            if not isinstance(getattr(self, attr), cls):
                raise SceneError(
                    f"{attr} must be a {cls.__name__}, got {type(getattr(self, attr)).__name__}"
                )
        organs = tuple(self.organs) if isinstance(self.organs, (list, tuple)) else None
        if organs is None or not all(isinstance(o, Organ) for o in organs):
            raise SceneError(f"organs must be a sequence of Organ, got {_show(self.organs)}")
        if not organs:
            raise SceneError("organs must hold at least 1 organ, got 0")
        _set(self, "organs", organs)
        self._check_geometry()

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
            if not torso.contains(organ.center_m):
                raise SceneError(
                    f"organs[{i}].center_m {_fmt_vec(organ.center_m)} must lie inside the "
                    f"torso cylinder{self._outside_detail(organ.center_m)}"
                )
        c = self.tumor.center_m
        if not torso.contains(c):
            raise SceneError(
                f"tumor.center_m {_fmt_vec(c)} must lie inside the torso cylinder"
                f"{self._outside_detail(c)}"
            )
        if not torso.contains_many(self.tumor.contour(64)).all():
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

    def to_dict(self) -> dict[str, Any]:
        """The scene as its JSON document; ``scene_from_dict(s.to_dict()) == s``."""
        t, tu, rb, tk = self.torso, self.tumor, self.robot, self.task
        doc: dict[str, Any] = {"schema": SCHEMA, "name": self.name}
        if self.description:
            doc["description"] = self.description
        doc["torso"] = {
            "center_m": t.center_m.tolist(),
            "axis": t.axis.tolist(),
            "alpha_zero_direction": t.alpha_zero_direction.tolist(),
            "radius_m": t.radius_m,
            "length_m": t.length_m,
        }
        doc["organs"] = [
            {"name": o.name, "center_m": o.center_m.tolist(), "radius_m": o.radius_m}
            for o in self.organs
        ]
        doc["tumor"] = {
            "center_m": tu.center_m.tolist(),
            "contour_radius_m": tu.contour_radius_m,
            "plane_normal": tu.plane_normal.tolist(),
        }
        doc["region"] = self.region.to_dict()
        doc["robot"] = {
            "name": rb.name,
            "base_xyz_m": rb.base_xyz_m.tolist(),
            "base_rpy_deg": rb.base_rpy_deg.tolist(),
        }
        doc["task"] = {f.name: getattr(tk, f.name) for f in fields(tk)}
        return doc

    def to_json(self, indent: int | None = 2) -> str:
        """The scene document as JSON text."""
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    def hash(self) -> str:
        """First 16 hex digits of the sha256 of the canonical JSON (sorted keys, compact)."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]

    def organ(self, name: str) -> Organ:
        """The organ called ``name``."""
        for o in self.organs:
            if o.name == name:
                return o
        raise KeyError(name)


# --------------------------------------------------------------------------------------
# Reading documents.


class _BadNumber(str):
    """A number literal no float can hold: ``NaN``, ``Infinity``, ``-Infinity`` (which
    Python's json would accept) or an overflowing ``1e999``; kept as its text."""


_NON_FINITE_WORDS = frozenset({"NaN", "Infinity", "-Infinity"})


def _parse_constant(text: str) -> _BadNumber:
    return _BadNumber(text)


def _parse_float(text: str) -> float | _BadNumber:
    x = float(text)
    return x if math.isfinite(x) else _BadNumber(text)


def _parse_int(text: str) -> int | _BadNumber:
    # float() of a digit string never raises; int() of one over 4300 digits would.
    return int(text) if math.isfinite(float(text)) else _BadNumber(text)


def _scan(doc: Any) -> None:
    """Refuse non-finite numbers and over-long lists in the known fields of ``doc``.

    Runs before the JSON Schema (whose cost grows with every list it walks, and which
    would take a NaN for a number), walking the document alongside the schema:
    unknown keys are not entered, the schema refuses them by name. Iterative (a nested
    Python object may be deeper than the recursion limit).
    """
    stack: list[tuple[Any, list[str | int], Mapping[str, Any]]] = [(doc, [], SCHEMA_JSON)]
    while stack:
        value, parts, schema = stack.pop()
        kind = schema.get("type")
        if isinstance(value, _BadNumber) or (isinstance(value, float) and not math.isfinite(value)):
            if kind == "number":
                # "1e999" is finite as written, yet no float holds it: say why it is refused.
                too_large = isinstance(value, _BadNumber) and value not in _NON_FINITE_WORDS
                why = " (too large for a float)" if too_large else ""
                raise SceneError(
                    f"{_field_of(parts)} must be a finite number, got {_show(value)}{why}"
                )
            if kind == "string" and isinstance(value, _BadNumber):  # a str to the schema
                raise SceneError(f"{_path(parts)} must be a string, got {_show(value)}")
            continue  # an object or list expected: the schema says so
        children: list[tuple[Any, list[str | int], Mapping[str, Any]]] = []
        if isinstance(value, Mapping) and kind == "object":
            props = schema.get("properties", {})
            children = [(v, [*parts, k], props[k]) for k, v in value.items() if k in props]
        elif isinstance(value, list) and kind == "array":
            if len(value) > _MAX_LIST_ITEMS:
                raise SceneError(
                    f"{_path(parts)} must be a short list (at most {MAX_ORGANS} organs, "
                    f"3 values per vector), got {len(value)} items"
                )
            children = [(v, [*parts, i], schema["items"]) for i, v in enumerate(value)]
        stack.extend(reversed(children))


_TYPE_NAMES = {
    "number": "a number",
    "string": "a string",
    "object": "an object",
    "array": "a list",
    "integer": "an integer",
}
# Order in which errors at the same depth are reported: an unknown key usually explains
# a missing one (a typo), and both explain a wrong value.
_PRIORITY = {"additionalProperties": 0, "required": 1, "type": 2}


def _lookup(doc: Any, parts: Sequence[str | int]) -> Any:
    node = doc
    for p in parts:
        node = node[p]
    return node


def _message(err: jsonschema.ValidationError, doc: Any) -> str:
    """One of our one-line messages for a JSON Schema error about ``doc``."""
    parts = list(err.absolute_path)
    kind = err.validator
    value = err.instance
    name = _field_of(parts)
    schema: Mapping[str, Any] = err.schema if isinstance(err.schema, Mapping) else {}
    if kind == "additionalProperties":
        allowed = list(schema.get("properties", {}))
        key = str(next(k for k in value if k not in allowed))
        missing = [k for k in schema.get("required", []) if k not in value]
        # A key longer than any allowed one by far is no typo (and difflib is quadratic).
        hint = difflib.get_close_matches(key, missing or allowed, n=1) if len(key) < 64 else []
        tip = f" (did you mean {hint[0]!r}?)" if hint else f" (allowed: {', '.join(allowed)})"
        return f"unknown key {_show(key)} {_where(parts)}{tip}"
    if kind == "required":
        missing = [k for k in err.validator_value if k not in value]
        return f"missing key {missing[0]!r} {_where(parts)}"
    if kind == "type":
        if _is_vec_item(parts):
            return f"{name} must be a list of 3 numbers, got {_show(_lookup(doc, parts[:-1]))}"
        if schema.get("maxItems") == 3:
            return f"{name} must be a list of 3 numbers, got {_show(value)}"
        expected = _TYPE_NAMES.get(str(err.validator_value), str(err.validator_value))
        return f"{name or 'scene document'} must be {expected}, got {_show(value)}"
    if kind in ("minItems", "maxItems"):
        if parts == ["organs"]:
            bound = "at least 1 organ" if kind == "minItems" else f"at most {MAX_ORGANS} organs"
            return f"organs must hold {bound}, got {len(value)}"
        return f"{name} must have 3 values, got {len(value)}"
    # A bound on one component of a vector names the component: torso.center_m[0].
    bounded = _path(parts)
    unit = ""
    if parts:
        unit = _unit_hint(str(parts[-2] if _is_vec_item(parts) else parts[-1]))
    if kind == "exclusiveMinimum":
        return f"{bounded} must be > {err.validator_value:g}, got {_show(value)}"
    if kind == "minimum":
        return f"{bounded} must be >= {err.validator_value:g}, got {_show(value)}{unit}"
    if kind == "maximum":
        return f"{bounded} must be <= {err.validator_value:g}, got {_show(value)}{unit}"
    if kind == "minLength":
        return f"{name} must not be empty, got {_show(value)}"
    if kind == "maxLength":
        return f"{name} must be at most {err.validator_value} characters, got {len(value)}"
    if kind == "const":
        return f"{name} must be {err.validator_value!r}, got {_show(value)}"
    return f"{name or 'scene document'}: {err.message}"


def _check_document(doc: Any) -> None:
    if not isinstance(doc, Mapping):
        raise SceneError(f"scene document must be a JSON object, got {_show(doc)}")
    if "schema" not in doc:
        raise SceneError("missing key 'schema' at top level")
    if doc["schema"] != SCHEMA:
        raise SceneError(f"schema must be {SCHEMA!r}, got {_show(doc['schema'])}")
    _scan(doc)
    errors = list(_VALIDATOR.iter_errors(doc))
    if errors:
        errors.sort(key=lambda e: (len(e.absolute_path), _PRIORITY.get(str(e.validator), 9)))
        raise SceneError(_message(errors[0], doc))


def scene_from_dict(doc: Mapping[str, Any]) -> Scene:
    """Build and validate a :class:`Scene` from its JSON document (not modified).

    Raises:
        SceneError: the document is invalid; the message names the field.
    """
    _check_document(doc)
    t, tu, rg = doc["torso"], doc["tumor"], doc["region"]
    robot = doc.get("robot", {})
    task = doc.get("task", {})
    organs = tuple(
        Organ(o["name"], o["center_m"], o["radius_m"], f"organs[{i}]")
        for i, o in enumerate(doc["organs"])
    )
    return Scene(
        name=doc["name"],
        description=doc.get("description", ""),
        torso=Torso(
            t["center_m"], t["axis"], t["alpha_zero_direction"], t["radius_m"], t["length_m"]
        ),
        organs=organs,
        tumor=Tumor(tu["center_m"], tu["contour_radius_m"], tu["plane_normal"]),
        region=Region(**rg),
        robot=RobotPlacement(**robot),
        task=TaskTiming(**task),
    )


class _DuplicateKey(ValueError):
    """Raised from inside the JSON parser for a key seen twice in one object."""


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(f"duplicate key {_show(k)}")
        out[k] = v
    return out


def _too_large(where: str, size: int) -> SceneError:
    return SceneError(
        f"{where} is too large: {size} bytes (limit {MAX_SCENE_BYTES} bytes; "
        "a scene is a few kilobytes)"
    )


def _max_depth(data: bytes) -> int:
    """Deepest nesting of ``[``/``{`` outside strings in JSON text; linear, no recursion.

    A quote opens or closes a string unless an odd run of backslashes precedes it
    (valid JSON has backslashes only inside strings; for invalid text the count may be
    off, and then the parser refuses the text or its RecursionError is reported).
    """
    b = np.frombuffer(data, dtype=np.uint8)
    if b.size == 0:
        return 0
    index = np.arange(b.size)
    # For every position, the index of the last byte at or before it that is not "\".
    last_plain = np.maximum.accumulate(np.where(b == 0x5C, -1, index))
    quotes = np.flatnonzero(b == 0x22)
    before = quotes - 1
    run = np.where(before >= 0, before - last_plain[np.maximum(before, 0)], 0)
    toggles = np.zeros(b.size, dtype=np.int8)
    toggles[quotes[run % 2 == 0]] = 1
    in_string = (np.cumsum(toggles, dtype=np.int64) & 1).astype(bool)
    step = ((b == 0x5B) | (b == 0x7B)).astype(np.int64) - ((b == 0x5D) | (b == 0x7D))
    step[in_string] = 0
    return int(np.cumsum(step).max())


def scene_from_json(text: str | bytes, source: str = "<upload>") -> Scene:
    """Parse and validate a scene document given as JSON text or UTF-8 bytes.

    What the command line (:func:`load_scene`) and the app's upload both use. Before
    parsing: at most :data:`MAX_SCENE_BYTES` of UTF-8 (a leading byte-order mark is
    allowed), nesting at most :data:`MAX_JSON_DEPTH` deep. While parsing: duplicate
    keys, ``NaN``/``Infinity`` literals and numbers that overflow a float are refused.
    Then :func:`scene_from_dict`.

    Args:
        text: the document.
        source: how messages name it, e.g. ``scene file case.json`` or an upload's name.

    Raises:
        SceneError: one line naming the source or the field.
    """
    where = _printable(str(source))
    if isinstance(text, (bytes, bytearray, memoryview)):
        data = bytes(text)
        if len(data) > MAX_SCENE_BYTES:
            raise _too_large(where, len(data))
        try:
            decoded = data.decode("utf-8")
        except UnicodeDecodeError as err:
            raise SceneError(
                f"{where} is not valid JSON: not UTF-8 text ({err.reason} at byte {err.start})"
            ) from None
    elif isinstance(text, str):
        decoded = text
        # One character is at least one byte: a long text is refused before encoding it.
        if len(decoded) > MAX_SCENE_BYTES:
            raise _too_large(where, len(decoded.encode("utf-8", "surrogatepass")))
        data = decoded.encode("utf-8", "surrogatepass")
        if len(data) > MAX_SCENE_BYTES:
            raise _too_large(where, len(data))
    else:
        raise SceneError(f"{where}: a scene must be JSON text, got {type(text).__name__}")
    decoded = decoded.removeprefix("\ufeff")
    depth = _max_depth(data)
    if depth > MAX_JSON_DEPTH:
        raise SceneError(
            f"{where} is nested too deeply: {depth} levels of lists/objects "
            f"(limit {MAX_JSON_DEPTH}; a scene nests 4 deep)"
        )
    try:
        doc = json.loads(
            decoded,
            object_pairs_hook=_no_duplicate_keys,
            parse_constant=_parse_constant,
            parse_float=_parse_float,
            parse_int=_parse_int,
        )
    except json.JSONDecodeError as err:
        raise SceneError(
            f"{where} is not valid JSON: line {err.lineno} column {err.colno}: "
            f"{json_error_text(err.msg)}"
        ) from None
    except _DuplicateKey as err:
        raise SceneError(f"{where} is not valid JSON: {err}") from None
    except RecursionError:
        # The depth scan's guess was fooled by invalid text; the parser still stopped.
        raise SceneError(
            f"{where} is nested too deeply (limit {MAX_JSON_DEPTH} levels of lists/objects)"
        ) from None
    return scene_from_dict(doc)


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file (see :func:`scene_from_json` for the limits).

    The size is checked with ``stat`` before reading, only regular files are read (not
    a FIFO that would block, nor ``/dev/zero``), and at most ``MAX_SCENE_BYTES + 1``
    bytes are ever read, in case the file grows meanwhile.

    Raises:
        SceneError: the file is missing, unreadable, too large, not JSON, or an
            invalid scene.
    """
    shown = _printable(str(path))
    where = f"scene file {shown}"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise SceneError(f"scene file not found: {shown}") from None
    except (OSError, ValueError) as err:  # ValueError: a NUL in the path
        raise SceneError(f"cannot read {where}: {getattr(err, 'strerror', None) or err}") from None
    if stat.S_ISDIR(st.st_mode):
        raise SceneError(f"{where} is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        raise SceneError(f"{where} is not a regular file")
    if st.st_size > MAX_SCENE_BYTES:
        raise _too_large(where, st.st_size)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_SCENE_BYTES + 1)
    except OSError as err:
        raise SceneError(f"cannot read {where}: {err.strerror or err}") from None
    return scene_from_json(data, where)


def default_scene_path() -> Path:
    """Path of the shipped default scene, ``assets/scenes/default.json``.

    Package data of ``portopt_core.assets``: in an installed wheel it is inside
    ``portopt_core/``, not next to it, so it is looked up, not derived from ``__file__``.
    """
    from .assets import path

    return path("scenes", "default.json")


def default_scene() -> Scene:
    """The shipped default scene (mirrors the paper's case)."""
    return load_scene(default_scene_path())
