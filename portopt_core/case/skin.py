"""Ports on a skin mesh: where a ray from inside the body last leaves the skin.

The port for (z, α) is the OUTERMOST intersection of the ray from the torso axis point at
z along n(α) (the largest t > 0: where it leaves the body for good, past folds), found by
Embree (float32) on the reversed ray and recomputed in float64 on the triangle it names;
its normal is the skin's outward normal there, interpolated from crease-limited
(:data:`CREASE_DEG`) area-weighted vertex normals. All coordinates are in the frame of the
:class:`MeshData` (the robot base frame) [m]. How, its precision and timings:
docs/method.md, ``case/skin.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from .meshes import MeshData

__all__ = ["CREASE_DEG", "SkinHits", "SkinSurface"]

#: Triangles meeting at a sharper angle than this [deg] do not smooth each other's normal.
CREASE_DEG = 60.0
# Rays closer to parallel with the hit triangle than this (|cos| of the angle between the
# ray and the plane's normal) keep Embree's float32 distance: the float64 plane
# intersection is ill-conditioned there.
_GRAZING_COS = 1e-9


@dataclass(frozen=True)
class SkinHits:
    """Outermost hits of n rays on the skin.

    Attributes:
        points: (n, 3) hit points [m]; NaN rows where the ray missed.
        normals: (n, 3) unit outward skin normals at the hits; NaN rows on a miss.
        hit: (n,) bool, whether the ray leaves the skin at some t > 0.
    """

    points: np.ndarray
    normals: np.ndarray
    hit: np.ndarray

    def __post_init__(self) -> None:
        for arr in (self.points, self.normals, self.hit):
            arr.setflags(write=False)


class SkinSurface:
    """Ray casting and inside tests on a closed, outward-oriented skin mesh.

    The Embree scene and the vertex-to-triangle table are built once here; the queries
    keep no state (the caller caches results per port).
    """

    def __init__(self, mesh: MeshData) -> None:
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        self._mesh = mesh
        lo, hi = v.min(axis=0), v.max(axis=0)
        # Embree works in float32 about the bounds' centre: base-frame coordinates may be
        # metres from the origin, which would cost float32 digits.
        self._centre = 0.5 * (lo + hi)
        self._radius = 0.5 * float(np.linalg.norm(hi - lo))
        self._tri = v[f] - self._centre  # (m, 3, 3) float64, centred
        self._bounds = (lo - self._centre, hi - self._centre)
        # The nine coordinate columns of the corners, contiguous, for the winding number.
        self._columns = tuple(
            np.ascontiguousarray(self._tri[:, k, j]) for k in range(3) for j in range(3)
        )
        cross = np.cross(self._tri[:, 1] - self._tri[:, 0], self._tri[:, 2] - self._tri[:, 0])
        self._area_normal = 0.5 * cross  # area [m^2] times the unit normal
        length = np.linalg.norm(cross, axis=1, keepdims=True)
        self._unit_normal = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
        # Triangles around each vertex, as a CSR table: _around[_start[i]:_start[i + 1]].
        self._around = np.argsort(f.ravel(), kind="stable") // 3
        self._start = np.concatenate([[0], np.cumsum(np.bincount(f.ravel(), minlength=len(v)))])
        self._faces = f
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self._scene,
            vertices=(v - self._centre).astype(np.float32),
            indices=f.astype(np.int32),
        )
        # Embree builds its BVH on the first query: one ray now, so that cost is paid here.
        self._scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))

    @property
    def mesh(self) -> MeshData:
        """The skin mesh (base frame) [m]."""
        return self._mesh

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> SkinHits:
        """The outermost intersection (largest t > 0) of each ray ``origins + t·directions``.

        Args:
            origins: (n, 3) or (3,) ray origins [m], base frame.
            directions: (n, 3) or (3,) ray directions (any non-zero length), base frame;
                broadcast against ``origins``.

        Returns:
            SkinHits with points [m] and unit outward normals; NaN rows and ``hit`` False
            for rays that never leave the skin ahead of their origin.
        """
        o, d = np.broadcast_arrays(
            np.atleast_2d(np.asarray(origins, dtype=np.float64)),
            np.atleast_2d(np.asarray(directions, dtype=np.float64)),
        )
        if o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"origins and directions must be (n, 3), got {o.shape}")
        norm = np.linalg.norm(d, axis=1)
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(norm)) and np.all(norm > 0.0)):
            raise ValueError("ray origins must be finite and directions finite and non-zero")
        n = len(o)
        if n == 0:
            return SkinHits(np.empty((0, 3)), np.empty((0, 3)), np.empty(0, dtype=bool))
        d = d / norm[:, None]
        oc = o - self._centre
        # Start beyond the bounding sphere and walk back to the origin: the reversed ray's
        # first hit is the forward ray's last, and capping its length at `back` keeps hits
        # behind the origin (t <= 0) out.
        back = np.linalg.norm(oc, axis=1) + 1.001 * self._radius + 1e-3
        far = oc + back[:, None] * d
        found = self._scene.run(
            far.astype(np.float32),
            (-d).astype(np.float32),
            dists=back.astype(np.float32),
            output=1,
        )
        prim = np.asarray(found["primID"], dtype=np.int64)
        tfar = np.asarray(found["tfar"], dtype=np.float64)
        hit = prim >= 0
        points = np.full((n, 3), np.nan)
        normals = np.full((n, 3), np.nan)
        if np.any(hit):
            idx = np.flatnonzero(hit)
            t, bary = self._refine(oc[idx], d[idx], prim[idx], back[idx] - tfar[idx])
            ahead = t > 0.0
            idx, t, bary, tri = idx[ahead], t[ahead], bary[ahead], prim[idx][ahead]
            hit[:] = False
            hit[idx] = True
            points[idx] = o[idx] + t[:, None] * d[idx]
            normals[idx] = self._normals(tri, bary)
        return SkinHits(points, normals, hit)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: whether each point (n, 3) [m] lies inside the closed skin.

        The generalised winding number (sum of the triangles' signed solid angles over
        4π, Van Oosterom–Strackee): 1 inside, 0 outside for a closed mesh, with no ray
        to graze an edge. Exact but O(points × triangles): ~2.5 ms a point within the
        bounds on 50k faces (points outside the bounds cost nothing).
        Points on the surface may go either way.
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64)) - self._centre
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points must be (n, 3), got {p.shape}")
        inside = np.zeros(len(p), dtype=bool)
        # Only points within the bounds can be inside: the others cost nothing.
        lo, hi = self._bounds
        todo = np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))
        # A few points at a time, so the (points x triangles) temporaries stay near 2 MB.
        chunk = max(1, 250_000 // len(self._tri))
        for s in range(0, len(todo), chunk):
            rows = todo[s : s + chunk]
            inside[rows] = _winding(self._columns, p[rows]) > 0.5
        return inside

    # ---- steps of cast

    def _refine(
        self, o: np.ndarray, d: np.ndarray, prim: np.ndarray, t32: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Float64 ray parameter t and barycentrics (h, 3) of each ray on its Embree triangle.

        ``o`` centred origins (h, 3), ``d`` unit directions, ``t32`` Embree's t.
        """
        tri = self._tri[prim]
        n = self._area_normal[prim]
        denom = np.einsum("ij,ij->i", n, d)
        grazing = np.abs(denom) <= _GRAZING_COS * np.linalg.norm(n, axis=1)
        safe = np.where(grazing, 1.0, denom)
        t = np.where(grazing, t32, np.einsum("ij,ij->i", n, tri[:, 0] - o) / safe)
        p = o + t[:, None] * d
        # Barycentrics from the sub-triangle areas (projected on the normal).
        w = np.stack(
            [
                np.einsum("ij,ij->i", np.cross(tri[:, 2] - tri[:, 1], p - tri[:, 1]), n),
                np.einsum("ij,ij->i", np.cross(tri[:, 0] - tri[:, 2], p - tri[:, 2]), n),
                np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], p - tri[:, 0]), n),
            ],
            axis=1,
        )
        # Near an edge float32 may have named the neighbour triangle: the point is then a
        # hair outside this one and its weights are clamped back onto it.
        w = np.clip(w, 0.0, None)
        total = w.sum(axis=1, keepdims=True)
        bary = np.where(total > 0.0, w / np.where(total > 0.0, total, 1.0), 1.0 / 3.0)
        return t, bary

    def _normals(self, prim: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Unit interpolated normals (h, 3) at barycentrics ``bary`` of triangles ``prim``."""
        corners = self._faces[prim].ravel()  # (3h,) vertex of each corner
        owner = np.repeat(prim, 3)  # the hit triangle each corner belongs to
        first, count = self._start[corners], self._start[corners + 1] - self._start[corners]
        row = np.repeat(np.arange(len(corners)), count)
        offset = np.arange(len(row)) - np.repeat(np.cumsum(count) - count, count)
        around = self._around[first[row] + offset]
        # Only triangles facing within CREASE_DEG of the hit triangle smooth its normal.
        smooth = np.einsum(
            "ij,ij->i", self._unit_normal[around], self._unit_normal[owner[row]]
        ) > np.cos(np.radians(CREASE_DEG))
        weights = self._area_normal[around[smooth]]
        corner = np.stack(
            [np.bincount(row[smooth], weights[:, k], minlength=len(corners)) for k in range(3)],
            axis=1,
        )
        corner = corner / np.linalg.norm(corner, axis=1, keepdims=True)
        normal = (corner.reshape(-1, 3, 3) * bary[:, :, None]).sum(axis=1)
        return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def inside_triangles(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n,) bool: generalised winding number > 1/2 of a closed triangle soup (m, 3, 3)
    about points (n, 3) [m] (exact for watertight meshes; no spatial index needed).

    Centred on the triangles' bounds, as :class:`SkinSurface` does: base-frame coordinates
    may lie metres from the origin, which would cost the solid angles digits; chunked so
    that the (points × triangles) temporaries stay small.
    """
    tri = np.asarray(tri, dtype=float)
    points = np.atleast_2d(np.asarray(points, dtype=float))
    inside = np.zeros(len(points), dtype=bool)
    if len(tri) == 0 or len(points) == 0:
        return inside
    ref = 0.5 * (tri.min(axis=(0, 1)) + tri.max(axis=(0, 1)))
    corners = tri - ref
    columns = tuple(np.ascontiguousarray(corners[:, k, c]) for k in range(3) for c in range(3))
    chunk = max(1, 250_000 // len(tri))
    for s in range(0, len(points), chunk):
        inside[s : s + chunk] = _winding(columns, points[s : s + chunk] - ref) > 0.5
    return inside


def _winding(tri: tuple[np.ndarray, ...], points: np.ndarray) -> np.ndarray:
    """Winding numbers of a closed triangle soup about points (k, 3).

    ``tri`` holds the nine coordinate columns (m,) of the corners a, b, c; written per
    component, which numpy runs ~4x faster than einsum over (k, m, 3) arrays.
    """
    ax, ay, az, bx, by, bz, cx, cy, cz = tri
    px, py, pz = points[:, 0:1], points[:, 1:2], points[:, 2:3]
    a0, a1, a2 = ax - px, ay - py, az - pz
    b0, b1, b2 = bx - px, by - py, bz - pz
    c0, c1, c2 = cx - px, cy - py, cz - pz
    la = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    lb = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    lc = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    det = a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)
    den = (
        la * lb * lc
        + (a0 * b0 + a1 * b1 + a2 * b2) * lc
        + (b0 * c0 + b1 * c1 + b2 * c2) * la
        + (c0 * a0 + c1 * a1 + c2 * a2) * lb
    )
    return np.arctan2(det, den).sum(axis=1) / (2.0 * np.pi)
