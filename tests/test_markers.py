"""The port markers' batched node on a real viser server: colours never get ahead of
the ports they colour, and every array the node ever gets has one length (the page
refuses a colour array of another length than the positions: "Invalid batched_colors
length", seen under load when the UI loop coloured the new ports while their positions
were still being computed, and in a tab that connected after the ports moved)."""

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
    cap = m.capacity
    assert len(m.handle.batched_positions) == len(m.handle.batched_colors) == cap
    assert np.count_nonzero(m.handle.batched_scales) == 10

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
    assert (np.asarray(m.handle.batched_colors) != 200).all()  # not yet
    release.set()
    placing.join(60)
    colouring.join(60)
    assert not placing.is_alive() and not colouring.is_alive()
    assert len(m.handle.batched_positions) == len(m.handle.batched_colors) == cap
    assert (np.asarray(m.handle.batched_colors)[:n] == 200).all()
    assert np.count_nonzero(m.handle.batched_scales) == n


def test_every_array_the_node_gets_has_the_length_of_its_first_message(server):
    """A tab that connects later replays the newest message of each property in the order
    they were last sent, against the count of the node's first message: every positions
    and colours array must have that length (they had the region's, which changes)."""
    from viser import _messages

    sent: list = []
    queue = server.scene._queue_scene_message

    def spy(message):
        if str(getattr(message, "name", "")).startswith("/ports/markers"):
            sent.append(message)
        return queue(message)

    server.scene._queue_scene_message = spy
    scene = default_scene()
    ports = [key(z, a) for z, a in scene.region.ports()]
    m = PortMarkers(server, on_click=lambda k: None)
    for keys in (ports[:10], ports, ports[:12], ports[20:40]):
        m.set_ports(scene, keys)
        n = len(keys)
        m.set_colours(np.full((n, 3), 90, np.uint8), np.ones(n))
    created = [s for s in sent if isinstance(s, _messages.BatchedMeshesMessage)]
    assert len(created) == 1
    count = len(created[0].props.batched_positions)
    lengths = {
        (name, len(value))
        for s in sent
        if isinstance(s, _messages.SceneNodeUpdateMessage)
        for name, value in s.updates.items()
        if name in ("batched_positions", "batched_colors", "batched_wxyzs", "batched_scales")
    }
    assert lengths and {n for _, n in lengths} == {count}, lengths

    # A region of more ports than the node holds: a new node of twice its capacity,
    # the old one removed (never re-added under its name).
    many = [key(z, a) for z in np.linspace(-0.2, 0.2, 60) for a in np.arange(90, 215, 2.5)]
    assert len(many) > m.capacity
    old = m.handle.name
    m.set_ports(scene, many)
    assert m.handle.name != old and m.capacity >= len(many)
    assert any(
        isinstance(s, _messages.RemoveSceneNodeMessage) and s.name == old for s in sent
    )
    assert len(m.handle.batched_positions) == m.capacity
