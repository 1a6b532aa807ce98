"""Candidate ports as small discs on the skin, one batched mesh for all of them.

Rings mark the resilient optimum (gold), the plain optimum (silver) and the selected port
(cyan); labels on short pins name the two optima. Picking is done here from the click's ray
and the clicking tab's camera (a disc is only a few pixels wide): an optimum's label, then a
disc, a ring's band, else the port whose grid cell the click falls in. The discs are one
``add_batched_meshes_simple`` node created once and updated in place (instance arrays and
scales, never its geometry; never removed and re-added): a geometry change makes viser
1.1.1's client draw a disposed mesh (GL_INVALID_OPERATION, tests/test_app_gl.py). Why:
docs/method.md, ``app/markers.py``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np
import trimesh
import viser

from portopt_core.case.scene import Scene
from portopt_core.outputs.colours import PENDING_RGB
from portopt_core.search import Key

from .scene_view import wxyz_from_z
from .skin_surface import port_points, skin_picker

BEST_RGB = (255, 190, 0)
BEST_PLAIN_RGB = (200, 205, 215)
SELECTED_RGB = (0, 220, 255)
#: Markers sit this far outside the cylinder [m] so that the skin does not hide half of them.
LIFT_M = 0.0015
#: The optima's labels float this far out along the skin normal [m], on a pin from their
#: port, so that they sit clear of the neighbouring discs.
PIN_M = 0.03
#: Screen-mode label metrics of viser 1.1.1: a 12 CSS px em at font_screen_scale 1,
#: glyphs about 0.62 em wide on average; the box gets this margin [px] around it.
LABEL_EM_PX = 12.0
LABEL_SCALE = 0.95
LABEL_MARGIN_PX = 4.0
#: Every marker is this disc (radius 1, height 0.35) scaled per instance to the disc
#: radius: the batched node's geometry never changes (see the module's note).
UNIT_DISC = trimesh.creation.cylinder(radius=1.0, height=0.35, sections=20)
#: Instances of the batched node, fixed for its life: a region's ports take the first
#: ones, the rest are drawn at scale 0. viser's client checks each per-instance colour
#: array against the instance count its positions set, and a tab that connects later
#: replays only the newest message of each property, in the order they were last sent:
#: after the ports moved without their colours changing, it met the newer colours
#: before the newer positions, against the count of the node's first message ("Invalid
#: batched_colors length: 525, expected 3 or 36"). With one count for the node's life
#: every array it ever gets has that length. A region of more ports makes a new node of
#: twice the capacity (a new name: the old one is removed, never re-added).
MARKER_CAPACITY = 2048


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
        #: Held by set_ports and set_colours: colours for the new ports must not reach the
        #: page before their positions (the page refuses colours of another length).
        self._lock = threading.Lock()
        self.keys: list[Key] = []
        self.positions = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))
        #: Per port, the engine's reason when its ray misses the skin ("" on the skin).
        self.off_skin: dict[Key, str] = {}
        self.handle = None
        self._radius: float | None = None
        self._count = 0
        #: Instances of the batched node (MARKER_CAPACITY, or more for a bigger region).
        self.capacity = 0
        self._generation = 0
        #: Size factor of each marker (set_colours); the disc's scale is radius × factor.
        self._factors = np.ones(0, dtype=np.float32)
        self._ring_r: dict[str, float] = {}
        self._label_text: dict[str, str] = {}
        self._rings: dict[str, object] = {}
        self._labels: dict[str, object] = {}
        self._pins: dict[str, object] = {}
        #: Where each visible mark is: name -> (port key, label world point or None).
        self.marked: dict[str, tuple[Key, np.ndarray | None]] = {}
        self._scene: Scene | None = None
        #: Called with the client (tab) of each click that selected a port.
        self.on_pick_client: Callable[[object], None] | None = None

        @server.scene.on_click()
        def _(event) -> None:
            k = self.pick(
                np.asarray(event.ray_origin, dtype=float),
                np.asarray(event.ray_direction, dtype=float),
                event.screen_pos,
                event.client.camera if event.client is not None else None,
            )
            if k is not None:
                if self.on_pick_client is not None:
                    self.on_pick_client(event.client)
                self._on_click(k)

    def set_ports(self, scene: Scene, keys: Sequence[Key]) -> None:
        """Place one marker per port (z, α) of ``keys`` on the scene's torso.

        The batched node is made once and then updated in place (instances, scales,
        colours); see the module's note on why it is never removed and re-added.
        """
        with self._lock:
            self._set_ports(scene, keys)

    def _set_ports(self, scene: Scene, keys: Sequence[Key]) -> None:
        self._scene = scene
        self.keys = list(keys)
        # The engine's port geometry: on the skin mesh when the scene has one (its normal
        # there), else on the torso cylinder. A port whose ray misses the skin is drawn at
        # the cylinder's point; it is infeasible (off_skin says why).
        body = port_points(scene, self.keys)
        n, p = body.normals, body.points
        self.off_skin = dict(zip(self.keys, body.off_skin, strict=True))
        self.normals, self.positions = n, p + LIFT_M * n
        radius = marker_radius(scene)
        count = len(self.keys)
        if count == 0:  # never 0 instances: keep the last ones, hidden
            self._radius, self._count = radius, 0
            if self.handle is not None:
                self.handle.visible = False
            return
        if count > self.capacity and self.handle is not None:
            self.handle.remove()
            self.handle = None
        if self.handle is None:
            self.capacity = max(MARKER_CAPACITY, self.capacity)
            while self.capacity < count:
                self.capacity *= 2
        cap = self.capacity
        wxyzs = np.zeros((cap, 4), dtype=np.float32)
        wxyzs[:, 0] = 1.0
        wxyzs[:count] = np.array([wxyz_from_z(v) for v in n]).reshape(-1, 4)
        pos = np.zeros((cap, 3), dtype=np.float32)
        pos[:count] = self.positions
        pos[count:] = self.positions[0]  # unused instances: at a port, at scale 0
        recount = count != self._count
        rescale = recount or radius != self._radius
        self._radius, self._count = radius, count
        if recount or self.handle is None:
            self._factors = np.ones(count, dtype=np.float32)
        if self.handle is None:
            self._generation += 1
            self.handle = self.server.scene.add_batched_meshes_simple(
                f"/ports/markers{'' if self._generation == 1 else f'_{self._generation}'}",
                UNIT_DISC.vertices.astype(np.float32),
                UNIT_DISC.faces.astype(np.int32),
                batched_wxyzs=wxyzs,
                batched_positions=pos,
                batched_scales=self._scales(),
                batched_colors=self._colours(None),
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
            )
            # No per-disc click handler: PortMarkers.pick answers every click (see above).
            return
        with self.server.atomic():  # one batch of messages
            self.handle.batched_positions = pos
            self.handle.batched_wxyzs = wxyzs
            if rescale:
                self.handle.batched_scales = self._scales()
            if recount:
                self.handle.batched_colors = self._colours(None)
            if not self.handle.visible:
                self.handle.visible = True

    @property
    def colours(self) -> np.ndarray:
        """The colours (n, 3) uint8 the page draws for the region's n ports."""
        if self.handle is None:
            return np.zeros((0, 3), dtype=np.uint8)
        return np.asarray(self.handle.batched_colors)[: self._count]

    @property
    def drawn_positions(self) -> np.ndarray:
        """The disc centres (n, 3) [m] the page draws for the region's n ports."""
        if self.handle is None:
            return np.zeros((0, 3))
        return np.asarray(self.handle.batched_positions)[: self._count]

    def _scales(self) -> np.ndarray:
        """Per-instance scales of the unit disc [m]: the radius times the size factor (0
        beyond the region's ports)."""
        out = np.zeros(self.capacity, dtype=np.float32)
        out[: self._count] = float(self._radius or 0.004) * self._factors[: self._count]
        return out

    def _colours(self, colours: np.ndarray | None) -> np.ndarray:
        """Per-instance colours (capacity, 3) uint8: ``colours`` for the ports (None: all
        pending), pending beyond them."""
        out = np.tile(np.array(PENDING_RGB, dtype=np.uint8), (self.capacity, 1))
        if colours is not None:
            out[: len(colours)] = colours
        return out

    def set_colours(self, colours: np.ndarray, scales: np.ndarray) -> None:
        """Per-marker colours (n, 3) uint8 and size factors (n,); ignored unless n is the
        number of ports now drawn."""
        with self._lock:
            if self.handle is None or not self.keys or len(colours) != self._count:
                return
            self._factors = np.asarray(scales, dtype=np.float32).reshape(-1)
            with self.server.atomic():
                self.handle.batched_colors = self._colours(np.asarray(colours, dtype=np.uint8))
                self.handle.batched_scales = self._scales()

    def index(self, k: Key) -> int | None:
        try:
            return self.keys.index(k)
        except ValueError:
            return None

    def world_point(self, k: Key) -> np.ndarray | None:
        """Where the marker of port k is drawn [m] (for tests that click it)."""
        i = self.index(k)
        return None if i is None else self.positions[i].copy()

    def port_point(self, scene: Scene, k: Key) -> tuple[np.ndarray, np.ndarray]:
        """(point on the body [m], outward normal) of port k, as its disc is drawn."""
        i = self.index(k) if scene is self._scene else None
        if i is not None:
            n = self.normals[i]
            return self.positions[i] - LIFT_M * n, n
        body = port_points(scene, [k])
        return body.points[0], body.normals[0]

    def mark(self, name: str, scene: Scene, k: Key | None, text: str | None = None) -> None:
        """Show ring ``name`` (best, best_plain, selected) around port k, or hide it.

        With ``text`` the ring gets a label on a pin standing PIN_M out of the skin.
        """
        colour = {"best": BEST_RGB, "best_plain": BEST_PLAIN_RGB, "selected": SELECTED_RGB}[name]
        ring = self._rings.get(name)
        label = self._labels.get(name)
        pin = self._pins.get(name)
        if k is None or not text:
            for h in (label, pin):
                if h is not None:
                    h.visible = False
        if k is None:
            if ring is not None:
                ring.visible = False
            self.marked.pop(name, None)
            return
        p, nrm = self.port_point(scene, k)
        p = p + (LIFT_M + 0.0008) * nrm
        r = self.ring_radius(name)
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
        if not text:
            self.marked[name] = (k, None)
            return
        top = p + PIN_M * nrm
        if label is None or self._label_text.get(name) != text:
            if label is not None:
                label.remove()
            label = self.server.scene.add_label(
                f"/ports/label_{name}",
                text,
                position=top,
                font_screen_scale=LABEL_SCALE,
                anchor="bottom-center",
            )
            self._label_text[name] = text
            self._labels[name] = label
        pts = np.array([[p + r * nrm * 0.2, top]], dtype=np.float32)
        if pin is None:
            pin = self.server.scene.add_line_segments(
                f"/ports/pin_{name}", pts, colors=colour, thickness=2.0, thickness_units="screen"
            )
            self._pins[name] = pin
        pin.points = pts
        pin.visible = True
        label.position = top
        label.visible = True
        self.marked[name] = (k, top)

    def ring_radius(self, name: str) -> float:
        """Major radius [m] of ring ``name`` (it scales with the discs)."""
        return (self._radius or 0.004) * {"best": 1.65, "best_plain": 1.65, "selected": 2.1}[name]

    # ------------------------------------------------------------------ picking
    def label_box(self, name: str, camera) -> tuple[float, float, float, float] | None:
        """Screen box (u0, v0, u1, v1), OpenCV-normalised 0..1, of the label of ``name``
        as the tab with ``camera`` draws it, margin included; None when not shown."""
        mk = self.marked.get(name)
        if mk is None or mk[1] is None or camera is None:
            return None
        w_px, h_px = float(camera.image_width), float(camera.image_height)
        if w_px <= 0 or h_px <= 0:
            return None
        uv = project(mk[1], camera)
        if uv is None:
            return None
        em = LABEL_EM_PX * LABEL_SCALE
        text = self._label_text.get(name, "")
        w = (0.62 * len(text) + 0.4) * em + 2 * LABEL_MARGIN_PX
        h = 1.45 * em + 2 * LABEL_MARGIN_PX
        u, v = uv
        # anchor bottom-center: the text stands on the pin's top.
        return (
            u - 0.5 * w / w_px,
            v - (h - LABEL_MARGIN_PX) / h_px,
            u + 0.5 * w / w_px,
            v + LABEL_MARGIN_PX / h_px,
        )

    def pick(
        self,
        origin: np.ndarray,
        direction: np.ndarray,
        screen_pos: tuple[float, float] | None = None,
        camera=None,
    ) -> Key | None:
        """The port a click selects, or None: an optimum's label, else the disc under
        the click, else a ring's band, else the grid cell the click falls in.

        ``origin``/``direction``: the click's ray [m] (world); ``screen_pos``: where it
        was, OpenCV-normalised; ``camera``: the clicking tab's camera.
        """
        scene = self._scene
        if scene is None or not self.keys:
            return None
        if screen_pos is not None and camera is not None:
            for name in ("best", "best_plain"):
                box = self.label_box(name, camera)
                if box is not None:
                    u, v = float(screen_pos[0]), float(screen_pos[1])
                    if box[0] <= u <= box[2] and box[1] <= v <= box[3]:
                        return self.marked[name][0]
        hit = body_hit(scene, origin, direction)
        if hit is None:
            return None
        r = self._radius or 0.004
        # A skin hit lies on the skin itself, a cylinder hit at the discs' lifted height.
        drawn = self.positions - (LIFT_M * self.normals if scene.skin is not None else 0.0)
        near = np.linalg.norm(drawn - hit, axis=1)
        i = int(np.argmin(near))
        if near[i] <= 1.1 * r:  # on a disc: that disc, even under another port's ring
            return self.keys[i]
        rings = []
        for name, (k, _top) in self.marked.items():
            d = float(np.linalg.norm(hit - self.port_point(scene, k)[0]))
            rr = self.ring_radius(name)
            if abs(d - rr) <= 0.18 * rr + 0.001:  # on the ring's band (1 mm of slack)
                rings.append((d, k))
        if rings:
            return min(rings)[0]
        return self.cell_port(scene, hit)

    def cell_port(self, scene: Scene, point: np.ndarray) -> Key | None:
        """The port whose grid cell holds the torso-surface ``point`` [m], or None.

        A cell spans half a grid step on each side of its port (a region one port wide
        in z or α gets 1.5 disc radii there); the nearest port wins.
        """
        t = scene.torso
        R = t.frame()
        d = np.asarray(point, dtype=float) - t.center_m
        z = float(d @ t.axis)
        a = np.degrees(np.arctan2(float(d @ R[:, 2]), float(d @ R[:, 0])))
        keys = np.asarray(self.keys, dtype=float)
        da = (a - keys[:, 1] + 180.0) % 360.0 - 180.0
        reg = scene.region
        r = self._radius or 0.004
        half_z = max(0.5 * reg.z_step_m if reg.n_z > 1 else 0.0, 1.5 * r)
        arc = np.radians(np.abs(da)) * t.radius_m
        half_arc = max(
            0.5 * np.radians(reg.alpha_step_deg) * t.radius_m if reg.n_alpha > 1 else 0.0, 1.5 * r
        )
        dz = np.abs(z - keys[:, 0])
        inside = (dz <= half_z + 1e-9) & (arc <= half_arc + 1e-9)
        if not np.any(inside):
            return None
        score = np.where(inside, (dz / half_z) ** 2 + (arc / half_arc) ** 2, np.inf)
        return self.keys[int(np.argmin(score))]


def project(p: np.ndarray, camera) -> tuple[float, float] | None:
    """OpenCV-normalised screen point (u, v) of world point p [m] for a viser camera
    (None when behind it)."""
    import viser.transforms as tf

    R = tf.SO3(np.asarray(camera.wxyz, dtype=float)).as_matrix()
    pc = R.T @ (np.asarray(p, dtype=float) - np.asarray(camera.position, dtype=float))
    if pc[2] <= 1e-9:
        return None
    f = 0.5 / np.tan(float(camera.fov) / 2)
    return (0.5 + f * pc[0] / pc[2] / float(camera.aspect), 0.5 + f * pc[1] / pc[2])


def body_hit(scene: Scene, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
    """Where a click's ray first meets the body [m]: the skin mesh when the scene has one,
    else the torso cylinder (lifted to the discs' height), or None."""
    picker = skin_picker(scene)
    if picker is None:
        return ray_cylinder(scene, origin, direction, LIFT_M)
    return picker.first_hit(origin, direction)


def ray_cylinder(
    scene: Scene, origin: np.ndarray, direction: np.ndarray, lift_m: float = 0.0
) -> np.ndarray | None:
    """Where the ray first meets the torso cylinder (radius + ``lift_m``) from outside,
    within the torso's length [m], or None."""
    t = scene.torso
    o = np.asarray(origin, dtype=float) - t.center_m
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    a = t.axis
    op, dp = o - (o @ a) * a, d - (d @ a) * a
    A, B, C = dp @ dp, 2 * (op @ dp), op @ op - (t.radius_m + lift_m) ** 2
    disc = B * B - 4 * A * C
    if A < 1e-12 or disc < 0:
        return None
    for s in sorted(((-B - np.sqrt(disc)) / (2 * A), (-B + np.sqrt(disc)) / (2 * A))):
        if s > 0:
            q = o + s * d
            if abs(q @ a) <= t.half_length_m + 1e-9:
                return q + t.center_m
    return None
