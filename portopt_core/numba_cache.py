"""A writable numba cache before any ``@njit(cache=True)`` of portopt is decorated.

Import this module first in every module that compiles with ``cache=True``
(:mod:`portopt_core.sim.step_kernel`, :mod:`portopt_core.case.sdf`).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import platformdirs
from numba.core import config as _numba_config

#: Folders whose modules compile with cache=True (numba caches next to the source).
_COMPILED_DIRS = tuple(Path(__file__).parent / d for d in ("case", "clearance", "sim"))


def _writable(d: Path) -> bool:
    """Whether files can be created in ``d`` (made if missing), tested as numba does."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=d).close()
    except OSError:
        return False
    return True


def _give_numba_a_cache_dir() -> None:
    """Point numba at a writable cache when the installed package's folder is read-only.

    cache=True stores next to this file; numba's only fallback is the user's cache
    directory, and with that unwritable too (a read-only install and home, e.g. a
    container's worker) every ``@njit(cache=True)`` below raised "no locator available"
    at import and nothing could simulate. Then: portopt's user cache directory, else a
    new private temporary one (never a fixed shared path: a cache is loaded as code).
    """
    # numba.core.config sets its options at import from the environment (no stubs).
    usual = all(_writable(d / "__pycache__") for d in _COMPILED_DIRS)
    if _numba_config.CACHE_DIR or usual:  # type: ignore[attr-defined]
        return  # NUMBA_CACHE_DIR set by the user, or the usual place works
    user = Path(platformdirs.user_cache_dir("portopt")) / "numba"
    _numba_config.CACHE_DIR = (  # type: ignore[attr-defined]
        str(user) if _writable(user) else tempfile.mkdtemp(prefix="portopt-numba-")
    )


_give_numba_a_cache_dir()


def drop_stale_cache(cache_of: Path, sources: Sequence[Path]) -> None:
    """Delete the numba cache files of module ``cache_of`` when a module it inlines changed.

    numba invalidates a cached function only when its *own* source file changes; a kernel
    that inlines another module's function (the step and the capsule distances inline
    ``case/sdf.py``'s ``sample_packed``) would silently keep its stale compiled code in
    ``__pycache__``. The hash of ``sources`` is recorded next to the cache; when it
    differs, the module's cache files go. Installed copies never change, so this only
    matters in a working tree.
    """
    import hashlib

    cache = cache_of.parent / "__pycache__"
    digest = hashlib.sha256()
    for src in sources:
        try:
            digest.update(src.read_bytes())
        except OSError:
            return
    stamp = cache / f"{cache_of.stem}.sources.sha256"
    want = digest.hexdigest()
    try:
        if stamp.read_text() == want:
            return
    except OSError:
        pass
    try:
        for f in cache.glob(f"{cache_of.stem}.*.nb[ic]"):
            f.unlink(missing_ok=True)
        stamp.write_text(want)
    except OSError:
        return  # a read-only install: nothing was compiled there, nothing to drop


_HERE = Path(__file__).parent
# The step inlines sdf.py (the stamp keeps its own file too, as it always has).
drop_stale_cache(
    _HERE / "sim" / "step_kernel.py",
    [_HERE / "sim" / "step_kernel.py", _HERE / "case" / "sdf.py"],
)
