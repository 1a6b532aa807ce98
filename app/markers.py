"""Candidate ports as small clickable discs on the skin, one batched mesh for all of them.

A click reports the instance index; the owner maps it back to (z [m], α [deg]).
Rings mark the resilient optimum (gold), the plain optimum (silver) and the selected
port (cyan); labels name the two optima.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import trimesh
import viser

from portopt_core.scene import Scene
from portopt_core.search import Key

from .measures import PENDING_RGB
from .scene_view import wxyz_from_z

BEST_RGB = (255, 190, 0)
BEST_PLAIN_RGB = (200, 205, 215)
SELECTED_RGB = (0, 220, 255)
#: Markers sit this far outside the cylinder [m] so that the skin does not hide half of them.
LIFT_M = 0.0015


def marker_radius(scene: Scene) -> float:
    """Disc radius [m]: 42 % of the grid spacing on the skin, within 1.5–6 mm."""
    r = scene.region
    arc = scene.torso.radius_m * np.radians(r.alpha_step_deg) if r.n_alpha > 1 else 1.0
    dz = r.z_step_m if r.n_z > 1 else 1.0
    return float(np.clip(0.42 * min(arc, dz), 0.0015, 0.006))


class PortMarkers:
    """The region's candidate ports, drawn on the torso surface."""

    def __init__(self, server: viser.ViserServer, on_click: Callable[[Key], None]) -> None:
        self.server = server
        self._on_click = on_click
        self.keys: list[Key] = []
        self.positions = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        self.handle = None
        self._radius: float | None = None
        self._count = 0
        self._ring_r: dict[str, float] = {}
        self._label_text: dict[str, str] = {}
        self._rings: dict[str, object] = {}
        self._labels: dict[str, object] = {}

    def set_ports(self, scene: Scene, keys: Sequence[Key]) -> None:
        """Place one marker per port (z, α) of ``keys`` on the scene's torso."""
        t = scene.torso
        self.keys = list(keys)
        n = np.array([t.normal(a) for _, a in self.keys]).reshape(-1, 3)
        p = np.array([t.port(z, a) for z, a in self.keys]).reshape(-1, 3)
        self.normals, self.positions = n, p + LIFT_M * n
        radius = marker_radius(scene)
        wxyzs = np.array([wxyz_from_z(v) for v in n]).reshape(-1, 4).astype(np.float32)
        pos = self.positions.astype(np.float32)
        count_same = self.handle is not None and len(self.keys) == self._count
        if count_same and radius == self._radius:
            with self.server.atomic():
                self.handle.batched_positions = pos
                self.handle.batched_wxyzs = wxyzs
            return
        if self.handle is not None:
            self.handle.remove()
            self.handle = None
        self._radius, self._count = radius, len(self.keys)
        if not self.keys:
            return
        disc = trimesh.creation.cylinder(radius=radius, height=0.35 * radius, sections=20)
        self.handle = self.server.scene.add_batched_meshes_simple(
            "/ports/markers",
            disc.vertices.astype(np.float32),
            disc.faces.astype(np.int32),
            batched_wxyzs=wxyzs,
            batched_positions=pos,
            batched_scales=np.ones(len(self.keys), dtype=np.float32),
            batched_colors=np.tile(np.array(PENDING_RGB, dtype=np.uint8), (len(self.keys), 1)),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )

        @self.handle.on_click
        def _(event) -> None:
            i = event.instance_index
            if i is not None and 0 <= i < len(self.keys):
                self._on_click(self.keys[i])

    def set_colours(self, colours: np.ndarray, scales: np.ndarray) -> None:
        """Per-marker colours (n, 3) uint8 and size factors (n,)."""
        if self.handle is None or len(colours) != len(self.keys):
            return
        with self.server.atomic():
            self.handle.batched_colors = np.asarray(colours, dtype=np.uint8)
            self.handle.batched_scales = np.asarray(scales, dtype=np.float32)

    def index(self, k: Key) -> int | None:
        try:
            return self.keys.index(k)
        except ValueError:
            return None

    def world_point(self, k: Key) -> np.ndarray | None:
        """Where the marker of port k is drawn [m] (for tests that click it)."""
        i = self.index(k)
        return None if i is None else self.positions[i].copy()

    def mark(self, name: str, scene: Scene, k: Key | None, text: str | None = None) -> None:
        """Show ring ``name`` (best, best_plain, selected) around port k, or hide it."""
        colour = {"best": BEST_RGB, "best_plain": BEST_PLAIN_RGB, "selected": SELECTED_RGB}[name]
        ring = self._rings.get(name)
        label = self._labels.get(name)
        if k is None:
            if ring is not None:
                ring.visible = False
            if label is not None:
                label.visible = False
            return
        t = scene.torso
        nrm = t.normal(k[1])
        p = t.port(*k) + (LIFT_M + 0.0008) * nrm
        r = (self._radius or 0.004) * {"best": 1.65, "best_plain": 1.65, "selected": 2.1}[name]
        if ring is None or self._ring_r.get(name) != r:
            if ring is not None:
                ring.remove()
            tor = trimesh.creation.torus(
                major_radius=r, minor_radius=0.18 * r, major_sections=40, minor_sections=8
            )
            ring = self.server.scene.add_mesh_simple(
                f"/ports/ring_{name}",
                tor.vertices.astype(np.float32),
                tor.faces.astype(np.int32),
                color=colour,
                cast_shadow=False,
            )
            self._ring_r[name] = r
            self._rings[name] = ring
        ring.position = p
        ring.wxyz = wxyz_from_z(nrm)
        ring.visible = True
        if text:
            if label is None or self._label_text.get(name) != text:
                if label is not None:
                    label.remove()
                label = self.server.scene.add_label(
                    f"/ports/label_{name}",
                    text,
                    position=p + 0.012 * nrm,
                    font_screen_scale=0.75,
                    anchor="bottom-center",
                )
                self._label_text[name] = text
                self._labels[name] = label
            label.position = p + 0.012 * nrm
            label.visible = True
