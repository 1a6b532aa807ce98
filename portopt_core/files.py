"""Writing files safely: atomic replacement, and file names made from user data.

Every file portopt writes goes through :func:`write_text_atomic` (or
:func:`write_json_atomic`): the content goes to a temporary file in the destination's
directory, is flushed and fsync'ed, and only then renamed over the destination with
:func:`os.replace` (atomic on POSIX and on Windows within one volume). A crash, a full
disk or an unserialisable value part-way through therefore never leaves a truncated
file behind: the destination holds either its old content or the whole new one.

:func:`safe_filename` turns a name taken from user data (a scene's ``name``, a port's
label) into one path component that cannot climb out of a directory, hide itself, hold
control characters or collide with a reserved device name.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import unicodedata
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["MAX_FILENAME_BYTES", "safe_filename", "write_json_atomic", "write_text_atomic"]

#: Longest name :func:`safe_filename` returns, in UTF-8 bytes; well under the 255 bytes
#: most file systems allow, leaving room for a browser's " (1)" or a temp suffix.
MAX_FILENAME_BYTES = 120

# Device names Windows reserves in any directory, with or without an extension.
_RESERVED = re.compile(r"^(con|prn|aux|nul|com[0-9¹²³]|lpt[0-9¹²³])(\..*)?$", re.IGNORECASE)
_KEEP = frozenset("._-+")


def _replaced_mode(path: Path) -> int | None:
    """Permission bits of the file being replaced, or None when there is none.

    A new file is created with 0o666 and the kernel applies the process umask, as
    ``open(path, "w")`` would; a replaced file keeps its own bits.
    """
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        return None


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str, encoding: str | None) -> Iterator[IO[Any]]:
    """Yield a file open on a temporary sibling of ``path``; rename it over ``path`` on success.

    On any exception the temporary file is removed and the destination left untouched.
    """
    dest = Path(path)
    directory = dest.parent
    keep_mode = _replaced_mode(dest)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    # A short random name (not derived from the destination's, which may be near the
    # file system's name length limit); O_EXCL so two writers never share one.
    while True:
        tmp = directory / f".portopt-{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        break
    try:
        if keep_mode is not None and hasattr(os, "fchmod"):
            os.fchmod(fd, keep_mode)
        with open(fd, mode, encoding=encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_directory(directory)


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text_atomic(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Replace the file at ``path`` with ``text``, atomically (temp file + fsync + rename).

    Raises:
        OSError: the directory is not writable, the disk is full, ...; ``path`` is unchanged.
    """
    with atomic_open(path, "w", encoding) as f:
        f.write(text)


def write_json_atomic(path: str | os.PathLike[str], doc: Any, indent: int | None = 1) -> None:
    """Write ``doc`` as strict JSON (NaN and Infinity refused) to ``path``, atomically.

    The document is streamed into the temporary file, so a value that cannot be
    serialised deep inside it fails after part of it was written: the destination is
    still untouched.

    Raises:
        TypeError, ValueError: ``doc`` is not strict JSON; OSError: as for
        :func:`write_text_atomic`. In every case ``path`` keeps its old content.
    """
    with atomic_open(path, "w", "utf-8") as f:
        json.dump(doc, f, indent=indent, allow_nan=False)
        f.write("\n")


def safe_filename(name: str, default: str = "portopt", max_bytes: int = MAX_FILENAME_BYTES) -> str:
    """One safe path component made from ``name`` (e.g. a scene's ``name`` + ``.json``).

    Unicode is NFKC-normalised (so a full-width solidus becomes ``/``), then every
    character that is not a letter, a digit or one of ``. _ - +`` becomes ``_`` (path
    separators, NUL and other control or format characters, spaces, quotes, ``:*?<>|``);
    runs of ``_`` are merged; leading and trailing dots, dashes and underscores go (no
    hidden files, no ``..``, no option-like names). Windows device names (``CON``,
    ``nul.json``, ...) get a leading ``_``. The result is cut to ``max_bytes`` UTF-8
    bytes, keeping a short extension. An empty result gives ``default``.
    """
    text = unicodedata.normalize("NFKC", str(name))
    chars = [c if (c.isalnum() or c in _KEEP) else "_" for c in text]
    cleaned = re.sub(r"_+", "_", "".join(chars)).strip("._-")
    if not cleaned:
        cleaned = default
    if _RESERVED.match(cleaned):
        cleaned = "_" + cleaned
    if len(cleaned.encode("utf-8")) > max_bytes:
        stem, dot, ext = cleaned.rpartition(".")
        suffix = "." + ext if dot and stem and len(ext.encode("utf-8")) <= 16 else ""
        base = stem if suffix else cleaned
        budget = max_bytes - len(suffix.encode("utf-8"))
        # Cut whole characters, never half of a multi-byte one.
        base = base.encode("utf-8")[:budget].decode("utf-8", "ignore").rstrip("._-")
        cleaned = (base or default) + suffix
    return cleaned
