"""Reading scene documents from JSON text and files, with the limits that keep it safe.

Before parsing: a size limit and a nesting limit; while parsing: duplicate keys,
``NaN``/``Infinity`` and overflowing numbers are refused. Then the document is checked
and built by :func:`.scene.scene_from_dict`.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SceneError
from .scene import Scene, scene_from_dict
from .values import (
    MAX_JSON_DEPTH,
    MAX_SCENE_BYTES,
    _parse_constant,
    _parse_float,
    _parse_int,
    _printable,
    _show,
    json_error_text,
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


def scene_from_json(
    text: str | bytes, source: str = "<upload>", base_dir: str | Path | None = None
) -> Scene:
    """Parse and validate a scene document given as JSON text or UTF-8 bytes.

    What :func:`load_scene` and the app's upload both use. At most :data:`MAX_SCENE_BYTES`
    of UTF-8 (a leading byte-order mark allowed), nesting at most :data:`MAX_JSON_DEPTH`;
    duplicate keys, ``NaN``/``Infinity`` and numbers that overflow a float are refused; then
    :func:`scene_from_dict`. ``source`` names the document in messages (``scene file
    case.json``, an upload's name); ``base_dir`` is where a /2 scene's relative mesh paths
    are read from.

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

    return scene_from_dict(doc, base_dir)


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
    # Mesh files are named relative to the scene file's folder.
    return scene_from_json(data, where, Path(path).resolve().parent)


def default_scene_path() -> Path:
    """Path of the shipped default scene, ``assets/scenes/default.json``.

    Package data of ``portopt_core.assets``: in an installed wheel it is inside
    ``portopt_core/``, not next to it, so it is looked up, not derived from ``__file__``.
    """
    from ..assets import path

    return path("scenes", "default.json")


def default_scene() -> Scene:
    """The shipped default scene (mirrors the paper's case)."""
    return load_scene(default_scene_path())

