"""The port in bedside terms: how deep, at what angle, and where on the patient.

- ``insertion_depth_m``: from the port on the skin to the tumour centre along the shaft
  (the planned insertion direction) [m].
- ``shaft_angle_to_normal_deg``: the angle between the shaft (outwards, towards the
  robot) and the skin's outward normal at the port (the cylinder's n(α) without a skin
  mesh) [deg]: 0 is square to the skin.
- ``from_midline_m`` and ``side``: the port's distance from the body's midsagittal plane
  (through the torso axis, containing the anterior direction), on the patient's left or
  right (``"midline"`` within 5 mm).
- ``above_iliac_crest_m`` (only where the body is the human model fitted to the torso:
  the default case and the phantom, whose cases have no scan frame): the port's level
  along the body's long axis above the iliac crest's (the model's pelvis top), + towards
  the head. An imported case has no such landmark unless it is segmented (not yet read).

The body's axes are those the human model is laid on (:func:`portopt_core.case.body.
body_pose`: anterior, superior = the torso axis, right). Frames: the scene's world frame,
metres; the numbers are frame-free distances and angles.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..case.scene import Scene

#: Within this distance [m] of the midsagittal plane a port is "on the midline".
MIDLINE_TOL_M = 0.005
#: Height [m] of the iliac crest (the model's pelvis top) above the model's pelvis
#: origin, model frame before scaling (portopt_core/case/body.py's RENAL_LEVEL_M note).
ILIAC_CREST_MODEL_M = 0.048


def bedside(scene: Scene, position_m: Any, direction: Any, normal: Any = None) -> dict[str, Any]:
    """The bedside block of a port at ``position_m`` [m] with insertion ``direction``
    (unit, into the body) and outward skin ``normal`` (None: the cylinder's)."""
    from ..case.body import RENAL_LEVEL_M, body_pose

    p = np.asarray(position_m, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    if normal is None:
        t = scene.torso
        rel = p - t.center_m
        radial = rel - (rel @ t.axis) * t.axis
        n = radial / np.linalg.norm(radial)
    else:
        n = np.asarray(normal, dtype=float)
        n = n / np.linalg.norm(n)
    depth = float(np.linalg.norm(np.asarray(scene.tumor.center_m) - p))
    angle = math.degrees(math.acos(float(np.clip(-d @ n, -1.0, 1.0))))
    pose = body_pose(scene)
    R = pose.rotation  # columns: anterior, superior, right
    lateral = float((p - scene.torso.center_m) @ R[:, 2])
    side = (
        "midline"
        if abs(lateral) < MIDLINE_TOL_M
        else ("patient's right" if lateral > 0 else "patient's left")
    )
    out: dict[str, Any] = {
        "insertion_depth_m": depth,
        "shaft_angle_to_normal_deg": angle,
        "from_midline_m": abs(lateral),
        "side": side,
    }
    if scene.frame_to_base is None:
        # The human model's iliac crest: RENAL_LEVEL_M sits on the torso centre (z = 0).
        crest = -(RENAL_LEVEL_M - ILIAC_CREST_MODEL_M) * pose.scale
        out["above_iliac_crest_m"] = float((p - scene.torso.center_m) @ R[:, 1] - crest)
    return out


def bedside_words(b: dict[str, Any]) -> str:
    """One line: "insert 11.7 cm deep, 12° off square to the skin; 4.1 cm right of the
    midline, 14.2 cm above the iliac crest"."""
    where = (
        "on the midline"
        if b["side"] == "midline"
        else f"{b['from_midline_m'] * 100:.1f} cm {b['side'].split()[-1]} of the midline"
    )
    crest = b.get("above_iliac_crest_m")
    level = (
        ""
        if crest is None
        else f", {abs(crest) * 100:.1f} cm {'above' if crest >= 0 else 'below'} the iliac crest"
    )
    return (
        f"insert {b['insertion_depth_m'] * 100:.1f} cm deep, "
        f"{b['shaft_angle_to_normal_deg']:.0f}° off square to the skin; {where}{level}"
    )
