"""The reach's replay: the arm's path from home to the port's reach solution.

The reach phase itself is a bounded IK (:mod:`.reach`) that is not scored; its replay is
a slow, collision-checked path (:mod:`portopt_core.clearance.check` judges it): home
(upright) → SAFE_READY → round the torso about its axis → in along the insertion axis.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from ..robot.model import N_ARM, N_DOF, Robot
from .reach import READY_POSTURES, solve_reach_from
from .task_plan import PortGeometry, min_jerk

if TYPE_CHECKING:
    from ..case.scene import Scene

#: The ready posture of the replay [rad] (tool pointing down over the patient's front,
#: the arm upright behind it): the one of READY_POSTURES that clears the table and body
#: (13 cm, the arm base to the table; tests/test_clearance_runs.py).
SAFE_READY = READY_POSTURES[1]
#: Steps of each segment of the replay's round-the-torso approach, and of the final
#: straight approach along the axis (at the scene's dt, 10 ms: 0.1 s and 0.5 s).
ARC_SEGMENT_STEPS = 10
AXIS_APPROACH_STEPS = 50
#: Gauss–Newton iterations and tolerance of the replay's waypoint IK (each seeded by
#: its neighbour, a few iterations; the replay is checked as it is, not assumed exact).
WAYPOINT_MAX_ITER = 30
#: IK waypoints on the insertion axis between the standoff and the port.
AXIS_WAYPOINTS = 3
WAYPOINT_TOL = 1e-5
#: Peak over mean speed of a min-jerk blend (15/8).
MIN_JERK_PEAK = 1.875


def _blend(a: np.ndarray, b: np.ndarray, n: int, robot: Robot, dt_s: float) -> np.ndarray:
    """States from a (included) towards b (excluded), min-jerk in joint space, in at least
    n steps and in as many more as keep every joint within its velocity limit."""
    need = MIN_JERK_PEAK * np.max(np.abs(b - a)[:N_ARM] / robot.velocity_limit[:N_ARM]) / dt_s
    n = max(n, int(np.ceil(need)))
    s, _ = min_jerk(np.arange(n) / n)
    return a + np.outer(s, b - a)


def approach_waypoints(
    robot: Robot,
    scene: Scene,
    geom: PortGeometry,
    x_port: np.ndarray,
    standoff_m: float,
    step_deg: float,
) -> list[np.ndarray]:
    """Arm states [rad] of the replay's approach, from above the patient to x_port.

    Built backwards from the port's reach solution x_port so that the arm's IK branch is
    continuous: the tool retracted ``standoff_m`` along its axis, then turned about the
    torso axis (through the torso's centre at the port's z) towards α = 90° (the top) in
    steps of at most ``step_deg``, each waypoint's IK seeded by the previous one.
    Returned in the forward order, x_port last.
    """
    torso = scene.torso
    centre = torso.center_m + geom.z_m * torso.axis
    tip0 = geom.position_m - standoff_m * geom.direction
    ws = [np.asarray(x_port, dtype=float)]

    def ik(point: np.ndarray, direction: np.ndarray) -> None:
        r = solve_reach_from(
            robot, point, direction, ws[-1][:N_ARM], max_iter=WAYPOINT_MAX_ITER, tol=WAYPOINT_TOL
        )
        ws.append(r.x)

    # Out along the axis in AXIS_WAYPOINTS steps (a joint-space blend between two IK
    # solutions 15 cm apart strays ~7 mm off the axis; 5 cm apart, < 1 mm).
    for k in range(1, AXIS_WAYPOINTS + 1):
        ik(geom.position_m - standoff_m * k / AXIS_WAYPOINTS * geom.direction, geom.direction)
    # Turning by θ about the torso axis takes n(α) to n(α − θ) (torso.normal's sense).
    n_a, n_b = torso.normal(geom.alpha_deg), torso.normal(geom.alpha_deg - 1.0)
    sense = 1.0 if np.cross(n_a, n_b) @ torso.axis >= 0 else -1.0
    total = geom.alpha_deg - 90.0
    n_seg = int(np.ceil(abs(total) / step_deg - 1e-9)) if step_deg > 0 else 0
    for k in range(1, n_seg + 1):
        R = pin.exp3(torso.axis * (sense * np.deg2rad(total * k / n_seg)))
        ik(centre + R @ (tip0 - centre), R @ geom.direction)
    return ws[::-1]


def reach_replay(
    robot: Robot,
    scene: Scene,
    geom: PortGeometry,
    x_port: np.ndarray,
    home_steps: int,
    ready_steps: int,
    standoff_m: float,
    step_deg: float,
    dt_s: float,
) -> np.ndarray:
    """(n, N_DOF) states [rad] of the replayed reach, x_port excluded (the first tracked
    step): home (upright) → SAFE_READY → the approach waypoints → x_port, every segment
    slow enough for the joints' velocity limits (dt_s: the control period [s])."""
    home = np.zeros(N_DOF)
    ready = np.zeros(N_DOF)
    ready[:N_ARM] = SAFE_READY
    ws = approach_waypoints(robot, scene, geom, x_port, standoff_m, step_deg)
    parts = [
        _blend(home, ready, home_steps, robot, dt_s),
        _blend(ready, ws[0], ready_steps, robot, dt_s),
    ]
    n_axis = -(-AXIS_APPROACH_STEPS // AXIS_WAYPOINTS)
    for i in range(len(ws) - 1):
        n = n_axis if i >= len(ws) - 1 - AXIS_WAYPOINTS else ARC_SEGMENT_STEPS
        parts.append(_blend(ws[i], ws[i + 1], n, robot, dt_s))
    return np.vstack(parts)
