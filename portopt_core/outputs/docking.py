"""Where to dock the robot, in the operating table's terms.

The table is the clearance check's box (:func:`portopt_core.clearance.geometry.table_box`):
its axes are the body's anterior (up from the table top), superior (towards the head end)
and right. A base pose given in the scene's world frame [m, deg] is told as:

- ``from_head_end_m``: how far from the table's head end towards its foot end the base's
  origin stands (along the table's long axis; negative: beyond the head end);
- ``from_edge_m``: how far out from the table's nearer long edge (the patient's left or
  right, ``side``); negative: under the table;
- ``below_top_m``: how far below the table top the base's origin (its mounting plate) is;
- ``yaw_deg``: the base's x axis (the iiwa's front) turned from "square to the table" (the
  horizontal direction from the base straight to that edge) towards the head end, deg.

These four numbers are the base pose in the table's frame (the table's head-end corner of
the nearer edge, on the top): what a team measures with a tape at the bedside.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..case.scene import Scene


def _box(scene: Scene) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R (3×3) columns anterior, superior, right; lo, hi (3,): the box in those axes [m];
    centre (3,) [m])."""
    from ..clearance.geometry import table_box

    extents, T = table_box(scene)
    R = T[:3, :3]
    c = R.T @ T[:3, 3]
    return R, c - extents / 2, c + extents / 2, T[:3, 3]


def docking(scene: Scene, base_xyz_m: Any, base_rpy_deg: Any) -> dict[str, Any]:
    """The base pose (world frame [m], rpy [deg]) in the table's terms (see the module)."""
    from ..case.scene import RobotPlacement

    R, lo, hi, _c = _box(scene)
    p = R.T @ np.asarray(base_xyz_m, dtype=float)  # anterior, superior, right [m]
    right_side = p[2] >= 0.5 * (lo[2] + hi[2])
    out = p[2] - hi[2] if right_side else lo[2] - p[2]
    rot = RobotPlacement(base_xyz_m=base_xyz_m, base_rpy_deg=base_rpy_deg).base_rotation()
    x = R.T @ rot[:, 0]  # the base's front in the table's axes
    # Square to the table: from the base towards the edge (−right on the right side).
    inward = np.array([0.0, 0.0, -1.0 if right_side else 1.0])
    head = np.array([0.0, 1.0, 0.0])
    yaw = math.degrees(math.atan2(float(x @ head), float(x @ inward)))
    return {
        "from_head_end_m": float(hi[1] - p[1]),
        "from_edge_m": float(out),
        "below_top_m": float(hi[0] - p[0]),
        "yaw_deg": yaw,
        "side": "patient's right" if right_side else "patient's left",
    }


def docking_words(d: dict[str, Any]) -> str:
    """One sentence for the bedside: "Dock the robot on the patient's left, 42 cm from the
    table's head end, 18 cm out from its edge, turned 5° towards the head"."""
    yaw = d["yaw_deg"]
    turn = (
        "square to the table"
        if abs(yaw) < 0.5
        else f"turned {abs(yaw):.0f}° towards the {'head' if yaw > 0 else 'foot'}"
    )
    out = d["from_edge_m"]
    edge = (
        f"{out * 100:.0f} cm out from its edge"
        if out >= 0
        else f"{-out * 100:.0f} cm under the table from its edge"
    )
    below = d["below_top_m"]
    level = (
        f"{below * 100:.0f} cm below the table top"
        if below >= 0.005
        else f"{-below * 100:.0f} cm above the table top"
        if below <= -0.005
        else "level with the table top"
    )
    return (
        f"Dock the robot on the {d['side']}, {d['from_head_end_m'] * 100:.0f} cm from the "
        f"table's head end, {edge}, {turn}; its base plate {level}."
    )
