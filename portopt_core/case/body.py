"""The patient's body for display, and the cylinder fitted to its torso.

example-robot-data's human model (``robots/human_description``, BSD-2-Clause, Gepetto) at
its neutral configuration, posed supine on the table so that its torso and abdomen fit
the scene's torso cylinder: what a surgeon recognises (the search uses the cylinder).
Model frame (ISB): x anterior, y superior, z the subject's right, origin the pelvis joint
(L5/S1). Posed head towards +axis, back on the table, scaled uniformly to the torso
radius, its renal level (:data:`RENAL_LEVEL_M`) at the torso centre. Lengths in metres;
meshes in the world (KUKA base) frame. The posing: docs/method.md, ``case/body.py``.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import trimesh

from ..errors import PortOptError
from .scene import Scene
from .skin import inside_triangles

__all__ = [
    "BODY_COLOR",
    "MAX_FACES",
    "RENAL_LEVEL_M",
    "TABLE_COLOR",
    "TORSO_PARTS",
    "BodyPart",
    "BodyPose",
    "CylinderFit",
    "anterior_direction",
    "body_pose",
    "fit_torso_cylinder",
    "human_urdf_path",
    "patient_body",
    "points_inside",
    "posed_torso_mesh",
    "table_mesh",
    "table_top_m",
]

#: Geometry objects of the human URDF that make up the torso and abdomen.
TORSO_PARTS: tuple[str, ...] = ("middle_thorax_0", "middle_abdomen_0")
#: Height [m] of the kidneys' centres above the model's pelvis origin (L5/S1), model
#: frame, before scaling. Kidney centres sit at L1/L2: the model's lumbar joints put
#: L5/S1 at 0 and T12/L1 at 0.223 m (L1/L2 ≈ 0.18), and real kidney centres lie about
#: 10 cm above the iliac crest (the model's pelvis top, 0.048 m → 0.15); we take 0.165.
RENAL_LEVEL_M = 0.165
#: Skin tone of the body parts (RGB 0–255).
BODY_COLOR: tuple[int, int, int] = (226, 186, 156)
#: Colour of the operating table (RGB 0–255).
TABLE_COLOR: tuple[int, int, int] = (120, 128, 140)
#: Decimate the body when it has more faces than this (and trimesh can).
MAX_FACES = 200_000
#: Thickness [m] of the table's top and the margin [m] it extends beyond the body.
TABLE_THICKNESS_M = 0.06
TABLE_MARGIN_M = 0.05
#: Narrowest table [m] (operating tables are about 0.5 m wide).
TABLE_MIN_WIDTH_M = 0.52
#: Faces whose normal is within 60° of the axis are end caps: left out of the radius fit.
_CAP_COS = 0.5


@dataclass(frozen=True, eq=False)
class BodyPart:
    """One mesh of the posed body.

    Attributes:
        name: the URDF geometry object's name (e.g. ``middle_thorax_0``).
        mesh: triangle mesh, vertices in the world frame [m].
        color: RGB 0–255.
    """

    name: str
    mesh: trimesh.Trimesh
    color: tuple[int, int, int]


class CylinderFit(NamedTuple):
    """A cylinder fitted to meshes; unpacks as ``(center, axis, radius, length)``.

    Attributes:
        center_m: point of the axis at the middle of the meshes' extent along it [m].
        axis: unit direction of the axis.
        radius_m: least-squares radius of the lateral skin [m].
        length_m: extent of the meshes along the axis [m].
        rms_m: area-weighted RMS of (distance to axis − radius) over the fitted skin [m].
    """

    center_m: np.ndarray
    axis: np.ndarray
    radius_m: float
    length_m: float
    rms_m: float = 0.0


class BodyPose(NamedTuple):
    """World ← model map of the body: p_world = translation + scale · rotation @ p_model."""

    rotation: np.ndarray
    translation_m: np.ndarray
    scale: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map model-frame points (n, 3) [m] to the world frame [m]."""
        return self.translation_m + self.scale * (np.asarray(points) @ self.rotation.T)

    def matrix(self) -> np.ndarray:
        """4×4 homogeneous matrix of the map (scale included in the 3×3 block)."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.rotation
        T[:3, 3] = self.translation_m
        return T


# --------------------------------------------------------------------------------------
# Loading the model (cached).


def human_urdf_path() -> tuple[Path, Path]:
    """(URDF path, package directory) of example-robot-data's human model.

    The URDF names its meshes ``package://example-robot-data/robots/...``; the package
    directory is the ``share`` folder that holds ``example-robot-data``.
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as err:
        raise PortOptError(
            "example-robot-data is not installed (pip install example-robot-data)"
        ) from err
    share = Path(str(dist.locate_file("cmeel.prefix/share")))
    urdf = share / "example-robot-data" / "robots" / "human_description" / "robots" / "human.urdf"
    if not urdf.is_file():
        raise PortOptError(f"example-robot-data's human model not found at {urdf}")
    return urdf, share


@lru_cache(maxsize=1)
def _model_parts() -> tuple[tuple[str, np.ndarray, np.ndarray], ...]:
    """(name, vertices [m] in the model frame at q = neutral, faces) of every visual mesh."""
    import pinocchio as pin  # imported here: only the display needs it

    urdf, share = human_urdf_path()
    model = pin.buildModelFromUrdf(str(urdf))
    geom = pin.buildGeomFromUrdf(
        model, str(urdf), pin.GeometryType.VISUAL, package_dirs=[str(share)]
    )
    data = model.createData()
    gdata = pin.GeometryData(geom)
    pin.forwardKinematics(model, data, pin.neutral(model))
    pin.updateGeometryPlacements(model, data, geom, gdata)
    parts = []
    for i, g in enumerate(geom.geometryObjects):
        mesh = trimesh.load(g.meshPath, force="mesh")
        placement = gdata.oMg[i]
        vertices = (np.asarray(mesh.vertices) * np.asarray(g.meshScale)) @ placement.rotation.T
        vertices = vertices + placement.translation
        faces = np.asarray(mesh.faces, dtype=np.int64)
        vertices.setflags(write=False)
        faces.setflags(write=False)
        parts.append((g.name, vertices, faces))
    n_faces = sum(len(f) for _, _, f in parts)
    if n_faces > MAX_FACES:
        parts = [_decimate(p, MAX_FACES / n_faces) for p in parts]
    return tuple(parts)


def _decimate(
    part: tuple[str, np.ndarray, np.ndarray], ratio: float
) -> tuple[str, np.ndarray, np.ndarray]:
    """Fewer faces for the browser, if trimesh's decimation (fast_simplification) is there."""
    name, vertices, faces = part
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    try:
        small = mesh.simplify_quadric_decimation(face_count=max(100, int(len(faces) * ratio)))
    except Exception:  # optional backend missing: keep the full mesh
        return part
    v, f = np.asarray(small.vertices), np.asarray(small.faces, dtype=np.int64)
    v.setflags(write=False)
    f.setflags(write=False)
    return name, v, f


def _model_meshes(names: Sequence[str] | None = None) -> list[tuple[str, trimesh.Trimesh]]:
    parts = _model_parts()
    known = [n for n, _, _ in parts]
    for n in names or ():
        if n not in known:
            raise KeyError(f"no body part {n!r}; parts: {', '.join(known)}")
    return [
        (n, trimesh.Trimesh(np.array(v), np.array(f), process=False))
        for n, v, f in parts
        if names is None or n in names
    ]


# --------------------------------------------------------------------------------------
# Geometry helpers.


def points_inside(
    meshes: trimesh.Trimesh | Sequence[trimesh.Trimesh], points: np.ndarray
) -> np.ndarray:
    """Boolean mask of points (n, 3) inside a closed mesh or a union of closed meshes.

    Uses the generalised winding number (sum of signed solid angles / 4π), exact for
    watertight meshes and needing no spatial index (trimesh's ``contains`` wants rtree).
    """
    meshes = [meshes] if isinstance(meshes, trimesh.Trimesh) else list(meshes)
    pts = np.atleast_2d(np.asarray(points, dtype=float))
    inside = np.zeros(len(pts), dtype=bool)
    for mesh in meshes:
        inside |= inside_triangles(np.asarray(mesh.triangles), pts)
    return inside


def _perpendicular_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    u = ref - (ref @ axis) * axis
    u /= np.linalg.norm(u)
    return u, np.cross(axis, u)


def _fit_circle(xy: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, float]:
    """Weighted geometric least-squares circle: min Σ w (‖p − c‖ − r)². Kåsa start, Gauss–Newton."""
    sw = np.sqrt(w / w.sum())
    A = np.column_stack([2 * xy, np.ones(len(xy))]) * sw[:, None]
    b = (xy**2).sum(axis=1) * sw
    cx, cy, k = np.linalg.lstsq(A, b, rcond=None)[0]
    c = np.array([cx, cy])
    r = float(np.sqrt(k + c @ c))
    for _ in range(50):
        diff = xy - c
        dist = np.linalg.norm(diff, axis=1)
        J = np.column_stack([-diff / dist[:, None], -np.ones(len(xy))]) * sw[:, None]
        step = np.linalg.lstsq(J, -(dist - r) * sw, rcond=None)[0]
        c, r = c + step[:2], r + float(step[2])
        if np.linalg.norm(step) < 1e-12:
            break
    return c, r


def fit_torso_cylinder(
    meshes: Sequence[trimesh.Trimesh] | None = None, axis: np.ndarray | None = None
) -> CylinderFit:
    """Fit a cylinder to the torso and abdomen (or to any closed meshes) [m].

    Area-weighted least squares of (distance to axis − radius) over the centroids of the
    union's outer faces, end caps (normal within 60° of the axis) left out; length and centre
    from the extent along the axis (docs/method.md, ``case/body.py``).

    Args:
        meshes: closed meshes [m]; default the model's torso and abdomen at neutral, in
            the model frame, with ``axis`` = +y (the long axis, towards the head).
        axis: direction of the axis; default as above (None otherwise: the principal axis).
    """
    if meshes is None:
        meshes = [m for _, m in _model_meshes(TORSO_PARTS)]
        if axis is None:
            axis = np.array([0.0, 1.0, 0.0])
    meshes = list(meshes)
    if not meshes:
        raise ValueError("fit_torso_cylinder needs at least one mesh")
    if axis is None:
        pts = np.vstack([m.triangles_center for m in meshes])
        wts = np.concatenate([m.area_faces for m in meshes])
        mean = np.average(pts, axis=0, weights=wts)
        cov = ((pts - mean) * wts[:, None]).T @ (pts - mean)
        axis = np.linalg.eigh(cov)[1][:, -1]
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    centroids, weights = [], []
    for i, mesh in enumerate(meshes):
        keep = np.abs(mesh.face_normals @ a) < _CAP_COS
        for other in meshes[:i] + meshes[i + 1 :]:
            lo, hi = other.bounds
            near = keep & np.all((mesh.triangles_center >= lo) & (mesh.triangles_center <= hi), 1)
            keep[near] = ~points_inside(other, mesh.triangles_center[near])
        centroids.append(mesh.triangles_center[keep])
        weights.append(mesh.area_faces[keep])
    P, W = np.vstack(centroids), np.concatenate(weights)
    u, v = _perpendicular_basis(a)
    c2, r = _fit_circle(np.column_stack([P @ u, P @ v]), W)
    dist = np.linalg.norm(np.column_stack([P @ u, P @ v]) - c2, axis=1)
    rms = float(np.sqrt(np.average((dist - r) ** 2, weights=W)))
    s = np.concatenate([np.asarray(m.vertices) @ a for m in meshes])
    lo, hi = float(s.min()), float(s.max())
    center = c2[0] * u + c2[1] * v + 0.5 * (lo + hi) * a
    return CylinderFit(center, a, float(r), hi - lo, rms)


#: Version of the cached torso fit (bump when fit_torso_cylinder changes).
_FIT_CACHE_VERSION = 1


@lru_cache(maxsize=1)
def _model_fit() -> CylinderFit:
    """The model's torso fit, from the disk cache when another process made it already
    (the fit's winding numbers cost ~2 s in every worker; the result is a pure function
    of the model's torso and abdomen meshes, which key the cache; JSON floats round-trip
    exactly, so a cached fit is bit-identical)."""
    import hashlib
    import json
    import os
    import tempfile

    from .sdf import cache_dir

    h = hashlib.sha256(f"portopt-torso-fit/{_FIT_CACHE_VERSION};".encode())
    for name, mesh in _model_meshes(TORSO_PARTS):
        h.update(name.encode())
        h.update(np.ascontiguousarray(mesh.vertices, dtype=float).tobytes())
        h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    path = cache_dir().parent / "human" / f"torso-fit-{h.hexdigest()[:32]}.json"
    try:
        d = json.loads(path.read_text())
        return CylinderFit(
            np.array(d["center_m"], dtype=float), np.array(d["axis"], dtype=float),
            float(d["radius_m"]), float(d["length_m"]), float(d["rms_m"]),
        )  # fmt: skip
    except (OSError, ValueError, KeyError, TypeError):
        pass
    fit = fit_torso_cylinder()
    doc = {
        "center_m": [float(v) for v in fit.center_m],
        "axis": [float(v) for v in fit.axis],
        "radius_m": float(fit.radius_m),
        "length_m": float(fit.length_m),
        "rms_m": float(fit.rms_m),
    }
    try:  # atomic; a cache that cannot be written is skipped
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(doc))
        os.replace(tmp, path)
    except OSError:
        pass
    return fit


# --------------------------------------------------------------------------------------
# Posing.


def body_pose(scene: Scene, align: Literal["kidneys", "torso"] = "kidneys") -> BodyPose:
    """The world ← model map that lays the body supine in the scene's torso cylinder.

    Args:
        scene: the scene; only its torso is used.
        align: which body point goes onto the torso centre along the axis: the renal
            level (:data:`RENAL_LEVEL_M`, default) or the middle of the fitted
            torso+abdomen (``"torso"``).
    """
    torso = scene.torso
    fit = _model_fit()
    axis = torso.axis
    anterior = anterior_direction(torso)
    right = np.cross(anterior, axis)  # ISB: z = x × y
    rotation = np.column_stack([anterior, axis, right])  # model x, y, z → world
    scale = torso.radius_m / fit.radius_m
    if align == "kidneys":
        anchor = fit.center_m + (RENAL_LEVEL_M - fit.center_m @ fit.axis) * fit.axis
    elif align == "torso":
        anchor = fit.center_m
    else:
        raise ValueError(f"align must be 'kidneys' or 'torso', got {align!r}")
    translation = torso.center_m - scale * (rotation @ anchor)
    return BodyPose(rotation, translation, float(scale))


def anterior_direction(torso) -> np.ndarray:
    """(3,) unit: the body's anterior direction of a supine pose on the torso (world up
    made perpendicular to the axis; the torso's α = 90° when the axis is nearly vertical).
    Heights along it are what :func:`table_top_m` and the scene's ``table.top_m`` give."""
    axis = torso.axis
    up = np.array([0.0, 0.0, 1.0])
    anterior = up - (up @ axis) * axis
    if np.linalg.norm(anterior) < 0.1:  # axis (nearly) vertical: no "up" to lie towards
        anterior = torso.normal(90.0)
    return anterior / np.linalg.norm(anterior)


def patient_body(scene: Scene, align: Literal["kidneys", "torso"] = "kidneys") -> list[BodyPart]:
    """The human lying supine on the table, fitted to the scene's torso (world frame, m)."""
    pose = body_pose(scene, align)
    parts = []
    for name, mesh in _model_meshes():
        posed = trimesh.Trimesh(pose.apply(mesh.vertices), mesh.faces, process=False)
        posed.visual.face_colors = [*BODY_COLOR, 255]
        parts.append(BodyPart(name, posed, BODY_COLOR))
    return parts


def posed_torso_mesh(
    scene: Scene, align: Literal["kidneys", "torso"] = "kidneys"
) -> trimesh.Trimesh:
    """The posed torso and abdomen meshes, concatenated (world frame, m)."""
    pose = body_pose(scene, align)
    meshes = [
        trimesh.Trimesh(pose.apply(m.vertices), m.faces, process=False)
        for _, m in _model_meshes(TORSO_PARTS)
    ]
    return trimesh.util.concatenate(meshes)


def table_top_m(scene: Scene, align: Literal["kidneys", "torso"] = "kidneys") -> float:
    """Height [m] of the table top along the body's anterior direction from the world
    origin: the scene's ``table.top_m`` when it has one (an import with ``--ct``: the
    imported body's back), else the lowest point of the posed torso+abdomen (the back
    rests on the table)."""
    table = getattr(scene, "table", None)
    if table is not None:
        return float(table.top_m)
    pose = body_pose(scene, align)
    anterior = pose.rotation[:, 0]
    return float((posed_torso_mesh(scene, align).vertices @ anterior).min())


def table_mesh(scene: Scene, align: Literal["kidneys", "torso"] = "kidneys") -> trimesh.Trimesh:
    """A box-shaped operating table under the patient (world frame, m).

    Its top touches the patient's back; it runs the body's length plus a margin each
    end and is at least :data:`TABLE_MIN_WIDTH_M` wide (wider if the arms need it).
    """
    pose = body_pose(scene, align)
    R = pose.rotation  # columns: anterior, superior, right
    verts = np.vstack([p.mesh.vertices for p in patient_body(scene, align)])
    local = verts @ R  # coordinates along anterior, superior, right
    top = table_top_m(scene, align)
    lo, hi = local.min(axis=0), local.max(axis=0)
    c_axis = 0.5 * (lo[1] + hi[1])
    length = hi[1] - lo[1] + 2 * TABLE_MARGIN_M
    c_lat = float(scene.torso.center_m @ R[:, 2])
    half_width = max(TABLE_MIN_WIDTH_M / 2, float(np.max(np.abs(local[:, 2] - c_lat))) + 0.02)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = R @ np.array([top - TABLE_THICKNESS_M / 2, c_axis, c_lat])
    box = trimesh.creation.box(extents=[TABLE_THICKNESS_M, length, 2 * half_width], transform=T)
    box.visual.face_colors = [*TABLE_COLOR, 255]
    return box
