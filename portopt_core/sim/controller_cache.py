"""Whether the compiled controller is in numba's on-disk cache (a cheap check).

On a fresh install the first process that simulates compiles the control step
(:mod:`.step_kernel`'s ``@njit(cache=True)`` functions: ~50 s of CPU); every later one
loads it from the cache (~1 s). :func:`controller_compiled` tells the two apart without
compiling or loading anything: it reads the cache's index files (a few kB, ~1 ms) and
looks for the entry numba itself would load for this machine and this source (numba's
own key: the signature, the CPU, the function's bytecode; an index written for another
source file stamp or numba version counts as empty, as numba counts it). The CLI, the
page and ``scripts/run.sh`` use it to say "compiling the controller (first run only)…"
while that happens, and nothing when it does not.
"""

from __future__ import annotations

#: The compiled functions called from Python for every port (the others are compiled
#: and cached with them): the reach IK's terms, the motor map, the whole control step.
ENTRY_POINTS = ("reach_terms", "tendon_map", "step")

#: What the CLI and the page say while the controller compiles.
COMPILING = "compiling the controller (first run only)…"
#: The same, once, where no elapsed time follows (``portopt search --quiet``, the install).
COMPILING_LONG = "compiling the controller (first run only, ~1 min)…"


def _cached(dispatcher) -> bool | None:
    cache = getattr(dispatcher, "_cache", None)
    cache_file = getattr(cache, "_cache_file", None)
    if cache_file is None:
        return None  # not a caching dispatcher (numba off, or no cache)
    if getattr(dispatcher, "overloads", None):
        return True  # compiled (or loaded) in this process already
    index = cache_file._load_index()
    if not index:
        return False
    codegen = dispatcher.targetctx.codegen()
    return any(cache._index_key(k[0], codegen) == k for k in index)


def controller_compiled() -> bool | None:
    """True when every compiled entry point of the controller is in numba's cache (or
    already in this process), False when a first simulation will compile it, None when
    it cannot be told (numba's JIT disabled, its private cache API changed)."""
    try:
        from . import organ_check
        from . import step_kernel as sk

        states = [_cached(getattr(sk, name)) for name in ENTRY_POINTS]
        states.append(_cached(organ_check.organ_minima))  # the organ check of every run
    except Exception:  # a numba whose internals differ: say nothing rather than fail
        return None
    if any(s is None for s in states):
        return None
    return all(states)


def compile_controller() -> float:
    """Compile (or load) everything a search compiles, in this process, into numba's
    on-disk cache: one default port run end to end (the reach IK, the motor map, the
    control step) and a tiny mesh's distance grid (the builders a mesh organ needs).
    Returns the seconds it took (~1 min on a fresh install, ~2 s once cached)."""
    import time

    import trimesh

    from ..case.io import default_scene
    from ..case.sdf import build_sdf_grid
    from .simulate import Simulator

    t0 = time.perf_counter()
    Simulator(default_scene()).run(0.0, 100.0)
    ball = trimesh.creation.icosphere(subdivisions=1, radius=0.02)
    build_sdf_grid(ball.vertices, ball.faces, margin_m=0.01, max_nodes=512, cache=False)
    return time.perf_counter() - t0


def main() -> int:
    """``python -m portopt_core.sim.controller_cache``: compile the controller now (the
    install does it: ``scripts/run.sh``), saying so when it is the slow first time."""
    import sys

    cold = controller_compiled() is False
    if cold:
        print(COMPILING_LONG, file=sys.stderr, flush=True)
    took = compile_controller()
    if cold:
        print(f"compiled the controller in {took:.0f} s", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
