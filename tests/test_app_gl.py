"""The port markers never make WebGL draw a disposed batched mesh (issue 9, item 6.12).

Chromium logged "GL_INVALID_OPERATION: glDrawElementsInstanced: Vertex shader input
type does not match the type of the bound vertex attribute" when the candidate ports
changed (the region's steps or ends) in a tab that had just loaded. The markers were one
``add_batched_meshes_simple`` node that was removed and re-added under the same name,
with a new disc geometry, whenever the port count or the disc radius changed. viser's
client (1.1.1, ``mesh/BatchedMeshBase.tsx``) keeps the React component of a re-added
node and rebuilds its InstancedMesh2 in an effect: the old mesh is disposed (its
``uint instanceIndex`` attribute deleted) but stays in the three.js scene until React
commits the new one; a frame drawn in between draws it with no ``instanceIndex`` array,
so WebGL feeds the shader's uint input the float default and fails the draw. Whether a
frame falls in that window depends on the page's scheduling, so a busy, freshly loaded
tab shows it; an idle tab rarely does.

The markers now keep one node with one unit-disc geometry and update positions,
orientations, scales (the disc radius) and colours in place, which viser's client does
without rebuilding the mesh. First the server-side invariant (no browser), then the
trigger in headless Chromium: fresh tabs whose ports change while they settle, with no
WebGL error on the console.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import viser
from portopt_app.markers import PortMarkers

from portopt_core.case.io import default_scene
from portopt_core.search import key

#: (z_min, z_max, z_step [m], α_min, α_max, α_step [deg]): port counts and disc radii
#: differ from one to the next (175, 91, 35 and 21 ports; 6 mm and 4.2 mm discs).
REGIONS = [
    (-0.10, 0.10, 0.05, 150.0, 210.0, 10.0),
    (-0.10, 0.10, 0.025, 150.0, 210.0, 10.0),
    (0.05, 0.15, 0.05, 150.0, 210.0, 10.0),
]


FIELDS = ("z_min_m", "z_max_m", "z_step_m", "alpha_min_deg", "alpha_max_deg", "alpha_step_deg")


def _ports(scene):
    return [key(z, a) for z, a in scene.region.ports()]


def test_marker_node_is_updated_in_place_when_the_ports_change():
    """Region changes (port count, disc radius, back again) never remove or re-add the
    batched markers node: the same handle, one disc geometry, new instance arrays."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        sent: list[str] = []
        queue = server.scene._queue_scene_message

        def spy(message):
            if getattr(message, "name", "") == "/ports/markers":
                sent.append(type(message).__name__)
            return queue(message)

        server.scene._queue_scene_message = spy
        m = PortMarkers(server, lambda k: None)
        base = default_scene()
        m.set_ports(base, _ports(base))
        handle = m.handle
        vertices = np.asarray(handle.vertices).copy()
        radii = []
        for region in REGIONS + [None]:  # None: back to the first region
            scene = (
                base
                if region is None
                else base.with_region(**dict(zip(FIELDS, region, strict=True)))
            )
            keys = _ports(scene)
            m.set_ports(scene, keys)
            assert m.handle is handle
            n, cap = len(keys), m.capacity
            # One instance count for the node's life (MARKER_CAPACITY): the ports first,
            # the rest drawn at scale 0.
            assert np.asarray(handle.batched_positions).shape == (cap, 3)
            assert np.asarray(handle.batched_wxyzs).shape == (cap, 4)
            assert np.asarray(handle.batched_colors).shape == (cap, 3)
            scales = np.asarray(handle.batched_scales)
            assert scales.shape == (cap,)
            np.testing.assert_allclose(scales[:n], m._radius, rtol=1e-6)
            assert not scales[n:].any()
            np.testing.assert_allclose(
                np.asarray(handle.batched_positions)[:n], m.positions, atol=1e-6
            )
            radii.append(m._radius)
            # Colours and size factors scale the unit disc by the current radius.
            m.set_colours(np.zeros((n, 3), np.uint8), np.full(n, 0.7, np.float32))
            np.testing.assert_allclose(
                np.asarray(handle.batched_scales)[:n], 0.7 * m._radius, rtol=1e-6
            )
            assert not np.asarray(handle.batched_colors)[:n].any()
        assert len(set(radii)) > 1, "the regions must change the disc radius too"
        np.testing.assert_array_equal(np.asarray(handle.vertices), vertices)
        assert sent.count("BatchedMeshesMessage") == 1, sent
        assert "RemoveSceneNodeMessage" not in sent, sent
    finally:
        server.stop()


# ================================================================== in the browser

from browser_util import (  # noqa: E402
    CHROMIUM,
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    PageErrors,
    open_page,
    start_app,
    sync_page,
    wait_frames,
)

needs_chromium = pytest.mark.skipif(
    not HAVE_CHROMIUM, reason=f"browser tests need Chromium at {CHROMIUM}"
)
ERRORS = PageErrors()


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db", workers=1)
    yield a
    a.stop()


@needs_chromium
@pytest.mark.browser
def test_ports_changing_while_a_tab_settles_draw_no_disposed_batched_mesh(app, browser):
    """Fresh tabs, each sent three region changes (each a new port count and a new disc
    radius) at a different moment after it shows the page, then back to the first
    region: the console shows no WebGL error and the markers follow the last region."""
    first = app.scene.region
    start = (
        first.z_min_m,
        first.z_max_m,
        first.z_step_m,
        first.alpha_min_deg,
        first.alpha_max_deg,
        first.alpha_step_deg,
    )
    for delay_ms in (300, 450, 600, 750):
        pg = open_page(browser, app.url, ERRORS)
        try:
            pg.locator("canvas[data-engine]").wait_for(state="visible", timeout=STATE_TIMEOUT_MS)
            pg.get_by_role("button", name="Run search", exact=True).wait_for(
                timeout=STATE_TIMEOUT_MS
            )
            # The trigger's timing, not a wait: the changes come at a chosen moment after
            # the tab shows the page, 30 ms apart (a frame falls between them or not).
            pg.wait_for_timeout(delay_ms)
            for region in REGIONS + [start]:
                assert app.region.set_region(*region)
                time.sleep(0.03)
            assert len(app.markers.keys) == first.size
            sync_page(pg, app)  # the tab has every change ...
            wait_frames(pg, 3)  # ... and has drawn a few frames of the new markers
            ERRORS.check()
        finally:
            pg.context.close()
