"""The app with avoidance on: the search runs the controller with the rows, the replay's
curves have an "avoidance active" row, and a port the rows saved says so in its panel.

A real viser server, its worker pool and helper process (no page: the panel's HTML and
the figure are the server's state), on two default ports: (0.15 m, 110°), lost to arm
link 6 without the rows and clear with them, and its neighbour (0.15 m, 115°).
"""

from __future__ import annotations

import pytest

from portopt_core.case.io import default_scene
from portopt_core.outputs.figures import AVOIDANCE_LABEL
from portopt_core.search import key

SAVED = (0.15, 110.0)


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from portopt_app.server import serve

    scene = default_scene().with_region(
        z_min_m=0.15, z_max_m=0.15, z_step_m=0.05,
        alpha_min_deg=110, alpha_max_deg=115, alpha_step_deg=5,
    )  # fmt: skip
    app = serve(scene, port=0, block=False, test_mode=True, workers=1,
                store_path=tmp_path_factory.mktemp("store") / "runs.db")  # fmt: skip
    yield app
    app.stop()


def test_a_port_saved_by_avoidance_says_so_and_its_curves_show_when(app) -> None:
    app.search_panel.avoidance.value = True
    app.run_search(resilience=False, avoidance=True)
    assert app.wait_until(
        lambda: app.state.document is not None and not app.runner.running, 600
    ), str(app.state.snapshot())
    doc = app.state.document
    assert doc["controller"]["avoidance"] is True
    saved = app.state.port(key(*SAVED))
    assert saved["feasible"], saved["reason"]
    assert saved["avoidance_steps"] > 0
    app.select(key(*SAVED))
    assert app.wait_until(lambda: "saved by avoidance" in app.port_info.content, 600), (
        app.port_info.content
    )
    panel = app.port_info.content
    assert f"steered the arm clear on {saved['avoidance_steps']} steps" in panel
    assert "arm link 6" in panel  # why it fails without the rows
    names = [tr.name for tr in app.curves.figure.data]
    assert AVOIDANCE_LABEL in names, names
    steer = next(tr for tr in app.curves.figure.data if tr.name == AVOIDANCE_LABEL)
    assert max(steer.y) >= 1 and min(steer.y) == 0
