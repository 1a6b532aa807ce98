"""The avoidance rows of one control step in compiled code: the fast path's dampers.

The same rows as :meth:`.simulate.Simulator.avoidance_rows` (the reference path, coal's
distances), from :mod:`portopt_core.clearance.distances`' compiled distances: each moving
arm capsule nearer than the influence distance d_i to the table box or the body grid
gives one row ṅ·J_p q̇ ≥ min(−k_pos (d − d_s), escape), n the normal at its witness
point p on the capsule's axis (ḋ = n·ṗ there), J_p that point's Jacobian; d_s the
clearance (the shaft: contact) plus the buffer. World = the scene's robot base frame,
metres; q̇ in the state's rates (the arm's joints and the IGES motors).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from .. import numba_cache
from ..clearance import distances as distances_module
from ..clearance.collision import OBSTACLE_BODY, OBSTACLE_SKIN, OBSTACLE_TABLE
from ..clearance.distances import OBSTACLE_TABLE_BOX, ArmDistances, arm_capsule_distances
from .step_kernel import N, point_jacobian_into

if TYPE_CHECKING:
    from ..clearance.collision import CollisionModel

#: Most rows in one step (one per moving capsule; the default robot has 11).
MAX_ROWS = 16
#: Layout of :func:`rows`' parameters: clearance d_s [m], band d_i − d_s [m], k_pos [1/s],
#: buffer [m], escape [m/s].
P_CLEAR, P_BAND, P_KPOS, P_BUFFER, P_ESCAPE = 0, 1, 2, 3, 4
#: Per-row record after A and b: the capsule's index, its obstacle, its distance d [m].
INFO_WIDTH = 3

numba_cache.drop_stale_cache(
    Path(__file__), [Path(distances_module.__file__), Path(__file__).with_name("step_kernel.py")]
)


@njit(cache=True)
def rows(
    q, J, Lu, placements, H, caps, joint, ends, radius, shaft, shaft_a, shaft_u, shaft_len,
    port, box_c, box_R, box_half, meta, data, step, prm, out, A, b, info,
):  # pragma: no cover - compiled  # fmt: skip
    """Write the step's rows into A (MAX_ROWS×12) and b (MAX_ROWS,), each row's capsule,
    obstacle and d into info (MAX_ROWS, 3); returns how many (0: the step has none).

    q (12,) joint angles [rad] (the arm's first 7 place the capsules), J pinocchio's
    WORLD-frame joint Jacobian (6×12) at q, Lu the motor map's Jacobian; the capsule
    arrays as :func:`.distances.arm_capsule_distances` takes them; prm as P_* says.
    """
    d_clear, band, k_pos, buf, escape = prm[0], prm[1], prm[2], prm[3], prm[4]
    s_end = arm_capsule_distances(
        q[:7], placements, H, caps, joint, ends, radius, shaft, shaft_a, shaft_u, shaft_len,
        port, True, box_c, box_R, box_half, meta, data, 0, step, out, d_clear + band,
    )  # fmt: skip
    Jp = np.empty((3, N))
    Ja = np.empty((3, N))
    Jb = np.empty((3, N))
    e = np.empty(3)
    m = 0
    for n in caps:
        o = 0 if out[n, 0, 0] <= out[n, 1, 0] else 1
        w = out[n, o]
        d = w[0]
        d_s = 0.0 if n == shaft else d_clear
        if not d < d_s + band or m == MAX_ROWS:
            continue
        p, nv = w[1:4], w[4:7]
        point_jacobian_into(J, Lu, joint[n], p, Jp)
        for c in range(N):
            A[m, c] = nv[0] * Jp[0, c] + nv[1] * Jp[1, c] + nv[2] * Jp[2, c]
        if n == shaft and s_end > 1e-9 and s_end < shaft_len - 1e-9 and w[7] >= 1.0 - 1e-6 / s_end:
            # The shaft's capsule ends PORT_EXCLUSION_M before the port, not at a point of
            # the tool: its end slides along u at ṡ = (port − a)ᵀ(J_{a+u} − J_a) q̇ − uᵀJ_a q̇
            # (a the flange end; as Simulator._shaft_end_term), and ḋ gains (n·u) ṡ.
            M = H[joint[n]]
            a = np.empty(3)
            u = np.empty(3)
            for i in range(3):
                a[i] = M[i, 3] + M[i, 0] * shaft_a[0] + M[i, 1] * shaft_a[1] + M[i, 2] * shaft_a[2]
                u[i] = M[i, 0] * shaft_u[0] + M[i, 1] * shaft_u[1] + M[i, 2] * shaft_u[2]
            point_jacobian_into(J, Lu, joint[n], a, Ja)
            for i in range(3):
                e[i] = a[i] + u[i]
            point_jacobian_into(J, Lu, joint[n], e, Jb)
            nu = nv[0] * u[0] + nv[1] * u[1] + nv[2] * u[2]
            for c in range(N):
                s_dot = 0.0
                for i in range(3):
                    s_dot += (port[i] - a[i]) * (Jb[i, c] - Ja[i, c]) - u[i] * Ja[i, c]
                A[m, c] += nu * s_dot
        b[m] = min(-k_pos * (d - (d_s + buf)), escape)
        info[m, 0] = n
        info[m, 1] = o
        info[m, 2] = d
        m += 1
    return m


class AvoidanceKernel:
    """The compiled rows of one Simulator: its capsules' arrays, its grids and buffers.

    Args:
        cm: the Simulator's collision model (its capsules, table, body or skin).
        clearance_m, influence_m: d_s and d_i [m] (the scene's ``safety``).
        k_pos [1/s], buffer_m [m], escape_mps [m/s]: as the reference rows take them.
    Not thread-safe (its buffers): one per Simulator, like the model.
    """

    def __init__(
        self, cm: CollisionModel, clearance_m: float, influence_m: float, k_pos: float,
        buffer_m: float, escape_mps: float,
    ) -> None:  # fmt: skip
        self.distances = ArmDistances(cm)
        dist = self.distances
        self.cm = cm
        self.prm = np.array(
            [clearance_m, influence_m - clearance_m, k_pos, buffer_m, escape_mps], dtype=float
        )
        self._caps = dist.rows
        self._body = OBSTACLE_SKIN if cm.scene.skin is not None else OBSTACLE_BODY
        self.A = np.zeros((MAX_ROWS, N))
        self.b = np.zeros(MAX_ROWS)
        self.info = np.zeros((MAX_ROWS, INFO_WIDTH))
        if len(self._caps) > MAX_ROWS:
            raise RuntimeError(f"{len(self._caps)} moving capsules; the rows hold {MAX_ROWS}")

    def __call__(self, q: np.ndarray, J: np.ndarray, Lu: np.ndarray, port: np.ndarray) -> int:
        """The rows at joint angles q (12,) [rad] with Jacobian J (pinocchio's data.J at q),
        motor map Jacobian Lu, port (3,) [m]: how many (in :attr:`A`, :attr:`b`)."""
        d = self.distances
        return rows(
            q, J, Lu, d.placements, d.H, self._caps, d.joint, d.ends, d.radius, d.shaft,
            d.shaft_a, d.shaft_u, d.shaft_len, port, d.box_c, d.box_R, d.box_half, d.meta,
            d.data, d.step_m, self.prm, d.out, self.A, self.b, self.info,
        )  # fmt: skip

    def binding(self, m: int) -> str:
        """The closest of the last call's m rows in words, as the reference names it."""
        if m == 0:
            return ""
        info = self.info[:m]
        shaft = self.distances.shaft
        margin = [d - (0.0 if int(n) == shaft else self.prm[P_CLEAR]) for n, _, d in info]
        n, o, d = info[int(np.argmin(margin))]
        obstacle = OBSTACLE_TABLE if int(o) == OBSTACLE_TABLE_BOX else self._body
        return f"{self.cm.labels[int(n)]} {d * 100:.1f} cm from the {obstacle}"
