"""Checks of a /2 scene's anatomy that need its meshes: where organs, tumour and skin are.

Run by :class:`~portopt_core.scene.Scene` once its parts are built, only when the scene
uses a /2 field (a /1 scene is checked exactly as before). Every refusal is one
:class:`~portopt_core.errors.SceneError` line naming the field.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import trimesh

from .errors import SceneError
from .scene_anatomy import MeshOrgan
from .scene_values import _fmt_vec

if TYPE_CHECKING:
    from .scene import Organ, Scene

#: A tumour centre this deep [m] inside an organ that does not host it is refused: the
#: tool would have to pass through that organ (a point on its surface is allowed).
TUMOR_DEPTH_TOL_M = 0.005
#: A host organ's surface must be within this distance [m] of the tumour centre.
HOST_REACH_M = 0.03
#: Without a skin, a mesh organ's centroid may lie at most this far [m] outside the torso
#: cylinder (a fitted cylinder is not the body).
CYLINDER_SLACK_M = 0.05
#: Axis points checked to lie inside the skin (ports are cast from them).
_AXIS_SAMPLES = 7


def organ_sdf(organ: Organ | MeshOrgan, points: np.ndarray) -> np.ndarray:
    """Exact signed distance [m] (negative inside) from points (n, 3) [m] to the organ."""
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    if isinstance(organ, MeshOrgan):
        mesh = trimesh.Trimesh(organ.vertices_m, organ.faces, process=False)
        # trimesh's sign is positive inside; ours is positive outside.
        return -np.asarray(trimesh.proximity.signed_distance(mesh, pts), dtype=float)
    return np.linalg.norm(pts - organ.center_m, axis=1) - organ.radius_m


def check_anatomy(scene: Scene) -> None:
    """Refuse a /2 scene whose organs, tumour or skin are not where a body has them."""
    skin = scene.skin.surface() if scene.skin is not None else None
    torso = scene.torso
    tumor = scene.tumor
    c = tumor.center_m
    if skin is not None:
        z = np.linspace(scene.region.z_min_m, scene.region.z_max_m, _AXIS_SAMPLES)
        axis_pts = torso.center_m + z[:, None] * torso.axis
        inside = skin.contains(axis_pts)
        if not inside.all():
            k = int(np.argmin(inside))
            raise SceneError(
                f"skin.mesh {scene.skin.data.path.name}: the skin does not contain the torso "
                f"axis at z = {z[k]:.3g} m (point {_fmt_vec(axis_pts[k])} m); ports are cast "
                "outwards from the axis, which must run inside the body"
            )
        if not skin.contains(c.reshape(1, 3))[0]:
            raise SceneError(f"tumor.center_m {_fmt_vec(c)} must lie inside the skin")
        if not skin.contains(tumor.contour(64)).all():
            field = "tumor.contour_m" if tumor.contour_m is not None else "tumor.contour_radius_m"
            raise SceneError(f"{field}: the contour must lie inside the skin")
    for i, organ in enumerate(scene.organs):
        where = f"organs[{i}]"
        if isinstance(organ, MeshOrgan):
            centre = organ.center_m
            if skin is not None:
                if not skin.contains(centre.reshape(1, 3))[0]:
                    raise SceneError(
                        f"{where}.mesh {organ.describe()}: the organ's centre "
                        f"{_fmt_vec(centre)} m lies outside the skin (wrong units or "
                        "frame.to_base?)"
                    )
            elif not torso.contains(centre, margin_m=-CYLINDER_SLACK_M):
                raise SceneError(
                    f"{where}.mesh {organ.describe()}: the organ's centre {_fmt_vec(centre)} m "
                    f"lies more than {CYLINDER_SLACK_M * 100:g} cm outside the torso cylinder "
                    "(wrong units or frame.to_base?)"
                )
        depth = -float(organ_sdf(organ, c)[0])  # > 0: the centre is inside
        if organ.hosts_tumor:
            if -depth > HOST_REACH_M:
                raise SceneError(
                    f"{where}.hosts_tumor: the tumour centre is {-depth * 100:.1f} cm from "
                    f"{organ.name}'s surface; a host organ carries the tumour (within "
                    f"{HOST_REACH_M * 100:g} cm)"
                )
        elif isinstance(organ, MeshOrgan) and depth > TUMOR_DEPTH_TOL_M:
            raise SceneError(
                f"tumor.center_m {_fmt_vec(c)} lies {depth * 100:.1f} cm inside {where} "
                f"{organ.name}, which does not host it (set \"hosts_tumor\": true on the organ "
                "that carries the tumour, or move the tumour)"
            )
