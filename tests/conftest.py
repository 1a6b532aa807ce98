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


#: Modules whose tests drive Chromium (``browser``) though not every test says so.
BROWSER_MODULES = {"test_page_idle", "test_report_browser", "test_upload_toast"}
#: Modules whose every test starts processes of its own: searches on worker pools, the
#: app with its workers, the CLI or the app in a subprocess, signals, a wheel's venv.
PROCESS_MODULES = {
    "test_app_logic", "test_case_report", "test_dask", "test_dask_cli", "test_faults",
    "test_mesh_scenes", "test_no_resilient", "test_search_build_fault", "test_search_document",
    "test_search_refine", "test_search_skip", "test_serve", "test_signals", "test_store",
    "test_watchdog", "test_wheel",
}  # fmt: skip
#: And the tests that do so in the other modules (by function name).
PROCESS_TESTS = {
    "test_cli": {
        "test_small_search_end_to_end_through_the_cli",
        "test_a_failed_write_keeps_the_old_output_file",
    },
    "test_clearance_runs": {
        "test_a_colliding_port_is_never_best_nor_exported",
        "test_a_search_where_nothing_comes_close_is_todays_search",
    },
    "test_files": {"test_a_write_the_kernel_refuses_midway_leaves_the_old_file"},
    "test_imaging": {"test_round_trip_import_search_export_slicer_maps_back_to_the_port"},
    "test_phantom": {"test_cli_example_in_a_subprocess"},
    "test_robust_meshes": {"test_a_search_of_a_fan_capped_skin_case_has_physical_reasons_only"},
    "test_scene_safety": {
        "test_a_bad_margin_through_a_real_process_is_one_error_line",
        "test_a_good_margin_passes_the_check_and_is_written_by_scene_out",
    },
    "test_scene_v2": {
        "test_search_of_a_bad_v2_scene_stops_before_searching_and_keeps_the_store",
        "test_a_bad_v2_scene_through_a_real_process_is_one_error_line_and_keeps_the_store",
        "test_an_open_mesh_trimesh_can_close_is_repaired_with_one_warning_line",
        "test_relative_mesh_paths_are_read_from_the_scene_files_folder_not_the_working_dir",
    },
    "test_slicer_export": {"test_round_trip_search_then_export_to_slicer_maps_back_to_the_port"},
}
#: The modules that take longest, started first: xdist hands out whole modules
#: (--dist loadfile), and a long one left for last would run alone at the end.
LONG_FIRST = [
    "test_wheel", "test_app", "test_app_session", "test_app_import", "test_store",
    "test_faults", "test_page_idle", "test_app_mesh", "test_watchdog", "test_app_view",
    "test_collision", "test_scene_v2", "test_robust_meshes", "test_signals", "test_app_errors",
]  # fmt: skip


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark the browser and process tests (``bash scripts/test.sh --fast`` leaves them out)
    and run the long modules first."""
    for item in items:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        name = getattr(item, "originalname", item.name)
        if module in BROWSER_MODULES:
            item.add_marker(pytest.mark.browser)
        # Every app module's app runs its own worker pool.
        if (
            module in PROCESS_MODULES
            or module.startswith("test_app")
            or name in PROCESS_TESTS.get(module, ())
        ):
            item.add_marker(pytest.mark.processes)
    rank = {m: i for i, m in enumerate(LONG_FIRST)}

    def order(item: pytest.Item) -> int:
        module = item.module.__name__.rpartition(".")[2] if item.module else ""
        return rank.get(module, len(rank))

    items.sort(key=order)  # stable: each module's own order is kept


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


@pytest.fixture(scope="session")
def _search_pool():
    """One warm 2-worker search pool per test process (tests/conftest: _module_search_pool)."""
    from portopt_core.search.pool import WorkerPool

    pool = WorkerPool(2, warm=None)
    yield pool
    pool.shutdown()


@pytest.fixture(scope="module", autouse=True)
def _module_search_pool(request: pytest.FixtureRequest):
    """A module that sets ``SHARED_SEARCH_POOL = True`` has its searches (run_search, and the
    CLI run in-process) use the session's warm pool instead of each spawning its own: for
    modules where the worker processes are not what is tested."""
    if not getattr(request.module, "SHARED_SEARCH_POOL", False):
        yield
        return
    from portopt_core import testing

    testing.share_pool(request.getfixturevalue("_search_pool"))
    yield
    testing.share_pool(None)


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
