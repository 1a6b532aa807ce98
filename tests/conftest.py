"""Test-wide isolation: no test reads or writes the user's real result store.

The app and ``portopt serve`` default to :func:`portopt_core.search.store.default_store_path`
(the user's data directory). A test run that wrote there would reuse its earlier runs
on the next one (a search that should take seconds would finish at once) and would mix
test cases into the user's stored cases. ``PORTOPT_STORE`` points every test, and every
subprocess a test starts, at a fresh store (one per module, one per test) instead; a
test that needs its own store passes one or sets the variable itself.

Likewise ``PORTOPT_CACHE_DIR`` (mesh organs' distance grids, ~12 MiB each) points at one
folder per test session, so tests neither fill nor read the user's cache; a test that
measures the cache sets its own.
"""

from __future__ import annotations

import os

import pytest


def _point_store_at(path: str):
    old = os.environ.get("PORTOPT_STORE")
    os.environ["PORTOPT_STORE"] = path
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("PORTOPT_STORE", None)
        else:
            os.environ["PORTOPT_STORE"] = old


@pytest.fixture(scope="session", autouse=True)
def _session_grid_cache(tmp_path_factory: pytest.TempPathFactory):
    """One distance-grid cache for the test session (subprocesses inherit it)."""
    old = os.environ.get("PORTOPT_CACHE_DIR")
    os.environ["PORTOPT_CACHE_DIR"] = str(tmp_path_factory.mktemp("grid-cache"))
    yield
    if old is None:
        os.environ.pop("PORTOPT_CACHE_DIR", None)
    else:
        os.environ["PORTOPT_CACHE_DIR"] = old


@pytest.fixture(scope="session", autouse=True)
def _compiled_step(_session_grid_cache):
    """Compile the control step once, in this process, before any test runs.

    numba compiles the step (step_kernel, daqp_c) on its first call and keeps it in its
    on-disk cache; on a fresh clone that first call takes ~50 s of CPU. Done here, the
    worker processes every search spawns load it from the cache (~1 s) instead of each
    compiling it inside a test's timeout or a port's 120 s watchdog (seen on a loaded
    machine: a timed-out port, a search fixture past its wait).
    """
    from portopt_core.case.io import default_scene
    from portopt_core.sim.simulate import Simulator

    Simulator(default_scene()).run(0.0, 100.0)


@pytest.fixture(scope="module", autouse=True)
def _module_result_store(tmp_path_factory: pytest.TempPathFactory):
    """A fresh store per test module (module-scoped apps are built with this one)."""
    yield from _point_store_at(str(tmp_path_factory.mktemp("store") / "runs.db"))


@pytest.fixture(autouse=True)
def _test_result_store(tmp_path_factory: pytest.TempPathFactory):
    """And a fresh one per test, so no test reuses another's simulations."""
    yield from _point_store_at(str(tmp_path_factory.mktemp("store") / "runs.db"))


@pytest.fixture(scope="module")
def browser():
    """One headless Chromium per test module (tests/browser_util.py); modules that drive
    the page ask for it (or open their own in their ``page`` fixture)."""
    sync_api = pytest.importorskip("playwright.sync_api")
    from browser_util import launch

    with sync_api.sync_playwright() as p:
        b = launch(p)
        yield b
        b.close()
