"""Collision geometry: capsules fitted to the robot's links, convex pieces of the obstacles.

Robot: one capsule (segment a–b, radius) per link that can touch the patient or the table
(iiwa base, links 1–7, flange, IGES motor pack, tool shaft; not the articulated tip),
fitted in the link's URDF frame to hold its mesh (:func:`fit_capsule`; its excess:
:func:`capsule_overshoot_m`). Obstacles, in the world frame (= the scene's base frame,
metres): the table box down to :data:`TABLE_DEPTH_M` below its top; without a skin (/1)
the torso cylinder and convex pieces of the posed body (:func:`body_pieces`); with a skin
(/2) convex slabs of it (:func:`skin_slabs`). Each piece's gap outside its mesh is kept.
The fits, the obstacles' choices and the measured gaps: docs/method.md, ``clearance/geometry.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import cast

import igl
import numpy as np
import trimesh

from ..robot.model import ROBOT_DIR

__all__ = [
    "BODY_GAP_TOL_M",
    "BODY_MIN_SLAB_M",
    "ROBOT_LINKS",
    "SHAFT_HUB_RADIUS_M",
    "SKIN_GAP_TOL_M",
    "SKIN_MIN_SLAB_M",
    "TABLE_DEPTH_M",
    "Capsule",
    "ConvexPiece",
    "MAX_NEIGHBOURS",
    "MAX_SPLITS",
    "LinkSpec",
    "body_pieces",
    "bounding_capsule",
    "capsule_mesh",
    "capsule_overshoot_m",
    "capsule_surface_points",
    "coal_pieces",
    "coal_ready",
    "convex_slabs",
    "fit_capsule",
    "hull_overshoot_m",
    "link_capsules",
    "link_mesh",
    "minimal_circle",
    "rotation_z_to",
    "skin_slabs",
    "slab_hulls",
    "table_box",
    "vertex_neighbours",
]

#: Depth [m] of the collision table below its top (an operating table's top is 0.7–1 m
#: above the floor; the robot's base stands at about the top's height).
TABLE_DEPTH_M = 0.8
#: A skin slab is split while its hull stands more than this outside the skin [m] …
SKIN_GAP_TOL_M = 0.005
#: … and is at least twice this thick [m] (a cross-section's own concavity, e.g. between
#: the shoulders, is not removed by thinner slabs).
SKIN_MIN_SLAB_M = 0.02
#: A slab of the torso or abdomen beyond the cylinder is split while its hull stands more
#: than this outside the mesh [m] and it is thicker than twice BODY_MIN_SLAB_M [m].
BODY_GAP_TOL_M = 0.01
BODY_MIN_SLAB_M = 0.02
#: Vertices of ``iges_base.stl`` farther than this from the tool axis [m] belong to the
#: shaft's clamp hub (radius 12 mm; the shaft's is 4 mm): the hub goes with the motor pack.
SHAFT_HUB_RADIUS_M = 0.008


# --------------------------------------------------------------------------- capsules
@dataclass(frozen=True)
class Capsule:
    """A capsule: the points within ``radius_m`` of the segment a–b.

    Attributes:
        a_m, b_m: (3,) segment ends [m] in the frame the capsule was fitted in.
        radius_m: radius [m].
    """

    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: float

    @property
    def length_m(self) -> float:
        """Length of the segment [m] (0 for a sphere)."""
        return float(np.linalg.norm(self.b_m - self.a_m))

    @property
    def center_m(self) -> np.ndarray:
        """(3,) midpoint of the segment [m]."""
        return 0.5 * (self.a_m + self.b_m)

    @property
    def axis(self) -> np.ndarray:
        """(3,) unit direction a → b (z when the segment is a point)."""
        d = self.b_m - self.a_m
        n = float(np.linalg.norm(d))
        return d / n if n > 0.0 else np.array([0.0, 0.0, 1.0])

    @property
    def volume_m3(self) -> float:
        """Volume [m³]."""
        r = self.radius_m
        return float(np.pi * r * r * self.length_m + 4.0 / 3.0 * np.pi * r**3)

    def distance_to_points(self, points: np.ndarray) -> np.ndarray:
        """(n,) distance [m] of points (n, 3) to the segment (same frame)."""
        p = np.atleast_2d(points)
        d = self.b_m - self.a_m
        L2 = float(d @ d)
        t = np.zeros(len(p)) if L2 == 0.0 else np.clip((p - self.a_m) @ d / L2, 0.0, 1.0)
        return np.linalg.norm(p - (self.a_m + t[:, None] * d), axis=1)


def _circle_2(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float]:
    c = 0.5 * (p + q)
    return c, float(np.linalg.norm(p - c))


def _circle_3(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float]:
    """Circumcircle of three points (the widest two-point circle if they are collinear)."""
    b, c = q - p, r - p
    den = 2.0 * (b[0] * c[1] - b[1] * c[0])
    if abs(den) < 1e-18:
        pairs = [_circle_2(p, q), _circle_2(p, r), _circle_2(q, r)]
        return max(pairs, key=lambda cr: cr[1])
    bb, cc = b @ b, c @ c
    u = np.array([c[1] * bb - b[1] * cc, b[0] * cc - c[0] * bb]) / den
    return p + u, float(np.linalg.norm(u))


def minimal_circle(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre (2,) and radius of the smallest circle holding 2-D points (n, 2) [m].

    Welzl's incremental algorithm over a fixed shuffle (seed 0: the fit is deterministic);
    the radius is then widened to the largest distance actually found, so that rounding
    never leaves a point outside.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    order = np.random.default_rng(0).permutation(len(pts))
    P = pts[order]
    tol = 1e-12
    c, r = P[0].copy(), 0.0
    for i in range(1, len(P)):
        if np.linalg.norm(P[i] - c) <= r + tol:
            continue
        c, r = P[i].copy(), 0.0
        for j in range(i):
            if np.linalg.norm(P[j] - c) <= r + tol:
                continue
            c, r = _circle_2(P[i], P[j])
            for k in range(j):
                if np.linalg.norm(P[k] - c) > r + tol:
                    c, r = _circle_3(P[i], P[j], P[k])
    r = float(np.max(np.linalg.norm(pts - c, axis=1)))
    return c, r


def _capsule_along(V: np.ndarray, u: np.ndarray) -> Capsule:
    """The tightest capsule holding vertices V (n, 3) whose axis is parallel to unit u."""
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    c2, r = minimal_circle(np.column_stack([V @ e1, V @ e2]))
    t = V @ u
    rho = np.linalg.norm(np.column_stack([V @ e1, V @ e2]) - c2, axis=1)
    # A vertex at axial t and distance rho from the line lies in the capsule iff the
    # segment reaches within s = √(r² − rho²) of t: the segment [t0, t1] must satisfy
    # t0 ≤ t + s and t1 ≥ t − s for every vertex.
    s = np.sqrt(np.maximum(r * r - rho * rho, 0.0))
    t0, t1 = float(np.min(t + s)), float(np.max(t - s))
    if t0 > t1:  # any point of [t1, t0] holds every vertex: a sphere
        t0 = t1 = 0.5 * (t0 + t1)
    base = c2[0] * e1 + c2[1] * e2
    cap = Capsule(base + t0 * u, base + t1 * u, r)
    # The radius as the largest distance of any vertex to the segment (≥ r only by rounding).
    return Capsule(cap.a_m, cap.b_m, max(r, float(cap.distance_to_points(V).max())))


def bounding_capsule(vertices: np.ndarray) -> Capsule:
    """A capsule holding ``vertices`` (n, 3) [m], quickly: along their principal axis
    through their mean, radius the largest distance to that line, the shortest segment
    (the broad phase's bound of an obstacle; :func:`fit_capsule` is tighter and slower)."""
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    m = V.mean(axis=0)
    _, U = np.linalg.eigh(np.cov((V - m).T))
    u = U[:, -1] / np.linalg.norm(U[:, -1])
    t = (V - m) @ u
    rho = np.linalg.norm((V - m) - t[:, None] * u, axis=1)
    r = float(rho.max())
    s = np.sqrt(np.maximum(r * r - rho * rho, 0.0))
    t0, t1 = float(np.min(t + s)), float(np.max(t - s))
    if t0 > t1:
        t0 = t1 = 0.5 * (t0 + t1)
    cap = Capsule(m + t0 * u, m + t1 * u, r)
    return Capsule(cap.a_m, cap.b_m, max(r, float(cap.distance_to_points(V).max())))


def fit_capsule(vertices: np.ndarray) -> Capsule:
    """The capsule of least volume holding ``vertices`` (n, 3) [m], along a principal axis.

    Each of the three principal axes of the vertices (eigenvectors of their covariance)
    is tried (:func:`_capsule_along`); the radius is the largest distance of any vertex to
    the segment, so the capsule holds the vertices' convex hull.
    """
    V = np.asarray(vertices, dtype=float).reshape(-1, 3)
    if len(V) < 2:
        raise ValueError(f"fit_capsule needs at least 2 vertices, got {len(V)}")
    _, U = np.linalg.eigh(np.cov((V - V.mean(axis=0)).T))
    fits = [_capsule_along(V, U[:, k] / np.linalg.norm(U[:, k])) for k in (2, 1, 0)]
    return min(fits, key=lambda c: c.volume_m3)


def capsule_surface_points(capsule: Capsule, spacing_m: float = 0.002) -> np.ndarray:
    """(n, 3) points [m] covering the capsule's surface, about ``spacing_m`` apart."""
    r, L = capsule.radius_m, capsule.length_m
    u = capsule.axis
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    n_th = max(8, int(np.ceil(2 * np.pi * r / spacing_m)))
    th = 2 * np.pi * np.arange(n_th) / n_th
    ring = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    n_z = max(2, int(np.ceil(L / spacing_m)) + 1)
    side = (
        capsule.a_m + np.linspace(0.0, L, n_z)[:, None, None] * u + r * ring[None, :, :]
    ).reshape(-1, 3)
    # Each hemisphere: a Fibonacci lattice over the half sphere (area 2πr²).
    n_h = max(16, int(np.ceil(2 * np.pi * r * r / spacing_m**2)))
    k = np.arange(n_h) + 0.5
    cz = k / n_h  # cos of the polar angle from the pole, uniform in area
    phi = np.pi * (1 + 5**0.5) * k
    sz = np.sqrt(1.0 - cz * cz)
    dirs = (np.cos(phi) * sz)[:, None] * e1 + (np.sin(phi) * sz)[:, None] * e2
    cap_b = capsule.b_m + r * (dirs + cz[:, None] * u)
    cap_a = capsule.a_m + r * (dirs - cz[:, None] * u)
    return np.vstack([side, cap_a, cap_b])


def capsule_overshoot_m(capsule: Capsule, mesh: trimesh.Trimesh, spacing_m: float = 0.002) -> float:
    """How far the capsule's surface stands from the mesh it encloses, at most [m].

    The largest distance of a surface point of the capsule (sampled every ``spacing_m``)
    to the mesh, by libigl's exact point–triangle distance. For any obstacle O,
    d(mesh, O) − d(capsule, O) lies in [0, this] (the capsule's closest point to O lies
    within this of the mesh), up to the sampling (the distance is 1-Lipschitz: the true
    maximum exceeds the sampled one by less than ``spacing_m``).
    """
    pts = capsule_surface_points(capsule, spacing_m)
    sq, _, _ = igl.point_mesh_squared_distance(pts, *_vf(mesh))
    return float(np.sqrt(np.max(sq)))


def _vf(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """A mesh's vertices (float64) and faces (int64), contiguous, for libigl."""
    V = np.ascontiguousarray(mesh.vertices, dtype=np.float64)
    return V, np.ascontiguousarray(mesh.faces, dtype=np.int64)


def capsule_mesh(capsule: Capsule, sections: int = 32) -> trimesh.Trimesh:
    """A triangle mesh of the capsule (for drawing and tests), same frame."""
    m = trimesh.creation.capsule(
        height=capsule.length_m, radius=capsule.radius_m, count=[sections, sections]
    )
    # trimesh's capsule runs along z from 0 to height: rotate z onto the axis, move to a.
    T = np.eye(4)
    T[:3, :3] = rotation_z_to(capsule.axis)
    T[:3, 3] = capsule.a_m
    m.apply_transform(T)
    return m


def rotation_z_to(u: np.ndarray) -> np.ndarray:
    """A rotation (3×3) taking +z to the unit vector u."""
    z = np.array([0.0, 0.0, 1.0])
    u = np.asarray(u, dtype=float) / np.linalg.norm(u)
    v = np.cross(z, u)
    s, c = float(np.linalg.norm(v)), float(z @ u)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


# ----------------------------------------------------------------------- robot links
@dataclass(frozen=True)
class LinkSpec:
    """A robot part that gets a capsule.

    Attributes:
        name: the part's id (a URDF link name, or ``iges_motor_pack`` / ``iges_shaft``).
        label: how a surgeon calls it ("arm link 4", "tool shaft").
        frame: the URDF link (pinocchio frame) its mesh is expressed in.
        meshes: the mesh files (in ``assets/robot/meshes``) whose vertices it encloses.
        part: which vertices of ``iges_base.stl`` it takes: "hub", "shaft" or "" (all).
    """

    name: str
    label: str
    frame: str
    meshes: tuple[str, ...]
    part: str = ""


ROBOT_LINKS: tuple[LinkSpec, ...] = (
    LinkSpec("iiwa_link_0", "arm base", "iiwa_link_0", ("iiwa_link_0",)),
    *(
        LinkSpec(f"iiwa_link_{i}", f"arm link {i}", f"iiwa_link_{i}", (f"iiwa_link_{i}",))
        for i in range(1, 8)
    ),
    LinkSpec("iiwa_flange", "arm flange", "iiwa_flange", ("iiwa_flange",)),
    LinkSpec("iges_motor_pack", "IGES motor pack", "iges_base", ("iges_motor_pack",)),
    LinkSpec("iges_shaft", "tool shaft", "iges_base", ("iges_base",), "shaft"),
)


@lru_cache(maxsize=32)
def _mesh_file(name: str) -> trimesh.Trimesh:
    return cast(trimesh.Trimesh, trimesh.load(ROBOT_DIR / "meshes" / f"{name}.stl", force="mesh"))


def _part_vertices(mesh_name: str, part: str) -> np.ndarray:
    V = np.asarray(_mesh_file(mesh_name).vertices, dtype=float)
    if mesh_name != "iges_base" or not part:
        return V
    radial = np.linalg.norm(V[:, :2], axis=1)  # the tool axis is the frame's z
    return V[radial > SHAFT_HUB_RADIUS_M] if part == "hub" else V[radial <= SHAFT_HUB_RADIUS_M]


def link_mesh(spec: LinkSpec) -> trimesh.Trimesh:
    """The part's mesh in its link frame (the shaft, the hub: the faces of their vertices)."""
    parts = []
    for name in spec.meshes:
        m = _mesh_file(name)
        if name == "iges_base" and spec.part:
            V = np.asarray(m.vertices)
            keep = np.linalg.norm(V[:, :2], axis=1) > SHAFT_HUB_RADIUS_M
            if spec.part == "shaft":
                keep = ~keep
            faces = m.faces[np.all(keep[m.faces], axis=1)]
            m = trimesh.Trimesh(V, faces, process=False)
            m.remove_unreferenced_vertices()
        parts.append(m)
    return cast(trimesh.Trimesh, trimesh.util.concatenate(parts))


@lru_cache(maxsize=1)
def link_capsules() -> tuple[Capsule, ...]:
    """The capsule of every :data:`ROBOT_LINKS` entry, in its link frame (same order)."""
    out = []
    for spec in ROBOT_LINKS:
        V = np.vstack([_part_vertices(m, spec.part) for m in spec.meshes])
        out.append(fit_capsule(V))
    return tuple(out)


# ------------------------------------------------------------------------- obstacles
@dataclass(frozen=True, eq=False)
class ConvexPiece:
    """A convex obstacle piece.

    Attributes:
        name: what it is made from ("right_upperarm_1", "middle_thorax_0 beyond the
            cylinder", "skin slab 3").
        vertices: (n, 3) hull vertices [m], world frame; faces: (m, 3) outward triangles.
        gap_m: how far the hull stands outside what it stands for, at most [m] (measured;
            NaN when not measured).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    gap_m: float = float("nan")


def table_box(scene) -> tuple[np.ndarray, np.ndarray]:
    """The collision table: (extents (3,) [m], pose (4, 4) world ← box centre).

    :func:`portopt_core.case.body.table_mesh`'s box, its top kept and its bottom moved down
    to :data:`TABLE_DEPTH_M` below the top (along the body's anterior direction).
    """
    from ..case.body import body_pose, table_mesh

    mesh = table_mesh(scene)
    R = body_pose(scene).rotation  # columns: anterior, superior, right (the box's axes)
    local = np.asarray(mesh.vertices) @ R
    lo, hi = local.min(axis=0), local.max(axis=0)
    lo[0] = hi[0] - TABLE_DEPTH_M
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = R @ (0.5 * (lo + hi))
    return hi - lo, T


def _hull(points: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def slab_hulls(
    vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray, edges: np.ndarray
) -> list[trimesh.Trimesh | None]:
    """Convex hulls of a closed mesh's slabs between consecutive planes ``axis · p = edges[k]``.

    A slab's hull is that of the mesh vertices inside it and the points where mesh edges
    cross its two planes (the cross-sections' corners): the hull of the slab of the
    solid. None for a slab the mesh does not reach.
    """
    V = np.asarray(vertices, dtype=float)
    mesh = trimesh.Trimesh(V, np.asarray(faces), process=False)
    E = mesh.edges_unique
    s = V @ axis
    sa, sb = s[E[:, 0]], s[E[:, 1]]

    def cut(e: float) -> np.ndarray:
        m = (sa - e) * (sb - e) < 0.0
        t = (e - sa[m]) / (sb[m] - sa[m])
        return V[E[m, 0]] + t[:, None] * (V[E[m, 1]] - V[E[m, 0]])

    cuts = [cut(float(e)) for e in edges]
    out: list[trimesh.Trimesh | None] = []
    for k in range(len(edges) - 1):
        inside = V[(s >= edges[k]) & (s <= edges[k + 1])]
        P = np.vstack([inside, cuts[k], cuts[k + 1]])
        out.append(_hull(P) if len(P) >= 4 else None)
    return out


def hull_overshoot_m(hull: trimesh.Trimesh, mesh: trimesh.Trimesh, n: int = 3000) -> float:
    """How far a hull's surface stands outside the closed mesh it holds, at most [m].

    ``n`` samples of the hull's surface (seed 0) and its vertices; libigl's exact
    point–triangle distance, signed by the fast winding number, for the samples outside the
    mesh (a slab's cut faces run inside the body: they add nothing outside it).
    """
    pts, _ = trimesh.sample.sample_surface(hull, n, seed=0)
    pts = np.ascontiguousarray(np.vstack([pts, hull.vertices]), dtype=np.float64)
    sd, _, _, _ = igl.signed_distance(pts, *_vf(mesh), sign_type=_WINDING)
    return float(max(0.0, np.max(sd)))


def convex_slabs(
    vertices: np.ndarray,
    faces: np.ndarray,
    axis: np.ndarray,
    name: str,
    tol_m: float,
    min_slab_m: float,
    span: tuple[float, float] | None = None,
    samples: int = 1500,
) -> list[ConvexPiece]:
    """Convex pieces of a closed mesh: hulls of its slabs across ``axis`` (unit), each
    split in two while its hull stands more than ``tol_m`` [m] outside the mesh and the
    slab is thicker than ``2 · min_slab_m`` [m].

    A hull's gap is the largest signed distance (libigl's exact point–triangle distance,
    fast winding-number sign) to the mesh of ``samples`` points of the hull's surface (seed 0)
    and its vertices; the cut faces run inside the mesh and add nothing outside it.
    ``span`` limits the pieces to ``axis · p`` within it (default: the whole mesh).
    Pieces are named ``"<name> slab k"`` (one piece: ``name``).
    """
    V = np.asarray(vertices, dtype=float)
    F = np.asarray(faces, dtype=np.int64)
    Vc, Fc = np.ascontiguousarray(V), np.ascontiguousarray(F)
    s = V @ axis
    lo, hi = (float(s.min()) - 1e-6, float(s.max()) + 1e-6) if span is None else span
    todo = [(lo, hi)]
    done: list[tuple[float, float, trimesh.Trimesh, float]] = []
    while todo:
        e0, e1 = todo.pop()
        (h,) = slab_hulls(V, F, axis, np.array([e0, e1]))
        if h is None:
            continue
        pts, _ = trimesh.sample.sample_surface(h, samples, seed=0)
        pts = np.ascontiguousarray(np.vstack([pts, h.vertices]), dtype=np.float64)
        sd, _, _, _ = igl.signed_distance(pts, Vc, Fc, sign_type=_WINDING)
        gap = max(0.0, float(np.max(sd)))
        if gap > tol_m and e1 - e0 > 2 * min_slab_m:
            mid = 0.5 * (e0 + e1)
            todo += [(e0, mid), (mid, e1)]
        else:
            done.append((e0, e1, h, gap))
    done.sort(key=lambda d: d[0])
    return coal_ready(
        [
            ConvexPiece(
                name if len(done) == 1 else f"{name} slab {k}",
                np.asarray(h.vertices),
                np.asarray(h.faces),
                g,
            )
            for k, (_, _, h, g) in enumerate(done)
        ]
    )


_WINDING = igl.SignedDistanceType.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER


# -------------------------------------------------------- pieces coal can take
def _edges(F: np.ndarray) -> np.ndarray:
    """(e, 2) a triangle mesh's distinct edges, each (low, high)."""
    E = np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    n = int(E.max()) + 1
    k = np.unique(E[:, 0] * n + E[:, 1])
    return np.column_stack([k // n, k % n])


def vertex_neighbours(faces: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """(n,) how many distinct vertices share an edge with each vertex of a triangle mesh
    (what coal's ``Convex::fillNeighbors`` counts)."""
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = (int(F.max()) + 1 if len(F) else 0) if n_vertices is None else int(n_vertices)
    if len(F) == 0:
        return np.zeros(n, dtype=np.int64)
    return np.bincount(_edges(F).ravel(), minlength=n)


def _zigzag(loop: list[int]) -> list[tuple[int, int, int]]:
    """Triangles of a convex polygon (vertex ids in order round it) as a strip that
    zig-zags across it: no vertex gets more than 4 diagonals (a fan gives one all). The
    triangles turn as the loop does."""
    i, j = 0, len(loop) - 1
    out: list[tuple[int, int, int]] = []
    left = True
    while j - i >= 2:
        if left:
            out.append((loop[i], loop[i + 1], loop[j]))
            i += 1
        else:
            out.append((loop[i], loop[j - 1], loop[j]))
            j -= 1
        left = not left
    return out


#: Two triangles of a hull across an edge lie in one flat facet when each one's corners
#: are within this of the other's plane [m, times the piece's size when that is above 1 m].
FLAT_TOL_M = 1e-9


def _flat_facets(V: np.ndarray, F: np.ndarray) -> list[np.ndarray]:
    """Groups of 2 or more edge-adjacent triangles of a closed mesh that lie in one plane:
    the connected groups of pairs across an edge whose corners lie within
    :data:`FLAT_TOL_M` of each other's plane, facing the same way."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    tol = FLAT_TOL_M * max(1.0, float(np.ptp(V, axis=0).max()))
    E = np.sort(np.vstack([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(F)), 3)
    order = np.lexsort((E[:, 1], E[:, 0]))
    Es, Os = E[order], owner[order]
    k = np.flatnonzero(np.all(Es[1:] == Es[:-1], axis=1))
    a, b = Os[k], Os[k + 1]
    N = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N /= np.maximum(np.linalg.norm(N, axis=1), 1e-300)[:, None]
    d = np.einsum("ij,ij->i", N, V[F[:, 0]])

    def within(f: np.ndarray, g: np.ndarray) -> np.ndarray:  # g's corners on f's plane
        off = np.einsum("ij,ikj->ik", N[f], V[F[g]]) - d[f][:, None]
        return np.all(np.abs(off) <= tol, axis=1)

    flat = (np.einsum("ij,ij->i", N[a], N[b]) > 0.0) & within(a, b) & within(b, a)
    a, b = a[flat], b[flat]
    n = len(F)
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.argsort(label, kind="stable")
    bounds = np.flatnonzero(np.diff(label[order])) + 1
    return [g for g in np.split(order, bounds) if len(g) > 1]


def _boundary_loop(F: np.ndarray) -> list[int] | None:
    """The corners of a consistently oriented group of triangles ``F`` (k, 3) in order
    round its boundary, turning as the triangles do (None unless that boundary is one
    simple loop)."""
    directed = {(int(a), int(b)) for t in F for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    nxt: dict[int, int] = {}
    for a, b in directed:
        if (b, a) not in directed:
            if a in nxt:
                return None
            nxt[a] = b
    if not nxt:
        return None
    start = next(iter(nxt))
    loop = [start]
    while (step := nxt.get(loop[-1])) != start:
        if step is None or len(loop) > len(nxt):
            return None
        loop.append(step)
    return loop if len(loop) == len(nxt) else None


def _retriangulate_facets(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A convex hull (outward triangles) with each flat facet of more than 3 corners
    re-triangulated by :func:`_zigzag` (qhull fans a flat facet out from one corner: a
    cylinder's end cap of n sections gives that corner n neighbours). The same surface;
    corners left inside a facet (on its plane, so inside the hull) are dropped."""
    keep = np.ones(len(F), dtype=bool)
    new: list[tuple[int, int, int]] = []
    for group in _flat_facets(V, F):
        if len(group) < 3:  # a flat quad: no fan to undo
            continue
        loop = _boundary_loop(F[group])
        if loop is None:
            continue
        keep[group] = False
        new += _zigzag(loop)
    if not new:
        return V, F
    F2 = np.vstack([F[keep], np.asarray(new, dtype=F.dtype)])
    used = np.unique(F2)
    index = np.full(len(V), -1, dtype=np.int64)
    index[used] = np.arange(len(used))
    return V[used], index[F2]


def _split_at(piece: ConvexPiece, v: int) -> list[ConvexPiece]:
    """The piece cut in two by a plane through its vertex ``v`` and the mean of v's
    neighbours, turned round that line so that each side holds half of them (of 64
    turns, the most even). Each half is the hull of the piece's vertices on its side and
    the points where the piece's edges cross the plane; the halves' union is the piece."""
    V = np.asarray(piece.vertices, dtype=float)
    E = _edges(np.asarray(piece.faces, dtype=np.int64))
    nb = np.concatenate([E[E[:, 0] == v, 1], E[E[:, 1] == v, 0]])
    p = V[v]
    u = V[nb].mean(axis=0) - p
    u = u / np.linalg.norm(u)
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    X = V[nb] - p
    theta = np.arctan2(X @ e2, X @ e1)  # the neighbours round u
    phis = np.pi * np.arange(64) / 64
    imbalance = [abs(int(np.sum(np.cos(theta - f) > 0.0)) - len(nb) // 2) for f in phis]
    phi = phis[int(np.argmin(imbalance))]
    n = np.cos(phi) * e1 + np.sin(phi) * e2  # the plane's normal, ⟂ u
    s = (V - p) @ n
    sa, sb = s[E[:, 0]], s[E[:, 1]]
    m = sa * sb < 0.0
    t = sa[m] / (sa[m] - sb[m])
    cut = V[E[m, 0]] + t[:, None] * (V[E[m, 1]] - V[E[m, 0]])
    on = V[s == 0.0]
    halves = []
    for side in (s < 0.0, s > 0.0):
        h = _hull(np.vstack([V[side], cut, on, p[None, :]]))
        halves.append(
            ConvexPiece(piece.name, np.asarray(h.vertices), np.asarray(h.faces), piece.gap_m)
        )
    return halves


#: coal keeps a convex's vertex neighbour count in an unsigned char and refuses a vertex
#: with 255 or more (``Too many neighbors`` in ``Convex::fillNeighbors``); pieces are
#: made to stay at or below this.
MAX_NEIGHBOURS = 250
#: At most this many cuts of one piece (:func:`coal_pieces`; each halves the neighbours
#: of the vertex it is made through).
MAX_SPLITS = 256


def coal_pieces(piece: ConvexPiece, max_neighbours: int = MAX_NEIGHBOURS) -> list[ConvexPiece]:
    """The piece as convex pieces coal can build: no vertex with more than
    ``max_neighbours`` neighbours.

    A piece within the bound is returned as it is (the same object: every case that
    worked keeps its geometry to the bit). Otherwise its flat facets are re-triangulated
    (:func:`_retriangulate_facets`: the same surface); a vertex that still has
    too many (an apex whose edges are all real edges of the hull, a cone's) gets the
    piece cut in two through it (:func:`_split_at`), and each half is made so in turn.
    The parts (if more than one) are named ``"<name> part k"``; their union is the piece,
    so each keeps the piece's ``gap_m`` (the clearance to them all is the clearance to the
    piece).
    """
    if (
        len(piece.faces) == 0
        or vertex_neighbours(piece.faces, len(piece.vertices)).max() <= max_neighbours
    ):
        return [piece]
    todo = [piece]
    done: list[ConvexPiece] = []
    splits = 0
    while todo:
        p = todo.pop()
        V, F = np.asarray(p.vertices, dtype=float), np.asarray(p.faces, dtype=np.int64)
        nb = vertex_neighbours(F, len(V))
        if nb.max() > max_neighbours:
            V, F = _retriangulate_facets(V, F)
            nb = vertex_neighbours(F, len(V))
        if nb.max() <= max_neighbours:
            done.append(ConvexPiece(p.name, V, F, piece.gap_m))
            continue
        splits += 1
        if splits > MAX_SPLITS:
            raise RuntimeError(
                f"convex piece {piece.name!r}: a vertex still has {int(nb.max())} "
                f"neighbours after {MAX_SPLITS} cuts (coal takes at most 254)"
            )
        todo += _split_at(ConvexPiece(p.name, V, F, piece.gap_m), int(np.argmax(nb)))
    if len(done) == 1:
        return done
    return [
        ConvexPiece(f"{piece.name} part {k}", p.vertices, p.faces, piece.gap_m)
        for k, p in enumerate(done)
    ]


def coal_ready(pieces: list[ConvexPiece]) -> list[ConvexPiece]:
    """Every piece through :func:`coal_pieces` (in order)."""
    return [q for p in pieces for q in coal_pieces(p)]


def body_pieces(scene) -> list[ConvexPiece]:
    """The patient's body for a scene without a skin, beside the torso cylinder.

    The convex hull of every part of the posed body (:func:`portopt_core.case.body.patient_body`)
    but the torso and abdomen (``gap_m`` not measured here: :func:`hull_overshoot_m`,
    docs/method.md), and :func:`convex_slabs` of those two beyond the cylinder's ends
    (what of them the cylinder does not cover) across the torso axis, gap ≤
    :data:`BODY_GAP_TOL_M` where slabs of :data:`BODY_MIN_SLAB_M` reach it.
    """
    from ..case.body import TORSO_PARTS, patient_body

    torso = scene.torso
    a = torso.axis
    c = float(torso.center_m @ a)
    lo, hi = c - torso.half_length_m, c + torso.half_length_m
    pieces: list[ConvexPiece] = []
    for part in patient_body(scene):
        V, F = np.asarray(part.mesh.vertices), np.asarray(part.mesh.faces)
        if part.name not in TORSO_PARTS:
            # One hull a part: slabs across its principal axis left 20–30 mm at the end
            # slabs and across the pelvis (the concavity is in the cross-sections) for 4×
            # the pieces and 8 s more to build (measured); its gap is measured once.
            h = part.mesh.convex_hull
            pieces.append(ConvexPiece(part.name, np.asarray(h.vertices), np.asarray(h.faces)))
            continue
        s = V @ a
        for side, e0, e1 in (("below", s.min() - 1e-6, lo), ("above", hi, s.max() + 1e-6)):
            if e1 - e0 > 1e-6:
                pieces += convex_slabs(
                    V, F, a, f"{part.name} {side} the cylinder", BODY_GAP_TOL_M,
                    BODY_MIN_SLAB_M, span=(float(e0), float(e1)),
                )  # fmt: skip
    return coal_ready(pieces)


def skin_slabs(vertices: np.ndarray, faces: np.ndarray, axis: np.ndarray) -> list[ConvexPiece]:
    """Convex pieces of a closed skin mesh: :func:`convex_slabs` across ``axis`` (the torso
    axis), gap ≤ :data:`SKIN_GAP_TOL_M` where slabs of :data:`SKIN_MIN_SLAB_M` reach it."""
    return convex_slabs(vertices, faces, axis, "skin", SKIN_GAP_TOL_M, SKIN_MIN_SLAB_M)
