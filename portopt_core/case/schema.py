"""The JSON Schema of scene documents (structure and single-field bounds) and its messages.

Upper bounds catch unit mistakes (centimetres typed where metres are expected): a 1 m
torso radius is no patient. The meaning of the values (geometry, files) is checked by
:mod:`.scene` once the structure is right.
"""

from __future__ import annotations

import copy
import difflib
import math
from collections.abc import Mapping, Sequence
from typing import Any

import jsonschema

from ..errors import SceneError
from .values import (
    _MAX_LIST_ITEMS,
    _NON_FINITE_WORDS,
    ALPHA_LIMIT_DEG,
    CLEARANCE_MAX_M,
    INFLUENCE_MAX_M,
    MAX_CONTOUR_POINTS,
    MAX_DESCRIPTION_CHARS,
    MAX_NAME_CHARS,
    MAX_ORGANS,
    MAX_ORGANS_V2,
    MAX_PATH_CHARS,
    MAX_POSITION_M,
    MIN_CONTOUR_POINTS,
    ORGAN_TOLERANCE_MAX_M,
    SCHEMA,
    SCHEMA_V2,
    _BadNumber,
    _field_of,
    _is_vec_item,
    _path,
    _show,
    _unit_hint,
    _where,
)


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
            # In /1 too (not a /2 field): the margin applies to every scene.
            "safety": _obj(
                {
                    "clearance_m": _num(
                        "least distance [m] of the arm links and the IGES motor pack to the "
                        "table and the body (default 0.02; the tool shaft: by contact)",
                        minimum=0,
                        maximum=CLEARANCE_MAX_M,
                    ),
                    "influence_m": _num(
                        "influence distance [m] of the avoidance rows: they act while an arm "
                        "capsule is closer than this to the table or the body (default "
                        "clearance_m + 0.05; must be > clearance_m)",
                        exclusiveMinimum=0,
                        maximum=INFLUENCE_MAX_M,
                    ),
                    "organ_tolerance_m": _num(
                        "how deep [m] the tool may go into an organ that is not displaceable "
                        "(default 0.002)",
                        minimum=0,
                        maximum=ORGAN_TOLERANCE_MAX_M,
                    ),
                },
                [],
                "how close the robot may come to the table and the patient",
            ),
        },
        ["schema", "name", "torso", "organs", "tumor", "region"],
        "a portopt scene",
    ),
}


def _mesh_ref(description: str) -> dict[str, Any]:
    return {
        "type": "string",
        "minLength": 1,
        "maxLength": MAX_PATH_CHARS,
        "description": description,
    }


def _sha() -> dict[str, Any]:
    return {
        "type": "string",
        "pattern": "^[0-9a-f]{64}$",
        "description": "sha256 of the mesh file (written by portopt; checked on reading)",
    }


def _units() -> dict[str, Any]:
    return {"type": "string", "description": "unit of the mesh file's coordinates: m or mm"}


def _v2_schema(v1: dict[str, Any]) -> dict[str, Any]:
    """The /2 schema: /1 plus mesh organs, a skin, a frame and a contour polyline.

    An organ item allows the fields of both kinds; which kind it is (a sphere needs
    ``center_m`` and ``radius_m``, a mesh ``mesh``) is checked when it is built, where the
    message can say which field is missing for which kind.
    """
    doc = copy.deepcopy(v1)
    doc["$id"] = "https://portopt.invalid/schemas/portopt.scene-2.json"
    props = doc["properties"]
    props["schema"] = {"const": SCHEMA_V2, "description": "document version tag"}
    organs = props["organs"]
    organs["maxItems"] = MAX_ORGANS_V2
    organs["description"] = "organs to avoid: spheres or closed surface meshes"
    item = organs["items"]
    item["required"] = ["name"]
    item["description"] = "one organ: a sphere (center_m, radius_m) or a mesh (mesh, ...)"
    item["properties"].update(
        {
            "mesh": _mesh_ref("STL/OBJ/PLY/GLB file; relative to the scene file"),
            "units": _units(),
            "field_extent_m": _num(
                "extent δ of the repulsive field [m] (default 0.05)",
                exclusiveMinimum=0,
                maximum=0.5,
            ),
            "offset_m": _vec3(
                "translation of the mesh [m], base frame, after frame.to_base", MAX_POSITION_M
            ),
            "hosts_tumor": {
                "type": "boolean",
                "description": "the organ carries the tumour: its field fades near the contour",
            },
            "displaceable": {
                "type": "boolean",
                "description": "the surgeon may push it aside (bowel): crossing it is a "
                "warning, not infeasible",
            },
            "sha256": _sha(),
        }
    )
    props["table"] = _obj(
        {
            "top_m": _num(
                "height [m] of the operating table's top along the body's anterior "
                "direction (default: posed from the human model)",
                minimum=-MAX_POSITION_M,
                maximum=MAX_POSITION_M,
            )
        },
        ["top_m"],
        "where the operating table's top is (written by an import with --ct)",
    )
    props["skin"] = _obj(
        {
            "mesh": _mesh_ref("the body surface: STL/OBJ/PLY/GLB"),
            "units": _units(),
            "sha256": _sha(),
            "scanned_z_m": {
                "type": "array",
                "description": "[z_lo, z_hi] along the torso axis from its centre [m] where "
                "the skin is the scan's; beyond, it is extrapolated (a short scan's ends swept)",
                "items": {"type": "number"},
                "minItems": 2,
                "maxItems": 2,
            },
        },
        ["mesh"],
        "the patient's skin: ports lie where the ray from the torso axis leaves it",
    )
    row = {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4}
    props["frame"] = _obj(
        {
            "to_base": {
                "type": "array",
                "description": "rigid 4x4, row-major: mesh coordinates (after units) to base",
                "items": row,
                "minItems": 4,
                "maxItems": 4,
            }
        },
        ["to_base"],
        "where the mesh files' coordinates are",
    )
    span = {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 3,
        "maxItems": 3,
    }
    props["robot"]["properties"]["base_grid"] = _obj(
        {
            "dx_m": dict(span, description="[min, max, step] of the base's offset along "
                         "world x [m] (the floor)"),
            "dy_m": dict(span, description="[min, max, step] of the base's offset along "
                         "world y [m] (the floor)"),
            "dyaw_deg": dict(span, description="[min, max, step] of the base's turn about "
                             "the world's vertical [deg]"),
        },  # fmt: skip
        [],
        "candidate bases searched with the ports: offsets from base_xyz_m / base_rpy_deg",
    )
    tumor = props["tumor"]
    tumor["required"] = ["center_m"]
    tumor["properties"]["contour_m"] = {
        "type": "array",
        "description": "closed 3-D polyline of the contour to cut [m] (instead of a radius)",
        "items": _vec3("a contour point [m]", MAX_POSITION_M),
        "minItems": MIN_CONTOUR_POINTS,
        "maxItems": MAX_CONTOUR_POINTS,
    }
    return doc


SCHEMA_JSON_V2: dict[str, Any] = _v2_schema(SCHEMA_JSON)

_VALIDATORS = {
    SCHEMA: jsonschema.Draft202012Validator(SCHEMA_JSON),
    SCHEMA_V2: jsonschema.Draft202012Validator(SCHEMA_JSON_V2),
}
_SCHEMAS = {SCHEMA: SCHEMA_JSON, SCHEMA_V2: SCHEMA_JSON_V2}
jsonschema.Draft202012Validator.check_schema(SCHEMA_JSON)
jsonschema.Draft202012Validator.check_schema(SCHEMA_JSON_V2)


def _scan(doc: Any, root: Mapping[str, Any] = SCHEMA_JSON) -> None:
    """Refuse non-finite numbers and over-long lists in the known fields of ``doc``.

    Runs before the JSON Schema (whose cost grows with every list it walks, and which
    would take a NaN for a number), walking the document alongside the schema:
    unknown keys are not entered, the schema refuses them by name. Iterative (a nested
    Python object may be deeper than the recursion limit).
    """
    stack: list[tuple[Any, list[str | int], Mapping[str, Any]]] = [(doc, [], root)]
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
            longest = max(_MAX_LIST_ITEMS, int(schema.get("maxItems", 0)))
            if longest > _MAX_LIST_ITEMS and len(value) > longest:
                raise SceneError(
                    f"{_path(parts)} must be a list of at most {longest} items, got {len(value)}"
                )
            if len(value) > longest:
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
            most = MAX_ORGANS_V2 if doc.get("schema") == SCHEMA_V2 else MAX_ORGANS
            bound = "at least 1 organ" if kind == "minItems" else f"at most {most} organs"
            return f"organs must hold {bound}, got {len(value)}"
        if schema.get("maxItems") == 3:
            return f"{name} must have 3 values, got {len(value)}"
        word = "at least" if kind == "minItems" else "at most"
        return f"{name} must have {word} {err.validator_value} items, got {len(value)}"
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
    if kind == "pattern":  # only a mesh entry's sha256 has one
        return f"{name} must be a sha256: 64 hex digits 0-9a-f, got {_show(value)}"
    return f"{name or 'scene document'}: {err.message}"


#: Keys that exist only in /2 documents, where they may appear.
_V2_TOP_KEYS = ("frame", "skin", "table")
_V2_ORGAN_KEYS = (
    "mesh", "units", "field_extent_m", "offset_m", "hosts_tumor", "displaceable", "sha256",
)  # fmt: skip


def _v2_field(doc: Mapping[str, Any]) -> str | None:
    """The first /2-only field a document uses (``organs[1].mesh``), or None."""
    for key in _V2_TOP_KEYS:
        if key in doc:
            return key
    organs = doc.get("organs")
    if isinstance(organs, list) and len(organs) <= _MAX_LIST_ITEMS:  # longer: refused later
        for i, organ in enumerate(organs):
            if isinstance(organ, Mapping):
                for key in _V2_ORGAN_KEYS:
                    if key in organ:
                        return f"organs[{i}].{key}"
    tumor = doc.get("tumor")
    if isinstance(tumor, Mapping) and "contour_m" in tumor:
        return "tumor.contour_m"
    robot = doc.get("robot")
    if isinstance(robot, Mapping) and "base_grid" in robot:
        return "robot.base_grid"
    return None


def _check_document(doc: Any) -> None:
    if not isinstance(doc, Mapping):
        raise SceneError(f"scene document must be a JSON object, got {_show(doc)}")
    if "schema" not in doc:
        raise SceneError("missing key 'schema' at top level")
    version = doc["schema"]
    if not isinstance(version, str) or version not in _VALIDATORS:
        raise SceneError(f"schema must be {SCHEMA!r} or {SCHEMA_V2!r}, got {_show(doc['schema'])}")
    # A /2 field in a /1 document: say which tag it needs, not "unknown key".
    v2 = _v2_field(doc) if version == SCHEMA else None
    if v2 is not None:
        raise SceneError(
            f'{v2} is a {SCHEMA_V2} field, but the document says "schema": "{SCHEMA}" '
            f'(set "schema": "{SCHEMA_V2}" to use meshes, a skin, a frame, a contour '
            "polyline, hosts_tumor, displaceable or a table)"
        )
    _scan(doc, _SCHEMAS[version])
    errors = list(_VALIDATORS[version].iter_errors(doc))
    if errors:
        errors.sort(key=lambda e: (len(e.absolute_path), _PRIORITY.get(str(e.validator), 9)))
        raise SceneError(_message(errors[0], doc))
