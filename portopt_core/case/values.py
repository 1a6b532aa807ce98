"""Values of a scene document: limits, how values are shown in messages, and coercion.

Every message of a scene error shows the value as the user wrote it (JSON spelling,
shortened) and names the field; these helpers are shared by the schema check, the
scene's parts and the reading of files.
"""

from __future__ import annotations

import math
import re
import unicodedata
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import InputError, SceneError

#: Version tag of the scene document.
SCHEMA = "portopt.scene/1"
#: Version tag of a scene that uses any patient-anatomy field (mesh organs, skin, frame,
#: a contour polyline, ``hosts_tumor``); a /1 document still loads and means what it did.
SCHEMA_V2 = "portopt.scene/2"
#: Largest number of organs of a /2 scene (a /1 scene keeps the /1 limit, MAX_ORGANS, so
#: that every /1 file loads).
MAX_ORGANS_V2 = 16
#: Fewest and most points of a tumour contour polyline (``tumor.contour_m``).
MIN_CONTOUR_POINTS = 8
MAX_CONTOUR_POINTS = 512
#: Default whole-robot clearance margin [m] (``safety.clearance_m``): how far the arm
#: links and the IGES motor pack must stay from the table and the body (the tool shaft is
#: judged by contact, margin 0).
CLEARANCE_DEFAULT_M = 0.02
#: Largest clearance margin accepted [m]: more is a unit mistake (centimetres typed as
#: metres); 20 cm of air round every link leaves no port.
CLEARANCE_MAX_M = 0.2
#: How much farther than the clearance margin the avoidance rows start acting by default
#: [m]: the influence distance d_i = ``safety.clearance_m`` + this (issue 20's velocity
#: dampers act while a capsule is closer than d_i; ``safety.influence_m`` sets d_i itself).
INFLUENCE_DEFAULT_MARGIN_M = 0.05
#: Largest influence distance accepted [m]: beyond it the dampers would slow the arm down
#: far from anything (and more is a unit mistake).
INFLUENCE_MAX_M = 0.3
#: Default depth [m] the tool may go into an organ it must not cross
#: (``safety.organ_tolerance_m``; :mod:`portopt_core.sim.organ_check`): contact, not a crossing.
ORGAN_TOLERANCE_DEFAULT_M = 0.002
#: Largest organ tolerance accepted [m]: more is a crossing, or a unit mistake.
ORGAN_TOLERANCE_MAX_M = 0.05
#: Longest mesh path [characters].
MAX_PATH_CHARS = 1000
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


def as_positive(value: Any, name: str) -> float:
    x = _number(value, name)
    if not x > 0:
        raise SceneError(f"{name} must be > 0, got {_show(value)}")
    return x


def as_vector(value: Any, name: str) -> np.ndarray:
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
    v = as_vector(value, name)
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
