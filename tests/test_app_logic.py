"""The app's own logic without a browser: colours, live search bookkeeping, region and
case editing (validation messages), and the region's drag handles on a real server."""

from __future__ import annotations

import html
import json
import math
import threading

import numpy as np
import pytest
from browser_util import STATE_TIMEOUT_S, held_search
from portopt_app.case_editor import edited_scene, parse_scene_upload
from portopt_app.region import project_to_torso
from portopt_app.state import SearchState

from portopt_core.case.io import default_scene
from portopt_core.errors import SceneError
from portopt_core.outputs.colours import (
    BY_KEY,
    BY_LABEL,
    INFEASIBLE_RGB,
    NO_VALUE_RGB,
    PENDING_RGB,
    UNREACHABLE_RGB,
    colormap,
    colour_bar_html,
    fmt,
    make_scale,
    port_colours,
)
from portopt_core.search import assemble_port, key
from portopt_core.search.resilience import neighbours


def _summary(z, a, F=-1.0, feasible=True):
    m = (
        None
        if not feasible
        else {
            "c_mean": 0.1,
            "c_max": 0.5,
            "dex_mean": 0.2,
            "dex_min": 0.1,
            "s_mean": 1e-3 * abs(F),
            "s_max": 2e-3,
            "F": F,
        }
    )
    return {
        "z_m": z,
        "alpha_deg": a,
        "position_m": [0, 0, 0],
        "direction": [1, 0, 0],
        "feasible": feasible,
        "reason": "" if feasible else "reach: no",
        "metrics": m,
        "errors": {"rcm_max_m": 1e-4, "tip_max_m": 1e-4},
        "steps": 10,
        "grid": False,
    }


def test_colormap_runs_from_dark_worse_to_bright_better():
    lo, hi = colormap(0.0), colormap(1.0)
    assert tuple(lo) == (68, 1, 84) and tuple(hi) == (253, 231, 37)
    assert np.array_equal(colormap(-3), lo) and np.array_equal(colormap(7), hi)


def test_fitness_is_coloured_on_log10_of_its_magnitude_with_larger_magnitude_better():
    F = BY_KEY["F"]
    scale = make_scale(F, [-1e-20, -1.0, -1e7])
    assert scale.log and scale.lo == pytest.approx(-20) and scale.hi == pytest.approx(7)
    assert scale.t(-1e7) == pytest.approx(1.0) and scale.t(-1e-20) == pytest.approx(0.0)
    assert scale.t(-1.0) == pytest.approx(20 / 27)
    # A cost is better when lower; it spans < 2 decades here, so it stays linear.
    c = make_scale(BY_KEY["c_mean"], [0.1, 0.2, 0.3])
    assert not c.log and c.t(0.1) == pytest.approx(1.0) and c.t(0.3) == pytest.approx(0.0)
    assert make_scale(BY_KEY["s_mean"], [1e-9, 1e-3]).log


def test_port_colours_mark_pending_unreachable_infeasible_and_missing_values():
    good = {"feasible": True, "metrics": {"F": -5.0}, "resilience": {"F_star": -2.0}}
    no_star = {"feasible": True, "metrics": {"F": -5.0}, "resilience": {"F_star": None}}
    bad = {"feasible": False, "metrics": None, "resilience": None}
    cols, scale = port_colours(
        [None, None, bad, no_star, good],
        BY_KEY["F_star"],
        unreachable=[False, True, False, False, False],
    )
    assert tuple(cols[0]) == PENDING_RGB and tuple(cols[1]) == UNREACHABLE_RGB
    assert tuple(cols[2]) == INFEASIBLE_RGB and tuple(cols[3]) == NO_VALUE_RGB
    assert scale.count == 1 and tuple(cols[4]) == tuple(colormap(0.5))
    html = colour_bar_html(scale, BY_KEY["F_star"])
    assert "log<sub>10</sub>|F*|" in html and "better" in html and "infeasible" in html


def test_numbers_are_written_for_people():
    assert fmt(420.0) == "420" and fmt(0.00831) == "0.00831"
    assert fmt(-7.27e7) == "-7.27·10<sup>7</sup>" and fmt(None) == "—" and fmt(math.nan) == "—"


def test_live_state_assembles_resilience_like_the_engine_and_ignores_stale_runs():
    scene = default_scene().with_region(
        z_min_m=0.0,
        z_max_m=0.0,
        z_step_m=0.05,
        alpha_min_deg=150,
        alpha_max_deg=150,
        alpha_step_deg=5,
    )
    st = SearchState()
    run = st.start(scene, resilience=True)
    g = key(0.0, 150.0)
    assert st.total == 13  # the port and its 12 neighbours
    assert st.add(run, _summary(0.0, 150.0, F=-8.0), 1, 13)
    assert st.port(g)["resilience"] is None  # neighbours not in yet
    ns = neighbours(0.0, 150.0)
    summaries = [_summary(z, a, F=-8.0 + 0.5 * i) for i, (z, a) in enumerate(ns)]
    for i, s in enumerate(summaries):
        assert st.add(run, s, i + 2, 13)
    want = assemble_port(
        {k: v for k, v in _summary(0.0, 150.0, F=-8.0).items() if k != "grid"},
        [{k: v for k, v in s.items() if k != "grid"} for s in summaries],
    )
    assert st.port(g)["resilience"] == want["resilience"]
    assert st.port(g)["resilience"]["F_star"] is not None
    best, plain = st.best()
    assert best is st.port(g) and plain is st.port(g)
    # A result of an older run is ignored after a new start.
    run2 = st.start(scene, resilience=False)
    assert not st.add(run, _summary(0.0, 150.0), 1, 1)
    assert st.port(g) is None and st.run_id == run2


def test_live_best_ranks_ports_without_full_neighbourhood_after_resilient_ones():
    scene = default_scene().with_region(
        z_min_m=0.0,
        z_max_m=0.0,
        z_step_m=0.05,
        alpha_min_deg=150,
        alpha_max_deg=155,
        alpha_step_deg=5,
    )
    st = SearchState()
    run = st.start(scene, resilience=False)
    st.add(run, _summary(0.0, 150.0, F=-3.0), 1, 2)
    st.add(run, _summary(0.0, 155.0, F=-9.0), 2, 2)
    best, plain = st.best()
    assert plain["alpha_deg"] == 155.0 and best is plain
    assert st.rank_of(key(0.0, 155.0)) == (1, 2)


def test_torso_projection_inverts_the_port_formula_across_the_180_degree_seam():
    scene = default_scene()
    for z, a in [(0.0, 90.0), (0.12, 179.0), (-0.2, 200.0), (0.05, 359.0), (0.0, -30.0)]:
        p = scene.torso.port(z, a) + 0.01 * scene.torso.normal(a)  # a little off the skin
        zz, aa = project_to_torso(scene, p, alpha_ref_deg=a + 20)
        assert zz == pytest.approx(z, abs=1e-12) and aa == pytest.approx(a, abs=1e-9)


def test_an_uploaded_scene_is_refused_with_one_line_that_names_the_problem():
    doc = default_scene().to_dict()
    assert parse_scene_upload("ok.json", json.dumps(doc).encode()) == default_scene()
    with pytest.raises(SceneError, match=r"bad\.json is not valid JSON: line 1 column"):
        parse_scene_upload("bad.json", b"{ not json")
    with pytest.raises(SceneError, match="duplicate key 'name'"):
        parse_scene_upload("d.json", b'{"name": "a", "name": "b"}')
    doc["torso"]["radius_m"] = -0.1
    with pytest.raises(SceneError, match=r"torso\.radius_m must be > 0, got -0\.1"):
        parse_scene_upload("neg.json", json.dumps(doc).encode())


def test_moving_an_organ_out_of_the_torso_is_refused_naming_the_field():
    scene = default_scene()
    moved = edited_scene(scene, ("organs", 0, "center_m"), [0.52, 0.0, 0.07])
    assert moved.organs[0].center_m.tolist() == [0.52, 0.0, 0.07]
    with pytest.raises(SceneError, match=r"organs\[0\]\.center_m .* must lie inside the torso"):
        edited_scene(scene, ("organs", 0, "center_m"), [2.0, 0.0, 0.0])
    with pytest.raises(SceneError, match=r"tumor\.center_m"):
        edited_scene(scene, ("tumor", "center_m"), [0.55, 0.0, 0.5])


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    """The module's result store (never the user's own)."""
    return tmp_path_factory.mktemp("store") / "runs.db"


@pytest.fixture(scope="module")
def app(store_path):
    from portopt_app.server import serve

    a = serve(
        default_scene(), port=0, block=False, test_mode=True, workers=1, store_path=store_path
    )
    yield a
    a.stop()


def test_dragging_a_region_handle_moves_the_region_and_its_ports(app):
    scene = app.scene
    h = app.region.handles[1]  # the (z_max, α_max) corner's handle
    from portopt_app.region import HANDLE_OFFSET

    target = (0.10, 170.0)
    where = scene.torso.port(target[0] + HANDLE_OFFSET[0], target[1] + HANDLE_OFFSET[1])
    h.position = where
    app.region._dragged(1, final=True)
    r = app.scene.region
    assert (r.z_max_m, r.alpha_max_deg) == pytest.approx(target)
    assert (r.z_min_m, r.alpha_min_deg) == (scene.region.z_min_m, scene.region.alpha_min_deg)
    assert len(app.markers.keys) == r.size == len(r.ports())
    assert app.region.z_range.value == pytest.approx((r.z_min_m * 100, 10.0))
    assert "candidate ports" in app.region.status.content


def test_a_refused_region_shows_the_engine_message_and_keeps_the_last_valid_one(app):
    before = app.scene.region
    ok = app.region.set_region(-0.05, 0.0, 0.20, 150.0, 160.0, 5.0)  # step larger than span
    assert not ok and app.scene.region == before
    assert "region.z_step_m" in app.region.status.content
    assert app.region.set_region(-0.05, 0.0, 0.05, 150.0, 160.0, 5.0)
    assert app.scene.region.size == 2 * 3 == len(app.markers.keys)


def test_editing_a_kidney_in_the_page_validates_and_redraws(app):
    case = app.case
    field = case.fields[0]  # the first organ's centre
    field.value = (2.0, 0.0, 0.0)  # outside the torso: refused, message in the page
    # Said in the page's terms, the engine's field path after it (issue 9.6.9).
    shown = html.unescape(case.message.content)
    assert "right kidney centre (2, 0, 0) m is outside the patient's torso" in shown
    assert "(organs[0].center_m)" in shown
    assert app.scene.organs[0].center_m.tolist() != [2.0, 0.0, 0.0]
    field.value = (0.51, -0.01, 0.06)
    assert app.scene.organs[0].center_m.tolist() == [0.51, -0.01, 0.06]
    assert "✓" in case.message.content
    # An edit keeps the region in effect (results, if any, stay on screen marked stale).
    assert "permitted region is kept" in case.message.content
    assert app.wait_until(lambda: "reachable" in case.reach.content, 60), case.reach.content


def test_loading_a_case_with_another_organ_rebuilds_the_editor_and_clears_results(app):
    doc = default_scene().to_dict()
    doc["name"] = "three organs"
    doc["organs"].append({"name": "liver_tip", "center_m": [0.56, 0.08, 0.12], "radius_m": 0.03})
    scene = parse_scene_upload("three.json", json.dumps(doc).encode())
    app.set_case(scene, "loaded from three.json")
    assert app.scene == scene and len(app.scene.organs) == 3
    assert len(app.case.fields) == 3 * 2 + 3 and len(app.case.handles) == 4
    assert app.selected is None and app.state.document is None
    assert len(app.case_view.organ_handles) == 2 * 3
    app.set_case(default_scene(), "reset")
    assert len(app.case.fields) == 2 * 2 + 3


def test_step_curves_shade_each_phase_over_its_own_time_span():
    from portopt_core.outputs.figures import step_curves

    phases = [("reach", 0, 250), ("insert", 250, 450), ("orient", 450, 600), ("cut", 600, 900)]
    n = 901
    traj = {
        "dt_s": 0.01,
        "c": np.linspace(0, 1, n),
        "dex": np.full(n, 0.2),
        "s": np.full(n, 1e-4),
        "phases": phases,
    }
    fig = step_curves(traj, "t")
    spans = {(round(s.x0, 9), round(s.x1, 9)) for s in fig.layout.shapes}
    assert spans == {(a * 0.01, b * 0.01) for _, a, b in phases}
    labels = {
        a.text: a.x for a in fig.layout.annotations if a.text in dict.fromkeys(p[0] for p in phases)
    }
    assert labels == {name: pytest.approx((a + b) / 2 * 0.01) for name, a, b in phases}


def test_the_grid_map_puts_each_port_in_its_cell_and_greys_infeasible_ones():
    from portopt_core.outputs.figures import grid_map

    F = BY_KEY["F"]
    ports = {
        key(0.0, 150.0): {"feasible": True, "metrics": {"F": -1e3}},
        key(0.05, 150.0): {"feasible": False, "metrics": None},
    }
    scale = make_scale(F, [-1e3])
    fig = grid_map([0.0, 0.05], [150.0, 155.0], ports, F, scale, None, None, None)
    values, bad = np.array(fig.data[0].z, dtype=float), np.array(fig.data[1].z, dtype=float)
    assert values[0, 0] == pytest.approx(3.0) and np.isnan(values[1, 0])
    assert bad[1, 0] == 0.0 and np.isnan(bad[0, 0]) and np.isnan(values[0, 1])
    assert list(fig.data[0].y) == pytest.approx([0.0, 5.0])  # z in cm


def test_stopping_the_app_during_a_search_cancels_it_and_leaves_no_worker_process(tmp_path):
    import multiprocessing as mp
    import time

    from portopt_app.server import serve

    before = {p.pid for p in mp.active_children()}
    a = serve(
        # Feasible ports on top of the torso: their neighbours are needed (~140
        # simulations). A region where the robot collides everywhere ends after its grid
        # ports (the neighbours of an infeasible port are skipped), before the stop.
        default_scene().with_region(
            z_min_m=0.0,
            z_max_m=0.1,
            z_step_m=0.05,
            alpha_min_deg=100,
            alpha_max_deg=130,
            alpha_step_deg=10,
        ),
        port=0,
        block=False,
        test_mode=True,
        workers=2,
        store_path=tmp_path / "runs.db",
    )
    a.run_search(resilience=True)

    def why() -> str:  # what the search was doing, for a failure (once seen in CI, 1 in 7)
        pool = a.runner.pool
        ready = None if pool is None else f"{pool.ready()} of {pool.workers} workers warm"
        return f"{a.state.snapshot()}; search thread alive: {a.runner.running}; {ready}"

    assert a.wait_until(lambda: a.state.snapshot()["done"] >= 1, 90), f"no result: {why()}"
    t0 = time.monotonic()
    a.stop()
    assert time.monotonic() - t0 < 30
    assert not a.runner.running
    snap = a.state.snapshot()
    assert snap["done"] < snap["total"] and a.state.document["cancelled"]
    left = [p for p in mp.active_children() if p.pid not in before]
    assert not left, f"worker processes left running: {left}"


def _search_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("portopt-search-")]


def _finished(app) -> bool:
    return app.state.document is not None and not app.state.running


def test_two_tabs_starting_searches_at_once_leave_one_consistent_run(app):
    """Run search pressed in two tabs at the same moment while a third search runs: the
    session ends with exactly the last-started run, complete, with nothing of the others."""
    app.set_case(default_scene(), "reset")
    # Each test searches its own region: a stored one would be reused, not run. The
    # regions are of ports whose robot clears the table and body (issue 11): the tests
    # need a best port.
    assert app.region.set_region(0.05, 0.05, 0.05, 100.0, 105.0, 5.0)
    grid = {key(z, a) for z, a in app.scene.region.ports()}
    with_neighbours = grid | {key(*n) for g in grid for n in neighbours(*g)}
    assert len(grid) == 2 and len(with_neighbours) == 26
    first = app.run_search(resilience=True)
    assert app.wait_until(lambda: app.state.snapshot()["done"] >= 1, 90), "no first result"
    barrier = threading.Barrier(2)
    ids: dict[bool, int] = {}
    at_once: list[int] = []

    def press_run(resilience: bool) -> None:
        barrier.wait()
        ids[resilience] = app.run_search(resilience=resilience)

    tabs = [threading.Thread(target=press_run, args=(r,)) for r in (True, False)]
    for t in tabs:
        t.start()
    for t in tabs:
        t.join(120)
    assert not any(t.is_alive() for t in tabs)
    assert sorted(ids.values()) == [first + 1, first + 2]
    winner = max(ids, key=ids.__getitem__)  # the resilience flag of the last-started run
    print(f"last started: resilience={winner}")

    def settled() -> bool:
        at_once.append(sum(t.is_alive() for t in _search_threads()))
        return _finished(app)

    assert app.wait_until(settled, 180), (app.state.snapshot(), app.state.error)
    assert max(at_once) <= 1, "two searches ran at the same time"
    st = app.state
    doc = st.document
    assert st.run_id == ids[winner] and st.resilience is winner
    assert doc["resilience_enabled"] is winner and not doc["cancelled"]
    want = with_neighbours if winner else grid
    # Every location of the winning run arrived, and nothing of the replaced runs.
    assert set(st.summaries) == want
    assert set(st.ports) == grid == {key(p["z_m"], p["alpha_deg"]) for p in doc["ports"]}
    assert st.done == st.total == doc["stats"]["unique_locations"] == len(want)
    # The colour choice is the winning call's (F* has no value without resilience).
    colour = BY_LABEL[app.colour_by.value].key
    assert colour != ("F" if winner else "F_star"), colour


def test_run_search_in_one_tab_while_another_tabs_search_runs_replaces_it_cleanly(app):
    """Tab B starts a quick look (no resilience) while tab A's resilient search runs:
    none of tab A's neighbour results may land in tab B's search."""
    # 6 ports, ~70 simulations with resilience, held after the first three results.
    assert app.region.set_region(-0.05, 0.0, 0.05, 95.0, 105.0, 5.0)
    grid = {key(z, a) for z, a in app.scene.region.ports()}
    assert len(grid) == 6
    with held_search(app, after=3):  # tab A's search runs until tab B's Run
        a_id = app.run_search(resilience=True)
        assert app.wait_until(lambda: app.state.snapshot()["done"] >= 3, 90), "no results"
        assert app.state.running, "tab A's search must still run when tab B presses Run"
        tab_b: list[int] = []
        t = threading.Thread(target=lambda: tab_b.append(app.run_search(resilience=False)))
        t.start()
        t.join(60)
    assert tab_b == [a_id + 1]
    assert app.wait_until(lambda: _finished(app), 120), app.state.snapshot()
    st = app.state
    assert st.run_id == a_id + 1 and not st.resilience
    assert set(st.summaries) == grid  # tab A's neighbours are not in tab B's state
    assert all(p["resilience"] is None for p in st.ports.values())
    assert st.document["stats"]["unique_locations"] == len(grid) == st.done == st.total
    assert BY_LABEL[app.colour_by.value].key != "F_star"
    # The search's own best is what both tabs' Select best picks.
    best, plain = st.best()
    assert best is plain and plain is not None
    assert key(plain["z_m"], plain["alpha_deg"]) == key(
        st.document["best_plain"]["z_m"], st.document["best_plain"]["alpha_deg"]
    )


def _case_of(scene) -> str:
    from portopt_core.search.store import case_key
    from portopt_core.sim.simulate import ControllerConfig

    return case_key(scene.to_dict(), ControllerConfig().to_dict())


def test_a_stored_case_reopens_with_its_region_and_results_and_no_simulation(app, store_path):
    from portopt_app.stored_cases import NO_CASE

    from portopt_core.search.store import ResultStore

    app.set_case(default_scene(), "reset")
    assert app.region.set_region(0.10, 0.10, 0.05, 115.0, 120.0, 5.0)
    searched = app.scene
    app.run_search(resilience=True)
    assert app.wait_until(lambda: _finished(app), 120), app.state.snapshot()
    before = app.state.document
    assert app.store_path == store_path and "runs.db" in app.stored.where.content
    # Another case replaces it in the page: other region, no results.
    app.set_case(default_scene(), "reset")
    assert app.state.document is None and app.scene.region != searched.region
    cases = app.stored.refresh()
    assert cases and app.stored.dropdown.value != NO_CASE and not app.stored.open.disabled
    ck = _case_of(searched)
    assert app.stored.select(ck)
    label = app.stored.dropdown.value
    assert label.startswith("default · ") and "2-port region" in label, label
    with ResultStore(store_path) as store:
        n_stored = store.count(ck)
    assert f"{n_stored} simulations stored" in label
    run_id = app.open_stored_case(app.stored.selected_key())
    assert run_id == app.state.run_id and not app.state.running
    after = app.state.document
    assert app.scene == searched  # the region came back with the case
    assert after["stats"]["simulations"] == 0
    assert after["stats"]["reused"] == after["stats"]["unique_locations"] == 26
    assert after["ports"] == before["ports"] and after["best"] == before["best"]
    assert after["table"] == before["table"]
    assert set(app.state.summaries) == {key(p["z_m"], p["alpha_deg"]) for p in before["ports"]} | {
        key(*n) for p in before["ports"] for n in neighbours(p["z_m"], p["alpha_deg"])
    }
    assert "26 stored simulations shown, 0 new." in app.stored.status.content
    assert app.search_panel.resilience.value is True
    # The reopened search is the one Export port uses.
    b = after["best"] or after["best_plain"]
    app.select(key(b["z_m"], b["alpha_deg"]))
    assert app.export_document()["z_m"] == b["z_m"]
    assert "stored search (reopened)" in app.port_info.content


def test_an_unknown_case_key_is_refused_in_the_folder_and_the_page_keeps_its_case(app):
    scene = app.scene
    assert app.open_stored_case("no-such-case") is None
    assert "no-such-case" in app.stored.status.content and app.scene == scene


def test_a_cancelled_case_reopens_with_what_finished_and_simulates_nothing(app):
    app.set_case(default_scene(), "reset")
    # 15 ports on top of the torso, ~150 simulations still needed with the search's
    # shortcut (most ports have a full F*): cancelled long before the end.
    assert app.region.set_region(0.0, 0.10, 0.05, 100.0, 140.0, 10.0)
    searched = app.scene
    app.run_search(resilience=True)
    assert app.wait_until(lambda: app.state.snapshot()["done"] >= 5, 90), "no results"
    app.cancel_search()
    assert app.wait_until(lambda: _finished(app), 60), app.state.snapshot()
    assert app.state.document["cancelled"]
    app.set_case(default_scene(), "reset")
    app.stored.refresh()
    run_id = app.open_stored_case(_case_of(searched))
    assert run_id is not None and app.scene == searched
    st = app.state.document["stats"]
    assert st["simulations"] == 0 and 5 <= st["reused"] < st["unique_locations"]
    missing = st["unique_locations"] - st["reused"] - st["skipped"]
    assert f"at most {missing} not stored (Run search computes only those that can still " in (
        app.stored.status.content
    )
    assert len(app.state.summaries) == st["reused"]
    # Run search then computes only missing ones: at most those, the rest skipped.
    app.run_search(resilience=True)
    assert app.wait_until(lambda: _finished(app), 180), app.state.snapshot()
    again = app.state.document["stats"]
    assert again["reused"] == st["reused"] and 0 < again["simulations"] <= missing
    assert again["simulations"] + again["skipped"] == st["unique_locations"] - st["reused"]


# ------------------------------------------------- issue 9.6: a surgeon's session
def _wait_status(app, text: str, timeout: float = STATE_TIMEOUT_S) -> str:
    """The Search folder's status line once the UI loop has drawn ``text`` in it."""
    app.wait_until(lambda: text in app.search_panel.status.content, timeout)
    return app.search_panel.status.content


def test_surgeon_messages_name_the_organ_the_problem_and_units_then_the_field():
    from portopt_app.messages import plain

    scene = default_scene()
    cases = [
        (("organs", 0, "center_m"), [2.0, 0.0, 0.0]),
        (("organs", 1, "radius_m"), -1.0),
        (("tumor", "center_m"), [0.55, 0.0, 0.5]),
    ]
    said = []
    for path, value in cases:
        with pytest.raises(SceneError) as err:
            edited_scene(scene, path, value)
        said.append(plain(str(err.value), scene))
    assert said[0].startswith("right kidney centre (2, 0, 0) m is outside the patient's torso")
    assert "cm from the torso's axis" in said[0] and said[0].endswith("(organs[0].center_m).")
    assert said[1].startswith("left kidney δ must be larger than 0 m; -1.0 m is refused")
    assert said[1].endswith("(organs[1].radius_m).")
    assert said[2].startswith("tumour centre (0.55, 0, 0.5) m is outside")
    with pytest.raises(SceneError) as err:
        scene.with_region(alpha_min_deg=100.0, alpha_max_deg=101.0)
    s = plain(str(err.value), scene)
    assert s.startswith("α step 5° is larger than the α range it divides (1°)"), s
    assert s.endswith("(region.alpha_step_deg).")
    with pytest.raises(SceneError) as err:
        scene.with_region(z_step_m=0.0)
    assert plain(str(err.value)) == (
        "z step must be larger than 0 cm; 0 cm is refused (region.z_step_m)."
    )
    # An upload's JSON error reads whole (the parser's "…starting at" looked cut off).
    with pytest.raises(SceneError) as err:
        parse_scene_upload("case.json", b'{"name": "abc')
    assert plain(str(err.value)) == (
        "case.json is not a valid scene file: a text in quotes is never closed; it starts "
        "at line 1, column 10."
    )
    # A message it does not know is shown as the engine wrote it.
    assert plain("something new went wrong") == "something new went wrong"


def test_editing_the_tumour_keeps_the_region_and_marks_the_results_stale(app):
    app.set_case(default_scene(), "reset")
    assert app.region.set_region(0.05, 0.05, 0.05, 120.0, 125.0, 5.0)
    region = app.scene.region
    app.run_search(resilience=False)
    assert app.wait_until(lambda: _finished(app), 90), app.state.snapshot()
    doc = app.state.document
    b = doc["best_plain"]
    app.select(key(b["z_m"], b["alpha_deg"]))
    assert not app.export.disabled
    tumour = app.case.fields[len(app.scene.organs) * 2]  # the tumour centre's box
    tumour.value = (0.52, 0.025, 0.12)
    assert app.scene.tumor.center_m.tolist() == [0.52, 0.025, 0.12]
    # The region stays, and so do the results (not dropped, not recomputed).
    assert app.scene.region == region and len(app.markers.keys) == 2
    assert app.state.document is doc
    msg = app.case.message.content
    assert "tumour centre (0.515, 0.025, 0.12) → (0.52, 0.025, 0.12) m" in msg
    assert "permitted region is kept (2 candidate ports)" in msg and "stale" in msg
    status = _wait_status(app, "Stale results")
    assert "tumour centre" in status and "Run search to score the current one" in status
    # The port panel says it too, and a port of another case cannot be exported.
    app.select(key(b["z_m"], b["alpha_deg"]))
    assert "portopt-stale-note" in app.port_info.content
    assert "plain optimum" not in app.port_info.content
    assert app.export.disabled
    # A new search of the edited case clears the mark.
    app.run_search(resilience=False)
    assert app.wait_until(lambda: _finished(app), 90), app.state.snapshot()
    app.wait_until(lambda: "Stale" not in app.search_panel.status.content, STATE_TIMEOUT_S)
    assert "Stale" not in app.search_panel.status.content
    # A region change marks the results of the old region stale (they were left as if
    # current before): the status says what changed.
    assert app.region.set_region(0.0, 0.05, 0.05, 120.0, 125.0, 5.0)
    assert "the permitted region" in _wait_status(app, "Stale results")
    app.set_case(default_scene(), "reset")


def test_refused_values_are_never_clamped_and_hold_run_search(app):
    app.set_case(default_scene(), "reset")
    case, region = app.case, app.region
    delta = case.fields[1]  # the right kidney's δ box
    # No client-side bounds: the browser would clamp a typed -1 to the minimum on blur.
    for h in (delta, region.z_step, region.a_step, *case.fields):
        assert getattr(h, "min", None) is None and getattr(h, "max", None) is None, h.label
    before = app.scene
    delta.value = -1.0
    assert app.scene.organs[0].radius_m == before.organs[0].radius_m == 0.05
    msg = case.message.content
    assert "Refused, not applied" in msg and "right kidney δ must be larger than 0 m" in msg
    assert "(organs[0].radius_m)" in msg and "The case keeps 0.05 m" in msg
    assert app.wait_until(lambda: app.search_panel.run.disabled, STATE_TIMEOUT_S), (
        "Run search stays on"
    )
    assert "a Case box holds a refused value" in app.search_panel.status.content
    delta.value = 0.05  # the value in effect typed back
    assert app.wait_until(lambda: not app.search_panel.run.disabled, STATE_TIMEOUT_S)
    # A step of 0 or -5 is refused, not turned into 0.1: the region and its ports stay.
    n_ports = len(app.markers.keys)
    for bad in (0.0, -5.0):
        region.z_step.value = bad
        assert app.scene.region == before.region and len(app.markers.keys) == n_ports
        assert "z step must be larger than 0 cm" in region.status.content
        assert "Still in effect" in region.status.content and "step 5 cm" in region.status.content
        assert app.wait_until(lambda: app.search_panel.run.disabled, STATE_TIMEOUT_S), (
            "Run search stays on"
        )
    # Run search cannot start what the page does not show (a click racing the redraw).
    run_id = app.state.run_id
    app._on_run(type("E", (), {"client": None})())
    assert app.state.run_id == run_id and not app.state.running
    region.z_step.value = 5.0
    assert region.invalid == "" and app.wait_until(
        lambda: not app.search_panel.run.disabled, STATE_TIMEOUT_S
    )
    assert "Run search will simulate 175 candidate ports" in _wait_status(app, "will simulate")


def test_an_angle_beyond_one_turn_typed_in_the_page_is_refused_not_wrapped(app):
    """The CLI's angle rule (issue 9.4) in the page: α 1000 is refused, not read as 280."""
    app.set_case(default_scene(), "reset")
    region = app.region
    before = app.scene.region
    # One port at 1000° (a span of 0) would pass every other rule: only the angle rule
    # refuses it (before it, the page searched α = 1000° as 280°).
    region.a_ends.value = (1000.0, 1000.0)
    assert app.scene.region == before, "the region must not change"
    assert "1000.0° is outside -360…360°" in region.status.content
    assert app.wait_until(lambda: app.search_panel.run.disabled, STATE_TIMEOUT_S), (
        "Run search stays on"
    )
    region.a_ends.value = (before.alpha_min_deg, before.alpha_max_deg)
    assert app.wait_until(lambda: not app.search_panel.run.disabled, STATE_TIMEOUT_S)
    assert region.invalid == ""


def test_ranges_are_typed_exactly_and_the_sliders_snap_to_the_step(app):
    app.set_case(default_scene(), "reset")
    region = app.region
    assert region.z_range.step == 5.0 and region.a_range.step == 5.0
    region.z_ends.value = (0.0, 15.0)
    region.a_ends.value = (90.0, 130.0)
    r = app.scene.region
    assert (r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg) == (0.0, 0.15, 90.0, 130.0)
    assert region.z_range.value == (0.0, 15.0) and region.a_range.value == (90.0, 130.0)
    region.a_step.value = 10.0
    assert region.a_range.step == 10.0 and app.scene.region.n_alpha == 5
    # A slider moved in the page is mirrored into the typed ends.
    region.z_range.value = (5.0, 15.0)
    assert region.z_ends.value == (5.0, 15.0) and app.scene.region.z_min_m == 0.05
    app.set_case(default_scene(), "reset")


def test_a_cancelled_search_shows_its_best_as_best_so_far_with_consistent_counts(app):
    app.set_case(default_scene(), "reset")
    # 15 ports where the robot mostly clears the patient (their neighbours are needed:
    # ~120 simulations with the search's shortcut): cancelled long before the end.
    assert app.region.set_region(-0.05, 0.05, 0.05, 95.0, 135.0, 10.0)
    app.run_search(resilience=True)
    assert app.wait_until(lambda: app.state.snapshot()["done"] >= 30, 120), "no results"
    app.cancel_search()
    assert app.wait_until(lambda: _finished(app), 60), app.state.snapshot()
    doc = app.state.document
    assert doc["cancelled"]
    st = doc["stats"]
    snap = app.state.snapshot()
    # The counters are the search's own: every simulation it kept is counted, so no
    # more ports can be scored than simulations ran.
    assert snap["done"] == st["simulations"] + st["reused"] < snap["total"]
    # What the search skipped is not work left (the bar's total shrinks as it goes).
    assert snap["total"] == st["unique_locations"] - st["skipped"]
    scored = sum(1 for p in doc["ports"] if p["resilience"] is not None)
    assert snap["scored"] == scored <= len(doc["ports"]) <= snap["done"]
    status = _wait_status(app, "search cancelled")
    assert f"<b>{snap['done']} / {snap['total']}</b>" in status
    assert f"{scored} of 15 ports scored" in status
    target = doc["best"] or doc["best_plain"]
    assert target is not None, "no feasible port before the cancel"
    app.select(key(target["z_m"], target["alpha_deg"]))
    panel = app.port_info.content
    # "★ best so far (…)" for the resilient best, "◆ best by F so far (…)" for the plain one.
    assert f"so far (search cancelled: {scored} of 15 ports)" in panel, panel
    assert "resilient optimum" not in panel and "plain optimum" not in panel
    # The exported port says its search was incomplete.
    pd = app.export_document()
    assert pd["search"] == {
        "complete": False,
        "cancelled": True,
        "ports_scored": scored,
        "ports_total": 15,
    }
    app.set_case(default_scene(), "reset")
