"""Test-wide isolation: no test reads or writes the user's real result store.

The app and ``portopt serve`` default to :func:`portopt_core.search.store.default_store_path`
(the user's data directory). A test run that wrote there would reuse its earlier runs
on the next one (a search that should take seconds would finish at once) and would mix
test cases into the user's stored cases. ``PORTOPT_STORE`` points every test, and every
subprocess a test starts, at a fresh store (one per module, one per test) instead; a
test that needs its own store passes one or sets the variable itself.

Likewise ``PORTOPT_CACHE_DIR`` (mesh organs' distance grids, ~12 MiB each) points at one
folder per test run (shared by its xdist workers), so tests neither fill nor read the
user's cache; a test that measures the cache sets its own.

The test harness's seams (:mod:`portopt_core.testing`: hooks, ``PORTOPT_FAULT``) are on for
the session: ``PORTOPT_TESTING=1`` is set, so every worker and subprocess sees it too.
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
def _testing_seams():
    """The testing seams on for the session (subprocesses inherit ``PORTOPT_TESTING``)."""
    from portopt_core import testing

    old = os.environ.get(testing.TESTING_ENV)
    testing.enable()
    yield
    testing.disable()
    if old is not None:
        os.environ[testing.TESTING_ENV] = old


#: Environment the run sets for itself (restored at its end): the grid cache's folder.
_RUN_ENV: dict[str, str | None] = {}


def _is_xdist_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def pytest_configure(config: pytest.Config) -> None:
    """Once per run, before any test process starts (the xdist controller, or the only one).

    - ``PORTOPT_CACHE_DIR``: one distance-grid folder for the run, shared by the xdist
      workers and every subprocess (all inherit the environment; the cache writes
      atomically), so a mesh's grid is built once per run, not once per worker.
    - The compiled control step: numba compiles it on its first call (~50 s of CPU on a
      fresh clone) and keeps it in its on-disk cache. Compiled here, every xdist worker
      and every search's worker process loads it (~1 s) instead of compiling it inside a
      test's timeout or a port's 120 s watchdog (seen on a loaded machine: a timed-out
      port, a search fixture past its wait), and two workers never compile it at once.
    """
    if _is_xdist_worker(config):
        return
    import tempfile

    _RUN_ENV["PORTOPT_CACHE_DIR"] = os.environ.get("PORTOPT_CACHE_DIR")
    os.environ["PORTOPT_CACHE_DIR"] = tempfile.mkdtemp(prefix="portopt-test-grids-")
    if config.option.collectonly:
        return
    from portopt_core.case.io import default_scene
    from portopt_core.sim.simulate import Simulator

    Simulator(default_scene()).run(0.0, 100.0)


def pytest_unconfigure(config: pytest.Config) -> None:
    if _is_xdist_worker(config) or "PORTOPT_CACHE_DIR" not in _RUN_ENV:
        return
    import shutil

    shutil.rmtree(os.environ["PORTOPT_CACHE_DIR"], ignore_errors=True)
    old = _RUN_ENV.pop("PORTOPT_CACHE_DIR")
    if old is None:
        os.environ.pop("PORTOPT_CACHE_DIR", None)
    else:
        os.environ["PORTOPT_CACHE_DIR"] = old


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
