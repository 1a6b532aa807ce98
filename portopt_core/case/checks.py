"""Checks of a /2 scene's anatomy that need its meshes: where organs, tumour and skin are.

Run by :class:`~.scene.Scene` once its parts are built, only when the scene
uses a /2 field (a /1 scene gets only the /1 checks). Every refusal is one
:class:`~portopt_core.errors.SceneError` line naming the field. Inside-the-skin is the
generalised winding number, most points certified in clusters (:func:`inside_mesh`);
a tumour's depth in an organ is exact (float64), for organs whose bounds hold it.
Cost and the certificate: docs/method.md, ``case/checks.py``.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ..errors import SceneError
from .anatomy import MeshOrgan
from .meshes import MeshData
from .skin import inside_triangles
from .values import _fmt_vec, _printable

if TYPE_CHECKING:
    from .scene import Organ, Scene

__all__ = [
    "CYLINDER_SLACK_M",
    "HOST_REACH_M",
    "TUMOR_DEPTH_TOL_M",
    "check_anatomy",
    "inside_mesh",
    "organ_sdf",
    "surface_clearance",
]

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
#: Contour points checked to lie inside the skin.
_CONTOUR_SAMPLES = 64
#: Two certified balls must overlap by this much [m] to join their points: far above the
#: float64 rounding of distances a few metres from the origin (~1e-15 m).
_OVERLAP_TOL_M = 1e-9
#: Triangles whose bounding ball is more than this many times the median are bounded one
#: by one (a cap's fan across a tessellated cylinder), the others through one k-d tree.
_LARGE_TRIANGLE = 4.0
#: Point-triangle pairs computed at once by :func:`organ_sdf` (bounds its temporaries).
_PAIRS_PER_CHUNK = 200_000


# --------------------------------------------------------------------------------------
# Geometry.


def surface_clearance(mesh: MeshData, points: np.ndarray) -> np.ndarray:
    """A lower bound [m] (>= 0) of each point's distance to the mesh's surface.

    Each triangle T lies in the ball of centre c_T (its centroid) and radius ρ_T (its
    farthest corner from c_T), so d(p, T) >= |p − c_T| − ρ_T and the distance to the
    surface is at least min_T (|p − c_T| − ρ_T). That minimum is taken exactly over the
    few large triangles and bounded below, through a k-d tree of the centroids, over the
    others: min_T |p − c_T| − max ρ_T.

    Args:
        mesh: the surface (base frame) [m].
        points: (n, 3) points [m], base frame.
    """
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    a, b, c = (mesh.vertices[mesh.faces[:, k]] for k in range(3))
    centre = (a + b + c) / 3.0
    rho = np.sqrt(np.max([np.einsum("ij,ij->i", q - centre, q - centre) for q in (a, b, c)], 0))
    large = rho > _LARGE_TRIANGLE * float(np.median(rho))
    bound = np.full(len(p), np.inf)
    small = ~large
    if np.any(small):
        # An unbalanced tree builds 2x faster; it is queried only a few dozen times.
        tree = cKDTree(centre[small], balanced_tree=False, compact_nodes=False)
        nearest, _ = tree.query(p)
        bound = np.minimum(bound, nearest - float(rho[small].max()))
    big_centre, big_rho = centre[large], rho[large]
    step = max(1, _PAIRS_PER_CHUNK // len(p))
    for s in range(0, len(big_rho), step):
        d = np.linalg.norm(p[:, None, :] - big_centre[None, s : s + step], axis=2)
        bound = np.minimum(bound, (d - big_rho[s : s + step]).min(axis=1))
    return np.maximum(bound, 0.0)


def inside_mesh(mesh: MeshData, points: np.ndarray) -> np.ndarray:
    """(n,) bool: whether each point (n, 3) [m] lies inside the closed mesh.

    The same decision as the generalised winding number of every point (winding > 1/2,
    :meth:`~.skin.SkinSurface.contains`), computed for one point of
    each cluster of points joined by overlapping surface-free balls
    (:func:`surface_clearance`): along the union of such balls no surface is crossed, so
    the winding number cannot change. A point near the surface is its own cluster.
    Every pair of points is compared: meant for the few dozen points of a scene check.
    """
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    n = len(p)
    if n == 0:
        return np.zeros(0, dtype=bool)
    clear = surface_clearance(mesh, p)
    gap = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    i, j = np.nonzero(gap < clear[:, None] + clear[None, :] - _OVERLAP_TOL_M)
    _, label = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)))
    first = np.unique(label, return_index=True)[1]
    return inside_triangles(mesh.vertices[mesh.faces], p[first])[label]


def organ_sdf(organ: Organ | MeshOrgan, points: np.ndarray) -> np.ndarray:
    """Exact signed distance [m] (negative inside) from points (n, 3) [m] to the organ.

    For a mesh: the distance to the nearest of all its triangles (float64, no index to
    build), the sign from the winding number.
    """
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    if not isinstance(organ, MeshOrgan):
        return np.linalg.norm(pts - organ.center_m, axis=1) - organ.radius_m
    tri = organ.vertices_m[organ.faces]
    dist = np.empty(len(pts))
    for k, q in enumerate(pts):
        best = np.inf
        for s in range(0, len(tri), _PAIRS_PER_CHUNK):
            part = tri[s : s + _PAIRS_PER_CHUNK]
            # A zero-area triangle may give NaN; it is skipped: in a closed mesh its edges
            # belong to its neighbours too.
            with np.errstate(all="ignore"):
                near = trimesh.triangles.closest_point(part, np.broadcast_to(q, (len(part), 3)))
            d = np.linalg.norm(near - q, axis=1)
            if np.any(np.isfinite(d)):
                best = min(best, float(np.nanmin(d)))
        dist[k] = best
    return np.where(inside_triangles(tri, pts), -dist, dist)


# --------------------------------------------------------------------------------------
# The checks.


#: Scenes whose anatomy passed (keys of :func:`_anatomy_key`): the app rebuilds the scene
#: at every region or task edit, and the checks (winding numbers on the skin) took
#: 0.1–0.5 s each time on a 152k-face skin.
_PASSED: OrderedDict[tuple[Any, ...], None] = OrderedDict()
_PASSED_MAX = 64


def _values(part: Any) -> tuple[Any, ...]:
    """A dataclass part's field values as a hashable tuple (arrays by their bytes)."""
    out: list[Any] = []
    for f in dataclasses.fields(part):
        v = getattr(part, f.name)
        out.append((v.shape, v.tobytes()) if isinstance(v, np.ndarray) else v)
    return tuple(out)


def _anatomy_key(scene: Scene) -> tuple[Any, ...]:
    """Everything check_anatomy reads: meshes by content, organs, tumour, torso, z range."""
    return (
        scene.skin.identity() if scene.skin is not None else None,
        None if scene.frame_to_base is None else scene.frame_to_base.tobytes(),
        tuple(o.identity() if isinstance(o, MeshOrgan) else _values(o) for o in scene.organs),
        _values(scene.tumor),
        _values(scene.torso),
        scene.region.z_min_m,
        scene.region.z_max_m,
    )


def check_anatomy(scene: Scene) -> None:
    """Refuse a /2 scene whose organs, tumour or skin are not where a body has them.

    A scene that passed once is not checked again when only what the checks do not read
    changes (the region's α range and steps, the task, the robot, names).
    """
    key = _anatomy_key(scene)
    if key in _PASSED:
        _PASSED.move_to_end(key)
        return
    _check_anatomy(scene)
    _PASSED[key] = None
    while len(_PASSED) > _PASSED_MAX:
        _PASSED.popitem(last=False)


def _check_anatomy(scene: Scene) -> None:
    torso, tumor = scene.torso, scene.tumor
    c = tumor.center_m
    meshes = [(i, o) for i, o in enumerate(scene.organs) if isinstance(o, MeshOrgan)]
    if scene.skin is not None:
        skin = scene.skin.data
        z = np.linspace(scene.region.z_min_m, scene.region.z_max_m, _AXIS_SAMPLES)
        axis_pts = torso.center_m + z[:, None] * torso.axis
        contour = tumor.contour(_CONTOUR_SAMPLES)
        centres = np.array([o.center_m for _, o in meshes]).reshape(-1, 3)
        # One query for every point: clusters span the groups (axis, tumour, organs).
        inside = inside_mesh(skin, np.vstack([axis_pts, c, contour, centres]))
        on_axis, at_tumor = inside[:_AXIS_SAMPLES], inside[_AXIS_SAMPLES]
        on_contour = inside[_AXIS_SAMPLES + 1 : _AXIS_SAMPLES + 1 + _CONTOUR_SAMPLES]
        at_centre = inside[_AXIS_SAMPLES + 1 + _CONTOUR_SAMPLES :]
        if not on_axis.all():
            k = int(np.argmin(on_axis))
            raise SceneError(
                f"skin.mesh {_printable(skin.path.name, 80)}: the skin does not contain the "
                f"torso axis at z = {z[k]:.3g} m (point {_fmt_vec(axis_pts[k])} m); ports are "
                "cast outwards from the axis, which must run inside the body"
            )
        if not at_tumor:
            raise SceneError(f"tumor.center_m {_fmt_vec(c)} must lie inside the skin")
        if not on_contour.all():
            field = "tumor.contour_m" if tumor.contour_m is not None else "tumor.contour_radius_m"
            raise SceneError(f"{field}: the contour must lie inside the skin")
        for (i, organ), ok in zip(meshes, at_centre, strict=True):
            if not ok:
                unmoved = bool(inside_mesh(skin, organ.center_m - organ.offset_m)[0])
                _outside(f"organs[{i}]", organ, "outside the skin", unmoved)
    else:
        for i, organ in meshes:
            if not torso.contains(organ.center_m, margin_m=-CYLINDER_SLACK_M):
                unmoved = organ.center_m - organ.offset_m
                _outside(
                    f"organs[{i}]",
                    organ,
                    f"more than {CYLINDER_SLACK_M * 100:g} cm outside the torso cylinder",
                    torso.contains(unmoved, margin_m=-CYLINDER_SLACK_M),
                )
    for i, organ in enumerate(scene.organs):
        _check_tumor_depth(f"organs[{i}]", organ, c)


def _outside(where: str, organ: MeshOrgan, outside: str, unmoved_inside: bool) -> None:
    """Refuse an organ whose centre lies ``outside`` the body, naming what put it there."""
    centre = _fmt_vec(organ.center_m)
    if unmoved_inside and np.any(organ.offset_m != 0.0):
        # The file alone puts the organ inside: the scene's offset moved it out.
        raise SceneError(
            f"{where}.offset_m {_fmt_vec(organ.offset_m)} m puts the centre of "
            f"{organ.describe()} at {centre} m, {outside} (without the offset it is inside)"
        )
    raise SceneError(
        f"{where}.mesh {organ.describe()}: the organ's centre {centre} m lies {outside} "
        "(wrong units or frame.to_base?)"
    )


def _check_tumor_depth(where: str, organ: Organ | MeshOrgan, c: np.ndarray) -> None:
    """A host organ must carry the tumour; another mesh organ must not swallow it."""
    if not organ.hosts_tumor:
        if not isinstance(organ, MeshOrgan):
            return  # a sphere keeps /1's rule: the tumour may lie in its bounding sphere
        lo, hi = organ.bounds_m
        if np.any(c < lo) or np.any(c > hi):
            return  # outside the organ's bounds, so outside the organ
    depth = -float(organ_sdf(organ, c)[0])  # > 0: the centre is inside
    if organ.hosts_tumor:
        if -depth > HOST_REACH_M:
            raise SceneError(
                f"{where}.hosts_tumor: the tumour centre is {-depth * 100:.1f} cm from "
                f"{organ.name}'s surface; a host organ carries the tumour (within "
                f"{HOST_REACH_M * 100:g} cm)"
            )
    elif depth > TUMOR_DEPTH_TOL_M:
        raise SceneError(
            f"tumor.center_m {_fmt_vec(c)} lies {depth * 100:.1f} cm inside {where} "
            f'{organ.name}, which does not host it (set "hosts_tumor": true on the organ '
            "that carries the tumour, or move the tumour)"
        )
