"""Whole-robot clearance of one simulated port: the replayed reach and every tracked phase.

:func:`check_clearance` sweeps the whole run (:meth:`.CollisionModel.sweep`) and returns
each link's smallest signed distance [m], its step and its phase; :func:`step_clearance`
gives every link's clearance at every step of a recorded run. Margins
(:func:`link_margins`): the scene's ``safety.clearance_m`` for the arm links and the IGES
motor pack, contact (0) for the tool shaft. Frames: the robot base frame, metres. Why
the shaft is judged by contact, and how the reach is replayed: docs/method.md,
``portopt_core/clearance/check.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .collision import CollisionModel, Contact

#: The links judged by contact only (margin 0), see the module docstring.
CONTACT_ONLY_LINKS = ("iges_shaft",)
#: The tool's own parts: their pose at a port is fixed by the port and the insertion
#: axis (the capsules are round about the tool axis), whatever the arm's posture.
TOOL_LINKS = ("iiwa_flange", "iges_motor_pack", "iges_shaft")
#: The reported minimum of each link is that of checking every step to within
#: SWEEP_TOL_M + SWEEP_REL_TOL × its height above its margin [m] (a link near its margin
#: is known to the mm, one far from it roughly); whether a link comes closer than its
#: margin is decided exactly (:meth:`.CollisionModel.sweep`).
SWEEP_TOL_M = 0.005
SWEEP_REL_TOL = 0.5


def link_margins(cm: CollisionModel, margin_m: float) -> np.ndarray:
    """(n_links,) margin [m] of each link: ``margin_m``, 0 for CONTACT_ONLY_LINKS."""
    return np.array([0.0 if n in CONTACT_ONLY_LINKS else margin_m for n in cm.links])


@dataclass(frozen=True)
class StepClearance:
    """Every link's clearance at every step of a run, and the link nearest its margin.

    Attributes:
        distance_m: (n, n_links) signed distance [m] of each link to the table or the body
            (< 0: inside by that depth); margin_m: (n_links,) each link's margin [m].
        binding: (n,) the link with the smallest distance − margin at each step.
        pair_m: (n, 2, 3) that link's [robot point, obstacle point] [m], world frame;
        obstacle: (n) the obstacle it is nearest.
    """

    distance_m: np.ndarray
    margin_m: np.ndarray
    binding: np.ndarray
    pair_m: np.ndarray
    obstacle: tuple[str, ...]


def step_clearance(
    cm: CollisionModel, q: np.ndarray, port_m: np.ndarray, n_free: int, margin_m: float
) -> StepClearance:
    """Each link's clearance at each of the states q (n, ≥7) [rad] of a recorded run: the
    first ``n_free`` (the reach) without the port, the rest with the port at ``port_m``
    (3,) [m]; margins from ``margin_m`` [m] (:func:`link_margins`). Exact at every step
    (no sweep): for a replay or a report, not for the search."""
    margins = np.asarray(link_margins(cm, margin_m), dtype=float)
    q = np.asarray(q, dtype=float)
    port = np.asarray(port_m, dtype=float)
    n, n_links = len(q), len(margins)
    dist = np.empty((n, n_links))
    pair = np.empty((n, 2, 3))
    binding = np.empty(n, dtype=np.int16)
    obstacle = []
    for i, qi in enumerate(q):
        cs = cm.contacts(qi, None if i < n_free else port)
        d = np.array([c.distance_m for c in cs])
        b = int(np.argmin(d - margins))
        dist[i], binding[i] = d, b
        pair[i, 0], pair[i, 1] = cs[b].robot_point_m, cs[b].obstacle_point_m
        obstacle.append(str(cs[b].obstacle))
    return StepClearance(dist, margins, binding, pair, tuple(obstacle))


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
