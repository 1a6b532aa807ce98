"""Whole-robot clearance of one simulated port: the replayed reach and every tracked phase.

:func:`reach_replay` is the reach motion as it is replayed (and checked): home → the
safe ready posture → above the patient at the port's z → round the torso, the tool
pointing at the torso axis :data:`~ControllerConfig.approach_standoff_m` outside the
port's circle → straight in along the insertion axis to the port. The paper's reach is
not scored; it used to be a joint-space blend home → the IK seed → the port, and three of
the four IK seeds park the tool tip inside the torso, so that blend swept the shaft
through the body for every port. The tracked phases (insert, orient, cut) are the
controller's own states.

:func:`check_clearance` sweeps the whole run (:meth:`.CollisionModel.sweep`, every
``clearance_every``-th step with the swept-capsule bound between checks) and returns
each link's smallest signed distance, its step and its phase. Margins
(:func:`link_margins`): the scene's ``safety.clearance_m`` for the arm links and the
IGES motor pack; the tool shaft is judged by contact (margin 0): it is thin, it runs
into the port by design (its last :data:`~.collision.PORT_EXCLUSION_M` before the port
are left out) and at flat ports it lies along the skin a few cm off it, which no margin
of the arm's size can allow.

Frames: everything is in the scene's world frame (the robot base frame), metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .collision import CollisionModel, Contact
from .reach import READY_POSTURES, solve_reach_from
from .robot import N_ARM, N_DOF, Robot
from .task_plan import PortGeometry, min_jerk

if TYPE_CHECKING:
    from .scene import Scene

#: The ready posture of the replay [rad] (tool pointing down over the patient's front,
#: the arm upright behind it): the one of READY_POSTURES that clears the table and body
#: (13 cm, the arm base to the table; tests/test_clearance_runs.py).
SAFE_READY = READY_POSTURES[1]
#: The links judged by contact only (margin 0), see the module docstring.
CONTACT_ONLY_LINKS = ("iges_shaft",)
#: The tool's own parts: their pose at a port is fixed by the port and the insertion
#: axis (the capsules are round about the tool axis), whatever the arm's posture.
TOOL_LINKS = ("iiwa_flange", "iges_motor_pack", "iges_shaft")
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
#: The reported minimum of each link is that of checking every step to within
#: SWEEP_TOL_M + SWEEP_REL_TOL × its height above its margin [m] (a link near its margin
#: is known to the mm, one far from it roughly); whether a link comes closer than its
#: margin is decided exactly (:meth:`.CollisionModel.sweep`).
SWEEP_TOL_M = 0.005
SWEEP_REL_TOL = 0.5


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


def link_margins(cm: CollisionModel, margin_m: float) -> np.ndarray:
    """(n_links,) margin [m] of each link: ``margin_m``, 0 for CONTACT_ONLY_LINKS."""
    return np.array([0.0 if n in CONTACT_ONLY_LINKS else margin_m for n in cm.links])


@dataclass(frozen=True)
class LinkClearance:
    """One link's closest approach over a run.

    Attributes:
        link / label: its id and its name for a surgeon. min_m: smallest signed distance
        [m] (< 0: inside the obstacle by that depth); margin_m: its margin [m]; step: the
        step of the run (0 = the start of the replayed reach); phase: reach, insert,
        orient or cut.
    """

    link: str
    label: str
    min_m: float
    margin_m: float
    step: int
    phase: str

    def to_dict(self) -> dict[str, object]:
        return {
            "link": self.link,
            "label": self.label,
            "min_m": self.min_m,
            "margin_m": self.margin_m,
            "step": self.step,
            "phase": self.phase,
        }


@dataclass(frozen=True)
class Clearance:
    """The robot's clearance over one run.

    Attributes:
        links: per link (CollisionModel.links order).
        binding: the link closest to (or furthest below) its margin.
        contact: the binding link's closest pair at its step.
        dt_s: control period [s]; evaluated / n_steps: steps at which some clearance was
        computed, and the run's steps.
    """

    links: tuple[LinkClearance, ...]
    binding: LinkClearance
    contact: Contact
    dt_s: float
    evaluated: int
    n_steps: int

    @property
    def min_m(self) -> float:
        """The binding link's smallest signed distance [m] (``metrics.clearance_m``)."""
        return self.binding.min_m

    @property
    def violated(self) -> bool:
        """Whether some link comes closer than its margin."""
        return self.binding.min_m < self.binding.margin_m

    @property
    def arm_bound(self) -> bool:
        """Whether the binding link is an arm link (another arm posture may clear it)."""
        return self.binding.link not in TOOL_LINKS

    def reason(self) -> str:
        """The infeasibility reason, naming the link, the obstacle, the depth and the step."""
        b, c = self.binding, self.contact
        where = f"at t = {b.step * self.dt_s:.2f} s, step {b.step} ({b.phase})"
        if b.min_m < 0:
            return f"{b.label} comes {-b.min_m * 100:.1f} cm inside the {c.obstacle} {where}"
        return (
            f"{b.label} comes within {b.min_m * 100:.1f} cm of the {c.obstacle} (margin "
            f"{b.margin_m * 100:g} cm) {where}"
        )

    def to_dict(self) -> dict[str, object]:
        return {
            "min_m": self.min_m,
            "link": self.binding.label,
            "obstacle": self.contact.obstacle,
            "part": self.contact.part,
            "step": self.binding.step,
            "t_s": self.binding.step * self.dt_s,
            "phase": self.binding.phase,
            "robot_point_m": [float(v) for v in self.contact.robot_point_m],
            "obstacle_point_m": [float(v) for v in self.contact.obstacle_point_m],
            "evaluated_steps": self.evaluated,
            "links": [lc.to_dict() for lc in self.links],
        }


def collides(summary: dict[str, object]) -> bool:
    """Whether a port summary (search JSON) is infeasible because the robot comes closer
    than its margin to the table or the body (its ``clearance`` block says so)."""
    c = summary.get("clearance")
    if summary.get("feasible") or not isinstance(c, dict):
        return False
    return any(lc["min_m"] < lc["margin_m"] for lc in c.get("links", []))


def phase_of(step: int, phases: list[tuple[str, int, int]]) -> str:
    """The phase holding ``step`` of a run ((name, start, end) ranges, end exclusive)."""
    for name, a, b in phases:
        if a <= step < b:
            return name
    return phases[-1][0]


def check_clearance(
    cm: CollisionModel,
    xs: np.ndarray,
    port_m: np.ndarray,
    n_free: int,
    phases: list[tuple[str, int, int]],
    dt_s: float,
    margins: np.ndarray,
    every: int,
) -> Clearance:
    """Sweep a run's states xs (n, ≥7) [rad] (the arm's 7 are used): the first ``n_free``
    (the reach) without the port, the rest with it; phases over the same steps."""
    sw = cm.sweep(
        xs, port_m, n_free, every=every, refine_below_m=margins, tolerance_m=SWEEP_TOL_M,
        rel_tolerance=SWEEP_REL_TOL,
    )  # fmt: skip
    links = tuple(
        LinkClearance(
            cm.links[i],
            cm.labels[i],
            float(sw.min_m[i]),
            float(margins[i]),
            int(sw.step[i]),
            phase_of(int(sw.step[i]), phases),
        )  # fmt: skip
        for i in range(len(cm.links))
    )
    b = int(np.argmin(sw.min_m - margins))
    step = links[b].step
    q = np.asarray(xs[step], dtype=float)
    contact = cm.link_contact(q, None if step < n_free else port_m, b)
    return Clearance(links, links[b], contact, dt_s, sw.n_evaluated, len(xs))
