"""The case in 3D: patient on the table, torso cylinder, organs, tumour, and the robot.

Everything is in the world frame (the KUKA base frame, z up), metres. The robot's
meshes are posed by pinocchio forward kinematics of the engine's own model. The body is
the scene's skin mesh when it has one (a /2 case: the patient's own surface, on which
the ports lie), else example-robot-data's human posed by
:func:`portopt_core.case.body.patient_body` around the torso cylinder.

Mesh organs and the skin are sent to the page once per geometry: a node shows a mesh's
triangles as read (base frame) and its ``position`` is the organ's ``offset_m``, so
moving an organ updates one position instead of sending its triangles again.
"""

from __future__ import annotations

import threading

import numpy as np
import pinocchio as pin
import trimesh
import viser
import viser.transforms as tf

from portopt_core.case.anatomy import MeshOrgan
from portopt_core.case.body import (
    BODY_COLOR,
    TABLE_COLOR,
    TORSO_PARTS,
    body_pose,
    patient_body,
    table_mesh,
)
from portopt_core.case.scene import Scene
from portopt_core.robot.model import URDF_PATH, Robot

# KIDNEY_RGB is re-exported: the legend and the tests take the colours from this module.
from .anatomy_view import KIDNEY_RGB, mesh_key, organ_colours  # noqa: F401
from .messages import pretty_name

# Display colours (RGB 0-255); the legend in the panel uses the same values.
TORSO_RGB = (80, 150, 230)
TUMOUR_RGB = (214, 40, 150)
CONTOUR_RGB = (255, 220, 0)
PLANE_RGB = (255, 170, 60)
TABLE_DISPLAY_RGB = tuple(min(255, c + 45) for c in TABLE_COLOR)  # lighter under our lights
FLOOR_Z_M = -0.85
TRUNK_OPACITY_FACTOR = 0.45  # operating-room floor, below the table (display only)
#: A skin mesh is drawn at this share of the skin opacity: translucent enough that the
#: organs read through it, opaque enough that it reads as skin over the grey table and
#: its shape (where the ports are) shows.
SKIN_OPACITY_FACTOR = 0.8


def wxyz_from_z(direction: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of the smallest rotation taking +z to ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, d)
    s, c = np.linalg.norm(axis), float(z @ d)
    if s < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0]) if c > 0 else np.array([0.0, 1.0, 0.0, 0.0])
    return tf.SO3.exp(axis / s * np.arctan2(s, c)).wxyz


def cylinder_patch(
    scene: Scene,
    z_lo: float,
    z_hi: float,
    a_lo: float,
    a_hi: float,
    radius_offset_m: float = 0.0,
    n_z: int = 2,
    n_a: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices, faces of the torso surface for z ∈ [z_lo, z_hi] [m], α ∈ [a_lo, a_hi] [deg]."""
    t = scene.torso
    R = t.frame()
    if n_a is None:
        n_a = max(2, int(abs(a_hi - a_lo) / 3.0) + 2)
    zs = np.linspace(z_lo, z_hi, max(2, n_z))
    al = np.radians(np.linspace(a_lo, a_hi, n_a))
    r = t.radius_m + radius_offset_m
    normals = np.cos(al)[:, None] * R[:, 0] + np.sin(al)[:, None] * R[:, 2]
    V = (t.center_m + zs[:, None, None] * t.axis + r * normals[None, :, :]).reshape(-1, 3)
    faces = []
    for i in range(len(zs) - 1):
        for j in range(n_a - 1):
            a, b = i * n_a + j, i * n_a + j + 1
            c, d = (i + 1) * n_a + j, (i + 1) * n_a + j + 1
            faces += [(a, c, b), (b, c, d)]
    return V.astype(np.float32), np.array(faces, dtype=np.int32)


def _circle(center: np.ndarray, u: np.ndarray, v: np.ndarray, r: float, n: int = 64) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, n + 1)
    return center + r * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)


def polyline_segments(points: np.ndarray) -> np.ndarray:
    """(n-1, 2, 3) segments of a polyline (n, 3); NaN points are skipped."""
    p = np.asarray(points, dtype=float)
    ok = np.all(np.isfinite(p), axis=1)
    seg = np.stack([p[:-1], p[1:]], axis=1)
    keep = ok[:-1] & ok[1:]
    return seg[keep].astype(np.float32)


#: The drawn trunk skin stays this far inside the torso cylinder [m] (display only).
SKIN_INSET_M = 0.001


def trunk_under_cylinder(vertices: np.ndarray, scene: Scene) -> np.ndarray:
    """The trunk's vertices [m] pulled radially to at most the torso radius − 1 mm.

    Why: the ports, the region patch and the rings lie on the torso cylinder (the
    search's body model), but the body mesh bulges up to ~1 cm beyond it. A translucent
    mesh in WebGL still writes depth, so the skin in front of the patch hid it in
    stripes and made the ports look as if under the skin. Drawn this way the skin
    matches the model the search uses. Beyond the cylinder's ends the limit opens at
    45° so that the chest and the pelvis keep their shape.
    """
    t = scene.torso
    V = np.asarray(vertices, dtype=float)
    d = V - t.center_m
    z = d @ t.axis
    radial = d - z[:, None] * t.axis
    r = np.linalg.norm(radial, axis=1)
    beyond = np.maximum(np.abs(z) - t.half_length_m, 0.0)
    limit = t.radius_m - SKIN_INSET_M + beyond
    f = np.where(r > limit, limit / np.maximum(r, 1e-12), 1.0)
    return (t.center_m + z[:, None] * t.axis + radial * f[:, None]).astype(np.float32)


#: A mesh organ whose centroid is this close to the torso axis [m] is labelled at its
#: foot end, others at their outermost point (see mesh_label_point).
AXIAL_ORGAN_M = 0.03


def mesh_label_point(scene: Scene, organ: MeshOrgan) -> np.ndarray:
    """Where a mesh organ's label stands [m]: at its vertex farthest out from the torso
    axis in the direction of its centroid (organs side by side are labelled apart), or
    for an organ along the axis (vessels, spine) at its end towards the feet."""
    t = scene.torso
    V = organ.vertices_m
    d = organ.center_m - t.center_m
    radial = d - (d @ t.axis) * t.axis
    if np.linalg.norm(radial) < AXIAL_ORGAN_M:
        return V[int(np.argmin((V - t.center_m) @ t.axis))]
    return V[int(np.argmax((V - t.center_m) @ (radial / np.linalg.norm(radial))))]


#: Colour of a short scan's extrapolated skin (its wireframe), RGB 0-255.
EXTRAPOLATED_RGB = (70, 110, 200)


def extrapolated_faces(scene: Scene) -> np.ndarray | None:
    """Indices of the skin's faces beyond the scanned range (``skin.scanned_z_m``: z along
    the torso axis from its centre [m], by the face's centroid); None without one."""
    if scene.skin is None or scene.skin.scanned_z_m is None:
        return None
    lo, hi = scene.skin.scanned_z_m
    V, F = scene.skin.data.vertices, scene.skin.data.faces
    z = (V[F].mean(axis=1) - scene.torso.center_m) @ scene.torso.axis
    return np.flatnonzero((z < lo) | (z > hi))


class CaseView:
    """Draws the patient, the table, the torso cylinder, the kidneys and the tumour."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.body_handles: list = []
        self.torso_handles: list = []
        self.static: list = []
        self.organ_handles: list = []
        self.tumour_handles: list = []
        self.skin_opacity = 0.5
        self._torso_visible = True
        self._body_key: tuple | None = None
        #: The skin mesh node of a /2 case (None: the human body is drawn instead).
        self.skin_handle = None
        #: A short scan's extrapolated skin, drawn as a wireframe over it (None: none).
        self.skin_ext_handle = None
        self._skin_key: str | None = None
        #: Organ nodes by index: (geometry key, node); a mesh node is reused while its key
        #: (triangles and colour) stays the same.
        self._organ_nodes: dict[int, tuple[tuple, object]] = {}
        #: Names of the organs the surgeon hid (display only; the search still avoids them).
        self.hidden: set[str] = set()
        self._scene: Scene | None = None

    # -------------------------------------------------------------- drawing
    def draw(self, scene: Scene) -> None:
        """(Re)draw the whole case; the body and table only when the torso changed."""
        body_key = (
            tuple(scene.torso.center_m),
            tuple(scene.torso.axis),
            scene.torso.radius_m,
            scene.torso.length_m,
            tuple(scene.torso.alpha_zero_direction),
            tuple(scene.robot.base_xyz_m),
            tuple(scene.robot.base_rpy_deg),
            None if scene.skin is None else mesh_key(scene.skin.data),
        )
        if body_key != self._body_key:
            self._draw_body(scene)
            self._body_key = body_key
        self.draw_organs(scene)

    def _draw_body(self, scene: Scene) -> None:
        for h in [*self.body_handles, *self.torso_handles, *self.static]:
            h.remove()
        self.body_handles = []
        if scene.skin is not None:
            self._draw_skin(scene)
        else:
            if self.skin_handle is not None:
                self.skin_handle.remove()
                self.skin_handle, self._skin_key = None, None
            self._draw_human(scene)
        self._draw_room(scene)
        self.torso_handles = self._draw_torso(scene)

    def _draw_skin(self, scene: Scene) -> None:
        """The scene's skin mesh (sent once per mesh), in place of the generic human.

        The generic body's head and limbs are not drawn around a patient's own skin:
        posed on the fitted cylinder they would not match a real patient's surface.
        """
        assert scene.skin is not None
        data = scene.skin.data
        key = mesh_key(data)
        if self.skin_handle is None or key != self._skin_key:
            if self.skin_handle is not None:
                self.skin_handle.remove()
            if self.skin_ext_handle is not None:
                self.skin_ext_handle.remove()
                self.skin_ext_handle = None
            ext = extrapolated_faces(scene)
            if ext is not None and len(ext):
                # A short scan's skin beyond its ends: drawn distinctly (a wireframe in its
                # own colour over the skin), for the surgeon sees it is a guess.
                self.skin_ext_handle = self.server.scene.add_mesh_simple(
                    "/case/skin_extrapolated",
                    np.asarray(data.vertices, dtype=np.float32),
                    np.asarray(data.faces[ext], dtype=np.int32),
                    color=EXTRAPOLATED_RGB,
                    wireframe=True,
                    opacity=0.45,
                    cast_shadow=False,
                    receive_shadow=False,
                )
            self.skin_handle = self.server.scene.add_mesh_simple(
                "/case/skin",
                np.asarray(data.vertices, dtype=np.float32),
                np.asarray(data.faces, dtype=np.int32),
                color=BODY_COLOR,
                opacity=self.skin_opacity * SKIN_OPACITY_FACTOR,
                material="standard",
                cast_shadow=False,
                receive_shadow=False,
                visible=self.skin_opacity > 0.01,
            )
            self._skin_key = key

    def _draw_human(self, scene: Scene) -> None:
        s = self.server.scene
        parts = patient_body(scene)
        # The trunk over the ports is drawn fainter than the rest of the body so that the
        # port colours and the organs read through the skin.
        trunk = trimesh.util.concatenate([p.mesh for p in parts if p.name in TORSO_PARTS])
        trunk.vertices = trunk_under_cylinder(trunk.vertices, scene)
        rest = trimesh.util.concatenate([p.mesh for p in parts if p.name not in TORSO_PARTS])
        self.body_handles = [
            s.add_mesh_simple(
                f"/case/body_{name}",
                m.vertices.astype(np.float32),
                m.faces.astype(np.int32),
                color=BODY_COLOR,
                opacity=self.skin_opacity * f,
                material="standard",
                cast_shadow=False,
                receive_shadow=False,
            )
            for name, m, f in (("trunk", trunk, TRUNK_OPACITY_FACTOR), ("rest", rest, 1.0))
        ]

    def _draw_room(self, scene: Scene) -> None:
        """The table, its column, the robot's pedestal, the floor and the world axes."""
        s = self.server.scene
        table = table_mesh(scene)
        if scene.skin is not None:
            # The table is sized for the generic body; its top goes under the skin's back.
            anterior = body_pose(scene).rotation[:, 0]
            back = float((np.asarray(scene.skin.data.vertices) @ anterior).min())
            top = float((np.asarray(table.vertices) @ anterior).max())
            table.apply_translation((back - top) * anterior)
        static = [
            s.add_mesh_simple(
                "/case/table",
                table.vertices.astype(np.float32),
                table.faces.astype(np.int32),
                color=TABLE_DISPLAY_RGB,
                flat_shading=True,
            )
        ]
        # A column under the table and a pedestal under the robot, down to the floor.
        lo = table.bounds[0]
        tc = table.bounds.mean(axis=0)
        h_col = lo[2] - FLOOR_Z_M
        if h_col > 0.05:
            static.append(
                s.add_box(
                    "/case/table_column",
                    color=(130, 136, 146),
                    dimensions=(0.22, 0.4, h_col),
                    position=(tc[0], tc[1], FLOOR_Z_M + h_col / 2),
                )
            )
        base = scene.robot.base_xyz_m
        h_ped = base[2] - FLOOR_Z_M
        if h_ped > 0.05:
            static.append(
                s.add_box(
                    "/case/robot_pedestal",
                    color=(105, 110, 120),
                    dimensions=(0.3, 0.3, h_ped),
                    position=(base[0], base[1], FLOOR_Z_M + h_ped / 2),
                )
            )
        static.append(
            s.add_grid(
                "/case/floor",
                width=4.0,
                height=4.0,
                cell_size=0.25,
                section_size=1.0,
                position=(0.4, 0.0, FLOOR_Z_M),
                plane_color=(238, 240, 243),
                plane_opacity=1.0,
                cell_color=(215, 218, 224),
                section_color=(190, 194, 202),
            )
        )
        static.append(
            s.add_frame("/case/world", axes_length=0.08, axes_radius=0.003, origin_radius=0.006)
        )
        self.static = static

    def _draw_torso(self, scene: Scene) -> list:
        s = self.server.scene
        t = scene.torso
        half = t.half_length_m
        V, F = cylinder_patch(scene, -half, half, 0.0, 360.0, n_z=2, n_a=73)
        hs = [
            s.add_mesh_simple(
                "/case/torso",
                V,
                F,
                color=TORSO_RGB,
                opacity=0.12,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
                visible=self._torso_visible,
            )
        ]
        R = t.frame()
        rings = np.concatenate(
            [
                polyline_segments(_circle(t.center_m + z * t.axis, R[:, 0], R[:, 2], t.radius_m))
                for z in (-half, half)
            ]
        )
        hs.append(
            s.add_line_segments(
                "/case/torso_rings",
                rings,
                colors=TORSO_RGB,
                thickness=1.5,
                thickness_units="screen",
                visible=self._torso_visible,
            )
        )
        hs.append(
            s.add_label(
                "/case/torso_label",
                f"torso cylinder r {t.radius_m * 100:.1f} cm, L {t.length_m * 100:.0f} cm",
                position=t.center_m + half * t.axis + t.radius_m * t.normal(90),
                font_screen_scale=0.8,
                anchor="bottom-center",
                visible=self._torso_visible,
            )
        )
        return hs

    def draw_organs(self, scene: Scene) -> None:
        """(Re)draw the organs and the tumour (its contour, cutting plane and direction).

        A mesh organ's node is kept while its triangles and colour stay the same (an
        organ moved, another edited): only its position (``offset_m``) is updated.
        """
        s = self.server.scene
        self._scene = scene
        kept = {id(node) for _key, node in self._organ_nodes.values()}
        # A sphere that a mesh organ replaces under the same name is left to viser's
        # same-name replacement (add_mesh_simple below), which sends the new node's pose:
        # removed first, the page kept the sphere's position for the new mesh (the
        # kidneys of a case imported over the default one were drawn 0.5 m off).
        replaced = {
            f"/case/organs/{i}" for i, o in enumerate(scene.organs) if isinstance(o, MeshOrgan)
        }
        for h in [*self.organ_handles, *self.tumour_handles]:
            if id(h) not in kept and getattr(h, "name", None) not in replaced:
                h.remove()  # mesh nodes are reused or removed below
        # Built aside and swapped in whole: a reader (the organ list's visibility, a test
        # waiting on a moved organ) never sees a half-built list (a fresh-clone CI read
        # organ_handles[2] of an empty list mid-redraw).
        handles: list = []
        colours = organ_colours(scene)
        meshes = any(isinstance(o, MeshOrgan) for o in scene.organs)
        for i, (o, rgb) in enumerate(zip(scene.organs, colours, strict=True)):
            visible = o.name not in self.hidden
            if isinstance(o, MeshOrgan):
                node = self._mesh_node(i, o, rgb)
                node.visible = visible
                anchor = mesh_label_point(scene, o)
                text = pretty_name(o.name)  # δ is in the Organs folder
            else:
                old = self._organ_nodes.pop(i, None)
                if old is not None:
                    old[1].remove()
                node = s.add_icosphere(
                    f"/case/organs/{i}",
                    radius=o.radius_m,
                    color=rgb,
                    # Opaque on purpose: WebGL draws opaque meshes before translucent
                    # ones, so the translucent skin and torso blend over the kidneys.
                    # Translucent (e.g. opacity 0.6), they would be sorted among the
                    # translucent meshes and the skin or torso drawn first would hide them.
                    opacity=None,
                    subdivisions=3,
                    position=o.center_m,
                    cast_shadow=False,
                    visible=visible,
                )
                anchor = o.center_m - np.array([0.0, 0.0, o.radius_m])
                name = pretty_name(o.name) if meshes else o.name.replace("_", " ")
                text = f"{name} (δ {o.radius_m * 100:.1f} cm)"
            handles.append(node)
            handles.append(
                s.add_label(
                    f"/case/organ_labels/{i}",
                    text,
                    position=anchor,
                    font_screen_scale=0.8,
                    anchor="top-center",
                    visible=visible,
                )
            )
        self.organ_handles = handles
        for i in [j for j in self._organ_nodes if j >= len(scene.organs)]:
            self._organ_nodes.pop(i)[1].remove()
        tu = scene.tumor
        u, _ = tu.plane_basis()
        n = tu.plane_normal
        contour = tu.contour(96)
        plane_r = tu.size_m * 1.9  # a circle's radius, or a polyline's reach
        disc = trimesh.creation.cylinder(radius=plane_r, height=0.0005, sections=48)
        self.tumour_handles = [
            s.add_icosphere("/case/tumour", radius=0.006, color=TUMOUR_RGB, position=tu.center_m),
            s.add_line_segments(
                "/case/tumour_contour",
                polyline_segments(contour),
                colors=CONTOUR_RGB,
                thickness=4.0,
                thickness_units="screen",
            ),
            s.add_mesh_simple(
                "/case/tumour_plane",
                disc.vertices.astype(np.float32),
                disc.faces.astype(np.int32),
                color=PLANE_RGB,
                opacity=0.45,
                side="double",
                position=tu.center_m,
                wxyz=wxyz_from_z(n),
                cast_shadow=False,
                receive_shadow=False,
            ),
            s.add_arrows(
                "/case/tumour_cut_dir",
                np.array([[tu.center_m + 0.035 * n, tu.center_m + 0.012 * n]]),
                colors=PLANE_RGB,
                shaft_radius=0.0012,
                head_radius=0.003,
                head_length=0.006,
            ),
            s.add_label(
                "/case/tumour_label",
                "tumour: contour + cutting plane",
                position=tu.center_m + plane_r * u,
                font_screen_scale=0.8,
                anchor="center-left",
            ),
        ]

    def _mesh_node(self, i: int, organ: MeshOrgan, rgb: tuple[int, int, int]):
        """Organ i's mesh node: the one on the page when its triangles and colour are
        unchanged (moved to the organ's offset), else a new one (sent once)."""
        key = (mesh_key(organ.data), rgb)
        old = self._organ_nodes.get(i)
        if old is not None and old[0] == key:
            node = old[1]
            if not np.array_equal(np.asarray(node.position), organ.offset_m):
                node.position = tuple(float(x) for x in organ.offset_m)
            return node
        # The old node (if any) is replaced by name, not removed first: see draw_organs.
        node = self.server.scene.add_mesh_simple(
            f"/case/organs/{i}",
            np.asarray(organ.data.vertices, dtype=np.float32),
            np.asarray(organ.data.faces, dtype=np.int32),
            color=rgb,
            opacity=None,  # opaque: see the sphere's note in draw_organs
            material="standard",
            flat_shading=False,
            position=tuple(float(x) for x in organ.offset_m),
            cast_shadow=False,
            receive_shadow=False,
        )
        self._organ_nodes[i] = (key, node)
        return node

    def set_organ_visible(self, name: str, visible: bool) -> None:
        """Show or hide one organ and its label (display only)."""
        if visible:
            self.hidden.discard(name)
        else:
            self.hidden.add(name)
        scene = self._scene
        if scene is None:
            return
        for i, o in enumerate(scene.organs):
            if o.name == name and 2 * i + 1 < len(self.organ_handles):
                with self.server.atomic():
                    self.organ_handles[2 * i].visible = bool(visible)
                    self.organ_handles[2 * i + 1].visible = bool(visible)

    # -------------------------------------------------------------- toggles
    def set_skin_opacity(self, opacity: float) -> None:
        self.skin_opacity = float(opacity)
        for h, f in zip(self.body_handles, (TRUNK_OPACITY_FACTOR, 1.0), strict=False):
            h.opacity = self.skin_opacity * f
            h.visible = self.skin_opacity > 0.01
        if self.skin_handle is not None:
            self.skin_handle.opacity = self.skin_opacity * SKIN_OPACITY_FACTOR
            self.skin_handle.visible = self.skin_opacity > 0.01

    def set_torso_visible(self, visible: bool) -> None:
        self._torso_visible = bool(visible)
        for h in self.torso_handles:
            h.visible = self._torso_visible


class RobotView:
    """The robot's visual meshes, posed by forward kinematics of joint angles q [rad]."""

    def __init__(self, server: viser.ViserServer, scene: Scene) -> None:
        self.server = server
        self.lock = threading.Lock()
        self.base = pin.SE3(scene.robot.base_transform())
        robot = Robot(base_transform=scene.robot.base_transform())
        self.model = robot.model
        self.data = self.model.createData()
        self.geom = pin.buildGeomFromUrdf(
            self.model,
            str(URDF_PATH),
            pin.GeometryType.VISUAL,
            package_dirs=[str(URDF_PATH.parent)],
        )
        self.gdata = pin.GeometryData(self.geom)
        self.handles = []
        for g in self.geom.geometryObjects:
            mesh = trimesh.load(g.meshPath, force="mesh")
            V = (np.asarray(mesh.vertices) * np.asarray(g.meshScale)).astype(np.float32)
            rgba = np.asarray(g.meshColor)
            self.handles.append(
                server.scene.add_mesh_simple(
                    f"/robot/{g.name}",
                    V,
                    np.asarray(mesh.faces, dtype=np.int32),
                    color=tuple(int(c) for c in np.clip(rgba[:3] * 255, 0, 255)),
                    flat_shading=False,
                    material="standard",
                )
            )
        self.label = server.scene.add_label(
            "/robot/label",
            "KUKA LBR iiwa 14 + Micro-IGES",
            position=self.base.translation + np.array([0.0, -0.16, 0.0]),
            font_screen_scale=0.8,
            anchor="top-center",
        )
        self.q = np.zeros(self.model.nq)
        self.set_q(self.q)

    def poses(self, q: np.ndarray) -> list[pin.SE3]:
        """World poses of every visual geometry at joint angles q [rad]."""
        with self.lock:
            pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
            pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
            out = []
            for g, M in zip(self.geom.geometryObjects, self.gdata.oMg, strict=True):
                # The base transform lives in joint 1's placement; geometry fixed to the
                # universe (link 0) must be moved by it here.
                out.append(self.base * M if g.parentJoint == 0 else pin.SE3(M))
            return out

    def set_base(self, base_transform: np.ndarray) -> None:
        """Stand the robot at ``base_transform`` (4×4, world ← base [m]) and re-pose it:
        joint 1's placement takes the base, as :class:`portopt_core.robot.model.Robot`
        does (the meshes stay; only their poses are sent)."""
        with self.lock:
            old = self.base
            self.base = pin.SE3(np.asarray(base_transform, dtype=float))
            j1 = self.model.jointPlacements[1]
            self.model.jointPlacements[1] = self.base * old.inverse() * j1
        self.label.position = self.base.translation + np.array([0.0, -0.16, 0.0])
        self.set_q(self.q)

    def set_q(self, q: np.ndarray) -> None:
        """Pose the meshes at joint angles q [rad] (12 values)."""
        self.q = np.asarray(q, dtype=float).copy()
        poses = self.poses(self.q)
        with self.server.atomic():
            for h, M in zip(self.handles, poses, strict=True):
                h.position = M.translation
                h.wxyz = tf.SO3.from_matrix(M.rotation).wxyz

    def remove(self) -> None:
        for h in self.handles:
            h.remove()
        self.label.remove()
        self.handles = []
