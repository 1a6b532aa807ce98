"""Compiled capsule distances to the table and the patient's body, for avoidance rows.

Each arm capsule (segment a–b, radius r; :class:`.collision.CollisionModel`'s) gets its
signed distance d [m] to the table box (:func:`capsule_box`, closed form) and to the body
(:func:`capsule_grid`, the axis sampled in a distance grid: the skin's, or without a skin
one grid of the torso cylinder and the body hulls, :func:`body_grid`), with the witness
point p on its axis and the normal n there, so that ḋ = n·ṗ for the axis point's velocity
(envelope theorem). World = the scene's robot base frame, metres. coal
(:class:`.collision.CollisionModel`) stays the reference: tests/test_distances.py.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from .. import numba_cache  # first: a writable cache before any @njit(cache=True)
from ..case import sdf as sdf_module
from ..case.sdf import (
    SdfGrid,
    build_sdf_grid,
    cache_dir,
    checked_mesh,
    compute_field,
    grid_layout,
    load_grid,
    pack_grids,
    sample_packed,
    store_grid,
)
from .collision import PORT_AXIS_TOL_M, PORT_EXCLUSION_M, _forward, _shaft_length
from .geometry import ConvexPiece, body_pieces

if TYPE_CHECKING:
    from ..case.scene import Scene
    from .collision import CollisionModel

__all__ = [
    "AXIS_STEP_M",
    "BODY_GRID_MAX_NODES",
    "GRID_READ_M",
    "OBSTACLE_BODY_GRID",
    "OBSTACLE_TABLE_BOX",
    "ArmDistances",
    "arm_capsule_distances",
    "body_grid",
    "capsule_box",
    "capsule_grid",
    "grid_margin_m",
]

#: Obstacle index in :func:`arm_capsule_distances`'s output.
OBSTACLE_TABLE_BOX, OBSTACLE_BODY_GRID = 0, 1
#: Capsule distances [m] up to this are read from inside the grid (the influence
#: distance's default is clearance 0.02 + 0.05 = 0.07 m; 0.3 m is not needed).
GRID_READ_M = 0.1
#: Default sampling step [m] along a capsule's axis in the grid (error: capsule_grid).
AXIS_STEP_M = 0.005
#: Node budget of the body's and the skin's avoidance grid (32 B a node: 32 MB).
BODY_GRID_MAX_NODES = 1_000_000
#: Spacing floor [m] of those grids.
BODY_GRID_MIN_SPACING_M = 0.004
#: Bumped when body_grid's content for the same pieces and parameters changes (cache key).
BODY_GRID_VERSION = 1
#: Two inside depths within this [m] are one kink of sdbox along the segment (rounding).
_TIE_M = 1e-10


# These kernels inline collision.py's _forward / _shaft_length and sdf.py's sample_packed.
numba_cache.drop_stale_cache(
    Path(__file__), [Path(__file__).with_name("collision.py"), Path(sdf_module.__file__)]
)


# ------------------------------------------------------------------ capsule vs box
@njit(cache=True)
def _sdbox(x: float, y: float, z: float, hx: float, hy: float, hz: float) -> float:
    """Signed distance [m] of the local point (x, y, z) to the box |x_k| ≤ h_k."""
    qx, qy, qz = abs(x) - hx, abs(y) - hy, abs(z) - hz
    ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
    return np.sqrt(ox * ox + oy * oy + oz * oz) + min(max(qx, max(qy, qz)), 0.0)


@njit(cache=True)
def _try(t, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz):  # pragma: no cover - compiled
    """(best, bt) updated with sdbox at the segment's parameter t, if t ∈ [0, 1]."""
    if not (0.0 <= t <= 1.0):  # also rejects NaN
        return best, bt
    v = _sdbox(x0 + t * ux, y0 + t * uy, z0 + t * uz, hx, hy, hz)
    if v < best:
        return v, t
    return best, bt


@njit(cache=True)
def _inside_piece(x, u, s_side):  # pragma: no cover - compiled
    """(slope along t, sign) of the depth |x| − h of one axis just on side s_side (±1)
    of the current point (x the coordinate there, u its rate along t; |x| ≤ _TIE_M is
    the kink at 0: t* computed there leaves rounding)."""
    if x > _TIE_M or (abs(x) <= _TIE_M and s_side * u > 0.0):
        return u, 1.0
    if x < -_TIE_M or (abs(x) <= _TIE_M and s_side * u < 0.0):
        return -u, -1.0
    return 0.0, 1.0


@njit(cache=True)
def capsule_box(a, b, r: float, c, R, half, out) -> float:  # pragma: no cover - compiled
    """Signed distance [m] between the capsule (segment a–b (3,), radius r [m]) and the
    box (centre c (3,), axes = R's columns (3, 3), half extents ``half`` (3,)), world.

    sdbox is convex, so f(t) = sdbox(a + t(b − a)) is convex on [0, 1], smooth between
    breakpoints: f is evaluated exactly at t = 0, 1 and, if the axis meets the box, where
    it enters and leaves, at x_k = 0 and where two inside depths are equal (s_j x_j − h_j
    = s_k x_k − h_k); else at the stationary point of the squared outside distance for
    every active set and signs the segment can have. d = min f − r (exact to rounding).
    Writes out (≥7,): witness point p on the axis (3), normal n (3) from the box toward
    the capsule with ḋ = n·ṗ(t*), t*. n is the unit gradient of sdbox at p, except when
    the axis penetrates and its deepest point is a kink of f: then the combination of the
    two sides' face normals (|n| < 1) that makes f's slope 0 (the true gradient of d).
    Penetrating (d < 0): min sdbox − r, the deepest axis point's depth, is ≥ coal's EPA
    distance (the translation separating the whole capsule, not only its deepest point).
    """
    hx, hy, hz = half[0], half[1], half[2]
    dax, day, daz = a[0] - c[0], a[1] - c[1], a[2] - c[2]
    ex, ey, ez = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    # Local coordinates (the axes are R's columns): x(t) = x0 + t·u.
    x0 = R[0, 0] * dax + R[1, 0] * day + R[2, 0] * daz
    y0 = R[0, 1] * dax + R[1, 1] * day + R[2, 1] * daz
    z0 = R[0, 2] * dax + R[1, 2] * day + R[2, 2] * daz
    ux = R[0, 0] * ex + R[1, 0] * ey + R[2, 0] * ez
    uy = R[0, 1] * ex + R[1, 1] * ey + R[2, 1] * ez
    uz = R[0, 2] * ex + R[1, 2] * ey + R[2, 2] * ez
    best, bt = _sdbox(x0, y0, z0, hx, hy, hz), 0.0
    best, bt = _try(1.0, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
    # Does the axis meet the box (slabs)? Then min f ≤ 0 lies where f = max_k q_k, at a
    # kink of it or an end of [t0, t1]; else f is the (C¹) outside distance.
    t0, t1 = 0.0, 1.0
    for k in range(3):
        xk = x0 if k == 0 else (y0 if k == 1 else z0)
        uk = ux if k == 0 else (uy if k == 1 else uz)
        hk = hx if k == 0 else (hy if k == 1 else hz)
        if uk == 0.0:
            if abs(xk) > hk:
                t0 = 2.0  # never inside
        else:
            ta, tb = (-hk - xk) / uk, (hk - xk) / uk
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    if t0 <= t1:
        best, bt = _try(t0, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
        best, bt = _try(t1, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
        for k in range(3):
            xk = x0 if k == 0 else (y0 if k == 1 else z0)
            uk = ux if k == 0 else (uy if k == 1 else uz)
            hk = hx if k == 0 else (hy if k == 1 else hz)
            if uk != 0.0:
                best, bt = _try(-xk / uk, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
            for j in range(k + 1, 3):
                xj = x0 if j == 0 else (y0 if j == 1 else z0)
                uj = ux if j == 0 else (uy if j == 1 else uz)
                hj = hx if j == 0 else (hy if j == 1 else hz)
                for sj in (-1.0, 1.0):
                    for sk in (-1.0, 1.0):
                        den = sj * uj - sk * uk
                        if den != 0.0:
                            t = (hj - hk - sj * xj + sk * xk) / den
                            best, bt = _try(t, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
    else:
        # f² = Σ_{k∈S} (s_k x_k(t) − h_k)² with the active set S and signs fixed between
        # breakpoints: its stationary point for every (S, s) the segment can have.
        ok = 0  # bit 2k: x_k > h_k somewhere on the segment; bit 2k + 1: x_k < −h_k
        for k in range(3):
            xk = x0 if k == 0 else (y0 if k == 1 else z0)
            uk = ux if k == 0 else (uy if k == 1 else uz)
            hk = hx if k == 0 else (hy if k == 1 else hz)
            if max(xk, xk + uk) > hk:
                ok |= 1 << (2 * k)
            if min(xk, xk + uk) < -hk:
                ok |= 1 << (2 * k + 1)
        for mask in range(1, 8):
            for signs in range(8):
                if signs & ~mask:
                    continue  # signs only for the axes in S
                num, den, feasible = 0.0, 0.0, True
                for k in range(3):
                    if mask & (1 << k):
                        neg = (signs >> k) & 1
                        if not (ok >> (2 * k + neg)) & 1:
                            feasible = False
                        xk = x0 if k == 0 else (y0 if k == 1 else z0)
                        uk = ux if k == 0 else (uy if k == 1 else uz)
                        hk = hx if k == 0 else (hy if k == 1 else hz)
                        sk = -1.0 if neg else 1.0
                        num += (sk * xk - hk) * sk * uk
                        den += uk * uk
                if feasible and den > 0.0:
                    best, bt = _try(-num / den, best, bt, x0, y0, z0, ux, uy, uz, hx, hy, hz)
    # The gradient (local) at t*.
    px, py, pz = x0 + bt * ux, y0 + bt * uy, z0 + bt * uz
    qx, qy, qz = abs(px) - hx, abs(py) - hy, abs(pz) - hz
    ox, oy, oz = max(qx, 0.0), max(qy, 0.0), max(qz, 0.0)
    no = np.sqrt(ox * ox + oy * oy + oz * oz)
    if no > 0.0:
        gx = (ox if px >= 0.0 else -ox) / no
        gy = (oy if py >= 0.0 else -oy) / no
        gz = (oz if pz >= 0.0 else -oz) / no
    else:
        # Inside (or on the surface): f = max_k (|x_k| − h_k), linear on each side of t*.
        # The active depth just right of t* has the largest slope among the tied ones,
        # just left the smallest; an interior minimum between two pieces is a kink.
        m = max(qx, max(qy, qz))
        kl, gsl, sl = 0, 1.0, np.inf  # left piece: axis, sign, slope
        kr, gsr, sr = 0, 1.0, -np.inf  # right piece
        for k in range(3):
            qk = qx if k == 0 else (qy if k == 1 else qz)
            if qk < m - _TIE_M:
                continue
            xk = px if k == 0 else (py if k == 1 else pz)
            uk = ux if k == 0 else (uy if k == 1 else uz)
            slope, sg = _inside_piece(xk, uk, 1.0)
            if slope > sr:
                kr, gsr, sr = k, sg, slope
            slope, sg = _inside_piece(xk, uk, -1.0)
            if slope < sl:
                kl, gsl, sl = k, sg, slope
        wl = 0.0  # the left piece's weight in n
        if bt >= 1.0:
            wl = 1.0
        elif bt > 0.0 and sl < 0.0 < sr:
            wl = sr / (sr - sl)  # wl·sl + (1 − wl)·sr = 0
        # else the right piece: t* = 0, or a flat piece (the axis parallel to its face)
        gx = (wl * gsl if kl == 0 else 0.0) + ((1.0 - wl) * gsr if kr == 0 else 0.0)
        gy = (wl * gsl if kl == 1 else 0.0) + ((1.0 - wl) * gsr if kr == 1 else 0.0)
        gz = (wl * gsl if kl == 2 else 0.0) + ((1.0 - wl) * gsr if kr == 2 else 0.0)
    for i in range(3):
        out[i] = a[i] + bt * (b[i] - a[i])
        out[3 + i] = R[i, 0] * gx + R[i, 1] * gy + R[i, 2] * gz
    out[6] = bt
    return best - r


# ------------------------------------------------------------------ capsule vs grid
@njit(cache=True)
def _sdf_value(meta, data, k, px, py, pz) -> float:  # pragma: no cover - compiled
    """sample_packed's sdf [m] alone (its value channel, the same operations in the same
    order: the same number), at half its cost (no gradient channels); +inf for nx = 0."""
    nx = int(meta[k, 4])
    if nx == 0:
        return np.inf
    ox, oy, oz, h = meta[k, 0], meta[k, 1], meta[k, 2], meta[k, 3]
    ny, nz, off = int(meta[k, 5]), int(meta[k, 6]), int(meta[k, 7])
    qx = min(max(px, ox), ox + (nx - 1) * h)
    qy = min(max(py, oy), oy + (ny - 1) * h)
    qz = min(max(pz, oz), oz + (nz - 1) * h)
    ex, ey, ez = px - qx, py - qy, pz - qz
    ux, uy, uz = (qx - ox) / h, (qy - oy) / h, (qz - oz) / h
    i = min(max(int(np.floor(ux)), 0), nx - 2)
    j = min(max(int(np.floor(uy)), 0), ny - 2)
    m = min(max(int(np.floor(uz)), 0), nz - 2)
    tx, ty, tz = ux - i, uy - j, uz - m
    sx, sy = ny * nz, nz
    b = off + (i * ny + j) * nz + m
    c00 = data[b, 0] * (1.0 - tx) + data[b + sx, 0] * tx
    c10 = data[b + sy, 0] * (1.0 - tx) + data[b + sx + sy, 0] * tx
    c01 = data[b + 1, 0] * (1.0 - tx) + data[b + sx + 1, 0] * tx
    c11 = data[b + sy + 1, 0] * (1.0 - tx) + data[b + sx + sy + 1, 0] * tx
    c0 = c00 * (1.0 - ty) + c10 * ty
    c1 = c01 * (1.0 - ty) + c11 * ty
    v = c0 * (1.0 - tz) + c1 * tz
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
    v += 0.5 * h * corr
    L = np.sqrt(ex * ex + ey * ey + ez * ez)
    if L > 0.0:
        v = v + L
    return v


@njit(cache=True)
def capsule_grid(meta, data, k: int, a, b, r: float, step: float, out) -> float:
    """Signed distance d [m] of the capsule (segment a–b (3,), radius r [m]) to the surface
    of packed grid k (:func:`.case.sdf.pack_grids`): min sdf − r over axis points ≤ step
    [m] apart (:func:`.case.sdf.sample_packed`). Writes out (≥7,): the witness axis point
    (3), the unit grid gradient there (3, the normal), its parameter t.

    Bound, F the field the nodes hold (1-Lipschitz), d* = min_axis F − r: d ≥ d* − ε
    always, and d ≤ d* + step/2 + ε where d* ≤ the grid's read distance (its margin −
    r − step/2: the sample nearest the minimum is then read inside the box, from exact
    nodes); ε = |interpolated − F| ≤ (3√3/4)·spacing for any 1-Lipschitz F with unit
    node gradients, far less where F is smooth (case/sdf.py). Outside the grid's box
    sample_packed returns sdf(q) + |p − q| (q: p clamped into the box), ≥ F(p) − ε and
    ≥ the margin − ε: never closer than the box's margin.
    """
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    L = np.sqrt(dx * dx + dy * dy + dz * dz)
    n = max(2, int(np.ceil(L / step)) + 1)  # spacing L / (n − 1) ≤ step
    best, bt = np.inf, 0.0
    for i in range(n):
        t = i / (n - 1)
        v = _sdf_value(meta, data, k, a[0] + t * dx, a[1] + t * dy, a[2] + t * dz)
        if v < best:
            best, bt = v, t
    return _witness(meta, data, k, a, b, bt, best, r, out)


@njit(cache=True)
def _witness(meta, data, k, a, b, bt, best, r, out) -> float:  # pragma: no cover - compiled
    """out = [the axis point at parameter bt (3), the unit grid gradient there (3), bt];
    returns the distance best − r [m]."""
    px = a[0] + bt * (b[0] - a[0])
    py = a[1] + bt * (b[1] - a[1])
    pz = a[2] + bt * (b[2] - a[2])
    sample_packed(meta, data, k, px, py, pz, out)  # the gradient at the winner only
    out[3], out[4], out[5] = out[1], out[2], out[3]
    out[0], out[1], out[2] = px, py, pz
    out[6] = bt
    return best - r


# ------------------------------------------------------------------ the body's grid
def grid_margin_m(max_radius_m: float, step_m: float, read_m: float = GRID_READ_M) -> float:
    """Grid margin [m] so that a capsule distance ≤ read_m is read inside the box: the
    axis sample nearest its closest point is then ≤ read_m + r + step/2 from the body
    (r ≤ max_radius_m)."""
    return float(read_m + max_radius_m + 0.5 * step_m)


@njit(cache=True)
def _cylinder_sd(P, c, ax, radius, half, out) -> None:  # pragma: no cover - compiled
    """out (n, 4): exact signed distance [m] and unit gradient of the finite cylinder
    (centre c, unit axis ax, radius, half length [m]) at points P (n, 3)."""
    for i in range(P.shape[0]):
        vx, vy, vz = P[i, 0] - c[0], P[i, 1] - c[1], P[i, 2] - c[2]
        s = vx * ax[0] + vy * ax[1] + vz * ax[2]
        wx, wy, wz = vx - s * ax[0], vy - s * ax[1], vz - s * ax[2]
        rho = np.sqrt(wx * wx + wy * wy + wz * wz)
        if rho > 1e-12:
            wx, wy, wz = wx / rho, wy / rho, wz / rho
        else:  # on the axis (w is rounding noise): any radial direction, ax × its least axis
            k = np.argmin(np.abs(ax))
            ex, ey, ez = (
                (1.0, 0.0, 0.0) if k == 0 else ((0.0, 1.0, 0.0) if k == 1 else (0.0, 0.0, 1.0))
            )
            wx, wy, wz = ax[1] * ez - ax[2] * ey, ax[2] * ex - ax[0] * ez, ax[0] * ey - ax[1] * ex
            nw = np.sqrt(wx * wx + wy * wy + wz * wz)
            wx, wy, wz = wx / nw, wy / nw, wz / nw
        sa = 1.0 if s >= 0.0 else -1.0
        dr, da = rho - radius, abs(s) - half
        orr, oa = max(dr, 0.0), max(da, 0.0)
        no = np.sqrt(orr * orr + oa * oa)
        if no > 0.0:
            out[i, 0] = no
            gr, ga = orr / no, oa / no
        else:
            out[i, 0] = max(dr, da)
            gr, ga = (1.0, 0.0) if dr >= da else (0.0, 1.0)
        out[i, 1] = gr * wx + ga * sa * ax[0]
        out[i, 2] = gr * wy + ga * sa * ax[1]
        out[i, 3] = gr * wz + ga * sa * ax[2]


def body_grid(
    scene: Scene,
    pieces: list[ConvexPiece] | None = None,
    *,
    margin_m: float,
    max_nodes: int = BODY_GRID_MAX_NODES,
    min_spacing_m: float = BODY_GRID_MIN_SPACING_M,
    cache: bool = True,
) -> SdfGrid:
    """One grid of the body of a scene without a skin: the torso cylinder and ``pieces``
    (default :func:`.geometry.body_pieces`; CollisionModel.body_pieces, what coal sees).

    Each node holds F = min_i sd_i over the pieces' exact signed distances (the cylinder
    in closed form, each hull by sdf.py's closest-point transform on the common lattice)
    and that piece's unit gradient. Outside every piece F is the union's signed distance
    exactly; inside it is an upper bound (a depth ≤ the union's). Nodes with F ≤ margin_m
    + √3·spacing are exact; the others hold some piece's sd (> that: a hull is computed
    only within its bounds + that). Box: the pieces' bounds grown by margin_m [m]
    (sdf.grid_layout). ~15 s: disk-cached (sdf.cache_dir, keyed by the pieces, the
    cylinder and the parameters).
    """
    if pieces is None:
        pieces = body_pieces(scene)
    t = scene.torso
    c = np.asarray(t.center_m, dtype=float)
    ax = np.asarray(t.axis, dtype=float)
    cyl = np.array([c - t.half_length_m * ax, c + t.half_length_m * ax])
    params = (float(margin_m), int(max_nodes), float(min_spacing_m))
    key = hashlib.sha256(f"portopt-body-grid/{BODY_GRID_VERSION};{params!r};".encode())
    key.update(np.ascontiguousarray([*c, *ax, t.radius_m, t.half_length_m]).tobytes())
    for p in pieces:
        key.update(np.ascontiguousarray(p.vertices, dtype=np.float64).tobytes())
        key.update(np.ascontiguousarray(p.faces, dtype=np.int64).tobytes())
    path = cache_dir() / f"body-{key.hexdigest()}.npz" if cache else None
    if path is not None and (grid := load_grid(path)) is not None:
        return grid
    V = np.vstack([np.asarray(p.vertices, dtype=float) for p in pieces] + [
        cyl + s * t.radius_m * e for s in (-1.0, 1.0) for e in np.eye(3)
    ])  # fmt: skip
    origin, h, shape = grid_layout(V.min(axis=0), V.max(axis=0), *params)
    axes = [origin[k] + np.arange(shape[k]) * h for k in range(3)]
    P = np.ascontiguousarray(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
    data = np.empty((len(P), 4))
    _cylinder_sd(P, c, ax, float(t.radius_m), float(t.half_length_m), data)
    data = data.reshape(*shape, 4)
    # Each hull's closest-point transform (sdf.py's, exact to rounding at the nodes) on the
    # common lattice's nodes within its bounds + cover: sd ≥ the distance to those bounds.
    cover = margin_m + np.sqrt(3.0) * h
    n = np.array(shape)
    for p in pieces:
        Vp, Fp = checked_mesh(p.vertices, p.faces)
        lo = np.maximum(np.floor((Vp.min(axis=0) - cover - origin) / h).astype(int), 0)
        hi = np.minimum(np.ceil((Vp.max(axis=0) + cover - origin) / h).astype(int), n - 1)
        sub = compute_field(Vp, Fp, origin + lo * h, h, tuple(int(x) for x in hi - lo + 1))
        view = data[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1]
        better = sub[..., 0] < view[..., 0]
        view[better] = sub[better]
    grid = SdfGrid(origin, h, data)
    if path is not None:
        store_grid(path, grid)
    return grid


# ------------------------------------------------------------------ all arm capsules
@njit(cache=True)
def arm_capsule_distances(
    q, placements, H, rows, joint, ends, radius, shaft, shaft_a, shaft_u, shaft_len,
    port, has_port, box_c, box_R, box_half, meta, data, k, step, out, far_m=np.inf,
):  # pragma: no cover - compiled  # fmt: skip
    """Every capsule in ``rows``: out[n, o] = [d [m], witness point (3), normal (3), t]
    against the table box (o = 0, :func:`capsule_box`) and packed grid k (o = 1,
    :func:`capsule_grid`), world. Returns the shaft's capsule length [m].

    q (7,) arm angles [rad] → H (8, 4, 4) (collision._forward); capsule n on joint
    joint[n] with ends[n] (2, 3) in its frame, radius[n]; the shaft (index ``shaft``,
    ends[shaft, 0] its flange end) ends PORT_EXCLUSION_M before the port as in
    CollisionModel (collision._shaft_length; the part inside the body is left out).
    ``far_m`` [m]: a capsule that :func:`_box_beyond` / :func:`_grid_beyond` shows to be
    at least that far from the table / the grid gets out[n, o] = [far_m, nan…] without
    its closed form or sampling, and the rest :func:`capsule_grid_pruned` (the avoidance
    rows need only capsules nearer than the influence distance); inf: everything exact.
    """
    _forward(q, placements, H)
    s_end = shaft_len
    if has_port:
        s_end = _shaft_length(
            H[joint[shaft]], shaft_a, shaft_u, shaft_len, port, PORT_EXCLUSION_M,
            PORT_AXIS_TOL_M,
        )  # fmt: skip
    pa = np.empty(3)
    pb = np.empty(3)
    for n in rows:
        M = H[joint[n]]
        e = ends[n]
        for i in range(3):
            pa[i] = M[i, 3] + M[i, 0] * e[0, 0] + M[i, 1] * e[0, 1] + M[i, 2] * e[0, 2]
            if n == shaft:
                eb0 = shaft_a[0] + s_end * shaft_u[0]
                eb1 = shaft_a[1] + s_end * shaft_u[1]
                eb2 = shaft_a[2] + s_end * shaft_u[2]
            else:
                eb0, eb1, eb2 = e[1, 0], e[1, 1], e[1, 2]
            pb[i] = M[i, 3] + M[i, 0] * eb0 + M[i, 1] * eb1 + M[i, 2] * eb2
        o = out[n, 0]
        if far_m < np.inf and _box_beyond(pa, pb, radius[n], box_c, box_R, box_half, far_m):
            o[0] = far_m  # no closer than far_m (its witness and normal not computed)
            o[1:] = np.nan
        else:
            o[0] = capsule_box(pa, pb, radius[n], box_c, box_R, box_half, o[1:])
        o = out[n, 1]
        if far_m == np.inf:
            o[0] = capsule_grid(meta, data, k, pa, pb, radius[n], step, o[1:])
        elif _grid_beyond(meta, data, k, pa, pb, radius[n], far_m):
            o[0] = far_m  # no closer than far_m (its witness and normal not computed)
            o[1:] = np.nan
        else:
            o[0] = capsule_grid_pruned(meta, data, k, pa, pb, radius[n], step, far_m, o[1:])
    return s_end


#: capsule_grid_pruned's blocks: this many axis samples between two block ends.
PRUNE_BLOCK = 4


@njit(cache=True)
def _inside_box(meta, k, px, py, pz) -> bool:  # pragma: no cover - compiled
    nx, ny, nz = int(meta[k, 4]), int(meta[k, 5]), int(meta[k, 6])
    ox, oy, oz, h = meta[k, 0], meta[k, 1], meta[k, 2], meta[k, 3]
    return (ox <= px <= ox + (nx - 1) * h and oy <= py <= oy + (ny - 1) * h
            and oz <= pz <= oz + (nz - 1) * h)  # fmt: skip


@njit(cache=True)
def capsule_grid_pruned(meta, data, k: int, a, b, r: float, step: float, far_m: float, out):
    """:func:`capsule_grid`'s minimum over the same axis samples, reading only the ones
    that can be below it or below far_m [m]: the samples every PRUNE_BLOCK are read
    first; a block between two read ends p0, p1 (both inside the grid's box) is skipped
    when (g(p0) + g(p1))/2 − |p1 − p0|/2 − 2ε − r ≥ min(the best so far − r, far_m), a
    lower bound of every sample in it (g read within ε of the 1-Lipschitz F, ε =
    (3√3/4)·spacing). The same value, witness and normal as capsule_grid wherever its
    value is < far_m (tested); a capsule ≥ far_m away may get a larger value ≥ far_m.
    """
    if int(meta[k, 4]) == 0:
        return capsule_grid(meta, data, k, a, b, r, step, out)
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    L = np.sqrt(dx * dx + dy * dy + dz * dz)
    n = max(2, int(np.ceil(L / step)) + 1)  # the same samples as capsule_grid
    gap = L / (n - 1)
    slack = 2.0 * 0.75 * np.sqrt(3.0) * meta[k, 3]
    n_blocks = (n - 1 + PRUNE_BLOCK - 1) // PRUNE_BLOCK
    ends = np.empty(n_blocks + 1)
    inside = np.empty(n_blocks + 1, dtype=np.bool_)
    best, bi = np.inf, 0
    for j in range(n_blocks + 1):
        i = min(j * PRUNE_BLOCK, n - 1)
        t = i / (n - 1)
        px, py, pz = a[0] + t * dx, a[1] + t * dy, a[2] + t * dz
        v = _sdf_value(meta, data, k, px, py, pz)
        ends[j] = v
        inside[j] = _inside_box(meta, k, px, py, pz)
        if v < best:
            best, bi = v, i
    for j in range(n_blocks):
        i0, i1 = j * PRUNE_BLOCK, min((j + 1) * PRUNE_BLOCK, n - 1)
        if i1 - i0 < 2:
            continue
        if inside[j] and inside[j + 1]:
            lb = 0.5 * (ends[j] + ends[j + 1]) - 0.5 * (i1 - i0) * gap - slack
            if lb - r >= min(best - r, far_m):
                continue
        for i in range(i0 + 1, i1):
            t = i / (n - 1)
            v = _sdf_value(meta, data, k, a[0] + t * dx, a[1] + t * dy, a[2] + t * dz)
            if v < best or (v == best and i < bi):
                best, bi = v, i
    return _witness(meta, data, k, a, b, bi / (n - 1), best, r, out)


@njit(cache=True)
def _box_beyond(a, b, r, c, R, half, far_m) -> bool:  # pragma: no cover - compiled
    """Whether capsule a–b (radius r [m]) is surely ≥ far_m [m] from the box (centre c,
    axes R's columns, half extents): sdbox is 1-Lipschitz, so every axis point is no
    nearer than sdbox(midpoint) − L/2."""
    mx, my, mz = 0.5 * (a[0] + b[0]) - c[0], 0.5 * (a[1] + b[1]) - c[1], 0.5 * (a[2] + b[2]) - c[2]
    x = R[0, 0] * mx + R[1, 0] * my + R[2, 0] * mz
    y = R[0, 1] * mx + R[1, 1] * my + R[2, 1] * mz
    z = R[0, 2] * mx + R[1, 2] * my + R[2, 2] * mz
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    half_len = 0.5 * np.sqrt(dx * dx + dy * dy + dz * dz)
    return _sdbox(x, y, z, half[0], half[1], half[2]) - half_len - r >= far_m


@njit(cache=True)
def _grid_beyond(meta, data, k, a, b, r, far_m) -> bool:  # pragma: no cover - compiled
    """Whether capsule a–b (radius r [m]) is surely ≥ far_m [m] from grid k's surface by
    :func:`capsule_grid`'s reading, from one sample at its axis' midpoint c, read inside
    the grid's box: every axis point p is within L/2 of c, and F (1-Lipschitz, read with
    error ≤ ε = (3√3/4)·spacing) gives sample(p) ≥ F(p) − ε ≥ F(c) − L/2 − ε ≥ sample(c)
    − L/2 − 2ε. So capsule_grid's value is ≥ far_m whenever this says True. A midpoint
    outside the box: F ≥ the box's sdbox everywhere (the body lies inside the box; a
    point inside the body is no deeper than its depth in the box), so sample(p) ≥
    sdbox(c) − L/2 − ε.

    The grid's values outside its box (sdf(q) + |p − q|) are ≥ F − ε too, so the skip
    never drops a capsule capsule_grid would give a row."""
    nx = int(meta[k, 4])
    if nx == 0:
        return True
    cx, cy, cz = 0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])
    ox, oy, oz, h = meta[k, 0], meta[k, 1], meta[k, 2], meta[k, 3]
    ny, nz = int(meta[k, 5]), int(meta[k, 6])
    dx, dy, dz = b[0] - a[0], b[1] - a[1], b[2] - a[2]
    half = 0.5 * np.sqrt(dx * dx + dy * dy + dz * dz)
    eps = 0.75 * np.sqrt(3.0) * h
    if not _inside_box(meta, k, cx, cy, cz):
        # Outside the box: the body lies inside it, so F ≥ sdbox of the box everywhere
        # (1-Lipschitz: at the midpoint, less L/2), and the samples read ≥ F − ε.
        hx, hy, hz = 0.5 * (nx - 1) * h, 0.5 * (ny - 1) * h, 0.5 * (nz - 1) * h
        box = _sdbox(cx - ox - hx, cy - oy - hy, cz - oz - hz, hx, hy, hz)
        return box - half - eps - r >= far_m
    return _sdf_value(meta, data, k, cx, cy, cz) - half - 2.0 * eps - r >= far_m


@dataclass(frozen=True)
class CapsuleDistances:
    """Every capsule's distance to the table and the body (:meth:`ArmDistances.evaluate`).

    Attributes:
        distance_m: (n_caps, 2) signed distance [m] to [table, body or skin].
        point_m: (n_caps, 2, 3) witness point on the capsule's axis [m], world.
        normal: (n_caps, 2, 3) normal from the obstacle toward the capsule there.
        obstacle: (n_caps,) the closer one (OBSTACLE_TABLE_BOX or OBSTACLE_BODY_GRID).
    """

    distance_m: np.ndarray
    point_m: np.ndarray
    normal: np.ndarray
    obstacle: np.ndarray


class ArmDistances:
    """The compiled distances of a :class:`.collision.CollisionModel`'s capsules.

    Args:
        cm: the model (its capsules, kinematics, table; its scene's skin or body pieces).
        step_m: axis sampling step [m] in the grid (error bound: :func:`capsule_grid`).
        read_m: capsule distances [m] up to this are read inside the grid's box.
        max_nodes: the grid's node budget (its spacing follows).
    Attributes: ``grid`` (the body's or the skin's SdfGrid), ``meta``/``data`` (packed),
        ``grid_margin`` [m] (its box's margin beyond the body: grid_margin_m); the
        arrays :func:`arm_capsule_distances` takes (``placements`` … ``box_half``, the
        pose buffer ``H``, the output ``out``; ``rows`` the moving capsules).
    Not thread-safe (its own output and pose buffers): one per worker, like the model.
    """

    def __init__(self, cm: CollisionModel, step_m: float = AXIS_STEP_M,
                 read_m: float = GRID_READ_M,
                 max_nodes: int = BODY_GRID_MAX_NODES) -> None:  # fmt: skip
        # CollisionModel's own arrays (no public accessor): the same capsules and FK.
        self.cm = cm
        self.step_m = float(step_m)
        self.placements = cm._placements
        self.joint = np.array(cm._joint, dtype=np.int64)
        self.ends = cm._ends.copy()
        self.radius = np.array([g.radius for g in cm._geoms])
        self.shaft = int(cm._shaft)
        self.shaft_a, self.shaft_u = cm._shaft_a.copy(), cm._shaft_u.copy()
        self.shaft_len = float(cm._shaft_len)
        self.rows = np.array(cm._dynamic, dtype=np.int64)
        table = cm.obstacles[0]
        self.box_c = table.bound_seg[0].copy()
        self.box_R = np.ascontiguousarray(table.box_axes)
        self.box_half = table.box_half.copy()
        margin = grid_margin_m(float(self.radius[self.rows].max()), self.step_m, read_m)
        self.grid_margin = margin  # [m]
        scene = cm.scene
        if scene.skin is not None:
            V, F = scene.skin.data.vertices, scene.skin.data.faces
            self.grid = build_sdf_grid(
                V, F, margin_m=margin, max_nodes=max_nodes,
                min_spacing_m=BODY_GRID_MIN_SPACING_M,
            )  # fmt: skip
        else:
            self.grid = body_grid(scene, cm.body_pieces, margin_m=margin, max_nodes=max_nodes)
        self.meta, self.data = pack_grids([self.grid])
        self.H = np.zeros((8, 4, 4))
        self.no_port = np.zeros(3)
        # The fixed capsules once (their distances do not depend on q).
        self.out = np.full((len(cm.links), 2, 8), np.nan)
        static = np.array(cm._static, dtype=np.int64)
        self._call(np.zeros(7), None, static)

    def _call(self, q7: np.ndarray, port_m: np.ndarray | None, rows: np.ndarray) -> float:
        return arm_capsule_distances(
            np.ascontiguousarray(q7, dtype=float), self.placements, self.H, rows,
            self.joint, self.ends, self.radius, self.shaft, self.shaft_a, self.shaft_u,
            self.shaft_len, self.no_port if port_m is None else np.asarray(port_m, float),
            port_m is not None, self.box_c, self.box_R, self.box_half, self.meta,
            self.data, 0, self.step_m, self.out,
        )  # fmt: skip

    def raw(self, q: np.ndarray, port_m: np.ndarray | None) -> np.ndarray:
        """(n_caps, 2, 8) [d [m], point (3), normal (3), t] per capsule and obstacle at
        q (≥7,) [rad] (the arm's first 7), port (3,) [m] or None (the whole shaft);
        the array is reused by the next call."""
        self._call(np.asarray(q, dtype=float)[:7], port_m, self.rows)
        return self.out

    def evaluate(self, q: np.ndarray, port_m: np.ndarray | None) -> CapsuleDistances:
        """:meth:`raw` as a :class:`CapsuleDistances` (copies)."""
        o = self.raw(q, port_m)
        d = o[:, :, 0].copy()
        return CapsuleDistances(d, o[:, :, 1:4].copy(), o[:, :, 4:7].copy(),
                                np.argmin(d, axis=1))  # fmt: skip
