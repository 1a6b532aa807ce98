"""Where the page draws things on the body: the skin mesh of a /2 scene, else the cylinder.

Everything the page draws on the body (port discs and rings, the region's patch and handles)
is placed with the engine's rays (:func:`portopt_core.sim.task_plan.port_geometry`: the
outermost hit from the torso axis), so a marker sits on the point the search simulates;
without a skin the torso cylinder is the body. A click's camera ray is answered by
:class:`SkinPicker` with its FIRST hit (trimesh's ray intersector, Embree when installed),
built once per skin. All coordinates are the world frame (robot base frame) [m].
Why the first hit for a click: docs/method.md, ``app/skin_surface.py``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import trimesh

from portopt_core.case.scene import Scene
from portopt_core.sim.task_plan import port_geometry


@dataclass(frozen=True)
class BodyPoints:
    """Points on the body for a list of ports (z, α).

    Attributes:
        points: (n, 3) positions [m]: the skin point, or the cylinder's when off the skin.
        normals: (n, 3) outward unit normals (the skin's, else the cylinder's n(α)).
        off_skin: (n,) the engine's reason when the port's ray misses the skin, else "".
    """

    points: np.ndarray
    normals: np.ndarray
    off_skin: tuple[str, ...]


def port_points(scene: Scene, keys: list[tuple[float, float]]) -> BodyPoints:
    """The engine's port geometry (position, normal) of each (z [m], α [deg]) in ``keys``.

    Without a skin: :func:`portopt_core.sim.task_plan.port_geometry` itself. With one, the
    same rays (origin on the torso axis at z, direction n(α)) through the same caster
    (``scene.skin.surface().cast``), all in one batch: port_geometry casts one ray per
    call (~1.4 ms each, 2.7 s for a 1,891-port region), the batch takes milliseconds.
    A ray that misses gets port_geometry's own ``off_skin`` reason and display point.
    """
    keys = list(keys)
    if scene.skin is None or not keys:
        pts, nrm, off = [], [], []
        for z, a in keys:
            g = port_geometry(scene, z, a)
            pts.append(g.position_m)
            nrm.append(g.normal)
            off.append(g.off_skin)
        return BodyPoints(
            np.array(pts, dtype=float).reshape(-1, 3),
            np.array(nrm, dtype=float).reshape(-1, 3),
            tuple(off),
        )
    t = scene.torso
    origins = np.array([t.center_m + z * t.axis for z, _ in keys])
    dirs = np.array([t.normal(a) for _, a in keys])
    hits = scene.skin.surface().cast(origins, dirs)
    points = np.array(hits.points, dtype=float)
    normals = np.array(hits.normals, dtype=float)
    reasons = [""] * len(keys)
    for i in np.flatnonzero(~np.asarray(hits.hit)):
        g = port_geometry(scene, *keys[i])
        points[i], normals[i], reasons[i] = g.position_m, g.normal, g.off_skin
    return BodyPoints(points, normals, tuple(reasons))


def body_grid(
    scene: Scene, zs: np.ndarray, alphas_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points, normals and hit mask of the port rays on a (len(zs), len(alphas)) grid.

    On the skin (one batched ray cast) when the scene has one, else on the torso
    cylinder (every point a hit). Shapes: (nz, na, 3), (nz, na, 3), (nz, na).
    """
    t = scene.torso
    R = t.frame()
    al = np.radians(np.asarray(alphas_deg, dtype=float))
    zs = np.asarray(zs, dtype=float)
    dirs = np.cos(al)[:, None] * R[:, 0] + np.sin(al)[:, None] * R[:, 2]  # (na, 3)
    origins = t.center_m + zs[:, None] * t.axis  # (nz, 3)
    nz, na = len(zs), len(al)
    if scene.skin is None:
        pts = origins[:, None, :] + t.radius_m * dirs[None, :, :]
        nrm = np.broadcast_to(dirs, (nz, na, 3)).copy()
        return pts, nrm, np.ones((nz, na), dtype=bool)
    o = np.repeat(origins, na, axis=0)
    d = np.tile(dirs, (nz, 1))
    hits = scene.skin.surface().cast(o, d)
    return (
        np.asarray(hits.points).reshape(nz, na, 3),
        np.asarray(hits.normals).reshape(nz, na, 3),
        np.asarray(hits.hit).reshape(nz, na),
    )


def grid_mesh(
    points: np.ndarray, normals: np.ndarray, hit: np.ndarray, lift_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh over a (nz, na) grid of body points, lifted ``lift_m`` [m] along
    the normals; cells with a corner off the skin are left out (a hole, not a bridge)."""
    nz, na = hit.shape
    V = (np.nan_to_num(points) + lift_m * np.nan_to_num(normals)).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(nz - 1), np.arange(na - 1), indexing="ij")
    a = (i * na + j).ravel()
    b, c, d = a + 1, a + na, a + na + 1
    ok = (hit[:-1, :-1] & hit[:-1, 1:] & hit[1:, :-1] & hit[1:, 1:]).ravel()
    faces = np.concatenate([np.stack([a, c, b], 1)[ok], np.stack([b, c, d], 1)[ok]])
    return V.astype(np.float32), faces.astype(np.int32).reshape(-1, 3)


def body_point(scene: Scene, z_m: float, alpha_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(point [m], outward normal) of (z, α) on the body; the cylinder's when the skin
    is missed there (a handle still needs a place to stand)."""
    p, n, hit = body_grid(scene, np.array([z_m]), np.array([alpha_deg]))
    if hit[0, 0]:
        return p[0, 0], n[0, 0]
    t = scene.torso
    return t.port(z_m, alpha_deg), t.normal(alpha_deg)


class SkinPicker:
    """First hits of click rays on one skin mesh (built once: ~50 ms for 50k faces)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self._mesh = trimesh.Trimesh(
            np.asarray(vertices, dtype=float), np.asarray(faces), process=False
        )
        self._lock = threading.Lock()  # trimesh's intersector is built lazily: once
        with self._lock:
            self._mesh.ray.intersects_any(np.zeros((1, 3)), np.ones((1, 3)))

    def first_hit(self, origin: np.ndarray, direction: np.ndarray) -> np.ndarray | None:
        """Where the ray ``origin + t·direction`` (t > 0) first meets the skin [m], or None."""
        o = np.asarray(origin, dtype=float).reshape(1, 3)
        d = np.asarray(direction, dtype=float).reshape(1, 3)
        with self._lock:
            loc, _ray, _tri = self._mesh.ray.intersects_location(o, d, multiple_hits=False)
        if len(loc) == 0:
            return None
        return np.asarray(loc[0], dtype=float)


_PICKERS: dict[str, SkinPicker] = {}
_PICKERS_LOCK = threading.Lock()


def skin_picker(scene: Scene) -> SkinPicker | None:
    """The click picker of the scene's skin (cached by the skin's content), or None."""
    if scene.skin is None:
        return None
    data = scene.skin.data
    key = f"{data.sha256}:{hash(np.asarray(data.vertices[:1]).tobytes())}:{len(data.vertices)}"
    with _PICKERS_LOCK:
        got = _PICKERS.get(key)
        if got is None:
            if len(_PICKERS) >= 4:  # a session sees few skins; keep the memory bounded
                _PICKERS.clear()
            got = _PICKERS[key] = SkinPicker(data.vertices, data.faces)
    return got
