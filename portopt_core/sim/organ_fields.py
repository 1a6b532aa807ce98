"""The repulsive fields of a scene's organs, as the controller's two paths use them.

A sphere of radius δ: the paper's v = k1·exp(−k2·d²/δ²)·d/‖d‖ (d from the centre), in
closed form. A mesh organ: ρ = sdf(p) + δ, v = k1·exp(−k2·ρ²/δ²)·∇sdf(p) (sdf negative
inside, from a grid sampled once per case: :mod:`.sdf`), of which the sphere is the special
case. The organ that hosts the tumour (``hosts_tumor``) is weighted 0 within ``size +
FADE_INNER_M`` of the tumour centre (size: the contour's largest distance from it), 1
beyond ``size + FADE_OUTER_M``, a smoothstep between. docs/method.md, ``sim/organ_fields.py``
(and "Mesh organs and the skin").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..case.sdf import SdfGrid, build_sdf_grid, pack_grids

if TYPE_CHECKING:
    from ..case.scene import Scene

#: The host organ's field is 0 within this distance [m] beyond the contour's size ...
FADE_INNER_M = 0.01
#: ... and whole beyond this one [m].
FADE_OUTER_M = 0.03
#: Smallest grid margin [m] round a mesh organ; the margin is also at least δ + 1 cm,
#: where the field has fallen to k1·exp(−k2·4) (≈ 4e-8 m/s with the paper's k).
MIN_GRID_MARGIN_M = 0.06

KIND_SPHERE = 0
KIND_MESH = 1


@dataclass(frozen=True)
class OrganFields:
    """Per-organ arrays of the field (k organs, in the scene's order).

    Attributes:
        kind: (k,) int64, KIND_SPHERE or KIND_MESH.
        center: (k, 3) sphere centres [m] (zeros for meshes).
        delta: (k,) the field's extent δ [m] (a sphere's radius).
        grids: the mesh organs' grids (None for spheres), offset applied.
        grid_meta, grid_data: the grids packed for the kernel (:func:`.sdf.pack_grids`).
        fade: (k,) 1.0 for a host organ, else 0.0.
        fade_params: (5,) tumour centre [m], r_in, r_out [m].
    """

    kind: np.ndarray
    center: np.ndarray
    delta: np.ndarray
    grids: tuple[SdfGrid | None, ...]
    grid_meta: np.ndarray
    grid_data: np.ndarray
    fade: np.ndarray
    fade_params: np.ndarray


def grid_margin_m(delta_m: float) -> float:
    """Margin [m] of a mesh organ's grid beyond its bounds (see MIN_GRID_MARGIN_M)."""
    return max(MIN_GRID_MARGIN_M, delta_m + 0.01)


def organ_fields(scene: Scene) -> OrganFields:
    """The arrays of ``scene``'s organs (mesh grids built or read from the disk cache)."""
    from ..case.anatomy import MeshOrgan

    k = len(scene.organs)
    kind = np.zeros(k, dtype=np.int64)
    center = np.zeros((k, 3))
    delta = np.zeros(k)
    grids: list[SdfGrid | None] = []
    fade = np.zeros(k)
    for i, o in enumerate(scene.organs):
        if isinstance(o, MeshOrgan):
            kind[i] = KIND_MESH
            delta[i] = o.field_extent_m
            grid = build_sdf_grid(
                o.data.vertices, o.data.faces, margin_m=grid_margin_m(o.field_extent_m)
            )
            grids.append(grid.translated(o.offset_m) if np.any(o.offset_m) else grid)
        else:
            center[i] = o.center_m
            delta[i] = o.radius_m
            grids.append(None)
        fade[i] = 1.0 if o.hosts_tumor else 0.0
    size = scene.tumor.size_m
    fade_params = np.array(
        [*scene.tumor.center_m, size + FADE_INNER_M, size + FADE_OUTER_M], dtype=float
    )
    meta, data = pack_grids(grids)
    return OrganFields(kind, center, delta, tuple(grids), meta, data, fade, fade_params)


def fade_weight(p: np.ndarray, fade_params: np.ndarray) -> float:
    """The host organ's weight at point p [m] (numpy twin of the kernel's ``fade_weight``)."""
    d = float(np.sqrt(np.sum((np.asarray(p) - fade_params[:3]) ** 2)))
    u = min(1.0, max(0.0, (d - fade_params[3]) / (fade_params[4] - fade_params[3])))
    return u * u * (3.0 - 2.0 * u)


def nearest_and_field(
    fields: OrganFields, k: int, P: np.ndarray, k1: float, k2: float
) -> tuple[int, np.ndarray]:
    """Organ k's nearest tool point (index into P (n, 3) [m]) and its v_rep [m/s].

    The reference path's arithmetic; the kernel's ``stage_tasks`` computes the same.
    """
    from .scores import repulsive_velocity

    if fields.kind[k] == KIND_SPHERE:
        dvec = P - fields.center[k]
        i = int(np.argmin(np.einsum("ij,ij->i", dvec, dvec)))
        v = repulsive_velocity(dvec[i], k1, k2, fields.delta[k])
    else:
        grid = fields.grids[k]
        assert grid is not None
        sdf, grad = grid.sample(P)
        i = int(np.argmin(sdf))
        rho = sdf[i] + fields.delta[k]
        v = k1 * np.exp(-k2 * rho * rho / fields.delta[k] ** 2) * grad[i]
    if fields.fade[k] > 0.0:
        v = v * fade_weight(P[i], fields.fade_params)
    return i, v
