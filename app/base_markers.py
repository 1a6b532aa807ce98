"""The candidate robot bases of a search over bases, as discs on the floor.

One disc per base of ``robot.base_grid`` at its origin (world frame; the floor is the
base's own height), coloured by that base's best score (the port map's measure and
colour scale: F* with resilience, else F; grey until it has one), and a ring round the
base in view. A click whose ray meets the floor plane within :data:`PICK_M` of a disc
chooses that base. The discs are one batched node with a fixed instance count
(:data:`~portopt_core.case.scene.MAX_BASES`; unused ones at scale 0), for the same reason
as the port markers' (app/markers.py): viser's client checks every per-instance array
against the count of the node's first message.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import trimesh
import viser

from portopt_core.case.scene import MAX_BASES, Scene
from portopt_core.outputs.colours import PENDING_RGB

BaseKey = tuple[float, float, float]

#: Disc radius [m] and how far from a disc's centre a click on the floor still picks it.
DISC_M = 0.035
PICK_M = 0.05
RING_RGB = (0, 220, 255)
NODE = "/bases/discs"
UNIT_DISC = trimesh.creation.cylinder(radius=1.0, height=0.12, sections=24)


class BaseMarkers:
    """The candidate bases on the floor, and the pick of one by a click."""

    def __init__(self, server: viser.ViserServer, on_click: Callable[[BaseKey, object], None]):
        self.server = server
        self._on_click = on_click
        self.offsets: list[BaseKey] = []
        self.positions = np.zeros((0, 3))
        self.chosen: BaseKey | None = None
        self.handle = server.scene.add_batched_meshes_simple(
            NODE,
            np.asarray(UNIT_DISC.vertices, np.float32),
            np.asarray(UNIT_DISC.faces, np.int32),
            batched_wxyzs=np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (MAX_BASES, 1)),
            batched_positions=np.zeros((MAX_BASES, 3), np.float32),
            batched_scales=np.zeros(MAX_BASES, np.float32),
            batched_colors=np.tile(np.array(PENDING_RGB, np.uint8), (MAX_BASES, 1)),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )
        self.ring = server.scene.add_mesh_simple(
            "/bases/ring",
            *_ring(),
            color=RING_RGB,
            visible=False,
        )

        @server.scene.on_click()
        def _(event) -> None:
            b = self.pick(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
            if b is not None:
                self._on_click(b, event.client)

    def set_bases(self, scene: Scene | None) -> None:
        """Draw ``scene``'s candidate bases (none without a base grid)."""
        grid = [] if scene is None or scene.robot.base_grid is None else scene.robot.bases()
        self.offsets = [o for o, _p in grid]
        self.positions = np.array([p.base_xyz_m for _o, p in grid]).reshape(-1, 3)
        pos = np.zeros((MAX_BASES, 3), np.float32)
        pos[: len(grid)] = self.positions
        # Lifted a little: the disc lies on the floor, not in it.
        pos[: len(grid), 2] += 0.003
        with self.server.atomic():
            self.handle.batched_positions = pos
            self.handle.batched_scales = self._scales(np.ones(len(grid)))
            self.set_colours([PENDING_RGB] * len(grid))
        if self.chosen not in self.offsets:
            self.choose(None)

    def set_colours(self, colours: Sequence[Sequence[int]]) -> None:
        """One RGB per base, in ``offsets`` order."""
        c = np.tile(np.array(PENDING_RGB, np.uint8), (MAX_BASES, 1))
        if len(colours):
            c[: len(colours)] = np.asarray(colours, np.uint8)
        self.handle.batched_colors = c

    def choose(self, offset: BaseKey | None) -> None:
        """Ring the base at ``offset`` (None: no ring)."""
        self.chosen = offset
        if offset is None or offset not in self.offsets:
            self.ring.visible = False
            return
        self.ring.position = self.positions[self.offsets.index(offset)]
        self.ring.visible = True

    def pick(self, origin: np.ndarray, direction: np.ndarray) -> BaseKey | None:
        """The base whose disc a click's ray meets on the floor plane (z of the bases),
        or None."""
        if not self.offsets:
            return None
        z = float(self.positions[0, 2])
        d = np.asarray(direction, dtype=float)
        if abs(d[2]) < 1e-9:
            return None
        t = (z - float(origin[2])) / d[2]
        if t <= 0:
            return None
        hit = np.asarray(origin, dtype=float) + t * d
        dist = np.linalg.norm(self.positions[:, :2] - hit[:2], axis=1)
        i = int(np.argmin(dist))
        return self.offsets[i] if dist[i] <= PICK_M else None

    def colours(self) -> np.ndarray:
        """The RGB of each base drawn (``offsets`` order)."""
        return np.asarray(self.handle.batched_colors)[: len(self.offsets)]

    def _scales(self, factors: np.ndarray) -> np.ndarray:
        """Per-instance scales of the unit disc [m] (0 beyond the grid's bases)."""
        s = np.zeros(MAX_BASES, np.float32)
        s[: len(factors)] = DISC_M * np.asarray(factors, np.float32)
        return s


def _ring() -> tuple[np.ndarray, np.ndarray]:
    """A flat ring round a disc (vertices [m] float32, faces uint32)."""
    m = trimesh.creation.annulus(r_min=DISC_M * 1.25, r_max=DISC_M * 1.55, height=0.006)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)
