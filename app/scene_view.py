"""The case in 3D: patient on the table, torso cylinder, kidneys, tumour, and the robot.

Everything is in the world frame (the KUKA base frame, z up), metres. The robot's
meshes are posed by pinocchio forward kinematics of the engine's own model; the body
is example-robot-data's human, posed by :func:`portopt_core.human.patient_body`.
"""

from __future__ import annotations

import threading

import numpy as np
import pinocchio as pin
import trimesh
import viser
import viser.transforms as tf

from portopt_core.human import BODY_COLOR, TABLE_COLOR, TORSO_PARTS, patient_body, table_mesh
from portopt_core.robot import URDF_PATH, Robot
from portopt_core.scene import Scene

# Display colours (RGB 0-255); the legend in the panel uses the same values.
TORSO_RGB = (80, 150, 230)
KIDNEY_RGB = (225, 45, 45)
TUMOUR_RGB = (214, 40, 150)
CONTOUR_RGB = (255, 220, 0)
PLANE_RGB = (255, 170, 60)
TABLE_DISPLAY_RGB = tuple(min(255, c + 45) for c in TABLE_COLOR)  # lighter under our lights
FLOOR_Z_M = -0.85
TRUNK_OPACITY_FACTOR = 0.45  # operating-room floor, below the table (display only)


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
        )
        if body_key != self._body_key:
            self._draw_body(scene)
            self._body_key = body_key
        self.draw_organs(scene)

    def _draw_body(self, scene: Scene) -> None:
        s = self.server.scene
        for h in [*self.body_handles, *self.torso_handles, *self.static]:
            h.remove()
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
        table = table_mesh(scene)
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
        self.torso_handles = self._draw_torso(scene)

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
        """(Re)draw the kidneys and the tumour (its contour, cutting plane and direction)."""
        s = self.server.scene
        for h in [*self.organ_handles, *self.tumour_handles]:
            h.remove()
        self.organ_handles = []
        for i, o in enumerate(scene.organs):
            self.organ_handles.append(
                s.add_icosphere(
                    f"/case/organs/{i}",
                    radius=o.radius_m,
                    color=KIDNEY_RGB,
                    # Opaque on purpose: WebGL draws opaque meshes before translucent
                    # ones, so the translucent skin and torso blend over the kidneys.
                    # At opacity 0.6 they were sorted among the translucent meshes and
                    # the skin or torso drawn first hid them (issue 9, 6.6).
                    opacity=None,
                    subdivisions=3,
                    position=o.center_m,
                    cast_shadow=False,
                )
            )
            self.organ_handles.append(
                s.add_label(
                    f"/case/organ_labels/{i}",
                    f"{o.name.replace('_', ' ')} (δ {o.radius_m * 100:.1f} cm)",
                    position=o.center_m - np.array([0.0, 0.0, o.radius_m]),
                    font_screen_scale=0.8,
                    anchor="top-center",
                )
            )
        tu = scene.tumor
        u, _ = tu.plane_basis()
        n = tu.plane_normal
        contour = tu.contour(96)
        plane_r = tu.contour_radius_m * 1.9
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

    # -------------------------------------------------------------- toggles
    def set_skin_opacity(self, opacity: float) -> None:
        self.skin_opacity = float(opacity)
        for h, f in zip(self.body_handles, (TRUNK_OPACITY_FACTOR, 1.0), strict=False):
            h.opacity = self.skin_opacity * f
            h.visible = self.skin_opacity > 0.01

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
