"""Build the shipped example case ``assets/scenes/mesh-phantom/`` (``portopt.scene/2``).

    python scripts/build_phantom.py            # rewrites assets/scenes/mesh-phantom/
    python scripts/build_phantom.py --out DIR  # writes the case elsewhere (same bytes)

A realistic stand-in for a patient's segmented CT: the skin and seven organs as closed
triangle meshes (binary STL, metres), placed in the body the app draws for the default
scene, with a renal tumour on the right kidney's upper pole. Every coordinate is in the
robot base frame (the world frame of the default scene); no ``frame`` is needed.

Body frame. The patient lies supine on the table (back at z ≈ −0.01 m), head towards +y;
anterior is +z and the patient's right is −x, the side facing the robot (docs/scene.md,
"Which kidney is which"). The skin is example-robot-data's human torso and abdomen
posed exactly as :func:`portopt_core.case.body.body_pose` poses them for the default scene;
the vertebral levels come from the same model: its lumbar joint (L5/S1) and thoracic
joint (T12/L1) mapped through that pose. The organs are analytic shapes sized for this
body (its trunk is round, 19–21 cm wide and 21–23 cm deep, narrower than an adult's
~32 cm, so the liver, spleen and vertebrae are scaled down; the kidneys keep an
adult's 11 × 6 × 4 cm, which leaves 7–8 mm between them and the spine or the skin):

* ``kidney_right``, ``kidney_left`` — bean shapes (three blended ellipsoids with a
  hilum notch), long axis tilted 9° medially and 15° posteriorly at the upper pole,
  the hilum turned 40° anteriorly from medial; beside the spine at T12–L3, the right one
  2 cm lower, centres near the default scene's kidney spheres;
* ``liver`` — a thick right lobe and a thin left lobe across the midline, right upper
  abdomen under the diaphragm, above and anterior to the right kidney, the kidney's
  impression cut out of it;
* ``spleen`` — a curved slab against the left posterolateral wall, above the left
  kidney, its concave visceral side facing anteromedially;
* ``aorta`` — a tube left-anterior of the vertebral bodies from the diaphragm (T12) to
  its bifurcation (L4); the iliac arteries are left out;
* ``inferior_vena_cava`` — a flattened tube right-anterior of the spine from L5 up to
  the liver (its retrohepatic part, behind the liver, is left out);
* ``lumbar_spine`` — the L1–L5 vertebral bodies and their discs as one column (body
  outline concave behind, waisted bodies, a narrower groove at each disc, lumbar
  lordosis); the posterior arches are left out (the tool never comes from behind).

Each organ is a radial graph over an icosphere (kidneys, liver, spleen: the surface
point along each direction from a centre, found by bisection on a signed distance
function, so the mesh is closed and never self-intersecting; the build checks each
direction crosses the surface once) or a swept tube with rounded ends (vessels,
spine). The tumour is a closed contour on the kidney's surface; its plane is fitted to
the contour and oriented out of the kidney.

Deterministic: no randomness but one seeded generator (the irregular resection
margin), no time, fixed float formatting; two runs give byte-identical files.

Needs ``manifold3d`` at build time only (``pip install manifold3d``), for the boolean
union of the torso and abdomen meshes into one closed skin; portopt itself never
imports it (the built meshes are committed). The organs need only numpy and trimesh.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
OUT_DIR = REPO / "assets" / "scenes" / "mesh-phantom"
DEFAULT_SCENE = REPO / "assets" / "scenes" / "default.json"

#: Seed of the one random generator (the irregular tumour margin).
SEED = 20240610
#: Most faces the skin may have (the port rays are cast against it for every port).
MAX_SKIN_FACES = 50_000
#: Icosphere subdivisions of the radial organs (4: 5120 faces).
ORGAN_SUBDIVISIONS = 4
#: Organ order in the scene file (the tumour's host first).
ORGAN_NAMES: tuple[str, ...] = (
    "kidney_right",
    "kidney_left",
    "liver",
    "spleen",
    "aorta",
    "inferior_vena_cava",
    "lumbar_spine",
)
#: Range [m] of each organ's repulsive field (δ of the mesh field ρ = sdf + δ). 5 cm for
#: every organ, as the default scene's kidney spheres: the field at the surface is then
#: the paper's k1·e^-k2 whatever δ, and δ only sets how far out it reaches.
FIELD_EXTENT_M = 0.05

# Vertebral levels in the model frame [m] (example-robot-data human URDF): the joints
# middle_lumbar (L5/S1, the model origin) and middle_thoracic (T12/L1) at q = neutral.
_L5S1_MODEL_Y = 0.0
_T12L1_MODEL_Y = 0.223


# --------------------------------------------------------------------------------------
# Body frame.


def _pose():
    """The default scene's world ← model pose of the human (portopt_core.case.body)."""
    from portopt_core.case.body import body_pose
    from portopt_core.case.io import default_scene

    return body_pose(default_scene())


def _landmarks() -> dict[str, float]:
    """Midline x [m] and the T12/L1 and L5/S1 heights y [m] in the world frame."""
    pose = _pose()
    top = pose.apply(np.array([[0.0, _T12L1_MODEL_Y, 0.0]]))[0]
    bottom = pose.apply(np.array([[0.0, _L5S1_MODEL_Y, 0.0]]))[0]
    return {"midline_x": float(bottom[0]), "t12l1_y": float(top[1]), "l5s1_y": float(bottom[1])}


# --------------------------------------------------------------------------------------
# Signed distance functions (negative inside) [m].

Sdf = Callable[[np.ndarray], np.ndarray]


def _ellipsoid(center, semi, rotation=None) -> Sdf:
    """Approximate signed distance to an ellipsoid (Quilez's k0(k0 − 1)/k1 bound).

    ``rotation`` has the ellipsoid's axes as columns (world ← local); ``semi`` [m].
    Exact on the surface (zero there) and close to the distance near it; only its zero
    set and sign are used here, the distance only steers the smooth blends.
    """
    c = np.asarray(center, dtype=float)
    s = np.asarray(semi, dtype=float)
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)

    def f(p: np.ndarray) -> np.ndarray:
        q = (p - c) @ R
        k0 = np.linalg.norm(q / s, axis=-1)
        k1 = np.linalg.norm(q / (s * s), axis=-1)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)

    return f


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth union (polynomial smooth minimum, blend width ``k`` [m])."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k / 4.0


def _union(sdfs: list[Sdf], k: float) -> Sdf:
    def f(p: np.ndarray) -> np.ndarray:
        d = sdfs[0](p)
        for g in sdfs[1:]:
            d = _smin(d, g(p), k)
        return d

    return f


def _subtract(base: Sdf, cutters: list[Sdf], k: float) -> Sdf:
    """``base`` minus each cutter, with a smooth edge (smooth maximum with −cutter)."""

    def f(p: np.ndarray) -> np.ndarray:
        d = base(p)
        for g in cutters:
            d = -_smin(-d, g(p), k)
        return d

    return f


# --------------------------------------------------------------------------------------
# Meshes from shapes.


def _radial_mesh(
    sdf: Sdf,
    center,
    rotation,
    semi,
    subdivisions: int = ORGAN_SUBDIVISIONS,
) -> trimesh.Trimesh:
    """The closed surface sdf = 0 as a radial graph over an icosphere.

    Each icosphere vertex gives a direction from ``center`` (pre-stretched by ``semi``
    along ``rotation``'s columns, so vertices spread evenly over an elongated organ);
    the surface point on that ray is found by bisection. A radial graph of positive
    radii is a closed surface that never crosses itself, whatever the shape; the shape
    must be star-shaped from ``center``, which is checked: every ray must cross the
    surface exactly once within twice the largest of ``semi`` (sampled every 1 mm),
    else ValueError.
    """
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    R = np.asarray(rotation, dtype=float)
    c = np.asarray(center, dtype=float)
    d = (np.asarray(sphere.vertices) * np.asarray(semi, dtype=float)) @ R.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(sdf(c[None]) >= 0):
        raise ValueError("the centre of a radial organ must lie inside it")
    ts = np.arange(0.0, 2.0 * max(semi), 1e-3)
    signs = np.stack([np.sign(sdf(c + t * d)) for t in ts], axis=1)
    crossings = np.count_nonzero(np.diff(signs, axis=1), axis=1)
    if np.any(crossings != 1):
        raise ValueError(
            f"shape not star-shaped from {np.round(c, 4).tolist()}: "
            f"{int(np.count_nonzero(crossings != 1))} of {len(d)} rays cross it "
            f"{sorted(set(crossings.tolist()) - {1})} times"
        )
    lo = np.zeros(len(d))
    hi = ts[np.argmax(signs > 0, axis=1)]
    for _ in range(40):  # a few cm / 2^40: far below float32 STL precision
        mid = 0.5 * (lo + hi)
        inside = sdf(c + mid[:, None] * d) < 0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    vertices = c + (0.5 * (lo + hi))[:, None] * d
    return trimesh.Trimesh(vertices, np.asarray(sphere.faces), process=False)


def _sweep_mesh(centers: np.ndarray, outlines: np.ndarray) -> trimesh.Trimesh:
    """A closed tube through rings of points, capped by a fan at each end.

    Args:
        centers: (n, 3) ring centres [m] along the tube, first and last the cap tips.
        outlines: (n, m, 2) ring points [m] in each ring's (lateral, anterior) frame:
            lateral = world x made perpendicular to the tube, anterior = lateral × tangent
            (world +z for a tube along +y). The first and last outlines are ignored
            (the tips are single points).
    """
    n, m = outlines.shape[:2]
    tangent = np.gradient(centers, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    ref = np.array([1.0, 0.0, 0.0])
    e1 = ref - (tangent @ ref)[:, None] * tangent
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(e1, tangent)
    rings = (
        centers[1:-1, None, :]
        + outlines[1:-1, :, 0:1] * e1[1:-1, None, :]
        + outlines[1:-1, :, 1:2] * e2[1:-1, None, :]
    )
    vertices = np.vstack([centers[:1], rings.reshape(-1, 3), centers[-1:]])
    k = n - 2  # rings
    idx = 1 + np.arange(k * m).reshape(k, m)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.column_stack([np.zeros(m, int), nxt[0], idx[0]])]
    for i in range(k - 1):
        faces.append(np.column_stack([idx[i], nxt[i], nxt[i + 1]]))
        faces.append(np.column_stack([idx[i], nxt[i + 1], idx[i + 1]]))
    faces.append(np.column_stack([np.full(m, len(vertices) - 1), idx[-1], nxt[-1]]))
    mesh = trimesh.Trimesh(vertices, np.vstack(faces), process=False)
    if mesh.volume < 0:  # the winding follows the outline's turn: make it outward
        mesh = trimesh.Trimesh(vertices, np.vstack(faces)[:, ::-1], process=False)
    return mesh


def _tube_mesh(
    ys: np.ndarray,
    sizes: np.ndarray,
    center: Callable[[np.ndarray, np.ndarray], np.ndarray],
    outline: Callable[[float, float], np.ndarray],
    dome_rings: int = 4,
) -> trimesh.Trimesh:
    """A closed tube along y with a dome at each end [m, world frame].

    Args:
        ys: increasing stations y [m] of the tube's straight part.
        sizes: (n, 2) half width and half depth [m] of the cross-section at each station.
        center: (y, sizes) → (n, 3) ring centres [m].
        outline: (half width, half depth) → (m, 2) ring points [m] (lateral, anterior).
        dome_rings: rings of each end's dome, a quarter ellipse 0.6 × the end's half
            depth high, ending in a tip.
    """
    phi = np.linspace(0.0, np.pi / 2, dome_rings + 1)[1:]  # the last one is the tip
    h_lo, h_hi = 0.6 * sizes[0, 1], 0.6 * sizes[-1, 1]
    y = np.concatenate([ys[0] - h_lo * np.sin(phi)[::-1], ys, ys[-1] + h_hi * np.sin(phi)])
    scale = np.concatenate([np.cos(phi)[::-1], np.ones(len(ys)), np.cos(phi)])
    size = np.vstack(
        [np.repeat(sizes[:1], dome_rings, 0), sizes, np.repeat(sizes[-1:], dome_rings, 0)]
    )
    centers = center(y, size)
    outlines = np.stack([outline(*(sz * f)) for sz, f in zip(size, scale, strict=True)])
    return _sweep_mesh(centers, outlines)


# --------------------------------------------------------------------------------------
# The organs.


def _frame(long_axis, toward) -> np.ndarray:
    """Rotation (columns u, v, w = u × v): u along ``long_axis``, v ``toward`` made ⟂ u."""
    u = np.asarray(long_axis, dtype=float)
    u = u / np.linalg.norm(u)
    v = np.asarray(toward, dtype=float)
    v = v - (v @ u) * u
    v /= np.linalg.norm(v)
    return np.column_stack([u, v, np.cross(u, v)])


#: Kidney centres [m]: the default scene's kidney spheres, (0.50, −0.005, 0.06) and
#: (0.60, 0.015, 0.06), moved 8 mm anterior, where this round trunk is wider (at
#: z = 0.06 its waist is 19 cm across for two kidneys, the spine and the psoas), and
#: 4 / 2 mm laterally, to clear the vertebral bodies.
KIDNEY_CENTER_M = {"right": (0.496, -0.005, 0.068), "left": (0.602, 0.015, 0.068)}
#: Length scale of each kidney (the left one is often a little longer).
KIDNEY_LENGTH_SCALE = {"right": 1.0, "left": 1.02}
#: Tilts [deg]: upper pole medial (coronal), upper pole posterior (sagittal), hilum
#: turned from medial towards anterior (about the long axis).
KIDNEY_TILT_DEG = {"coronal": 9.0, "sagittal": 15.0, "hilum": 40.0}


def kidney_frame(side: str) -> np.ndarray:
    """World ← local rotation of a kidney: columns u (to the upper pole), v (hilum), w."""
    medial = np.array([1.0 if side == "right" else -1.0, 0.0, 0.0])
    t = {k: np.deg2rad(v) for k, v in KIDNEY_TILT_DEG.items()}
    up = np.array([0.0, 1.0, 0.0]) + np.tan(t["coronal"]) * medial
    up += np.tan(t["sagittal"]) * np.array([0.0, 0.0, -1.0])
    hilum = np.cos(t["hilum"]) * medial + np.sin(t["hilum"]) * np.array([0.0, 0.0, 1.0])
    return _frame(up, hilum)


def kidney_sdf(side: str) -> Sdf:
    """Signed distance [m] of a kidney: two poles and a middle blended, minus the hilum.

    Local axes (:func:`kidney_frame`): u long, v towards the hilum, w thickness.
    """
    c = np.asarray(KIDNEY_CENTER_M[side], dtype=float)
    R = kidney_frame(side)
    stretch = np.array([KIDNEY_LENGTH_SCALE[side], 1.0, 1.0])

    def part(local_center, semi):
        center = c + R @ (stretch * np.asarray(local_center, dtype=float))
        return _ellipsoid(center, stretch * np.asarray(semi, dtype=float), R)

    body = _union(
        [
            part((0.025, 0.005, 0.0), (0.031, 0.025, 0.0185)),  # upper pole
            part((-0.025, 0.005, 0.0), (0.031, 0.024, 0.0175)),  # lower pole
            part((0.0, -0.006, 0.0), (0.030, 0.025, 0.0185)),  # middle, bulging laterally
        ],
        k=0.015,
    )
    hilum = part((0.0, 0.030, 0.0), (0.017, 0.016, 0.011))
    return _subtract(body, [hilum], k=0.006)


def kidney_mesh(side: str) -> trimesh.Trimesh:
    """Closed mesh of the ``"right"`` or ``"left"`` kidney [m, world frame]."""
    R = kidney_frame(side)
    # seen from 1 cm lateral of the centre every ray meets the hilum's notch once
    center = np.asarray(KIDNEY_CENTER_M[side]) + R @ (0.0, -0.010, 0.0)
    return _radial_mesh(kidney_sdf(side), center, R, (0.055, 0.03, 0.02))


def _body_levels() -> dict[str, float]:
    """Landmarks of the body (:func:`_landmarks`), cached: the model takes a second."""
    global _LEVELS
    if _LEVELS is None:
        _LEVELS = _landmarks()
    return _LEVELS


_LEVELS: dict[str, float] | None = None

#: Vertebral body sizes [m] from L1 to L5: half width (left–right), half depth (AP).
#: An adult's lumbar bodies are 4.2–5 cm wide and 3.3–3.7 cm deep; these are 0.8× that
#: for this smaller trunk.
SPINE_HALF_WIDTH_M = (0.0165, 0.0172, 0.0179, 0.0186, 0.0193)
SPINE_HALF_DEPTH_M = (0.0130, 0.0135, 0.0140, 0.0143, 0.0146)
#: Depth z [m] of the vertebral bodies' centres at L1 and L5, and the extra forward
#: bulge at L3 (lumbar lordosis). The back's skin is at z ≈ 0 on the midline; the
#: bodies lie 6–9 cm in front of it (spinous processes, canal and arch behind them).
SPINE_Z_M = 0.075
SPINE_LORDOSIS_M = 0.008
#: Fraction of each vertebral segment (a body and the disc below it) taken by the body.
SPINE_BODY_FRACTION = 0.78


def _segment_m() -> float:
    """Height [m] of one lumbar segment (body + disc): a fifth of T12/L1 to L5/S1."""
    lv = _body_levels()
    return (lv["t12l1_y"] - lv["l5s1_y"]) / 5.0


def _level(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lumbar level 0 (L1) … 4 (L5) at heights y [m] (clamped beyond the column), and
    the position within it: 0 at the top of the body, 1 at the foot of its disc."""
    s = (_body_levels()["t12l1_y"] - np.asarray(y, dtype=float)) / _segment_m()
    level = np.clip(np.floor(s), 0, 4).astype(int)
    return level, s - level


def spine_center(y: np.ndarray) -> np.ndarray:
    """Centre line (n, 3) of the vertebral bodies at heights y [m] (world frame, m)."""
    lv = _body_levels()
    top, bottom = lv["t12l1_y"], lv["l5s1_y"]
    y = np.asarray(y, dtype=float)
    s = (y - 0.5 * (top + bottom)) / (0.5 * (top - bottom))
    z = SPINE_Z_M + SPINE_LORDOSIS_M * (1.0 - s * s)
    return np.column_stack([np.full_like(y, lv["midline_x"]), y, z])


def spine_front_z(y: np.ndarray) -> np.ndarray:
    """z [m] of the vertebral bodies' front at heights y [m] (the vessels lie on it)."""
    level, _ = _level(y)
    return spine_center(y)[:, 2] + np.asarray(SPINE_HALF_DEPTH_M)[level]


def _vertebral_outline(half_width: float, half_depth: float, m: int = 48) -> np.ndarray:
    """Axial outline (m, 2) [m] of a vertebral body: (lateral, anterior) offsets, the
    back flattened and notched for the spinal canal."""
    phi = np.linspace(0.0, 2.0 * np.pi, m, endpoint=False)
    c, s = np.cos(phi), np.sin(phi)
    b = half_depth * s
    back = s < 0
    # a flatter back wall (|sin|^0.5) dipping 25 % of the depth at the midline
    b[back] = -half_depth * np.sqrt(-s[back]) * (1.0 - 0.25 * np.exp(-((c[back] / 0.35) ** 2)))
    return np.column_stack([half_width * c, b])


def spine_mesh() -> trimesh.Trimesh:
    """L1–L5 vertebral bodies and their discs as one closed column [m, world frame].

    From the top of L1 (T12/L1) to the foot of L5's body (the L5/S1 disc left out);
    each body is waisted (6 % narrower at mid-height), each disc 8 % narrower than
    the bodies beside it.
    """
    seg = _segment_m()
    top = _body_levels()["t12l1_y"]
    ys = np.linspace(top - (4 + SPINE_BODY_FRACTION) * seg, top, 5 * 16)
    level, q = _level(ys)
    level = np.where(q > 1.0, 4, level)
    in_body = q <= SPINE_BODY_FRACTION
    waist = 1.0 - 0.06 * np.sin(np.pi * np.clip(q / SPINE_BODY_FRACTION, 0.0, 1.0))
    scale = np.where(in_body, waist, 0.92)
    sizes = np.column_stack(
        [
            np.asarray(SPINE_HALF_WIDTH_M)[level] * scale,
            np.asarray(SPINE_HALF_DEPTH_M)[level] * scale,
        ]
    )
    return _tube_mesh(ys, sizes, lambda y, _sz: spine_center(y), _vertebral_outline, 3)


def _ellipse_outline(half_width: float, half_depth: float, m: int = 32) -> np.ndarray:
    phi = np.linspace(0.0, 2.0 * np.pi, m, endpoint=False)
    return np.column_stack([half_width * np.cos(phi), half_depth * np.sin(phi)])


def _vessel_mesh(
    y_range: tuple[float, float], offset_x: float, gap: float, sizes: Callable
) -> trimesh.Trimesh:
    """A great vessel lying on the front of the spine, rounded ends [m, world].

    Args:
        y_range: lowest and highest y [m] of its straight part.
        offset_x: its axis' offset [m] from the midline (+x is the patient's left).
        gap: clearance [m] between the vertebral bodies' front and the vessel.
        sizes: y (n,) [m] → (n, 2) half width (x) and half depth (z) [m].
    """

    def center(y, size):
        c = spine_center(y)
        c[:, 0] += offset_x
        c[:, 2] = spine_front_z(np.clip(y, y_range[0], y_range[1])) + gap + size[:, 1]
        return c

    ys = np.linspace(y_range[0], y_range[1], 48)
    return _tube_mesh(ys, sizes(ys), center, _ellipse_outline)


def aorta_mesh() -> trimesh.Trimesh:
    """The abdominal aorta [m, world]: 1.3 cm left of the midline, 2 mm in front of the
    vertebral bodies, from the diaphragm (2.5 cm above T12/L1) to its bifurcation at
    mid-L4; 2.0 cm across at the top, 1.7 cm at the bifurcation."""
    top = _body_levels()["t12l1_y"]
    y_lo, y_hi = top - 3.5 * _segment_m(), top + 0.025

    def sizes(y):
        r = 0.0085 + 0.0015 * np.clip((y - y_lo) / (y_hi - y_lo), 0.0, 1.0)
        return np.column_stack([r, r])

    return _vessel_mesh((y_lo, y_hi), 0.013, 0.002, sizes)


#: Height y [m] where the inferior vena cava's straight part ends, under the liver (it
#: runs on behind the liver to the heart; that part is not modelled).
IVC_TOP_Y_M = 0.055


def ivc_mesh() -> trimesh.Trimesh:
    """The inferior vena cava [m, world]: 2.0 cm right of the midline, in front of the
    right side of the vertebral bodies, from its confluence at L5 up to 3 cm below the
    liver; oval, 2.4 cm wide and 1.6 cm deep (a vein flattens)."""
    y_lo = _body_levels()["l5s1_y"] + 0.5 * _segment_m()

    def sizes(y):
        return np.column_stack([np.full_like(y, 0.012), np.full_like(y, 0.008)])

    return _vessel_mesh((y_lo, IVC_TOP_Y_M), -0.020, 0.0, sizes)


#: Centre [m] the liver's surface is found from (inside its right lobe).
LIVER_CENTER_M = (0.505, 0.120, 0.120)


def _turned(angle_rad: float) -> np.ndarray:
    """Rotation about the body axis (world y) by ``angle_rad``, world x turning towards
    +z (anterior); its columns are the turned x, y and z axes."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def liver_sdf() -> Sdf:
    """Signed distance [m] of the liver: a thick right lobe against the right and
    posterior wall, blended into a thin left lobe behind the anterior wall, minus the
    right kidney's impression (4 mm clear of the kidney).

    Semi-axes (lateral, craniocaudal, anteroposterior) [m]: right lobe 6.0, 3.5, 6.6 cm
    turned 20° (its back leans laterally), left lobe 3.4, 4.6, 2.4 cm turned −17° (it
    follows the anterior wall to the left); blended over 3 cm the liver is 14 × 9 × 14 cm
    (this trunk's chest is short: the model's T12 to clavicle is 18 cm, an adult's 30).
    """
    lobes = _union(
        [
            _ellipsoid((0.506, 0.120, 0.112), (0.060, 0.035, 0.066), _turned(-0.35)),
            _ellipsoid((0.556, 0.132, 0.160), (0.034, 0.046, 0.024), _turned(0.30)),
        ],
        k=0.03,
    )
    kidney = kidney_sdf("right")
    return _subtract(lobes, [lambda p: kidney(p) - 0.004], k=0.01)


def liver_mesh() -> trimesh.Trimesh:
    """Closed mesh of the liver [m, world frame]."""
    return _radial_mesh(liver_sdf(), LIVER_CENTER_M, np.eye(3), (0.06, 0.06, 0.07))


#: Spleen centre [m]: left posterolateral, above the left kidney, under the ribs.
SPLEEN_CENTER_M = (0.618, 0.122, 0.062)


def spleen_frame() -> np.ndarray:
    """World ← local rotation of the spleen: u long axis (upper pole: up, back and
    medial), v towards its convex diaphragmatic face (posterolateral), w = u × v."""
    return _frame((-0.15, 1.0, -0.35), (0.75, 0.0, -0.66))


def spleen_sdf() -> Sdf:
    """Signed distance [m] of the spleen: a lens about 10 × 6 × 3.3 cm along the body
    wall, its visceral (anteromedial) face hollowed by the stomach and the kidney."""
    c = np.asarray(SPLEEN_CENTER_M)
    R = spleen_frame()
    lens = _union(
        [
            _ellipsoid(c + R @ (0.023, 0.0, 0.0), (0.028, 0.018, 0.030), R),
            _ellipsoid(c + R @ (-0.023, 0.0, 0.0), (0.028, 0.018, 0.028), R),
        ],
        k=0.02,
    )
    visceral = _ellipsoid(c + R @ (0.0, -0.054, 0.0), (0.060, 0.040, 0.050), R)
    return _subtract(lens, [visceral], k=0.015)


def spleen_mesh() -> trimesh.Trimesh:
    """Closed mesh of the spleen [m, world frame]."""
    R = spleen_frame()
    # seen from 4 mm towards the convex face, every ray meets the hollowed lens once
    center = np.asarray(SPLEEN_CENTER_M) + R @ (0.0, 0.004, 0.0)
    return _radial_mesh(spleen_sdf(), center, R, (0.05, 0.018, 0.03))


def organ_meshes() -> dict[str, trimesh.Trimesh]:
    """Every organ's closed mesh [m, world frame], in :data:`ORGAN_NAMES` order."""
    makers = {
        "kidney_right": lambda: kidney_mesh("right"),
        "kidney_left": lambda: kidney_mesh("left"),
        "liver": liver_mesh,
        "spleen": spleen_mesh,
        "aorta": aorta_mesh,
        "inferior_vena_cava": ivc_mesh,
        "lumbar_spine": spine_mesh,
    }
    return {name: makers[name]() for name in ORGAN_NAMES}


# --------------------------------------------------------------------------------------
# The skin.


def skin_mesh() -> trimesh.Trimesh:
    """The posed torso and abdomen merged into one closed, outward surface [m, world].

    The two meshes of example-robot-data's human overlap (the abdomen's sphere bulges
    out of the torso's barrel); their boolean union (manifold3d, exact on closed
    inputs) is the skin. Posed by :func:`portopt_core.case.body.body_pose` for the default
    scene, as the app draws the body.
    """
    try:
        import manifold3d
    except ImportError:
        raise SystemExit(
            "build_phantom.py needs manifold3d for the skin (pip install manifold3d)"
        ) from None
    from portopt_core.case.body import TORSO_PARTS, _model_meshes

    pose = _pose()
    union = None
    for _, mesh in _model_meshes(TORSO_PARTS):
        part = manifold3d.Manifold(
            manifold3d.Mesh(
                vert_properties=np.asarray(pose.apply(mesh.vertices), dtype=np.float32),
                tri_verts=np.asarray(mesh.faces, dtype=np.uint32),
            )
        )
        if part.status() != manifold3d.Error.NoError:
            raise SystemExit(f"body part is not a closed manifold: {part.status()}")
        union = part if union is None else union + part
    out = union.to_mesh()
    skin = trimesh.Trimesh(
        np.asarray(out.vert_properties[:, :3], dtype=float),
        np.asarray(out.tri_verts, dtype=np.int64),
        process=False,
    )
    if len(skin.faces) > MAX_SKIN_FACES:  # the model has 10 890 faces: never seen
        raise SystemExit(f"skin has {len(skin.faces)} faces (limit {MAX_SKIN_FACES})")
    return skin


# --------------------------------------------------------------------------------------
# The tumour.

#: Where the tumour sits on the right kidney: this far [m] above the kidney's centre
#: along its long axis (the upper pole's third begins 1.9 cm above it), seen from
#: the axis in this world direction (anterior and lateral: the patient's right, −x).
TUMOR_ALONG_AXIS_M = 0.030
TUMOR_DIRECTION = (-0.6, 0.0, 0.8)
#: Mean radius [m] of the resection contour, its irregularity (relative amplitude of
#: each of the 2nd–4th harmonics, at most) and its number of distinct points.
TUMOR_RADIUS_M = 0.012
TUMOR_IRREGULARITY = 0.06
TUMOR_POINTS = 24


def _gradient(sdf: Sdf, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """Central-difference gradient (n, 3) of an sdf at points (n, 3) [m]."""
    e = np.eye(3) * h
    return np.stack([(sdf(p + e[i]) - sdf(p - e[i])) / (2 * h) for i in range(3)], axis=-1)


def _onto_surface(sdf: Sdf, p: np.ndarray, steps: int = 20) -> np.ndarray:
    """Points (n, 3) moved onto sdf = 0 by Newton steps along the gradient [m]."""
    p = np.array(p, dtype=float)
    for _ in range(steps):
        g = _gradient(sdf, p)
        p -= (sdf(p) / np.einsum("ij,ij->i", g, g))[:, None] * g
    return p


def _closest_on_mesh(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """The closest point of the mesh's surface to each point (n, 3) [m] (exact, every
    triangle tried; no spatial index needed for a few dozen points)."""
    tri = np.asarray(mesh.triangles)
    out = np.empty_like(points)
    for i, p in enumerate(points):
        q = trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), axis=0))
        out[i] = q[np.argmin(np.linalg.norm(q - p, axis=1))]
    return out


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) in the plane ⟂ normal as portopt's Tumor.plane_basis: u the world x axis
    projected (world y when |n_x| > 0.9), v = n × u."""
    ref = np.array([0.0, 1.0, 0.0]) if abs(normal[0]) > 0.9 else np.array([1.0, 0.0, 0.0])
    u = ref - (ref @ normal) * normal
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def tumor_spec(kidney: trimesh.Trimesh) -> dict:
    """The tumour on the right kidney's upper pole [m, world frame].

    Returns a dict with ``center_m`` (on the kidney's surface), ``contour_m`` (closed:
    :data:`TUMOR_POINTS` distinct points on the kidney mesh, then the first again),
    ``plane_normal`` (the plane fitted to the contour, pointing out of the kidney),
    ``surface_normal`` (the kidney's outward normal at the centre) and figures for the
    build report.
    """
    sdf = kidney_sdf("right")
    R = kidney_frame("right")
    axis_point = np.asarray(KIDNEY_CENTER_M["right"]) + TUMOR_ALONG_AXIS_M * R[:, 0]
    d = np.asarray(TUMOR_DIRECTION, dtype=float)
    d -= (d @ R[:, 0]) * R[:, 0]
    d /= np.linalg.norm(d)
    # the surface point on the ray from the axis (bisection: inside at 0, outside at 5 cm)
    lo, hi = 0.0, 0.05
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if sdf((axis_point + mid * d)[None])[0] < 0 else (lo, mid)
    center = axis_point + 0.5 * (lo + hi) * d
    normal = _gradient(sdf, center[None])[0]
    normal /= np.linalg.norm(normal)
    # an irregular margin: a few low harmonics with seeded amplitudes and phases
    rng = np.random.default_rng(SEED)
    harmonics = np.arange(2, 5)
    amp = rng.uniform(0.0, TUMOR_IRREGULARITY, len(harmonics))
    phase = rng.uniform(0.0, 2.0 * np.pi, len(harmonics))
    theta = np.arange(TUMOR_POINTS) * (2.0 * np.pi / TUMOR_POINTS)
    radius = TUMOR_RADIUS_M * (
        1.0 + (amp[:, None] * np.cos(harmonics[:, None] * theta + phase[:, None])).sum(axis=0)
    )
    u, v = _plane_basis(normal)
    ring = center + radius[:, None] * (np.cos(theta)[:, None] * u + np.sin(theta)[:, None] * v)
    smooth = _onto_surface(sdf, ring)
    center_on_mesh = _closest_on_mesh(kidney, center[None])[0]
    contour = _closest_on_mesh(kidney, smooth)
    mean = contour.mean(axis=0)
    plane_n = np.linalg.svd(contour - mean)[2][2]
    plane_n = plane_n if plane_n @ normal > 0 else -plane_n
    return {
        "center_m": center_on_mesh,
        "contour_m": np.vstack([contour, contour[:1]]),
        "plane_normal": plane_n,
        "surface_normal": normal,
        "along_axis_m": float((center_on_mesh - KIDNEY_CENTER_M["right"]) @ R[:, 0]),
        "radius_mean_m": float(np.linalg.norm(contour - center_on_mesh, axis=1).mean()),
        "radius_range_m": (
            float(np.linalg.norm(contour - center_on_mesh, axis=1).min()),
            float(np.linalg.norm(contour - center_on_mesh, axis=1).max()),
        ),
        "plane_rms_m": float(np.sqrt(np.mean(((contour - mean) @ plane_n) ** 2))),
        "snap_m": float(np.linalg.norm(contour - smooth, axis=1).max()),
    }


# --------------------------------------------------------------------------------------
# Files.


def stl_bytes(mesh: trimesh.Trimesh, label: str) -> bytes:
    """Binary STL of a mesh (float32, the facet normals recomputed), byte-stable.

    The 80-byte header names the case and the units; it never starts with ``solid``
    (readers take such a file for ASCII STL).
    """
    header = f"portopt mesh-phantom {label} [m, robot base frame]".encode("ascii")
    if len(header) > 80:
        raise ValueError(f"STL header too long: {label!r}")
    tri = np.asarray(mesh.triangles, dtype=float)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    record = np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    data = np.zeros(len(tri), dtype=record)
    data["n"] = n
    data["v"] = tri
    return header.ljust(80, b" ") + struct.pack("<I", len(tri)) + data.tobytes()


def _num(x: float) -> float:
    """A coordinate [m] or unit-vector component for the JSON file: 1 µm resolution,
    no negative zero."""
    return round(float(x), 6) + 0.0


def _json_text(doc, indent: int = 0) -> str:
    """JSON like the shipped scenes: objects one key a line, number lists on one line."""
    pad = "  " * (indent + 1)
    if isinstance(doc, dict):
        items = [f"{pad}{json.dumps(k)}: {_json_text(v, indent + 1)}" for k, v in doc.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(doc, list) and doc and all(isinstance(x, (int, float)) for x in doc):
        return "[" + ", ".join(json.dumps(x) for x in doc) + "]"
    if isinstance(doc, list) and doc and all(isinstance(x, dict) for x in doc):
        # organs: one object a line, as in default.json
        return "[\n" + ",\n".join(pad + json.dumps(x) for x in doc) + "\n" + "  " * indent + "]"
    if isinstance(doc, list):
        items = [pad + _json_text(x, indent + 1) for x in doc]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(doc, ensure_ascii=False)


DESCRIPTION = (
    "A realistic phantom of the paper's case: renal tumour on the anterolateral upper pole "
    "of the right kidney, patient supine with the head towards +y and the right side "
    "towards the robot; KUKA iiwa 14 + Micro-IGES. The skin is example-robot-data's human "
    "torso and abdomen (posed as the app poses the body for the default scene) merged into "
    "one closed surface; the kidneys, liver, spleen, aorta, inferior vena cava and lumbar "
    "spine are closed meshes placed for that body (scripts/build_phantom.py builds them). "
    "Same torso axis, region, robot and task as the default scene. Robot base frame, metres."
)


def scene_document(tumor: dict) -> dict:
    """The ``portopt.scene/2`` document: the default scene's torso, region, robot and task
    (read from assets/scenes/default.json), this case's skin, organs and tumour."""
    default = json.loads(DEFAULT_SCENE.read_text(encoding="utf-8"))
    organs = []
    for name in ORGAN_NAMES:
        organ = {"name": name, "mesh": f"{name}.stl", "units": "m"}
        organ["field_extent_m"] = FIELD_EXTENT_M
        if name == "kidney_right":
            organ["hosts_tumor"] = True
        organs.append(organ)
    return {
        "schema": "portopt.scene/2",
        "name": "mesh-phantom",
        "description": DESCRIPTION,
        "torso": default["torso"],
        "skin": {"mesh": "skin.stl", "units": "m"},
        "organs": organs,
        "tumor": {
            "center_m": [_num(x) for x in tumor["center_m"]],
            "contour_m": [[_num(x) for x in p] for p in tumor["contour_m"]],
            "plane_normal": [_num(x) for x in tumor["plane_normal"]],
        },
        "region": default["region"],
        "robot": default["robot"],
        "task": default["task"],
    }


def case_files(check: bool = True) -> tuple[dict[str, bytes], dict]:
    """Every file of the case (name → bytes) and the figures of the build's checks
    (:func:`check_case`; ``check=False`` skips them, which takes most of the time)."""
    skin = skin_mesh()
    organs = organ_meshes()
    tumor = tumor_spec(organs["kidney_right"])
    doc = scene_document(tumor)
    files = {"scene.json": (_json_text(doc) + "\n").encode("utf-8")}
    files["skin.stl"] = stl_bytes(skin, "skin")
    for name, mesh in organs.items():
        files[f"{name}.stl"] = stl_bytes(mesh, name)
    return files, (check_case(skin, organs, tumor, doc) if check else {})


# --------------------------------------------------------------------------------------
# Checks.


def ray_hits(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Ray parameters t (n, m) [m for unit directions] where each ray meets each of the
    mesh's m triangles, NaN where it does not (Möller–Trumbore, float64, t > 0)."""
    tri = np.asarray(mesh.triangles, dtype=float)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.full((len(origins), len(tri)), np.nan)
    for i, (o, d) in enumerate(zip(origins, directions, strict=True)):
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - a
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        out[i, hit] = t[hit]
    return out


def region_rays(doc: dict) -> tuple[np.ndarray, np.ndarray, list[tuple[float, float]]]:
    """Origins (n, 3) on the torso axis, unit directions n(α) (n, 3) and the (z [m],
    α [deg]) of every port of the scene's region (row-major, z outer), world frame.

    As portopt's grid: n = floor(span/step + 1e-9) + 1 values from the minimum;
    n(α) = cos α · e0 + sin α · (e0 × axis)."""
    t, r = doc["torso"], doc["region"]
    c = np.asarray(t["center_m"], dtype=float)
    axis = np.asarray(t["axis"], dtype=float)
    axis /= np.linalg.norm(axis)
    e0 = np.asarray(t["alpha_zero_direction"], dtype=float)
    e0 /= np.linalg.norm(e0)
    e1 = np.cross(e0, axis)

    def grid(lo, hi, step):
        n = int(np.floor((hi - lo) / step + 1e-9)) + 1 if hi > lo else 1
        return [round(lo + k * step, 9) for k in range(n)]

    ports = [
        (z, a)
        for z in grid(r["z_min_m"], r["z_max_m"], r["z_step_m"])
        for a in grid(r["alpha_min_deg"], r["alpha_max_deg"], r["alpha_step_deg"])
    ]
    zs = np.array([p[0] for p in ports])
    al = np.deg2rad([p[1] for p in ports])
    origins = c + zs[:, None] * axis
    dirs = np.cos(al)[:, None] * e0 + np.sin(al)[:, None] * e1
    return origins, dirs, ports


def _pca_extents(mesh: trimesh.Trimesh) -> np.ndarray:
    """Extents [m] of a mesh along its principal axes of inertia, longest first."""
    return np.sort([np.ptp(mesh.vertices @ e) for e in mesh.principal_inertia_vectors])[::-1]


def check_case(skin: trimesh.Trimesh, organs: dict, tumor: dict, doc: dict) -> dict:
    """Check the case's geometry; return its figures. Raises SystemExit on a failure.

    Checked: every mesh closed and outward (positive volume); the skin ≤ 50k faces,
    holding the torso axis over the region's z range and left by every port ray; every
    organ vertex inside the skin and outside every other organ; kidneys 11 × 6 × 4 cm
    ± 1.5 cm; the tumour centre on the right kidney's surface in its upper third, its
    contour within 1 mm of the surface, its plane within 10° of the surface normal.
    """
    from portopt_core.case.body import points_inside

    problems: list[str] = []
    fig: dict = {}
    for name, m in {"skin": skin, **organs}.items():
        if not (m.is_watertight and m.is_winding_consistent and m.volume > 0):
            problems.append(f"{name}: not a closed outward mesh")
        fig[f"{name}.faces"] = len(m.faces)
        fig[f"{name}.volume_cm3"] = m.volume * 1e6
    if len(skin.faces) > MAX_SKIN_FACES:
        problems.append(f"skin: {len(skin.faces)} faces > {MAX_SKIN_FACES}")
    t, r = doc["torso"], doc["region"]
    axis = np.asarray(t["axis"], dtype=float) / np.linalg.norm(t["axis"])
    zs = np.arange(r["z_min_m"], r["z_max_m"] + 1e-9, 0.005)
    on_axis = np.asarray(t["center_m"]) + zs[:, None] * axis
    fig["skin.axis_inside"] = bool(points_inside(skin, on_axis).all())
    if not fig["skin.axis_inside"]:
        problems.append("skin: the torso axis leaves the skin within the region's z range")
    origins, dirs, _ports = region_rays(doc)
    exits = np.nanmax(ray_hits(skin, origins, dirs), axis=1)
    fig["skin.rays"] = len(exits)
    fig["skin.rays_leaving"] = int(np.count_nonzero(np.isfinite(exits)))
    fig["skin.exit_m"] = (float(np.nanmin(exits)), float(np.nanmax(exits)))
    if fig["skin.rays_leaving"] != len(exits):
        problems.append(f"skin: {len(exits) - fig['skin.rays_leaving']} port rays miss it")
    names = list(organs)
    for i, a in enumerate(names):
        inside = points_inside(skin, organs[a].vertices)
        if not inside.all():
            problems.append(f"{a}: {np.count_nonzero(~inside)} vertices outside the skin")
        for b in names[i + 1 :]:
            ma, mb = organs[a], organs[b]
            if np.any(ma.bounds[1] < mb.bounds[0]) or np.any(mb.bounds[1] < ma.bounds[0]):
                continue
            n_in = np.count_nonzero(points_inside(mb, ma.vertices))
            n_in += np.count_nonzero(points_inside(ma, mb.vertices))
            if n_in:
                problems.append(f"{a} and {b} overlap ({n_in} vertices inside the other)")
    fig["clearance_mm"] = _clearances(skin, organs)
    for side in ("right", "left"):
        ext = _pca_extents(organs[f"kidney_{side}"])
        fig[f"kidney_{side}.extents_cm"] = tuple(float(x) for x in ext * 100)
        if np.any(np.abs(ext - (0.11, 0.06, 0.04)) > 0.015):
            problems.append(f"kidney_{side}: extents {np.round(ext * 100, 1)} cm, not 11 x 6 x 4")
    kidney = organs["kidney_right"]
    c = np.asarray(tumor["center_m"])
    fig["tumor.center_to_surface_mm"] = 1e3 * float(
        np.linalg.norm(_closest_on_mesh(kidney, c[None])[0] - c)
    )
    half = 0.5 * _pca_extents(kidney)[0]
    fig["tumor.along_axis_cm"] = 100 * tumor["along_axis_m"]
    fig["tumor.upper_third_from_cm"] = 100 * half / 3
    if tumor["along_axis_m"] < half / 3:
        problems.append("tumour: not in the kidney's upper third")
    contour = np.asarray(tumor["contour_m"])
    fig["tumor.contour_points"] = len(contour) - 1
    fig["tumor.contour_to_surface_mm"] = 1e3 * float(
        np.linalg.norm(_closest_on_mesh(kidney, contour) - contour, axis=1).max()
    )
    fig["tumor.radius_mm"] = (
        1e3 * tumor["radius_mean_m"],
        *(1e3 * x for x in tumor["radius_range_m"]),
    )
    fig["tumor.plane_rms_mm"] = 1e3 * tumor["plane_rms_m"]
    cosang = float(np.clip(tumor["plane_normal"] @ tumor["surface_normal"], -1, 1))
    fig["tumor.plane_vs_surface_deg"] = float(np.degrees(np.arccos(cosang)))
    if fig["tumor.center_to_surface_mm"] > 0.5 or fig["tumor.contour_to_surface_mm"] > 1.0:
        problems.append("tumour: centre or contour off the kidney's surface")
    if fig["tumor.plane_vs_surface_deg"] > 10:
        problems.append("tumour: contour plane more than 10 deg from the surface normal")
    fig["tumor.clear_lines"] = _clear_lines(organs, c, origins + exits[:, None] * dirs)
    if problems:
        raise SystemExit("mesh-phantom check failed:\n  " + "\n  ".join(problems))
    return fig


def _clear_lines(organs: dict, target: np.ndarray, ports: np.ndarray) -> tuple[int, int]:
    """How many straight lines from the ports (n, 3) [m] to the tumour centre cross no
    organ (the right kidney only where they end on it, within 2 mm)."""
    d = target - ports
    length = np.linalg.norm(d, axis=1)
    d /= length[:, None]
    blocked = np.zeros(len(ports), dtype=bool)
    for name, mesh in organs.items():
        t = ray_hits(mesh, ports, d)
        end = length - (0.002 if name == "kidney_right" else 0.0)
        blocked |= np.any(t < end[:, None], axis=1)
    return int(np.count_nonzero(~blocked)), len(ports)


def _gap_m(a: trimesh.Trimesh, b: trimesh.Trimesh, chunk: int = 256) -> float:
    """Smallest distance [m] from a vertex of ``a`` to the surface of ``b`` (exact).

    Pruned without changing the result: U, the smallest vertex–vertex distance, bounds
    the answer from above; a triangle whose bounding sphere (about its centroid) is
    farther than U from a vertex cannot hold that vertex's closest point, so only the
    remaining (vertex, triangle) pairs are measured exactly.
    """
    pa, vb = np.asarray(a.vertices), np.asarray(b.vertices)
    tri = np.asarray(b.triangles)
    cen = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1)
    upper = min(float(_distances(pa[s : s + chunk], vb).min()) for s in range(0, len(pa), chunk))
    best = upper
    for s in range(0, len(pa), chunk):
        p = pa[s : s + chunk]
        i, j = np.nonzero(_distances(p, cen) - rad <= upper + 1e-6)
        if len(i):
            q = trimesh.triangles.closest_point(tri[j], p[i])
            best = min(best, float(np.linalg.norm(q - p[i], axis=1).min()))
    return best


def _distances(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Euclidean distances (n, m) [m] between points p (n, 3) and q (m, 3); through the
    Gram matrix (one BLAS product), so rounding can make them ~1e-9 m short; the caller
    only prunes with them."""
    d2 = (p * p).sum(axis=1)[:, None] + (q * q).sum(axis=1)[None] - 2.0 * (p @ q.T)
    return np.sqrt(np.maximum(d2, 0.0))


def _clearances(skin: trimesh.Trimesh, organs: dict) -> dict[str, float]:
    """Smallest gap [mm] between each organ's vertices and the skin, and between organs
    closer than 3 cm (the smaller of the two directions)."""
    out = {f"{a}-skin": 1e3 * _gap_m(m, skin) for a, m in organs.items()}
    names = list(organs)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ma, mb = organs[a], organs[b]
            if np.any(ma.bounds[1] + 0.03 < mb.bounds[0]) or np.any(
                mb.bounds[1] + 0.03 < ma.bounds[0]
            ):
                continue
            gap = 1e3 * min(_gap_m(ma, mb), _gap_m(mb, ma))
            if gap < 30:
                out[f"{a}-{b}"] = gap
    return out


# --------------------------------------------------------------------------------------
# Command line.


def write_case(out_dir: Path, files: dict[str, bytes]) -> None:
    """Write the case's files into ``out_dir`` (created); other files there are left."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (out_dir / name).write_bytes(data)


def _report(files: dict[str, bytes], fig: dict) -> str:
    lines = [f"{name}: {len(data)} bytes" for name, data in files.items()]
    lines.append(f"total: {sum(len(d) for d in files.values()) / 1e6:.2f} MB (goal < 5 MB)")
    for key, value in fig.items():
        if isinstance(value, dict):
            lines += [f"{key} {k}: {v:.1f}" for k, v in value.items()]
        elif isinstance(value, float):
            lines.append(f"{key}: {value:.2f}")
        elif isinstance(value, tuple) and all(isinstance(x, float) for x in value):
            lines.append(f"{key}: {', '.join(f'{x:.3f}' for x in value)}")
        else:
            lines.append(f"{key}: {value}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", type=Path, default=OUT_DIR, help=f"output folder (default {OUT_DIR})"
    )
    args = parser.parse_args(argv)
    files, fig = case_files()
    write_case(args.out, files)
    print(_report(files, fig))
    print(f"wrote {len(files)} files to {args.out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))  # run from a checkout without installing portopt
    raise SystemExit(main())
