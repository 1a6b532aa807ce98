"""Does the tool cross an organ? The organ check of every tracked run.

Every control step of insertion, orientation and cut, the tool inside the body (the shaft
from the port on, the four articulated segments, the tip) is measured against every organ
but the tumour's host: signed distance of the centre line minus ``TOOL_RADIUS_M`` [m] (< 0:
the depth inside). Spheres in closed form (exact); meshes by sphere tracing their distance
grid, exact to ``STEP_M`` (0.5 mm) below 5 mm, to ``REL_STEP`` (10 %) above, plus the grid's
error; beyond the grid's box a lower bound. Deeper than ``safety.organ_tolerance_m`` (2 mm)
makes the port infeasible (a ``displaceable`` organ: a warning). The march and its bound:
docs/method.md, ``sim/organ_check.py`` (and "Organs the tool may not cross").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from .. import numba_cache  # noqa: F401  (a writable cache before any @njit(cache=True))
from ..case.sdf import sample_packed
from .organ_fields import KIND_SPHERE, OrganFields

if TYPE_CHECKING:
    from ..case.scene import Scene

#: The tool's radius [m]: the shaft of ``iges_base.stl`` (4 mm; clearance.geometry).
TOOL_RADIUS_M = 0.004
#: Smallest step [m] of the march along a segment: the check's accuracy near an organ.
STEP_M = 0.0005
#: Relative step beyond STEP_M / REL_STEP (5 mm) from an organ: 10 % of the distance.
REL_STEP = 0.1
#: Sample spacing [m] of the length of tool inside an organ (reported, not judged).
THROUGH_STEP_M = 0.0005

#: Names of the tool's parts: the centre line's segments 0 (shaft) … 4, and its tip.
PART_SHAFT, PART_ARTICULATED, PART_TIP = "tool shaft", "articulated tool", "tool tip"


@njit(cache=True)
def _mesh_value(meta, data, k, box, px, py, pz, sd):
    """A mesh organ's signed distance [m] at p: its grid inside the grid's box, else the
    distance to the mesh's bounding box ``box`` (6,) (a lower bound)."""
    h = meta[k, 3]
    ox, oy, oz = meta[k, 0], meta[k, 1], meta[k, 2]
    hx = ox + (meta[k, 4] - 1.0) * h
    hy = oy + (meta[k, 5] - 1.0) * h
    hz = oz + (meta[k, 6] - 1.0) * h
    if ox <= px <= hx and oy <= py <= hy and oz <= pz <= hz:
        sample_packed(meta, data, k, px, py, pz, sd)
        return sd[0]
    dx = max(box[0] - px, 0.0, px - box[3])
    dy = max(box[1] - py, 0.0, py - box[4])
    dz = max(box[2] - pz, 0.0, pz - box[5])
    return np.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True)
def organ_minima(tool, rcm, seg, check, kind, centre, radius, meta, data, boxes, out):
    """Per organ, the smallest signed distance of the tool inside the body over a run.

    ``tool`` (N, 6, 3): the centre line's vertices per step [m]; ``rcm`` (N, 3): the tool point
    at the port [m], on segment ``seg`` (N,) (the inside part runs from it to the tip).
    ``check`` (k,): organ k checked; ``kind`` (k,): KIND_SPHERE or KIND_MESH; ``centre`` (k,
    3), ``radius`` (k,) [m]: a sphere's; ``meta``, ``data``: the packed grids; ``boxes`` (k,
    6): a mesh's bounds (min xyz, max xyz) [m]. ``out`` (k, 6) is written: min distance [m]
    (centre line; +inf if not checked), step, segment, and the point [m]. A mesh organ is
    marched along the inside part as one path by arc length (docs/method.md,
    ``sim/organ_check.py``).
    """
    n_steps = tool.shape[0]
    n_org = check.shape[0]
    sd = np.empty(4)
    path = np.empty((6, 3))
    cum = np.empty(6)
    for k in range(n_org):
        out[k, 0] = np.inf
        out[k, 1:] = -1.0
    for t in range(n_steps):
        s0 = int(seg[t])
        # The inside part: the port point, then the vertices after its segment.
        nv = 6 - s0
        path[0, 0], path[0, 1], path[0, 2] = rcm[t, 0], rcm[t, 1], rcm[t, 2]
        cum[0] = 0.0
        for i in range(1, nv):
            for r in range(3):
                path[i, r] = tool[t, s0 + i, r]
            dx = path[i, 0] - path[i - 1, 0]
            dy = path[i, 1] - path[i - 1, 1]
            dz = path[i, 2] - path[i - 1, 2]
            cum[i] = cum[i - 1] + np.sqrt(dx * dx + dy * dy + dz * dz)
        total = cum[nv - 1]
        for k in range(n_org):
            if not check[k]:
                continue
            m = out[k, 0]
            if kind[k] == KIND_SPHERE:
                cx, cy, cz = centre[k, 0], centre[k, 1], centre[k, 2]
                for i in range(nv - 1):
                    ax, ay, az = path[i, 0], path[i, 1], path[i, 2]
                    ux = path[i + 1, 0] - ax
                    uy = path[i + 1, 1] - ay
                    uz = path[i + 1, 2] - az
                    L2 = ux * ux + uy * uy + uz * uz
                    u = 0.0
                    if L2 > 0.0:
                        u = ((cx - ax) * ux + (cy - ay) * uy + (cz - az) * uz) / L2
                        u = min(1.0, max(0.0, u))
                    px, py, pz = ax + u * ux, ay + u * uy, az + u * uz
                    v = np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2) - radius[k]
                    if v < m:
                        m = v
                        out[k, 0], out[k, 1], out[k, 2] = v, t, s0 + i
                        out[k, 3], out[k, 4], out[k, 5] = px, py, pz
                continue
            d = 0.0
            i = 0
            while True:
                while i < nv - 2 and d > cum[i + 1]:
                    i += 1
                L = cum[i + 1] - cum[i]
                u = 0.0 if L <= 0.0 else min(1.0, (d - cum[i]) / L)
                px = path[i, 0] + u * (path[i + 1, 0] - path[i, 0])
                py = path[i, 1] + u * (path[i + 1, 1] - path[i, 1])
                pz = path[i, 2] + u * (path[i + 1, 2] - path[i, 2])
                v = _mesh_value(meta, data, k, boxes[k], px, py, pz, sd)
                if v < m:
                    m = v
                    out[k, 0], out[k, 1], out[k, 2] = v, t, s0 + i
                    out[k, 3], out[k, 4], out[k, 5] = px, py, pz
                if d >= total:
                    break
                d = min(total, d + max(v - m, 0.0) + max(STEP_M, REL_STEP * v))


@dataclass(frozen=True)
class OrganApproach:
    """One organ's closest approach by the tool over a run.

    Attributes:
        name: the organ; displaceable: bowel that the surgeon may retract.
        clearance_m: the tool surface's smallest signed distance to it [m] (< 0: inside by
            that depth); step: the tracked step (0 = start of insertion) where it is least;
            phase: insert, orient or cut; part: which part of the tool (PART_*);
            point_m: the tool's centre-line point there [m]; through_m: the length of tool
            inside the organ at that step [m].
    """

    name: str
    displaceable: bool
    clearance_m: float
    step: int
    phase: str
    part: str
    point_m: tuple[float, float, float]
    through_m: float

    def to_dict(self) -> dict[str, object]:
        return {
            "name": self.name,
            "displaceable": self.displaceable,
            "clearance_m": self.clearance_m,
            "step": self.step,
            "phase": self.phase,
            "part": self.part,
            "point_m": list(self.point_m),
            "through_m": self.through_m,
        }


@dataclass(frozen=True)
class OrganCheck:
    """The organ check of one run.

    Attributes:
        organs: every checked organ's closest approach (the scene's order).
        tolerance_m: how deep [m] the tool may go into a non-displaceable organ.
        dt_s: control period [s]; step_offset: steps before the tracked phases in the
            run's timeline (the replayed reach), so that times match the replay's.
    """

    organs: tuple[OrganApproach, ...]
    tolerance_m: float
    dt_s: float
    step_offset: int

    def crossed(self, displaceable: bool) -> list[OrganApproach]:
        """The organs (displaceable or not) the tool goes deeper into than the tolerance."""
        return [
            o for o in self.organs
            if o.displaceable == displaceable and o.clearance_m < -self.tolerance_m
        ]  # fmt: skip

    @property
    def binding(self) -> OrganApproach | None:
        """The organ that makes the port infeasible (the deepest), else the nearest
        non-displaceable one, else the nearest (None: no organ checked)."""
        hard = self.crossed(False)
        pool = hard or [o for o in self.organs if not o.displaceable] or list(self.organs)
        return min(pool, key=lambda o: o.clearance_m) if pool else None

    @property
    def min_m(self) -> float | None:
        """``metrics.organ_clearance_m``: the binding organ's clearance [m]."""
        b = self.binding
        return None if b is None else b.clearance_m

    @property
    def violated(self) -> bool:
        return bool(self.crossed(False))

    def describe(self, o: OrganApproach) -> str:
        """'tool shaft passes 4.9 cm through the liver (1.8 cm deep) at t = …'."""
        step = o.step + self.step_offset
        tag = " (displaceable)" if o.displaceable else ""
        return (
            f"{o.part} passes {o.through_m * 100:.1f} cm through the {o.name}{tag} "
            f"({-o.clearance_m * 100:.1f} cm deep; tolerance {self.tolerance_m * 1e3:g} mm) "
            f"at t = {step * self.dt_s:.2f} s, step {step} ({o.phase})"
        )

    def reason(self) -> str:
        """The infeasibility reason (empty when not violated)."""
        b = self.binding
        return self.describe(b) if b is not None and self.violated else ""

    def warnings(self) -> list[str]:
        """One line per displaceable organ the tool crosses."""
        return [self.describe(o) for o in self.crossed(True)]

    def to_dict(self) -> dict[str, object]:
        b = self.binding
        return {
            "min_m": self.min_m,
            "organ": None if b is None else b.name,
            "tolerance_m": self.tolerance_m,
            "tool_radius_m": TOOL_RADIUS_M,
            "step_offset": self.step_offset,
            "organs": [o.to_dict() for o in self.organs],
        }


def checked_organs(scene: Scene) -> np.ndarray:
    """(k,) bool: the organs the tool is checked against (all but the tumour's host)."""
    return np.array([not o.hosts_tumor for o in scene.organs], dtype=np.bool_)


def mesh_boxes(scene: Scene) -> np.ndarray:
    """(k, 6) each mesh organ's bounds [m] (min xyz, max xyz; zeros for a sphere)."""
    out = np.zeros((len(scene.organs), 6))
    for i, o in enumerate(scene.organs):
        b = getattr(o, "bounds_m", None)
        if b is not None:
            out[i] = np.asarray(b).ravel()
    return out


def _values(fields: OrganFields, k: int, points: np.ndarray) -> np.ndarray:
    """Organ k's signed distance [m] at points (n, 3) (centre-line values, as the march)."""
    if fields.kind[k] == KIND_SPHERE:
        return np.linalg.norm(points - fields.center[k], axis=1) - fields.delta[k]
    # The grid's own vectorised sampler (SdfGrid.sample, the kernel's numpy twin): inside
    # its box the march's values; beyond it (>= 6 cm from the organ) both are positive,
    # so the length inside the organ is the same.
    grid = fields.grids[k]
    assert grid is not None
    return grid.sample(points)[0]


def _inside_polyline(tool: np.ndarray, rcm: np.ndarray, seg: int) -> np.ndarray:
    """Vertices of the part of the centre line inside the body: rcm, then seg+1 … tip."""
    return np.vstack([rcm, tool[seg + 1 :]])


def through_length(
    fields: OrganFields, k: int, box: np.ndarray, line: np.ndarray, radius_m: float
) -> float:
    """Length [m] of the polyline ``line`` whose tool surface is inside organ k (sampled
    every THROUGH_STEP_M)."""
    total = 0.0
    for a, b in zip(line[:-1], line[1:], strict=True):
        L = float(np.linalg.norm(b - a))
        n = max(1, int(np.ceil(L / THROUGH_STEP_M)))
        mids = a + (b - a) * ((np.arange(n) + 0.5) / n)[:, None]
        total += L / n * int(np.count_nonzero(_values(fields, k, mids) < radius_m))
    return total


def check_organs(
    scene: Scene,
    fields: OrganFields,
    tool: np.ndarray,
    rcm: np.ndarray,
    seg: np.ndarray,
    phases: list[tuple[str, int, int]],
    dt_s: float,
    step_offset: int,
    boxes: np.ndarray | None = None,
) -> OrganCheck:
    """The organ check of a tracked run (N steps: tool (N, 6, 3), rcm (N, 3) [m], seg (N,));
    ``phases`` over the tracked steps (0 = start of insertion)."""
    check = checked_organs(scene)
    boxes = mesh_boxes(scene) if boxes is None else boxes
    out = np.empty((len(check), 6))
    organ_minima(
        np.ascontiguousarray(tool), np.ascontiguousarray(rcm), np.asarray(seg, np.int64),
        check, fields.kind, fields.center, fields.delta, fields.grid_meta, fields.grid_data,
        boxes, out,
    )  # fmt: skip
    approaches = []
    for k, o in enumerate(scene.organs):
        if not check[k] or not np.isfinite(out[k, 0]):
            continue
        step, s = int(out[k, 1]), int(out[k, 2])
        point = out[k, 3:6]
        clearance = float(out[k, 0]) - TOOL_RADIUS_M
        if s == 0:
            part = PART_SHAFT
        elif s == 4 and np.allclose(point, tool[step, 5], atol=1e-9):
            part = PART_TIP
        else:
            part = PART_ARTICULATED
        through = 0.0
        if clearance < 0.0:
            line = _inside_polyline(tool[step], rcm[step], int(seg[step]))
            through = through_length(fields, k, boxes[k], line, TOOL_RADIUS_M)
        phase = next((n for n, a, b in phases if a <= step < b), phases[-1][0])
        approaches.append(
            OrganApproach(
                o.name,
                bool(getattr(o, "displaceable", False)),
                clearance,
                step,
                phase,
                part,
                (float(point[0]), float(point[1]), float(point[2])),
                through,
            )  # fmt: skip
        )
    return OrganCheck(tuple(approaches), scene.safety.organ_tolerance_m, dt_s, step_offset)
