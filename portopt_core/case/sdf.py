"""Signed-distance grids of mesh organs: built once per mesh (disk-cached), sampled per step.

A mesh organ's field needs sdf(p) (signed distance [m] to its surface, negative inside)
and the unit outward gradient ∇sdf(p) at the 34 tool points every control step, inside
the compiled step: both are tabulated once on a regular grid (:func:`build_sdf_grid`, a
closest-point transform, exact to rounding at the nodes) and sampled by trilinear
interpolation (:func:`sample_packed`, tens of ns a point). All arrays are float64 in the
robot's base frame; :meth:`SdfGrid.translated` is the only frame change (a translation).
The transform's steps, its accuracy and cost: docs/method.md, ``case/sdf.py``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import platformdirs
from numba import njit

from .. import numba_cache  # noqa: F401  (first: a writable cache before any @njit(cache=True))
from ..errors import SceneError

#: Bumped whenever the grid's content for the same mesh and parameters changes (cache key).
FORMAT_VERSION = 1
#: Nodes within this many spacings of the surface get their closest triangle by brute
#: force over each triangle's grown bounding box (exact); the sweeps fill in the rest.
BAND_CELLS = 2.0
#: Sweep directions, in order (each a pass over the whole grid). Two suffice to reach
#: every node: after (+, +, +) every node ≥ (per axis) some band node b has a candidate,
#: and any node p is ≤ max(p, b), so (−, −, −) reaches it. The walk then corrects the
#: candidate; more sweeps (8 as in Bridson's makelevelset3) changed no node on the test
#: meshes and cost 2×.
SWEEPS = ((1, 1, 1), (-1, -1, -1))
#: Up-sweep neighbours a node tries in a sweep: 3 (along the axes) or 7 (with diagonals).
SWEEP_NEIGHBOURS = 3
#: A node whose closest point is more than this many spacings from an axis neighbour's is
#: near the medial axis (or deep inside, where closest points spread out): its closest
#: point is taken from libigl's exact query instead. At 2 spacings 2 nodes of a 50k-face
#: kidney kept a wrong local minimum (0.13 µm too far); at 1.5 none of the test meshes'.
MEDIAL_JUMP_CELLS = 1.5
#: Below this distance [m] to the surface the direction p − c is rounding noise: the
#: gradient is the closest face's normal instead.
ON_SURFACE_M = 1e-9
#: How the sdf is interpolated: trilinearly, plus ½·h·Σ_n w_n g_n·(t − d_n) over the 8
#: corner nodes n (weights w_n, unit offsets d_n ∈ {0,1}³, exact node gradients g_n).
#: Trilinear interpolation alone over-estimates a convex distance by ½·Σ_a f_aa t_a(1−t_a)h²
#: and the nodes' first-order Taylor values Σ w_n (f_n + g_n·(p − n)) under-estimate it by
#: the same amount, so their average — this formula — is exact for every quadratic field
#: (the cross terms vanish under the product weights). Measured against trimesh's exact
#: distance on an icosphere (subdivision 4, radius 5 cm, spacing 3.06 mm, 3000 points 0–5 cm
#: outside): trilinear median 19.7 µm, 95th percentile 44 µm, mean +21 µm (biased);
#: corrected median 3.4 µm, 95th percentile 13 µm, mean −0.1 µm. The field's exponent is so
#: steep (d ln v/dρ = −2k2ρ/δ² ≈ −280 /m at ρ = 1.4δ) that a 20 µm bias moved s̄ by ~0.6 %.
GRADIENT_CORRECTION = True
#: Environment variable that replaces platformdirs' user cache folder as the cache root.
CACHE_ENV = "PORTOPT_CACHE_DIR"


@dataclass(frozen=True, eq=False)
class SdfGrid:
    """A mesh organ's signed distance and its gradient tabulated at grid nodes.

    Attributes:
        origin_m: (3,) base-frame position [m] of node (0, 0, 0); node (i, j, l) is at
            ``origin_m + spacing_m · (i, j, l)``.
        spacing_m: node spacing [m], the same on all axes.
        data: (nx, ny, nz, 4) float64, C-contiguous, read-only: [sdf [m], gx, gy, gz] per
            node, sdf negative inside, g the unit outward gradient (base-frame axes).
    """

    origin_m: np.ndarray
    spacing_m: float
    data: np.ndarray

    def __post_init__(self) -> None:
        origin = np.array(self.origin_m, dtype=np.float64).reshape(3)
        data = np.ascontiguousarray(self.data, dtype=np.float64)
        if data.ndim != 4 or data.shape[3] != 4 or min(data.shape[:3]) < 2:
            raise ValueError(f"SdfGrid.data must be (nx, ny, nz, 4), nx..nz ≥ 2, got {data.shape}")
        if not (np.isfinite(self.spacing_m) and self.spacing_m > 0):
            raise ValueError(f"SdfGrid.spacing_m must be > 0, got {self.spacing_m}")
        origin.flags.writeable = False
        if data.flags.writeable:
            # Grids are shared (translated copies, the packed kernel array): never edited.
            data = data.view()
            data.flags.writeable = False
        object.__setattr__(self, "origin_m", origin)
        object.__setattr__(self, "spacing_m", float(self.spacing_m))
        object.__setattr__(self, "data", data)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Node counts (nx, ny, nz)."""
        nx, ny, nz, _ = self.data.shape
        return nx, ny, nz

    @property
    def upper_m(self) -> np.ndarray:
        """(3,) base-frame position [m] of the last node (nx − 1, ny − 1, nz − 1)."""
        n = np.array(self.shape, dtype=np.float64)
        return self.origin_m + (n - 1.0) * self.spacing_m

    def translated(self, offset_m: np.ndarray | Sequence[float]) -> SdfGrid:
        """The same field moved by ``offset_m`` (3,) [m] in the base frame (data shared)."""
        off = np.asarray(offset_m, dtype=np.float64).reshape(3)
        return SdfGrid(self.origin_m + off, self.spacing_m, self.data)

    def sample(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """sdf (n,) [m] and unit gradient (n, 3) at base-frame ``points`` (n, 3) [m].

        The numpy twin of :func:`sample_packed`: the same formulas in the same order, so
        both agree to rounding (tested to 1e-12). Outside the grid box see
        :func:`sample_packed` for the extension.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        nx, ny, nz = self.shape
        h = self.spacing_m
        o = self.origin_m
        flat = self.data.reshape(-1, 4)
        n_axes = (nx, ny, nz)
        q = np.empty_like(p)
        e = np.empty_like(p)
        idx = np.empty(p.shape, dtype=np.int64)
        t = np.empty_like(p)
        for a in range(3):
            hi = o[a] + (n_axes[a] - 1) * h
            q[:, a] = np.minimum(np.maximum(p[:, a], o[a]), hi)
            e[:, a] = p[:, a] - q[:, a]
            u = (q[:, a] - o[a]) / h
            i = np.floor(u).astype(np.int64)
            i = np.minimum(np.maximum(i, 0), n_axes[a] - 2)
            idx[:, a] = i
            t[:, a] = u - i
        tx, ty, tz = t[:, 0:1], t[:, 1:2], t[:, 2:3]
        base = (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]
        sx, sy = ny * nz, nz
        c000, c100 = flat[base], flat[base + sx]
        c010, c110 = flat[base + sy], flat[base + sx + sy]
        c001, c101 = flat[base + 1], flat[base + sx + 1]
        c011, c111 = flat[base + sy + 1], flat[base + sx + sy + 1]
        c00 = c000 * (1.0 - tx) + c100 * tx
        c10 = c010 * (1.0 - tx) + c110 * tx
        c01 = c001 * (1.0 - tx) + c101 * tx
        c11 = c011 * (1.0 - tx) + c111 * tx
        c0 = c00 * (1.0 - ty) + c10 * ty
        c1 = c01 * (1.0 - ty) + c11 * ty
        c = c0 * (1.0 - tz) + c1 * tz
        s = c[:, 0].copy()
        # Gradient correction (see GRADIENT_CORRECTION), in sample_packed's order.
        corr = np.zeros(len(p))
        for dx in range(2):
            wx = t[:, 0] if dx else 1.0 - t[:, 0]
            for dy in range(2):
                wy = t[:, 1] if dy else 1.0 - t[:, 1]
                for dz in range(2):
                    wz = t[:, 2] if dz else 1.0 - t[:, 2]
                    node = flat[base + dx * sx + dy * sy + dz]
                    corr += (wx * wy * wz) * (
                        node[:, 1] * (t[:, 0] - dx)
                        + node[:, 2] * (t[:, 1] - dy)
                        + node[:, 3] * (t[:, 2] - dz)
                    )
        s = s + 0.5 * h * corr
        g = c[:, 1:4].copy()
        nrm = np.sqrt(g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1] + g[:, 2] * g[:, 2])
        ok = nrm > 0.0
        g[ok] = g[ok] / nrm[ok, None]
        g[~ok] = 0.0
        # Outside the box: sdf(q) + |p − q|, gradient from q's estimated surface point.
        L = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
        out = L > 0.0
        if np.any(out):
            so, go, eo, Lo = s[out], g[out], e[out], L[out]
            scale = np.maximum(so, h)
            v = scale[:, None] * go + eo
            nv = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
            s[out] = so + Lo
            g[out] = v / nv[:, None]
        return s, g


@njit(cache=True)
def sample_packed(meta, data, k, px, py, pz, out):
    """sdf [m] and unit gradient of packed grid ``k`` at base-frame point (px, py, pz) [m].

    ``meta`` (K, 8) and ``data`` (total, 4) come from :func:`pack_grids`; ``out`` (4,) is
    written: sdf [m], gx, gy, gz. Inside the grid box: trilinear interpolation plus the
    gradient correction (:data:`GRADIENT_CORRECTION`), the gradient normalised (0 where it
    vanishes). Outside, q the point clamped into the box, e = p − q: sdf(p) = sdf(q) + |e|
    (an upper bound, continuous) and ∇ = normalise(s·g(q) + e), s = max(sdf(q), spacing).
    A grid row with nx = 0 (not a mesh organ) gives sdf = +inf, gradient 0.
    Why these extensions: docs/method.md, ``case/sdf.py``.
    """
    nx = int(meta[k, 4])
    if nx == 0:
        out[0] = np.inf
        out[1] = 0.0
        out[2] = 0.0
        out[3] = 0.0
        return
    ox, oy, oz, h = meta[k, 0], meta[k, 1], meta[k, 2], meta[k, 3]
    ny, nz, off = int(meta[k, 5]), int(meta[k, 6]), int(meta[k, 7])
    hx = ox + (nx - 1) * h
    hy = oy + (ny - 1) * h
    hz = oz + (nz - 1) * h
    qx = min(max(px, ox), hx)
    qy = min(max(py, oy), hy)
    qz = min(max(pz, oz), hz)
    ex, ey, ez = px - qx, py - qy, pz - qz
    ux = (qx - ox) / h
    uy = (qy - oy) / h
    uz = (qz - oz) / h
    i = min(max(int(np.floor(ux)), 0), nx - 2)
    j = min(max(int(np.floor(uy)), 0), ny - 2)
    m = min(max(int(np.floor(uz)), 0), nz - 2)
    tx, ty, tz = ux - i, uy - j, uz - m
    sx, sy = ny * nz, nz
    b = off + (i * ny + j) * nz + m
    for c in range(4):
        c00 = data[b, c] * (1.0 - tx) + data[b + sx, c] * tx
        c10 = data[b + sy, c] * (1.0 - tx) + data[b + sx + sy, c] * tx
        c01 = data[b + 1, c] * (1.0 - tx) + data[b + sx + 1, c] * tx
        c11 = data[b + sy + 1, c] * (1.0 - tx) + data[b + sx + sy + 1, c] * tx
        c0 = c00 * (1.0 - ty) + c10 * ty
        c1 = c01 * (1.0 - ty) + c11 * ty
        out[c] = c0 * (1.0 - tz) + c1 * tz
    # Gradient correction (see GRADIENT_CORRECTION): + ½·h·Σ w_n g_n·(t − d_n).
    corr = 0.0
    for dx in range(2):
        wx = tx if dx else 1.0 - tx
        for dy in range(2):
            wy = ty if dy else 1.0 - ty
            for dz in range(2):
                wz = tz if dz else 1.0 - tz
                n = b + dx * sx + dy * sy + dz
                corr += (wx * wy * wz) * (
                    data[n, 1] * (tx - dx) + data[n, 2] * (ty - dy) + data[n, 3] * (tz - dz)
                )
    out[0] += 0.5 * h * corr
    gx, gy, gz = out[1], out[2], out[3]
    nrm = np.sqrt(gx * gx + gy * gy + gz * gz)
    if nrm > 0.0:
        gx, gy, gz = gx / nrm, gy / nrm, gz / nrm
    else:
        gx, gy, gz = 0.0, 0.0, 0.0
    L = np.sqrt(ex * ex + ey * ey + ez * ez)
    if L > 0.0:
        s = out[0]
        scale = max(s, h)
        vx, vy, vz = scale * gx + ex, scale * gy + ey, scale * gz + ez
        nv = np.sqrt(vx * vx + vy * vy + vz * vz)
        out[0] = s + L
        gx, gy, gz = vx / nv, vy / nv, vz / nv
    out[1], out[2], out[3] = gx, gy, gz


def pack_grids(grids: Sequence[SdfGrid | None]) -> tuple[np.ndarray, np.ndarray]:
    """All grids in two arrays, one compiled type for the kernel whatever the organs.

    Returns:
        meta (k, 8) float64: per grid [ox, oy, oz [m], spacing [m], nx, ny, nz, offset],
            offset = index of its node (0, 0, 0) in ``data``; a ``None`` entry (a sphere
            organ) is a row of zeros (nx = 0).
        data (total_nodes, 4) float64, C-contiguous: every grid's data flattened in C
            order and concatenated ((1, 4) zeros if there is no grid, so the array is
            never empty).
    """
    meta = np.zeros((len(grids), 8))
    blocks: list[np.ndarray] = []
    offset = 0
    for k, g in enumerate(grids):
        if g is None:
            continue
        nx, ny, nz = g.shape
        meta[k] = [*g.origin_m, g.spacing_m, nx, ny, nz, offset]
        blocks.append(g.data.reshape(-1, 4))
        offset += nx * ny * nz
    data = np.ascontiguousarray(np.concatenate(blocks)) if blocks else np.zeros((1, 4))
    return meta, data


# --- building ---------------------------------------------------------------------------


@njit(cache=True)
def _closest_on_segment(px, py, pz, ax, ay, az, bx, by, bz):
    """Closest point of segment a–b to p (a point if a = b)."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    dd = dx * dx + dy * dy + dz * dz
    if dd <= 0.0:
        return ax, ay, az
    t = ((px - ax) * dx + (py - ay) * dy + (pz - az) * dz) / dd
    t = min(1.0, max(0.0, t))
    return ax + t * dx, ay + t * dy, az + t * dz


@njit(cache=True)
def _closest_on_triangle(px, py, pz, T, f):
    """Closest point (x, y, z) [m] of triangle f to p; T (m, 9) = a, b − a, c − a per face.

    Ericson's Voronoi-region walk (Real-Time Collision Detection §5.1.5); a degenerate
    triangle (zero area: its region tests divide by zero) is its nearest edge.
    """
    ax, ay, az = T[f, 0], T[f, 1], T[f, 2]
    abx, aby, abz = T[f, 3], T[f, 4], T[f, 5]
    acx, acy, acz = T[f, 6], T[f, 7], T[f, 8]
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    if nx * nx + ny * ny + nz * nz <= 1e-30 * (
        (abx * abx + aby * aby + abz * abz) * (acx * acx + acy * acy + acz * acz)
    ):
        bx, by, bz = ax + abx, ay + aby, az + abz
        cx, cy, cz = ax + acx, ay + acy, az + acz
        best = np.inf
        rx, ry, rz = ax, ay, az
        for s in range(3):
            if s == 0:
                qx, qy, qz = _closest_on_segment(px, py, pz, ax, ay, az, bx, by, bz)
            elif s == 1:
                qx, qy, qz = _closest_on_segment(px, py, pz, bx, by, bz, cx, cy, cz)
            else:
                qx, qy, qz = _closest_on_segment(px, py, pz, cx, cy, cz, ax, ay, az)
            d2 = (px - qx) ** 2 + (py - qy) ** 2 + (pz - qz) ** 2
            if d2 < best:
                best, rx, ry, rz = d2, qx, qy, qz
        return rx, ry, rz
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return ax, ay, az
    bpx, bpy, bpz = apx - abx, apy - aby, apz - abz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return ax + abx, ay + aby, az + abz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return ax + v * abx, ay + v * aby, az + v * abz
    cpx, cpy, cpz = apx - acx, apy - acy, apz - acz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return ax + acx, ay + acy, az + acz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return ax + w * acx, ay + w * acy, az + w * acz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (
            ax + abx + w * (acx - abx),
            ay + aby + w * (acy - aby),
            az + abz + w * (acz - abz),
        )
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return ax + abx * v + acx * w, ay + aby * v + acy * w, az + abz * v + acz * w


@njit(cache=True)
def _dist2(px, py, pz, T, f):
    cx, cy, cz = _closest_on_triangle(px, py, pz, T, f)
    return (px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2


@njit(cache=True)
def _band(origin, h, nx, ny, nz, T, lo, hi, band, d2, tri):
    """Each triangle against the nodes of its bounding box (lo, hi (m, 3)) grown by band."""
    for f in range(T.shape[0]):
        i0 = max(0, int(np.ceil((lo[f, 0] - band - origin[0]) / h)))
        i1 = min(nx - 1, int(np.floor((hi[f, 0] + band - origin[0]) / h)))
        j0 = max(0, int(np.ceil((lo[f, 1] - band - origin[1]) / h)))
        j1 = min(ny - 1, int(np.floor((hi[f, 1] + band - origin[1]) / h)))
        m0 = max(0, int(np.ceil((lo[f, 2] - band - origin[2]) / h)))
        m1 = min(nz - 1, int(np.floor((hi[f, 2] + band - origin[2]) / h)))
        for i in range(i0, i1 + 1):
            px = origin[0] + i * h
            for j in range(j0, j1 + 1):
                py = origin[1] + j * h
                for m in range(m0, m1 + 1):
                    pz = origin[2] + m * h
                    dd = _dist2(px, py, pz, T, f)
                    if dd < d2[i, j, m]:
                        d2[i, j, m] = dd
                        tri[i, j, m] = f


@njit(cache=True)
def _walk(px, py, pz, T, F, ring_ptr, ring, f, best):
    """Descend from triangle f over vertex-sharing triangles to a local minimum of the
    distance to the surface; returns (triangle, squared distance [m²])."""
    while True:
        f0 = f
        for k in range(3):
            v = F[f0, k]
            for q in range(ring_ptr[v], ring_ptr[v + 1]):
                g = ring[q]
                if g == f0:
                    continue
                dd = _dist2(px, py, pz, T, g)
                if dd < best:
                    best, f = dd, g
        if f == f0:
            return f, best


@njit(cache=True)
def _sweep(origin, h, T, F, ring_ptr, ring, d2, tri, state, sx, sy, sz, n_nb):
    """One sweep in direction (sx, sy, sz) ∈ {±1}³: each node not exact already
    (state 2) tries the closest triangles of its up-sweep neighbours (3 along the axes, or
    7 with the diagonals) and, if one is nearer or it never did (state 0), walks from the
    best to a local minimum (then state 1)."""
    nx, ny, nz = d2.shape
    for ii in range(nx):
        i = ii if sx > 0 else nx - 1 - ii
        px = origin[0] + i * h
        for jj in range(ny):
            j = jj if sy > 0 else ny - 1 - jj
            py = origin[1] + j * h
            for mm in range(nz):
                m = mm if sz > 0 else nz - 1 - mm
                if state[i, j, m] == 2:
                    continue
                pz = origin[2] + m * h
                best = d2[i, j, m]
                fb = tri[i, j, m]
                changed = False
                for c in range(1, 8):
                    if n_nb == 3 and c != 1 and c != 2 and c != 4:
                        continue
                    ni = i - sx * (c & 1)
                    nj = j - sy * ((c >> 1) & 1)
                    nm = m - sz * ((c >> 2) & 1)
                    if ni < 0 or ni >= nx or nj < 0 or nj >= ny or nm < 0 or nm >= nz:
                        continue
                    f = tri[ni, nj, nm]
                    if f < 0 or f == fb:
                        continue
                    dd = _dist2(px, py, pz, T, f)
                    if dd < best:
                        best, fb, changed = dd, f, True
                if fb >= 0 and (changed or state[i, j, m] == 0):
                    fb, best = _walk(px, py, pz, T, F, ring_ptr, ring, fb, best)
                    state[i, j, m] = 1
                d2[i, j, m] = best
                tri[i, j, m] = fb


@njit(cache=True)
def _closest_points(origin, h, T, tri, cp):
    """Write cp (nx, ny, nz, 3): each node's closest point [m] on its triangle."""
    nx, ny, nz = tri.shape
    for i in range(nx):
        px = origin[0] + i * h
        for j in range(ny):
            py = origin[1] + j * h
            for m in range(nz):
                pz = origin[2] + m * h
                cx, cy, cz = _closest_on_triangle(px, py, pz, T, tri[i, j, m])
                cp[i, j, m, 0], cp[i, j, m, 1], cp[i, j, m, 2] = cx, cy, cz


@njit(cache=True)
def _node_field(origin, h, normals, tri, cp, inside, out):
    """Write out (nx, ny, nz, 4): sdf [m] and unit outward gradient per node."""
    nx, ny, nz = tri.shape
    for i in range(nx):
        px = origin[0] + i * h
        for j in range(ny):
            py = origin[1] + j * h
            for m in range(nz):
                pz = origin[2] + m * h
                dx, dy, dz = px - cp[i, j, m, 0], py - cp[i, j, m, 1], pz - cp[i, j, m, 2]
                d = np.sqrt(dx * dx + dy * dy + dz * dz)
                sgn = -1.0 if inside[i, j, m] else 1.0
                out[i, j, m, 0] = sgn * d
                if d > ON_SURFACE_M:
                    out[i, j, m, 1] = sgn * dx / d
                    out[i, j, m, 2] = sgn * dy / d
                    out[i, j, m, 3] = sgn * dz / d
                else:
                    f = tri[i, j, m]
                    out[i, j, m, 1] = normals[f, 0]
                    out[i, j, m, 2] = normals[f, 1]
                    out[i, j, m, 3] = normals[f, 2]


def _medial_suspects(cp: np.ndarray, state: np.ndarray, jump_m: float) -> np.ndarray:
    """Nodes (bool (nx, ny, nz)) whose closest point is more than jump_m [m] from an axis
    neighbour's: near the medial axis, where the walk may end in the wrong local minimum."""
    sus = np.zeros(state.shape, dtype=bool)
    for ax in range(3):
        far = np.linalg.norm(np.diff(cp, axis=ax), axis=-1) > jump_m
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[ax], hi[ax] = slice(None, -1), slice(1, None)
        sus[tuple(lo)] |= far
        sus[tuple(hi)] |= far
    return sus & (state != 2)


def grid_layout(
    lo_m: np.ndarray, hi_m: np.ndarray, margin_m: float, max_nodes: int, min_spacing_m: float
) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    """Origin (3,) [m], spacing [m] and node counts of the grid round the box [lo, hi] [m].

    The box grows by ``margin_m`` on every side; the spacing is the smallest that keeps
    nx·ny·nz ≤ max_nodes, but not below ``min_spacing_m``; the nodes are centred on the
    grown box (so every side keeps at least the margin).
    """
    ext = (np.asarray(hi_m, float) - np.asarray(lo_m, float)) + 2.0 * margin_m

    def count(h: float) -> int:
        return int(np.prod(np.ceil(ext / h - 1e-9).astype(np.int64) + 1))

    # count() falls as h grows: bisect between an infeasible and a feasible spacing.
    h_lo = float(np.prod(ext) / max_nodes) ** (1.0 / 3.0) * 0.999
    h_hi = float(ext.max())
    if count(h_lo) <= max_nodes:
        h_hi = h_lo
    for _ in range(60):
        if h_hi - h_lo <= 1e-12 * h_hi:
            break
        mid = 0.5 * (h_lo + h_hi)
        if count(mid) <= max_nodes:
            h_hi = mid
        else:
            h_lo = mid
    h = max(float(min_spacing_m), h_hi)
    n = np.ceil(ext / h - 1e-9).astype(np.int64) + 1
    centre = 0.5 * (np.asarray(lo_m, float) + np.asarray(hi_m, float))
    origin = centre - 0.5 * (n - 1) * h
    return origin, h, (int(n[0]), int(n[1]), int(n[2]))


def checked_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V float64 (n, 3), F int64 (m, 3)) C-contiguous, outward-oriented; SceneError if not
    a closed triangle mesh."""
    try:
        V = np.ascontiguousarray(vertices, dtype=np.float64)
        F = np.asarray(faces)
    except (TypeError, ValueError) as err:
        raise SceneError(f"mesh: vertices and faces must be numeric arrays ({err})") from err
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 4:
        raise SceneError(f"mesh vertices: must be (n ≥ 4, 3) [m], got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise SceneError("mesh vertices: must be finite, got NaN or inf")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) < 4 or not np.issubdtype(F.dtype, np.integer):
        raise SceneError(
            f"mesh faces: must be (m ≥ 4, 3) integer vertex indices, got {F.dtype} {F.shape}"
        )
    F = np.ascontiguousarray(F, dtype=np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise SceneError(
            f"mesh faces: vertex indices must be in 0..{len(V) - 1}, got {F.min()}..{F.max()}"
        )
    # Closed: every undirected edge is shared by exactly two faces.
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e[:, 0] * len(V) + e[:, 1], return_counts=True)
    if np.any(counts != 2):
        raise SceneError(
            f"mesh: not closed ({int(np.sum(counts == 1))} boundary edges, "
            f"{int(np.sum(counts > 2))} shared by more than two faces); a signed distance "
            "needs a closed surface (repair it, e.g. with trimesh.repair)"
        )
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0
    if not volume > 0.0:
        if volume < 0.0:
            F = np.ascontiguousarray(F[:, [0, 2, 1]])  # inside-out: the same closed surface
        else:
            raise SceneError("mesh: encloses no volume (flat or degenerate surface)")
    return V, F


def compute_field(V: np.ndarray, F: np.ndarray, origin: np.ndarray, h: float, shape) -> np.ndarray:
    """The (nx, ny, nz, 4) node data of mesh (V, F) on the given grid (see module doc)."""
    import igl  # libigl: only the build needs it (a ~0.1 s import)

    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    T = np.ascontiguousarray(np.hstack([a, b - a, c - a]))
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    normals = np.ascontiguousarray(np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0))
    # Each vertex's triangles (CSR), for the walk.
    order = np.argsort(F.reshape(-1), kind="stable")
    ring = np.ascontiguousarray(order // 3)
    ring_ptr = np.zeros(len(V) + 1, dtype=np.int64)
    ring_ptr[1:] = np.cumsum(np.bincount(F.reshape(-1), minlength=len(V)))
    nx, ny, nz = shape
    d2 = np.full(shape, np.inf)
    tri = np.full(shape, -1, dtype=np.int64)
    band = BAND_CELLS * h
    _band(origin, h, nx, ny, nz, T, lo, hi, band, d2, tri)
    state = np.where(d2 <= band * band, 2, 0).astype(np.int8)
    for sx, sy, sz in SWEEPS:
        _sweep(origin, h, T, F, ring_ptr, ring, d2, tri, state, sx, sy, sz, SWEEP_NEIGHBOURS)
    if np.any(tri < 0):
        raise RuntimeError("sdf sweeps left nodes without a closest triangle")  # cannot happen
    cp = np.empty((*shape, 3))
    _closest_points(origin, h, T, tri, cp)
    axes = [origin[k] + np.arange(shape[k]) * h for k in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    sus = _medial_suspects(cp, state, MEDIAL_JUMP_CELLS * h).reshape(-1)
    if np.any(sus):
        sq, idx, closest = igl.point_mesh_squared_distance(P[sus], V, F)
        better = sq < d2.reshape(-1)[sus]
        rows = np.flatnonzero(sus)[better]
        tri.reshape(-1)[rows] = idx[better]
        cp.reshape(-1, 3)[rows] = closest[better]
    inside = (igl.fast_winding_number(V, F, P) > 0.5).reshape(shape)
    out = np.empty((*shape, 4))
    _node_field(origin, h, normals, tri, cp, inside, out)
    return out


# --- cache ------------------------------------------------------------------------------


def cache_dir() -> Path:
    """Folder of cached grids: ``$PORTOPT_CACHE_DIR/sdf`` or the user cache's ``sdf``."""
    root = os.environ.get(CACHE_ENV) or platformdirs.user_cache_dir("portopt")
    return Path(root) / "sdf"


def _cache_key(V: np.ndarray, F: np.ndarray, params: tuple[float, int, float]) -> str:
    h = hashlib.sha256()
    h.update(f"portopt-sdf/{FORMAT_VERSION};{V.shape};{F.shape};{params!r};".encode())
    h.update(V.tobytes())
    h.update(F.tobytes())
    return h.hexdigest()


def load_grid(path: Path) -> SdfGrid | None:
    """The grid stored at ``path``, or None if it is missing, unreadable or corrupt."""
    try:
        with np.load(path, allow_pickle=False) as z:
            version = int(z["version"])
            origin, spacing, data = z["origin_m"], float(z["spacing_m"]), z["data"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    if (
        version != FORMAT_VERSION
        or origin.shape != (3,)
        or data.dtype != np.float64
        or data.ndim != 4
        or data.shape[3] != 4
        or not (np.all(np.isfinite(origin)) and np.all(np.isfinite(data)))
    ):
        return None
    try:
        return SdfGrid(origin, spacing, data)
    except ValueError:
        return None


def store_grid(path: Path, grid: SdfGrid) -> None:
    """Write atomically (a temporary file in the same folder, then os.replace); a cache
    that cannot be written is skipped (the grid is still returned)."""
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            np.savez(
                fh,
                version=np.int64(FORMAT_VERSION),
                origin_m=grid.origin_m,
                spacing_m=np.float64(grid.spacing_m),
                data=grid.data,
            )
        os.replace(tmp, path)
        tmp = None
    except OSError:
        pass  # read-only or full disk: work without the cache
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


def build_sdf_grid(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    margin_m: float = 0.06,
    max_nodes: int = 400_000,
    min_spacing_m: float = 0.0015,
    cache: bool = True,
) -> SdfGrid:
    """The signed-distance grid of a closed, outward-oriented triangle mesh (base frame, [m]).

    ``vertices`` (n, 3) [m] are in the robot's base frame (so is the grid); ``faces`` (m, 3)
    (an inside-out mesh is reoriented). The box is the mesh bounds grown by ``margin_m`` [m]
    on every side; the spacing grows until at most ``max_nodes`` nodes fit, never below
    ``min_spacing_m`` [m]. ``cache``: read / write the result in :func:`cache_dir`, keyed by
    the sha256 of the mesh arrays, the parameters and FORMAT_VERSION.

    Raises:
        SceneError: not a closed triangle mesh, or parameters out of range.
    """
    if not (np.isfinite(margin_m) and margin_m > 0.0):
        raise SceneError(f"sdf margin_m must be > 0 [m], got {margin_m}")
    if not (np.isfinite(min_spacing_m) and min_spacing_m > 0.0):
        raise SceneError(f"sdf min_spacing_m must be > 0 [m], got {min_spacing_m}")
    if int(max_nodes) != max_nodes or max_nodes < 8:
        raise SceneError(f"sdf max_nodes must be an integer ≥ 8, got {max_nodes}")
    V, F = checked_mesh(vertices, faces)
    params = (float(margin_m), int(max_nodes), float(min_spacing_m))
    path = cache_dir() / f"{_cache_key(V, F, params)}.npz" if cache else None
    if path is not None:
        grid = load_grid(path)
        if grid is not None:
            return grid
    origin, h, shape = grid_layout(V.min(axis=0), V.max(axis=0), *params)
    grid = SdfGrid(origin, h, compute_field(V, F, origin, h, shape))
    if path is not None:
        store_grid(path, grid)
    return grid
