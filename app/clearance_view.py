"""The robot's clearance in the replay: the deciding robot–obstacle pair and the capsules.

At each replay step the pair (robot point, obstacle point [m], world frame) of the robot
part nearest its own margin is a line between two small spheres, coloured by its clearance
against that margin (:func:`app.clearance.clearance_rgb`: red inside, orange closer than the
margin, green clear); *Show collision capsules* draws the check's capsules. Every node is
made once and then only moved (the capsules: two batched meshes whose geometry never
changes). Details: docs/method.md, ``app/clearance_view.py``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh
import viser

from .clearance import CLEAR_RGB, capsule_poses, clearance_rgb

#: Colour and opacity of the capsules that are not the closest one.
CAPSULE_RGB = (90, 150, 240)
CAPSULE_OPACITY = 0.4
#: Radius [m] of the closest pair's end spheres, and the line's width [px].
PAIR_SPHERE_M = 0.006
PAIR_LINE_PX = 3.0
#: Facets of the drawn capsules.
CYLINDER_SECTIONS = 48
SPHERE_SUBDIVISIONS = 3


def _circumscribed_cylinder(sections: int) -> trimesh.Trimesh:
    """A unit cylinder (radius 1, height 1, axis z, centred) whose flat facets touch the
    unit circle from outside: a polygon through the circle would lie up to
    1 − cos(π / sections) inside it, and the arm's mesh, which the capsule encloses
    tightly, would show through the facets' middles in stripes."""
    m = trimesh.creation.cylinder(
        radius=1.0 / np.cos(np.pi / sections), height=1.0, sections=sections
    )
    return m


def _circumscribed_sphere(subdivisions: int) -> trimesh.Trimesh:
    """A unit icosphere scaled so that every face lies outside the unit sphere."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    inner = float(np.min(np.abs(np.einsum("ij,ij->i", m.triangles_center, m.face_normals))))
    return trimesh.Trimesh(m.vertices / inner, m.faces, process=False)


UNIT_CYLINDER = _circumscribed_cylinder(CYLINDER_SECTIONS)
UNIT_SPHERE = _circumscribed_sphere(SPHERE_SUBDIVISIONS)


class ClearanceOverlay:
    """The closest pair and the collision capsules of the replay (persistent nodes)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self.line = None
        self.robot_pt = None
        self.obstacle_pt = None
        self.bodies = None
        self.ends = None
        self._n_caps = 0
        self._pair_rgb: tuple[int, int, int] | None = None
        self._cap_rgb: np.ndarray | None = None

    # ------------------------------------------------------------- closest pair
    def _pair_nodes(self) -> None:
        if self.line is not None:
            return
        s = self.server.scene
        self.line = s.add_line_segments(
            "/replay/closest_pair",
            np.zeros((1, 2, 3), np.float32),
            colors=CLEAR_RGB,
            thickness=PAIR_LINE_PX,
            thickness_units="screen",
            visible=False,
        )
        self.robot_pt = s.add_icosphere(
            "/replay/closest_robot", radius=PAIR_SPHERE_M, color=CLEAR_RGB, visible=False,
            cast_shadow=False,
        )  # fmt: skip
        self.obstacle_pt = s.add_icosphere(
            "/replay/closest_obstacle", radius=PAIR_SPHERE_M, color=CLEAR_RGB, visible=False,
            cast_shadow=False,
        )  # fmt: skip

    def show_pair(self, pair: np.ndarray | None, distance_m: float, margin_m: float) -> None:
        """The closest pair (2, 3) [robot point, obstacle point] [m], or hide it (None)."""
        if pair is None or not np.all(np.isfinite(pair)):
            self.hide_pair()
            return
        self._pair_nodes()
        rgb = clearance_rgb(float(distance_m), float(margin_m))
        p = np.asarray(pair, dtype=np.float32).reshape(1, 2, 3)
        self.line.points = p
        if rgb != self._pair_rgb:
            self._pair_rgb = rgb
            self.line.colors = np.tile(np.array(rgb, np.uint8), (1, 2, 1))
            self.robot_pt.color = rgb
            self.obstacle_pt.color = rgb
        self.robot_pt.position = p[0, 0]
        self.obstacle_pt.position = p[0, 1]
        for h in (self.line, self.robot_pt, self.obstacle_pt):
            if not h.visible:
                h.visible = True

    def hide_pair(self) -> None:
        for h in (self.line, self.robot_pt, self.obstacle_pt):
            if h is not None and h.visible:
                h.visible = False

    @property
    def pair_rgb(self) -> tuple[int, int, int] | None:
        """The closest pair's colour as last drawn."""
        return self._pair_rgb

    # ------------------------------------------------------------- capsules
    def _capsule_nodes(self, n: int) -> None:
        if self.bodies is not None and n == self._n_caps:
            return
        if self.bodies is not None:  # another robot (never in practice): new instance count
            self.bodies.remove()
            self.ends.remove()
        s = self.server.scene
        self._n_caps = n
        eye = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1))
        self.bodies = s.add_batched_meshes_simple(
            "/replay/capsules/bodies",
            UNIT_CYLINDER.vertices.astype(np.float32),
            UNIT_CYLINDER.faces.astype(np.int32),
            batched_wxyzs=eye,
            batched_positions=np.zeros((n, 3), np.float32),
            batched_scales=np.full((n, 3), 1e-3, np.float32),
            batched_colors=np.tile(np.array(CAPSULE_RGB, np.uint8), (n, 1)),
            opacity=CAPSULE_OPACITY,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        self.ends = s.add_batched_meshes_simple(
            "/replay/capsules/ends",
            UNIT_SPHERE.vertices.astype(np.float32),
            UNIT_SPHERE.faces.astype(np.int32),
            batched_wxyzs=np.tile(eye, (2, 1)),
            batched_positions=np.zeros((2 * n, 3), np.float32),
            batched_scales=np.full(2 * n, 1e-3, np.float32),
            batched_colors=np.tile(np.array(CAPSULE_RGB, np.uint8), (2 * n, 1)),
            opacity=CAPSULE_OPACITY,
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
            visible=False,
        )
        self._cap_rgb = None

    def show_capsules(
        self,
        segments: np.ndarray | None,
        radii: np.ndarray | None,
        colours: np.ndarray | None = None,
    ) -> None:
        """Pose the capsules (n, 2, 3) [m] with radii (n,) [m] in ``colours`` (n, 3) uint8
        (default all :data:`CAPSULE_RGB`); hide them when ``segments`` is None."""
        if segments is None or radii is None or len(segments) == 0:
            self.hide_capsules()
            return
        seg = np.asarray(segments, dtype=float)
        r = np.asarray(radii, dtype=float)
        self._capsule_nodes(len(seg))
        centres, wxyzs, scales = capsule_poses(seg, r)
        self.bodies.batched_positions = centres.astype(np.float32)
        self.bodies.batched_wxyzs = wxyzs.astype(np.float32)
        self.bodies.batched_scales = scales.astype(np.float32)
        self.ends.batched_positions = seg.reshape(-1, 3).astype(np.float32)
        self.ends.batched_scales = np.repeat(r, 2).astype(np.float32)
        if colours is None or len(colours) != len(seg):
            rgb = np.tile(np.array(CAPSULE_RGB, np.uint8), (len(seg), 1))
        else:
            rgb = np.asarray(colours, dtype=np.uint8)
        if self._cap_rgb is None or not np.array_equal(rgb, self._cap_rgb):
            self._cap_rgb = rgb.copy()
            self.bodies.batched_colors = rgb
            self.ends.batched_colors = np.repeat(rgb, 2, axis=0)
        for h in (self.bodies, self.ends):
            if not h.visible:
                h.visible = True

    def hide_capsules(self) -> None:
        for h in (self.bodies, self.ends):
            if h is not None and h.visible:
                h.visible = False

    @property
    def capsules_shown(self) -> bool:
        return self.bodies is not None and bool(self.bodies.visible)

    def hide(self) -> None:
        self.hide_pair()
        self.hide_capsules()

    def state(self) -> dict[str, Any]:
        """What is drawn (for tests): pair colour, capsule count and visibility."""
        return {
            "pair_visible": self.line is not None and bool(self.line.visible),
            "pair_rgb": self._pair_rgb,
            "capsules_visible": self.capsules_shown,
            "capsules": self._n_caps,
        }
