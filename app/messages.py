"""The engine's messages said in the page's terms, and what changed between two cases.

The engine (``portopt_core.case.scene``) names fields by their document path and speaks in
metres, as the command line must. A surgeon reading the page wants the organ's name,
what is wrong, and the units on screen (the region is in cm and degrees). :func:`plain`
rewrites the messages it knows and always keeps the engine's field path after the
plain text, so an engineer can still find the field; a message it does not know is
shown as the engine wrote it (nothing is hidden).
"""

from __future__ import annotations

import math
import re

import numpy as np

from portopt_core.case.anatomy import MeshOrgan
from portopt_core.case.scene import Organ, Scene

#: Region fields: (what the page calls it, unit on screen, factor from the document's unit).
REGION_FIELDS = {
    "z_min_m": ("z from", "cm", 100.0),
    "z_max_m": ("z to", "cm", 100.0),
    "z_step_m": ("z step", "cm", 100.0),
    "alpha_min_deg": ("α from", "°", 1.0),
    "alpha_max_deg": ("α to", "°", 1.0),
    "alpha_step_deg": ("α step", "°", 1.0),
}

#: Python's JSON parser messages in plain words (the engine quotes them verbatim; one of
#: them, "Unterminated string starting at", reads as if it were cut off).
_JSON = {
    "Unterminated string (it starts there)": "a text in quotes is never closed; it starts",
    "Expecting ',' delimiter": "a comma is missing",
    "Expecting ':' delimiter": "a colon is missing after a key",
    "Expecting property name enclosed in double quotes": "a key is not in double quotes",
    "Expecting value": "a value is missing or is not JSON",
    "Extra data": "there is more text after the end of the scene",
    "Invalid control character at": "a text in quotes holds a line break or control character",
    "Invalid \\escape": "a text in quotes holds an invalid backslash escape",
}

_NUM = r"[-+]?(?:\d+\.?\d*(?:[eE][-+]?\d+)?|inf|nan|Infinity|NaN)"


def _g(x: float, unit: str) -> str:
    """A number as the page shows it: up to 4 significant digits, then its unit."""
    if not math.isfinite(x):
        return str(x)
    sep = "" if unit == "°" else " "
    return f"{x:.4g}{sep}{unit}"


def _f(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        return math.nan


def organ_label(scene: Scene | None, i: int) -> str:
    """``kidney_right`` → ``right kidney``; other names with underscores as spaces."""
    if scene is None or not 0 <= i < len(scene.organs):
        return f"organ {i + 1}"
    return pretty_name(scene.organs[i].name)


def pretty_name(name: str) -> str:
    parts = name.replace("-", "_").split("_")
    if len(parts) == 2 and parts[1] in ("left", "right"):
        return f"{parts[1]} {parts[0]}"
    return " ".join(parts)


def _thing(path: str, scene: Scene | None) -> str | None:
    """What the page calls the field at a document path (None: not a field it edits)."""
    m = re.fullmatch(r"organs\[(\d+)\]\.(center_m|radius_m|name|offset_m|field_extent_m)", path)
    if m:
        organ = organ_label(scene, int(m.group(1)))
        return {
            "center_m": f"{organ} centre",
            "radius_m": f"{organ} δ",
            "offset_m": f"{organ} position",
            "field_extent_m": f"{organ} δ",
        }.get(m.group(2), f"{organ} name")
    return {
        "tumor.center_m": "tumour centre",
        "tumor.contour_radius_m": "tumour contour radius",
        "tumor.plane_normal": "cutting plane normal",
        "torso.radius_m": "torso radius",
        "torso.length_m": "torso length",
    }.get(path)


def plain(message: str, scene: Scene | None = None) -> str:
    """``message`` (an engine SceneError text) said in the page's terms, path last.

    ``scene`` names the organs (by their index in the message).
    """
    msg = message.strip()
    # ---- JSON syntax of an uploaded file: "NAME is not valid JSON: line L column C: MSG"
    m = re.fullmatch(r"(.*) is not valid JSON: line (\d+) column (\d+): (.*)", msg)
    if m:
        what = _JSON.get(m.group(4).strip(), m.group(4).strip())
        return (
            f"{m.group(1)} is not a valid scene file: {what} at line {m.group(2)}, "
            f"column {m.group(3)}."
        )
    # ---- region: one field against a bound
    m = re.fullmatch(r"region\.(\w+) must be > 0, got (\S+)", msg)
    if m and m.group(1) in REGION_FIELDS:
        name, unit, k = REGION_FIELDS[m.group(1)]
        return (
            f"{name} must be larger than 0 {unit}; {_g(_f(m.group(2)) * k, unit)} is refused "
            f"(region.{m.group(1)})."
        )
    m = re.fullmatch(
        rf"region\.(\w+) \(({_NUM})\) must not be larger than the span .*? \(({_NUM})\).*", msg
    )
    if m and m.group(1) in REGION_FIELDS:
        name, unit, k = REGION_FIELDS[m.group(1)]
        axis = name.split()[0]
        return (
            f"{name} {_g(_f(m.group(2)) * k, unit)} is larger than the {axis} range it divides "
            f"({_g(_f(m.group(3)) * k, unit)}): choose a smaller step or a wider range "
            f"(region.{m.group(1)})."
        )
    m = re.fullmatch(rf"region: (\w+) \(({_NUM})\) must be <= (\w+) \(({_NUM})\)", msg)
    if m and m.group(1) in REGION_FIELDS and m.group(3) in REGION_FIELDS:
        lo, unit, k = REGION_FIELDS[m.group(1)]
        hi = REGION_FIELDS[m.group(3)][0]
        return (
            f"{lo} {_g(_f(m.group(2)) * k, unit)} is beyond {hi} {_g(_f(m.group(4)) * k, unit)}: "
            f"the range must run from the lower to the higher value (region.{m.group(1)})."
        )
    m = re.fullmatch(
        rf"region\.(z_m\w+) \(({_NUM})\) must be within the torso's half length ({_NUM}).*", msg
    )
    if m and m.group(1) in REGION_FIELDS:
        name, unit, k = REGION_FIELDS[m.group(1)]
        half = _f(m.group(3)) * 100
        return (
            f"{name} {_g(_f(m.group(2)) * k, unit)} is off the torso: ports lie on it, between "
            f"{_g(-half, 'cm')} and {_g(half, 'cm')} (region.{m.group(1)})."
        )
    m = re.fullmatch(r"region: (\S+) ports is too many \(limit (\d+)\).*", msg)
    if m:
        return (
            f"this region has {m.group(1)} candidate ports, more than a search takes "
            f"({m.group(2)}): use larger steps or a smaller range (region)."
        )
    m = re.fullmatch(r"region: alpha span .*\((\S+)\) must be < 360 degrees", msg)
    if m:
        return f"the α range spans {m.group(1)}°: it must be less than a full turn (region)."
    m = re.fullmatch(r"region\.(\w+) must be within (\S+)\.\.(\S+) degrees, got (\S+)", msg)
    if m and m.group(1) in REGION_FIELDS:
        name = REGION_FIELDS[m.group(1)][0]
        return f"{name} {m.group(4)}° is outside {m.group(2)}…{m.group(3)}° (region.{m.group(1)})."
    # ---- ports on a skin mesh, mesh organs moved where a body does not hold them
    said = _anatomy(msg, scene)
    if said:
        return said
    # ---- case fields
    m = re.fullmatch(
        r"(\S+) \(([^)]*)\) must lie inside the torso cylinder "
        rf"\(it is ({_NUM}) m from the axis, radius ({_NUM}) m; ({_NUM}) m along the axis, "
        rf"half length ({_NUM}) m\)",
        msg,
    )
    if m and _thing(m.group(1), scene):
        thing = _thing(m.group(1), scene)
        r, radius = _f(m.group(3)), _f(m.group(4))
        z, half = _f(m.group(5)), _f(m.group(6))
        why = []
        if r > radius:
            why.append(
                f"{_g(r * 100, 'cm')} from the torso's axis, the torso's radius is "
                f"{_g(radius * 100, 'cm')}"
            )
        if abs(z) > half:
            why.append(
                f"{_g(z * 100, 'cm')} along the torso, which ends at ±{_g(half * 100, 'cm')}"
            )
        detail = "; ".join(why) or "on the torso's boundary"
        return (
            f"{thing} ({m.group(2)}) m is outside the patient's torso: it is {detail} "
            f"({m.group(1)})."
        )
    m = re.fullmatch(r"tumor\.contour_radius_m \((\S+)\): the contour must lie inside .*", msg)
    if m:
        return (
            f"the tumour contour (radius {_g(_f(m.group(1)) * 100, 'cm')}) reaches outside "
            "the torso (tumor.contour_radius_m)."
        )
    m = re.fullmatch(r"(\S+) must be > 0, got (\S+)", msg)
    if m and _thing(m.group(1), scene):
        return (
            f"{_thing(m.group(1), scene)} must be larger than 0 m; {m.group(2)} m is refused "
            f"({m.group(1)})."
        )
    m = re.fullmatch(r"(\S+) must be (<=|>=) (\S+), got (\S+)( \(units: metres\))?", msg)
    if m and _thing(m.group(1), scene):
        word = "at most" if m.group(2) == "<=" else "at least"
        return (
            f"{_thing(m.group(1), scene)} must be {word} {m.group(3)} m; {m.group(4)} m is "
            f"refused ({m.group(1)})."
        )
    m = re.fullmatch(r"(\S+) must not be the zero vector.*", msg)
    if m and _thing(m.group(1), scene):
        return f"{_thing(m.group(1), scene)} must not be (0, 0, 0) ({m.group(1)})."
    m = re.fullmatch(r"(\S+?)(?:\[\d\])? must be a finite number, got (\S+)", msg)
    if m and _thing(m.group(1), scene):
        return f"{_thing(m.group(1), scene)} must be a number, not {m.group(2)} ({m.group(1)})."
    return msg


def _organ_at(scene: Scene | None, index: str, name: str | None = None) -> str:
    """The page's name of organ ``index`` (a string of digits), else of ``name``."""
    i = int(index)
    if scene is not None and 0 <= i < len(scene.organs):
        return organ_label(scene, i)
    return pretty_name(name) if name else f"organ {i + 1}"


def _anatomy(msg: str, scene: Scene | None) -> str | None:
    """Messages of a /2 case (skin rays, mesh organs, the tumour's host) in plain words."""
    m = re.fullmatch(
        rf"skin: the ray from the torso axis at z ({_NUM}) cm along alpha ({_NUM}) deg "
        r"does not leave the skin mesh.*",
        msg,
    )
    if m:
        return (
            f"no skin here: the line out from the torso axis at z {_f(m.group(1)):+.1f} cm, "
            f"α {_f(m.group(2)):g}° never comes out through the patient's skin, so there "
            "is no port to place (skin.mesh)."
        )
    m = re.fullmatch(
        rf"organs\[(\d+)\]\.mesh .*?: the organ's centre \(([^)]*)\) m lies (outside the skin|"
        rf"more than ({_NUM}) cm outside the torso cylinder).*",
        msg,
    )
    if m:
        where = "the patient's skin" if m.group(3) == "outside the skin" else "the torso"
        return (
            f"{_organ_at(scene, m.group(1))} would lie outside {where} (its centre "
            f"({m.group(2)}) m): move it back into the body (organs[{m.group(1)}])."
        )
    m = re.fullmatch(
        r"organs\[(\d+)\]\.offset_m \(([^)]*)\) m puts the centre of .*? at \(([^)]*)\) m, "
        r"(outside the skin|more than .* outside the torso cylinder) \(without the offset.*",
        msg,
    )
    if m:
        where = "the patient's skin" if m.group(4) == "outside the skin" else "the torso"
        return (
            f"{_organ_at(scene, m.group(1))} would lie outside {where} (its centre would be "
            f"at ({m.group(3)}) m): move it back into the body (organs[{m.group(1)}].offset_m)."
        )
    m = re.fullmatch(
        rf"tumor\.center_m \(([^)]*)\) lies ({_NUM}) cm inside organs\[(\d+)\] (\S+), "
        r"which does not host it.*",
        msg,
    )
    if m:
        organ = _organ_at(scene, m.group(3), m.group(4))
        return (
            f"the tumour centre would lie {_f(m.group(2)):.1f} cm inside the {organ}, which "
            "does not carry it: the tool would have to pass through it; move the organ or "
            f"the tumour (tumor.center_m, organs[{m.group(3)}])."
        )
    m = re.fullmatch(
        rf"organs\[(\d+)\]\.hosts_tumor: the tumour centre is ({_NUM}) cm from (\S+)'s "
        rf"surface; a host organ carries the tumour \(within ({_NUM}) cm\)",
        msg,
    )
    if m:
        organ = _organ_at(scene, m.group(1), m.group(3))
        return (
            f"the {organ} carries the tumour, so the tumour must stay within "
            f"{_f(m.group(4)):g} cm of its surface; it would be {_f(m.group(2)):.1f} cm away "
            f"(organs[{m.group(1)}].hosts_tumor)."
        )
    m = re.fullmatch(r"tumor\.center_m \(([^)]*)\) must lie inside the skin", msg)
    if m:
        return (
            f"the tumour centre ({m.group(1)}) m would lie outside the patient's skin "
            "(tumor.center_m)."
        )
    m = re.fullmatch(r"(tumor\.contour_m|tumor\.contour_radius_m): the contour must lie inside "
                     r"the skin", msg)  # fmt: skip
    if m:
        return f"the tumour contour would reach outside the patient's skin ({m.group(1)})."
    return None


def _vec(v) -> str:
    return "(" + ", ".join(f"{float(x):.4g}" for x in v) + ")"


def case_changes(old: Scene, new: Scene) -> list[str]:
    """What differs between two cases, in the page's words (``[]``: the same case).

    The region is reported as one item; the case proper (organs, tumour, torso, robot,
    task) item by item, so that a message can say what was changed.
    """
    out: list[str] = []
    if [o.name for o in old.organs] != [o.name for o in new.organs]:
        out.append("the organs")
    else:
        for i, (a, b) in enumerate(zip(old.organs, new.organs, strict=True)):
            name = organ_label(new, i)
            if isinstance(a, MeshOrgan) != isinstance(b, MeshOrgan):
                out.append(f"{name} (sphere ↔ mesh)")
                continue
            if isinstance(a, MeshOrgan) and isinstance(b, MeshOrgan):
                if a.data.sha256 != b.data.sha256 or a.units != b.units:
                    out.append(f"{name} mesh")
                elif not (a.center_m == b.center_m).all():
                    mm = (b.offset_m - a.offset_m) * 1e3
                    out.append(
                        f"{name} moved by ({', '.join(f'{x:.1f}' for x in mm)}) mm, centre "
                        f"{_vec(a.center_m)} → {_vec(b.center_m)} m"
                    )
                if a.field_extent_m != b.field_extent_m:
                    out.append(f"{name} δ {a.field_extent_m:.4g} → {b.field_extent_m:.4g} m")
                if a.hosts_tumor != b.hosts_tumor:
                    out.append(f"{name} carries the tumour: {a.hosts_tumor} → {b.hosts_tumor}")
                continue
            if not (a.center_m == b.center_m).all():
                out.append(f"{name} centre {_vec(a.center_m)} → {_vec(b.center_m)} m")
            if isinstance(a, Organ) and isinstance(b, Organ) and a.radius_m != b.radius_m:
                out.append(f"{name} δ {a.radius_m:.4g} → {b.radius_m:.4g} m")
    ta, tb = old.tumor, new.tumor
    if not (ta.center_m == tb.center_m).all():
        out.append(f"tumour centre {_vec(ta.center_m)} → {_vec(tb.center_m)} m")
    if (ta.contour_m is None) != (tb.contour_m is None) or (
        ta.contour_m is not None
        and tb.contour_m is not None
        and not np.array_equal(ta.contour_m - ta.center_m, tb.contour_m - tb.center_m)
    ):
        out.append("the tumour contour")
    elif ta.contour_radius_m != tb.contour_radius_m:
        out.append(f"tumour contour radius {ta.contour_radius_m:.4g} → {tb.contour_radius_m:.4g} m")
    if not (ta.plane_normal == tb.plane_normal).all():
        out.append(f"cutting plane normal {_vec(ta.plane_normal)} → {_vec(tb.plane_normal)}")
    if old.torso != new.torso:
        out.append("the torso")
    if old.skin != new.skin:
        out.append("the skin mesh")
    if not _same_frame(old, new):
        out.append("the mesh frame (frame.to_base)")
    if old.robot != new.robot:
        out.append("the robot's placement")
    if old.task != new.task:
        out.append("the task timing")
    if old.name != new.name and not out:
        out.append(f"the case name ({old.name} → {new.name})")
    if old.region != new.region:
        out.append("the permitted region")
    return out


def _same_frame(a: Scene, b: Scene) -> bool:
    fa, fb = a.frame_to_base, b.frame_to_base
    if fa is None or fb is None:
        return fa is None and fb is None
    return bool(np.array_equal(fa, fb))
