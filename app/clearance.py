"""The robot's clearance to the operating table and the patient's body, for the page.

Pure helpers (no viser): which ports the robot's clearance made infeasible, the
clearance numbers of a port in the page's words, the colour of a clearance against
its margin, and the poses of the collision capsules drawn in the replay.

The engine (``portopt_core.clearance.check``) checks every link capsule of the
arm and the tool against the table and the body over the whole run and writes, per port,
``metrics.clearance_m`` (the "binding" link's smallest signed distance [m]: the link that
comes closest to its own margin; < 0 = inside the obstacle by that depth),
``errors.clearance_link`` and a ``clearance`` block (``min_m``, ``link``, ``obstacle``,
``t_s``, ``phase``, ``links``: each link's ``min_m`` and ``margin_m``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from portopt_core.case.values import CLEARANCE_DEFAULT_M

# The engine's rules (the case report and the maps use them too), for the page's modules.
from portopt_core.clearance.summary import (  # noqa: F401
    binding_margin,
    collision_infeasible,
    port_link_margins,
)
from portopt_core.search.document import PortEntry

#: Colours (RGB 0-255) of a clearance: inside the obstacle, closer than the margin, clear.
INSIDE_RGB = (230, 20, 20)
NEAR_RGB = (255, 150, 0)
CLEAR_RGB = (40, 190, 70)


def scene_margin(scene: Any) -> float:
    """The scene's whole-robot clearance margin [m] (``safety.clearance_m``, default 2 cm)."""
    v = getattr(getattr(scene, "safety", None), "clearance_m", CLEARANCE_DEFAULT_M)
    try:
        v = float(v)
    except (TypeError, ValueError):
        return CLEARANCE_DEFAULT_M
    return v if math.isfinite(v) else CLEARANCE_DEFAULT_M


def clearance_info(port: dict[str, Any] | None) -> dict[str, Any] | None:
    """A port's clearance numbers, from its block or, without one, from ``metrics`` and
    ``errors``: {min_m, link, obstacle, margin_m, t_s, phase, violated}; None when the
    port has none (keys missing in the port are None)."""
    if not port:
        return None
    p = PortEntry.from_dict(port)
    block = p.clearance
    if block is not None and block.has("min_m"):
        d = block.min_m
    else:
        d = None if p.metrics is None else p.metrics.clearance_m
    if d is None:
        return None
    d = float(d)
    if not math.isfinite(d):
        return None
    link = (block.link if block else None) or (p.errors.clearance_link if p.errors else None)
    margin = port_link_margins(port).get(str(link)) if block else None
    return {
        "min_m": d,
        "link": link,
        "obstacle": None if block is None else block.obstacle,
        "margin_m": margin,
        "t_s": None if block is None else block.t_s,
        "phase": None if block is None else block.phase,
        "violated": margin is not None and d < margin,
    }


def cm(v_m: float, digits: int = 1) -> str:
    """A length [m] in cm with a true minus sign ("−11.6")."""
    x = round(float(v_m) * 100.0, digits) + 0.0  # + 0.0: no "−0.0"
    return f"{x:.{digits}f}".replace("-", "−")


def clearance_text(info: dict[str, Any]) -> str:
    """The clearance in words (plain text): "1.4 cm (tool shaft to the patient's body)",
    "−11.6 cm (IGES motor pack inside the operating table)"."""
    d = float(info["min_m"])
    link = info.get("link") or "robot"
    obstacle = info.get("obstacle")
    if obstacle:
        where = f"{link} inside the {obstacle}" if d < 0 else f"{link} to the {obstacle}"
    else:
        where = str(link)
    return f"{cm(d)} cm ({where})"


def clearance_rgb(distance_m: float, margin_m: float) -> tuple[int, int, int]:
    """Red inside the obstacle (< 0), orange closer than the margin, green clear."""
    if not math.isfinite(distance_m) or distance_m < 0:
        return INSIDE_RGB
    if distance_m < margin_m:
        return NEAR_RGB
    return CLEAR_RGB


def step_margins(labels: list[str] | None, margins: dict[str, float], default: float) -> np.ndarray:
    """(n,) margin [m] at each replay step: that of the step's closest link (by label,
    from the port's clearance block), else ``default``."""
    if not labels:
        return np.zeros(0)
    return np.array([margins.get(str(lb), default) for lb in labels], dtype=float)


def quat_from_z(directions: np.ndarray) -> np.ndarray:
    """(n, 4) unit quaternions (w, x, y, z) of the smallest rotations taking +z to each of
    ``directions`` (n, 3) (any length > 0; a zero vector gives the identity)."""
    d = np.asarray(directions, dtype=float).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    u = np.divide(d, n, out=np.tile([0.0, 0.0, 1.0], (len(d), 1)), where=n > 1e-12)
    # q = (1 + z·u, z × u) normalised; z × u = (−u_y, u_x, 0).
    q = np.stack([1.0 + u[:, 2], -u[:, 1], u[:, 0], np.zeros(len(u))], axis=1)
    qn = np.linalg.norm(q, axis=1, keepdims=True)
    flip = qn[:, 0] < 1e-9  # u = −z: half a turn about x
    q[flip] = (0.0, 1.0, 0.0, 0.0)
    qn[flip] = 1.0
    return q / qn


def capsule_poses(
    segments: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses of a unit cylinder (radius 1, height 1, axis z, centred) drawn as each capsule's
    body: (centres (n, 3) [m], wxyzs (n, 4), scales (n, 3) = (r, r, |b − a|)).

    ``segments`` (n, 2, 3): each capsule's axis ends a, b [m]; ``radii`` (n,) [m]. The
    cylinder's axis lies along b − a and its centre at (a + b) / 2; the end caps are
    spheres of radius r at a and b.
    """
    seg = np.asarray(segments, dtype=float).reshape(-1, 2, 3)
    r = np.asarray(radii, dtype=float).reshape(-1)
    a, b = seg[:, 0], seg[:, 1]
    axis = b - a
    length = np.linalg.norm(axis, axis=1)
    scales = np.stack([r, r, np.maximum(length, 1e-6)], axis=1)
    return 0.5 * (a + b), quat_from_z(axis), scales


def rotate(wxyz: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(n, 3) vectors v rotated by unit quaternions wxyz (n, 4)."""
    q = np.asarray(wxyz, dtype=float).reshape(-1, 4)
    v = np.broadcast_to(np.asarray(v, dtype=float), (len(q), 3))
    w, xyz = q[:, :1], q[:, 1:]
    t = 2.0 * np.cross(xyz, v)
    return v + w * t + np.cross(xyz, t)
