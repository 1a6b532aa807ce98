"""numba_cache.drop_stale_cache: a kernel's cache goes when a module it inlines changes
(numba itself only watches the kernel's own file)."""

from __future__ import annotations

from pathlib import Path

from portopt_core.numba_cache import drop_stale_cache


def test_the_cache_goes_when_an_inlined_source_changes_and_stays_otherwise(tmp_path: Path):
    kernel, inlined = tmp_path / "kernel.py", tmp_path / "inlined.py"
    kernel.write_text("x = 1\n")
    inlined.write_text("y = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    other = cache / "other.f-1.py311.nbi"
    other.write_bytes(b"")

    def compiled() -> Path:
        f = cache / "kernel.step-10.py311.nbi"
        f.write_bytes(b"")
        return f

    f = compiled()
    drop_stale_cache(kernel, [inlined])  # no stamp yet: dropped, stamp written
    assert not f.exists() and (cache / "kernel.sources.sha256").is_file()
    f = compiled()
    drop_stale_cache(kernel, [inlined])  # nothing changed: kept
    assert f.exists()
    inlined.write_text("y = 2\n")
    drop_stale_cache(kernel, [inlined])  # the inlined module changed: dropped
    assert not f.exists() and other.exists()  # another module's cache is not touched
