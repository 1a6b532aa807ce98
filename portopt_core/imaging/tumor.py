"""The scene's tumour from an imported structure, or from a centre and a radius.

From a structure (``--tumor LABEL``, :func:`tumor_from_surface`): centre its volume's
centroid; cutting plane perpendicular to its largest moment of inertia's axis (or, within
:data:`ROUND_TOL`, facing the region's middle port), its normal on that port's side;
contour its outline along :data:`CONTOUR_POINTS` rays pushed out by
:data:`RESECTION_MARGIN_M` (5 mm). From a centre and radius (RAS mm,
:func:`tumor_from_sphere`): a circle in the given normal's plane, else facing that port.
The host (:func:`host_organ`): the organ whose surface is nearest the centre, within
:data:`HOST_REACH_M` (3 cm). The rules and their accuracy: docs/method.md, ``imaging/tumor.py``.
"""

from __future__ import annotations

import numpy as np
import trimesh

from ..errors import InputError
from .surfaces import Surface

__all__ = [
    "CONTOUR_POINTS",
    "RESECTION_MARGIN_M",
    "ROUND_TOL",
    "host_organ",
    "tumor_from_sphere",
    "tumor_from_surface",
]

#: Resection margin [m] round a tumour structure's outline.
RESECTION_MARGIN_M = 0.005
#: Points of the contour polyline.
CONTOUR_POINTS = 64
#: Moments of inertia within this relative spread count as a round tumour.
ROUND_TOL = 0.10
#: Largest distance [m] from the tumour centre to its host organ's surface.
HOST_REACH_M = 0.03
#: Largest ``--tumor-radius`` [mm]: the resection contour of a keyhole partial resection;
#: a circle 10 cm across is not one (a radius over 5 cm is bad input).
MAX_RADIUS_MM = 50.0


def _approach(center_b: np.ndarray, port_b: np.ndarray) -> np.ndarray:
    """Unit direction [base] from the tumour centre to the region's middle port."""
    d = np.asarray(port_b, dtype=float) - center_b
    n = np.linalg.norm(d)
    if n < 1e-9:
        raise InputError("the tumour lies on the skin's middle port: give --tumor-normal")
    return d / n


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - (ref @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def tumor_from_surface(
    surface: Surface,
    to_base: np.ndarray,
    port_b: np.ndarray,
    margin_m: float = RESECTION_MARGIN_M,
) -> tuple[dict[str, object], str]:
    """The scene's ``tumor`` entry (base frame) from a structure, and the plane rule used.

    ``port_b`` [m, base] is the region's middle port (z = 0, the middle α) on the torso
    cylinder: the side the tool comes from.
    """
    R, t = to_base[:3, :3], to_base[:3, 3]
    mesh = trimesh.Trimesh(surface.vertices @ R.T + t, surface.faces, process=False)
    c = np.asarray(mesh.center_mass, dtype=float)
    towards = _approach(c, port_b)
    moments, vectors = np.linalg.eigh(np.asarray(mesh.moment_inertia, dtype=float))
    if moments[-1] <= (1.0 + ROUND_TOL) * moments[0]:
        n, rule = towards, "nearly round: the plane faces the region's middle port"
    else:
        n, rule = vectors[:, -1], "the plane of its largest cross-section"
    if n @ towards < 0.0:
        n = -n
    u, v = _basis(n)
    segments = trimesh.intersections.mesh_plane(mesh, n, c)
    if len(segments) == 0:
        raise InputError(f"{surface.source}: the tumour {surface.name!r} has no cross-section")
    p0 = np.column_stack([(segments[:, 0] - c) @ u, (segments[:, 0] - c) @ v])
    p1 = np.column_stack([(segments[:, 1] - c) @ u, (segments[:, 1] - c) @ v])
    theta = np.linspace(0.0, 2.0 * np.pi, CONTOUR_POINTS, endpoint=False)
    d = np.column_stack([np.cos(theta), np.sin(theta)])
    r = _outer_radius(d, p0, p1)
    if np.any(~np.isfinite(r)):  # the centre is outside the section: use its support
        pts = np.vstack([p0, p1])
        r = (d @ pts.T).max(axis=1)
        rule += "; outline taken as its support function (the centre lies outside it)"
    ring = c + (r + margin_m)[:, None] * (d[:, :1] * u + d[:, 1:] * v)
    entry = {
        "center_m": [round(float(x), 9) for x in c],
        "contour_m": [[round(float(x), 9) for x in p] for p in ring],
        "plane_normal": [round(float(x), 12) for x in n],
    }
    return entry, rule


def _outer_radius(d: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(n,) farthest hit of each unit ray ``d`` from 0 with 2-D segments p0→p1 (inf: none)."""
    e = p1 - p0  # (k, 2)
    # Solve t·d = p0 + s·e for t, s (2×2 per ray and segment, by Cramer's rule).
    den = d[:, None, 0] * (-e[None, :, 1]) - d[:, None, 1] * (-e[None, :, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (p0[None, :, 0] * (-e[None, :, 1]) - p0[None, :, 1] * (-e[None, :, 0])) / den
        ss = (d[:, None, 0] * p0[None, :, 1] - d[:, None, 1] * p0[None, :, 0]) / den
    hit = (np.abs(den) > 1e-15) & (tt >= 0.0) & (ss >= -1e-9) & (ss <= 1.0 + 1e-9)
    out = np.where(hit, tt, -np.inf).max(axis=1)
    return np.where(np.isfinite(out), out, np.inf)


def check_radius_mm(radius_mm: float) -> None:
    """Refuse a ``--tumor-radius`` outside 0 < R ≤ MAX_RADIUS_MM (one line)."""
    if not (np.isfinite(radius_mm) and 0.0 < radius_mm <= MAX_RADIUS_MM):
        raise InputError(
            f"--tumor-radius must be > 0 and <= {MAX_RADIUS_MM:g} mm, got {radius_mm:g}"
        )


def tumor_from_sphere(
    center_ras_mm: np.ndarray,
    radius_mm: float,
    normal_ras: np.ndarray | None,
    to_base: np.ndarray,
    port_b: np.ndarray,
) -> dict[str, object]:
    """The scene's ``tumor`` entry (base frame) from a centre and radius in RAS mm
    (``port_b``: the region's middle port, see :func:`tumor_from_surface`)."""
    check_radius_mm(radius_mm)
    R, t = to_base[:3, :3], to_base[:3, 3]
    c = R @ (np.asarray(center_ras_mm, dtype=float) / 1000.0) + t  # RAS mm → m → base
    if normal_ras is None:
        n = _approach(c, port_b)
    else:
        n = np.asarray(normal_ras, dtype=float)
        if not np.linalg.norm(n) > 0.0:
            raise InputError("--tumor-normal must not be zero")
        n = R @ (n / np.linalg.norm(n))  # a direction: rotated only
    return {
        "center_m": [round(float(x), 9) for x in c],
        "contour_radius_m": radius_mm / 1000.0,
        "plane_normal": [round(float(x), 12) for x in n],
    }


def host_organ(center_ras_m: np.ndarray, organs: dict[str, Surface]) -> tuple[str | None, float]:
    """(name, signed distance [m]) of the organ whose surface is nearest the tumour
    centre (negative: inside it), or (None, inf) if none is within HOST_REACH_M."""
    best, best_d = None, np.inf
    p = np.asarray(center_ras_m, dtype=float).reshape(1, 3)
    for name, s in organs.items():
        lo, hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
        if np.any(p[0] < lo - HOST_REACH_M) or np.any(p[0] > hi + HOST_REACH_M):
            continue
        mesh = s.mesh()
        _, dist, _ = trimesh.proximity.closest_point(mesh, p)
        inside = bool(_winding_inside(mesh, p[0]))
        d = -float(dist[0]) if inside else float(dist[0])
        if d < best_d:
            best, best_d = name, d
    if best is None or best_d > HOST_REACH_M:
        return None, float("inf")
    return best, best_d


def _winding_inside(mesh: trimesh.Trimesh, p: np.ndarray) -> bool:
    from ..case.skin import inside_triangles

    return bool(inside_triangles(np.asarray(mesh.triangles), p.reshape(1, 3))[0])
