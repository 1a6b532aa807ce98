"""The port markers' batched node on a real viser server: colours never get ahead of
the ports they colour (the page refuses a colour array of another length than the
positions: "Invalid batched_colors length", seen under load when the UI loop coloured
the new ports while their positions were still being computed)."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import viser
from portopt_app import markers as markers_module
from portopt_app.markers import PortMarkers

from portopt_core.case.io import default_scene
from portopt_core.search import key


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


def test_colours_for_new_ports_wait_until_the_ports_are_placed(server, monkeypatch):
    scene = default_scene()
    ports = [key(z, a) for z, a in scene.region.ports()]
    m = PortMarkers(server, on_click=lambda k: None)
    m.set_ports(scene, ports[:10])
    assert len(m.handle.batched_positions) == len(m.handle.batched_colors) == 10

    # Hold the next set_ports inside its geometry (between its keys and its positions).
    entered, release = threading.Event(), threading.Event()
    real = markers_module.port_points

    def slow_port_points(sc, keys):
        entered.set()
        assert release.wait(60)
        return real(sc, keys)

    monkeypatch.setattr(markers_module, "port_points", slow_port_points)
    placing = threading.Thread(target=m.set_ports, args=(scene, ports))
    placing.start()
    assert entered.wait(60)
    n = len(ports)
    colouring = threading.Thread(
        target=m.set_colours, args=(np.full((n, 3), 200, np.uint8), np.ones(n))
    )
    colouring.start()
    colouring.join(0.5)  # would have applied by now if it did not wait
    assert len(m.handle.batched_colors) == len(m.handle.batched_positions) == 10
    release.set()
    placing.join(60)
    colouring.join(60)
    assert not placing.is_alive() and not colouring.is_alive()
    assert len(m.handle.batched_positions) == len(m.handle.batched_colors) == n
    assert (np.asarray(m.handle.batched_colors) == 200).all()
