"""Atomic writes keep the old file on every failure; safe file names stay one harmless
path component whatever the user typed."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import unicodedata
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from portopt_core.files import (
    MAX_FILENAME_BYTES,
    safe_filename,
    write_json_atomic,
    write_text_atomic,
)

OLD = '{"old": "content, complete"}\n'


def leftovers(directory: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


def test_write_text_atomic_replaces_the_whole_file(tmp_path: Path) -> None:
    dest = tmp_path / "out.json"
    dest.write_text(OLD * 1000)
    write_text_atomic(dest, "new\n")
    assert dest.read_text() == "new\n"
    assert leftovers(tmp_path, {"out.json"}) == []


class _SpyList(list):
    """A list whose iteration (json.dump streams lists item by item) records how much of
    the temporary file was already on disk when the bad value came."""

    def __init__(self, items: list[Any], directory: Path) -> None:
        super().__init__(items)
        self.directory = directory
        self.temp_sizes: list[int] = []

    def __iter__(self):
        for i, item in enumerate(super().__iter__()):
            if i == len(self) - 1:
                self.temp_sizes = [
                    p.stat().st_size for p in self.directory.iterdir() if p.suffix == ".tmp"
                ]
            yield item


def test_a_value_json_cannot_write_midway_leaves_the_old_file(tmp_path: Path) -> None:
    dest = tmp_path / "out.json"
    dest.write_text(OLD)
    doc = _SpyList([{"x": 1.5, "pad": "y" * 100}] * 2000 + [object()], tmp_path)
    with pytest.raises(TypeError, match="not JSON serializable"):
        write_json_atomic(dest, {"ports": doc})
    # 200 kB were already written to the temporary file when the failure came ...
    assert len(doc.temp_sizes) == 1 and doc.temp_sizes[0] > 100_000
    # ... and the destination never saw any of it.
    assert dest.read_text() == OLD
    assert leftovers(tmp_path, {"out.json"}) == []


def test_nan_is_refused_and_the_old_file_kept(tmp_path: Path) -> None:
    dest = tmp_path / "out.json"
    dest.write_text(OLD)
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        write_json_atomic(dest, {"a": [1.0] * 10_000 + [float("nan")]})
    assert dest.read_text() == OLD
    assert leftovers(tmp_path, {"out.json"}) == []


def test_a_write_the_kernel_refuses_midway_leaves_the_old_file(tmp_path: Path) -> None:
    # A real failure after a partial write: the process may write at most 4 kB per file
    # (RLIMIT_FSIZE), so writing 100 kB fails with EFBIG part-way.
    dest = tmp_path / "out.json"
    dest.write_text(OLD)
    child = f"""
import resource, signal, sys
from portopt_core.files import write_text_atomic
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    write_text_atomic({str(dest)!r}, "x" * 100_000)
except OSError as err:
    print(err.errno)
"""
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(errno.EFBIG)
    assert dest.read_text() == OLD
    assert leftovers(tmp_path, {"out.json"}) == []


def test_a_directory_in_the_way_is_an_error_and_leaves_no_temp_file(tmp_path: Path) -> None:
    (tmp_path / "d").mkdir()
    with pytest.raises(OSError):
        write_json_atomic(tmp_path / "d", {"a": 1})
    assert leftovers(tmp_path, {"d"}) == []
    with pytest.raises(FileNotFoundError):
        write_json_atomic(tmp_path / "missing" / "o.json", {"a": 1})


def test_permissions_follow_umask_for_a_new_file_and_stay_for_a_replaced_one(
    tmp_path: Path,
) -> None:
    umask = os.umask(0o022)
    try:
        new = tmp_path / "new.json"
        write_json_atomic(new, {"a": 1})
        assert new.stat().st_mode & 0o777 == 0o644  # not mkstemp's 0o600
        kept = tmp_path / "kept.json"
        kept.write_text(OLD)
        kept.chmod(0o640)
        write_json_atomic(kept, {"a": 2})
        assert kept.stat().st_mode & 0o777 == 0o640
        assert json.loads(kept.read_text()) == {"a": 2}
    finally:
        os.umask(umask)


# ---- safe_filename ----------------------------------------------------------------------

HOSTILE_NAMES = [
    "../../etc/passwd",
    "..\\..\\windows\\system32",
    "/abs/path.json",
    "a\x00b.json",
    "line\nbreak\r.json",
    "x" * 1000 + ".json",
    "é" * 300 + ".scene.json",
    "\u202egnp.exe",  # right-to-left override: shows as "exe.png"
    "\uff0fetc\uff0fpasswd",  # full-width solidus
    "",
    ".",
    "..",
    "...",
    "-rf",
    ".hidden",
    "CON",
    "nul.json",
    "com1.scene.json",
    "a:b*c?d<e>f|g\"h'i",
    "\x1b[31mred",
    "   ",
]


def _is_safe(result: str) -> None:
    assert result and result not in (".", "..")
    assert os.path.basename(result) == result
    assert "/" not in result and "\\" not in result and "\x00" not in result
    assert result.isprintable() and " " not in result
    assert not result.startswith((".", "-"))
    assert len(result.encode("utf-8")) <= MAX_FILENAME_BYTES
    assert unicodedata.normalize("NFKC", result) == result


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_safe_filename_makes_one_harmless_path_component(name: str, tmp_path: Path) -> None:
    result = safe_filename(name)
    _is_safe(result)
    # Joined to a directory it stays in that directory, and it can really be created.
    target = (tmp_path / result).resolve()
    assert target.parent == tmp_path.resolve()
    write_text_atomic(target, "ok")
    assert target.read_text() == "ok"


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("../../etc/passwd", "etc_passwd"),
        ("default.scene.json", "default.scene.json"),
        ("Fall Müller 2024", "Fall_Müller_2024"),
        ("portopt_port_z+0.050m_a120deg.json", "portopt_port_z+0.050m_a120deg.json"),
        ("a\x00b.json", "a_b.json"),
        ("", "portopt"),
        (".", "portopt"),
        ("..", "portopt"),
        ("CON", "_CON"),
        ("nul.json", "_nul.json"),
        ("\uff0fetc", "etc"),
    ],
)
def test_safe_filename_examples(name: str, expected: str) -> None:
    assert safe_filename(name) == expected


def test_long_names_are_cut_on_a_character_boundary_keeping_the_extension() -> None:
    result = safe_filename("é" * 300 + ".json")
    assert result.endswith(".json") and set(result[:-5]) == {"é"}
    assert MAX_FILENAME_BYTES - 1 <= len(result.encode("utf-8")) <= MAX_FILENAME_BYTES
    assert safe_filename("x" * 1000) == "x" * MAX_FILENAME_BYTES


@settings(derandomize=True, database=None, max_examples=500, deadline=2000)
@given(name=st.text(max_size=300))
def test_safe_filename_is_safe_for_any_text(name: str) -> None:
    _is_safe(safe_filename(name))
