"""Compiled (numba) arithmetic of one control step: the fast path of :mod:`.simulate`.

The reference path's mathematics (``ControllerConfig(implementation="reference")``, which
tests compare it with). Pinocchio evaluates the kinematics (joint placements, the
WORLD-frame Jacobian ``data.J``); everything else is one compiled call, :func:`step`:
:func:`stage_tasks`, level 1's QP (daqp's C entry, :func:`.daqp_c.quadprog`),
:func:`stage_level2` and its QP, :func:`stage_level3` and its QP, :func:`stage_finish`.
Units m, rad, s; Jacobians with respect to x = [q_arm, θ_motors]. Pinocchio joint ids (id j
drives velocity column j − 1): 7 iiwa_joint_7 (the shaft), 8 roll, 9 elbow 1, 10 elbow 2,
11 wrist (the tip frame's parent), 12 jaws. The stages: docs/method.md, ``sim/step_kernel.py``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from .. import numba_cache  # noqa: F401  (a writable cache before any @njit(cache=True))
from ..case.sdf import sample_packed
from . import (
    daqp_c,
)

#: Null-space rank tolerance on singular values (as in :mod:`.hqp`).
RANK_TOL = 1e-10
#: Singular values at or below this make δ zero (as in :mod:`.scores`).
SINGULAR_TOL = 1e-9

N = 12
N_ARM = 7
N_SHAFT = 28
POSTURE = (8, 9, 10)
#: Joint owning each of the 34 tool points (28 shaft points, roll … jaws, tip).
POINT_JOINT = np.array([7] * N_SHAFT + [8, 9, 10, 11, 12, 11], dtype=np.int64)
#: Joint owning each of the 5 segments of the tool's centre line.
SEGMENT_JOINT = np.array([7, 8, 9, 10, 11], dtype=np.int64)
#: Record columns after the scores: the centre line's 6 vertices (18) [m] and the index
#: of the segment at the port (1), see :func:`record_layout`.
TOOL_COLUMNS = 19


@njit(cache=True)
def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _cross(a, b, out):
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def log3(R):
    """Rotation vector (3,) [rad] of rotation matrix R (the inverse of Rodrigues' formula).

    Same result as ``pinocchio.log3`` (tested), including near 0 and near π.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = min(1.0, max(-1.0, 0.5 * (tr - 1.0)))
    th = np.arccos(c)
    w = np.empty(3)
    w[0] = 0.5 * (R[2, 1] - R[1, 2])
    w[1] = 0.5 * (R[0, 2] - R[2, 0])
    w[2] = 0.5 * (R[1, 0] - R[0, 1])
    if th < 1e-4:
        # θ/sin θ = 1 + θ²/6 + O(θ⁴)
        return w * (1.0 + th * th / 6.0)
    if th < np.pi - 1e-3:
        return w * (th / np.sin(th))
    # Near π, sin θ → 0: take the axis from the symmetric part, its sign from w.
    a = np.empty(3)
    for i in range(3):
        a[i] = np.sqrt(max(0.0, (R[i, i] - c) / (1.0 - c)))
    k = 0
    for i in range(1, 3):
        if a[i] > a[k]:
            k = i
    # Off-diagonal sums fix the relative signs: R_ij + R_ji = 2(1 − c) a_i a_j.
    for i in range(3):
        if i != k:
            a[i] = (R[i, k] + R[k, i]) / (2.0 * (1.0 - c) * a[k])
    if a[0] * w[0] + a[1] * w[1] + a[2] * w[2] < 0.0:
        a = -a
    return th * a / np.sqrt(a[0] ** 2 + a[1] ** 2 + a[2] ** 2)


@njit(cache=True)
def _mul44(A, B, out):
    """out = A·B for 4×4 homogeneous transforms (scalar loops: no BLAS call overhead)."""
    for i in range(3):
        for j in range(4):
            acc = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
            out[i, j] = acc + A[i, 3] if j == 3 else acc
    out[3, 0] = 0.0
    out[3, 1] = 0.0
    out[3, 2] = 0.0
    out[3, 3] = 1.0


@njit(cache=True)
def iges_chain(M7, q, placements, axes, out):
    """World placements (5, 4, 4) of joints 8–12 (roll … jaws) from joint 7's, M7.

    out[k] = out[k−1]·placements[k]·Rot(axis_k, q[7 + k]) with axes 0/1/2 = x/y/z —
    the same product pinocchio's forward kinematics forms (tested against data.oMi);
    done here so that one placement, not six, crosses from pinocchio to Python per step.
    """
    T = np.empty((4, 4))
    Rq = np.eye(4)
    prev = M7
    for k in range(5):
        _mul44(prev, placements[k], T)
        c, s = np.cos(q[N_ARM + k]), np.sin(q[N_ARM + k])
        Rq[:3, :3] = 0.0
        a = axes[k]
        i1, i2 = (a + 1) % 3, (a + 2) % 3
        Rq[a, a] = 1.0
        Rq[i1, i1] = c
        Rq[i2, i2] = c
        Rq[i1, i2] = -s
        Rq[i2, i1] = s
        _mul44(T, Rq, out[k])
        prev = out[k]


@njit(cache=True)
def _perp_basis(u):
    """3×2 orthonormal basis perpendicular to unit u (the same choice as reach._perp_basis)."""
    a = np.zeros(3)
    if abs(u[0]) < 0.9:
        a[0] = 1.0
    else:
        a[1] = 1.0
    e1 = np.empty(3)
    _cross(u, a, e1)
    e1 /= np.sqrt(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2)
    e2 = np.empty(3)
    _cross(u, e1, e2)
    Nb = np.empty((3, 2))
    Nb[:, 0] = e1
    Nb[:, 1] = e2
    return Nb


@njit(cache=True)
def _point_jacobian(J, Lu, joint, p):
    """3×12 Jacobian (w.r.t. the state) of world point p [m] rigidly attached to ``joint``.

    J is pinocchio's WORLD-frame joint Jacobian: column c holds (v_O, ω) of joint c + 1,
    v_O the velocity of the point at the world origin, so a point moves with v_O + ω × p.
    Joints after ``joint`` do not move it; the motor columns are then mixed by L.
    """
    Jq = np.zeros((3, N))
    point_jacobian_into(J, Lu, joint, p, Jq)
    return Jq


@njit(cache=True)
def point_jacobian_into(J, Lu, joint, p, out):
    """:func:`_point_jacobian` written into out (3×12): the same numbers, no allocation."""
    for c in range(joint):
        wx, wy, wz = J[3, c], J[4, c], J[5, c]
        out[0, c] = J[0, c] + wy * p[2] - wz * p[1]
        out[1, c] = J[1, c] + wz * p[0] - wx * p[2]
        out[2, c] = J[2, c] + wx * p[1] - wy * p[0]
    for c in range(joint, N):
        out[0, c] = 0.0
        out[1, c] = 0.0
        out[2, c] = 0.0
    if joint > N_ARM:
        _mix_motor_columns(out, Lu)


@njit(cache=True)
def _mix_motor_columns(Jr, Lu):
    """In place: the motor columns of rows Jr become J_q[:, 7:] · L (chain rule to θ_u)."""
    tmp = np.empty(N - N_ARM)
    for i in range(Jr.shape[0]):
        for a in range(N - N_ARM):
            acc = 0.0
            for b in range(N - N_ARM):
                acc += Jr[i, N_ARM + b] * Lu[b, a]
            tmp[a] = acc
        Jr[i, N_ARM:] = tmp


@njit(cache=True)
def _point_joint(i):
    """POINT_JOINT[i] without a global array (numba re-reads those on every call)."""
    if i < N_SHAFT:
        return 7
    if i < N_SHAFT + 5:
        return 8 + i - N_SHAFT
    return 11


@njit(cache=True)
def _null_space_svd(A):
    """Orthonormal basis (12×m) of the null space of A, rank from singular values > RANK_TOL."""
    _, s, Vt = np.linalg.svd(A)
    rank = 0
    for v in s:
        if v > RANK_TOL:
            rank += 1
    return np.ascontiguousarray(Vt[rank:].T)


@njit(cache=True)
def _qrcp_rows(Wt):
    """Householder QR with column pivoting of W = Wtᵀ (n×m, m ≤ n), given as its rows
    Wt (m×n, C order), which it overwrites.

    Returns (V, beta, r): Q = H₁…H_m with H_k = I − beta_k v_k v_kᵀ (v_k = row k of V,
    zero before entry k) and r = |diag(R)|, non-increasing. Pivoting (the remaining
    column of largest norm first) makes the QR rank revealing: a rank-k W gives
    round-off-sized r after entry k. Written out because on these tiny matrices
    LAPACK's fixed cost dominates (an SVD of 8×12 from numba: ~12 µs; this: ~1 µs).
    W's columns are Wt's rows so that every inner loop runs along memory (and no
    transposed copy is made); the operations and their order are those of the
    column-major form.
    """
    m, n = Wt.shape
    buf = np.zeros(m * n + 2 * m)  # V, beta, r in one allocation
    V = buf[: m * n].reshape((m, n))
    beta = buf[m * n : m * n + m]
    r = buf[m * n + m :]
    for k in range(m):
        best, jb = -1.0, k
        for j in range(k, m):
            nj = 0.0
            for i in range(k, n):
                nj += Wt[j, i] * Wt[j, i]
            if nj > best:
                best, jb = nj, j
        if jb != k:
            for i in range(n):
                tmp = Wt[k, i]
                Wt[k, i] = Wt[jb, i]
                Wt[jb, i] = tmp
        normx = np.sqrt(best)
        r[k] = normx
        if normx == 0.0:
            continue
        alpha = -normx if Wt[k, k] >= 0.0 else normx
        for i in range(k, n):
            V[k, i] = Wt[k, i]
        V[k, k] -= alpha
        vv = 0.0
        for i in range(k, n):
            vv += V[k, i] * V[k, i]
        beta[k] = 2.0 / vv
        for j in range(k + 1, m):
            sj = 0.0
            for i in range(k, n):
                sj += V[k, i] * Wt[j, i]
            sj *= beta[k]
            for i in range(k, n):
                Wt[j, i] -= sj * V[k, i]
    return V, beta, r


@njit(cache=True)
def _q_columns(V, beta, first, count):
    """Columns first … first+count−1 of Q = H₁…H_m (see :func:`_qrcp_rows`), as n×count."""
    m, n = V.shape
    Q = np.zeros((n, count))
    for c in range(count):
        Q[first + c, c] = 1.0
    for k in range(m - 1, -1, -1):
        if beta[k] == 0.0:
            continue
        for c in range(count):
            s = 0.0
            for i in range(k, n):
                s += V[k, i] * Q[i, c]
            s *= beta[k]
            for i in range(k, n):
                Q[i, c] -= s * V[k, i]
    return Q


@njit(cache=True)
def _null_space(A):
    """Orthonormal basis (n×(n−rank)) of the null space of A (m×n, m ≤ n).

    Q's last columns from the pivoted QR of Aᵀ. The rank counts pivots > RANK_TOL,
    the reference's rule for singular values; pivots and singular values are not the
    same numbers, so a pivot anywhere in [1e-12, 1e-6] (where the two rules could
    disagree) hands the decision to the SVD. Regular and exactly singular tasks never
    come near that band.
    """
    m, n = A.shape
    V, beta, r = _qrcp_rows(A.copy())
    rank = 0
    for k in range(m):
        if 1e-12 <= r[k] <= 1e-6:
            return _null_space_svd(A)
        if r[k] > RANK_TOL:
            rank += 1
    return _q_columns(V, beta, rank, n - rank)


@njit(cache=True)
def _dexterity(J1, J2, pen):
    """δ_t = (det(J1 J1ᵀ)·det(J2 P1 J2ᵀ))^(1/12), columns scaled by the penalty (see metrics).

    Both determinants are squared products of the R diagonal of a pivoted QR: of J1ᵀ,
    then of (J2 P1)ᵀ with J2 P1 = J2 − (J2 V)Vᵀ, V = Q's first columns (an orthonormal
    basis of J1's rows). Gram matrices would be cheaper still but cannot resolve a
    singular value below ~1e-8 (eigenvalue errors ~eps·‖J‖²), and the 1/12 root turns
    that into δ ≈ 0.002 where it is 0. δ is 0 when a pivot is ≤ SINGULAR_TOL (the
    reference: a singular value ≤ SINGULAR_TOL).
    """
    n = J1.shape[1]
    J1s = J1 * pen
    J2s = J2 * pen
    m1 = J1s.shape[0]
    V, beta, r1 = _qrcp_rows(J1s)  # J1s, J2P1: new arrays, free to overwrite
    log_det = 0.0
    for v in r1:
        if v <= SINGULAR_TOL:
            return 0.0
        log_det += 2.0 * np.log(v)
    Q1 = _q_columns(V, beta, 0, m1)
    J2P1 = J2s - (J2s @ Q1) @ Q1.T
    _, _, r2 = _qrcp_rows(J2P1)
    for v in r2:
        if v <= SINGULAR_TOL:
            return 0.0
        log_det += 2.0 * np.log(v)
    return np.exp(log_det / n)


#: The step's workspace: one flat float64 buffer, cut into these (name, offset, shape)
#: views both here (:func:`_views`, compiled) and by the caller (:func:`workspace`), so
#: the stages pass one array instead of returning ~20 (each returned array costs numba
#: ~0.35 µs to box). Z1, Hr2, gr2 (level 2) and Z2, Hr3, gr3 (level 3) are regions of
#: the largest size; a null space of dimension m uses their first 12·m, m·m and m
#: entries as contiguous (12×m), (m×m), (m,) arrays (m varies: while the port lies on
#: the tip's own link, J_RCM's rows are combinations of J_tip's and [J_RCM; J_tip]
#: has rank 6, not 8).
WS_LAYOUT = (
    ("H1", 0, (12, 12)),
    ("g1", 144, (12,)),
    ("l1", 156, (12,)),
    ("u1", 168, (12,)),
    ("qdot", 180, (12,)),
    ("H2", 192, (12, 12)),
    ("g2", 336, (12,)),
    ("H3", 348, (12, 12)),
    ("Z1", 492, (144,)),
    ("Hr2", 636, (144,)),
    ("gr2", 780, (12,)),
    ("lo", 792, (12,)),
    ("hi", 804, (12,)),
    ("Z2", 816, (144,)),
    ("Hr3", 960, (144,)),
    ("gr3", 1104, (12,)),
    ("lb", 1116, (12,)),
    ("ub", 1128, (12,)),
    ("J_rcm", 1140, (2, 12)),
    ("v_rcm", 1164, (2,)),
    ("J_tip", 1166, (6, 12)),
    ("v_p", 1238, (6,)),
    ("x", 1244, (12,)),
    ("q", 1256, (12,)),
    ("Lu", 1268, (5, 5)),
)
WS_SIZE = 1293


def workspace() -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A zeroed workspace buffer and its named (contiguous) views, as laid out in WS_LAYOUT."""
    F = np.zeros(WS_SIZE)
    views = {}
    for name, off, shape in WS_LAYOUT:
        size = int(np.prod(shape))
        views[name] = F[off : off + size].reshape(shape)
    return F, views


@njit(cache=True)
def _views(F):
    """The WS_LAYOUT views of F, in that order (offsets written out: numba needs constants)."""
    return (
        F[0:144].reshape((12, 12)),
        F[144:156],
        F[156:168],
        F[168:180],
        F[180:192],
        F[192:336].reshape((12, 12)),
        F[336:348],
        F[348:492].reshape((12, 12)),
        F[492:636],
        F[636:780],
        F[780:792],
        F[792:804],
        F[804:816],
        F[816:960],
        F[960:1104],
        F[1104:1116],
        F[1116:1128],
        F[1128:1140],
        F[1140:1164].reshape((2, 12)),
        F[1164:1166],
        F[1166:1238].reshape((6, 12)),
        F[1238:1244],
        F[1244:1256],
        F[1256:1268],
        F[1268:1293].reshape((5, 5)),
    )


@njit(cache=True)
def fade_weight(p, fade_params):
    """Weight in [0, 1] of a host organ's field at point p [m]: 0 within r_in of the tumour
    centre, 1 beyond r_out, a smoothstep between (C¹, so the field stays smooth).

    fade_params = (cx, cy, cz, r_in, r_out) [m]; see :mod:`.organ_fields`.
    """
    dx, dy, dz = p[0] - fade_params[0], p[1] - fade_params[1], p[2] - fade_params[2]
    d = np.sqrt(dx * dx + dy * dy + dz * dz)
    u = (d - fade_params[3]) / (fade_params[4] - fade_params[3])
    u = min(1.0, max(0.0, u))
    return u * u * (3.0 - 2.0 * u)


@njit(cache=True)
def stage_tasks(
    V, J_obs, v_full, J, M7, chain, placements, axes, t, p_ref_t, R_ref_t, v_ref_t, w_ref_t,
    rcm_vel_t, port, organ_c, organ_r, shaft_off, tip_off, tip_rot, lim, gains, damp2, rec,
    posture, organ_kind, grid_meta, grid_data, fade, fade_params,
):  # fmt: skip
    """Everything of step t that does not need a QP solution; returns (m1, m2), the
    dimensions of the null spaces of level 1 and of levels 1–2.

    Reads x, q, Lu from the views ``V`` and writes J_rcm … Hr3, lb, ub, qdot (= clip(0, lb,
    ub)) there, per organ the nearest point's Jacobian ``J_obs`` (3k×12) and v_rep ``v_full``
    (k, 3) [m/s], and row t of ``rec``. Inputs: pinocchio's WORLD-frame Jacobian ``J`` (6×12),
    joint 7's placement, the plan's rows of step t ([m], [m/s], [rad/s]), the port [m], the
    organs (spheres, mesh grids, the host's fade), limits, gains and Λ². Every argument, its
    shape and unit: docs/method.md, ``sim/step_kernel.py``.
    """
    (H1, g1, l1, u1, qdot, H2, g2, H3, Z1, Hr2, _gr2, _lo, _hi, Z2, Hr3, _gr3, lb, ub,
     J_rcm, v_rcm, J_tip, v_p, x, q, Lu) = V  # fmt: skip
    iges_chain(M7, q, placements, axes, chain)
    M11 = chain[3]
    k_rcm, k_pos, k_ori = gains[0], gains[1], gains[2]
    k1, k2, dt = gains[5], gains[6], gains[7]
    n_org = organ_c.shape[0]
    # --- tool points (34, 3)
    P = np.empty((N_SHAFT + 6, 3))
    # Scalar loops, not `@`: numba sends every small product to BLAS (~0.2 µs a call).
    for i in range(N_SHAFT):
        for r in range(3):
            P[i, r] = (
                M7[r, 0] * shaft_off[i, 0] + M7[r, 1] * shaft_off[i, 1]
                + M7[r, 2] * shaft_off[i, 2] + M7[r, 3]
            )  # fmt: skip
    for k in range(5):  # roll, elbow 1, elbow 2, wrist, jaws: the joints' origins
        P[N_SHAFT + k] = chain[k, :3, 3]
    R11 = np.ascontiguousarray(M11[:3, :3])
    p = R11 @ tip_off + M11[:3, 3]
    P[N_SHAFT + 5] = p
    R = R11 @ tip_rot
    # --- level 2: tip twist target and Jacobian
    # (Below, temporaries live in one scratch array and products are written in place
    # with np.dot(a, b, out), the very BLAS call `a @ b` makes: ~90 fewer allocations a
    # step, the same numbers.)
    S = np.zeros(96)
    ab, pa, cpt, dc = S[0:3], S[3:6], S[6:9], S[9:12]
    c_best, u_best, e, e_perp = S[12:15], S[15:18], S[18:21], S[21:24]
    t3, t12a, t12b = S[24:27], S[27:39], S[39:51]
    pj = S[51:87].reshape((3, N))
    J_tip[3:] = 0.0
    point_jacobian_into(J, Lu, 11, p, J_tip[:3])
    J_tip[3:, :11] = J[3:, :11]
    _mix_motor_columns(J_tip[3:], Lu)
    v_p[:3] = v_ref_t + k_pos * (p_ref_t - p)
    v_p[3:] = w_ref_t + k_ori * log3(R_ref_t @ R.T)
    # --- level 1: the tool point nearest the port, rows perpendicular to the local axis
    seg_best, d_best = 0, np.inf
    verts = np.empty((6, 3))
    verts[0] = P[0]
    verts[1:5] = P[N_SHAFT : N_SHAFT + 4]
    verts[5] = p
    for s_i in range(5):
        a = verts[s_i]
        b = verts[s_i + 1]
        for r in range(3):
            ab[r] = b[r] - a[r]
            pa[r] = port[r] - a[r]
        L2 = _dot3(ab, ab)
        tt = min(1.0, max(0.0, _dot3(pa, ab) / max(L2, 1e-18)))
        for r in range(3):
            cpt[r] = a[r] + ab[r] * tt
            dc[r] = cpt[r] - port[r]
        d = _dot3(dc, dc)
        if d < d_best:
            d_best, seg_best = d, s_i
            nrm = np.sqrt(max(L2, 1e-18))
            for r in range(3):
                c_best[r] = cpt[r]
                u_best[r] = ab[r] / nrm
    for r in range(3):
        e[r] = c_best[r] - port[r]
    eu = e @ u_best
    for r in range(3):
        e_perp[r] = e[r] - eu * u_best[r]
    Nb = _perp_basis(u_best)
    point_jacobian_into(J, Lu, 7 + seg_best, c_best, pj)  # SEGMENT_JOINT
    np.dot(Nb.T, pj, J_rcm)
    for r in range(3):
        t3[r] = rcm_vel_t[r] - k_rcm * e_perp[r]
    np.dot(Nb.T, t3, v_rcm)
    # --- level 3 ingredients: per organ the nearest tool point and its field
    s_sum = 0.0
    sd = np.empty(4)
    g_best = np.empty(3)
    for k in range(n_org):
        if organ_kind[k] == 0:
            # A sphere: exactly the paper's field (and today's arithmetic, bit for bit).
            i_best, dd_best = 0, np.inf
            cx, cy, cz = organ_c[k, 0], organ_c[k, 1], organ_c[k, 2]
            for i in range(P.shape[0]):
                dd = (P[i, 0] - cx) ** 2 + (P[i, 1] - cy) ** 2 + (P[i, 2] - cz) ** 2
                if dd < dd_best:
                    dd_best, i_best = dd, i
            dv = P[i_best] - organ_c[k]
            nrm = np.sqrt(dd_best)
            if nrm < 1e-12:
                v_full[k] = 0.0
            else:
                v_full[k] = k1 * np.exp(-k2 * dd_best / organ_r[k] ** 2) * dv / nrm
        else:
            # A mesh: the point of smallest signed distance; ρ = sdf + δ along ∇sdf.
            i_best, s_best = 0, np.inf
            for i in range(P.shape[0]):
                sample_packed(grid_meta, grid_data, k, P[i, 0], P[i, 1], P[i, 2], sd)
                if sd[0] < s_best:
                    s_best, i_best = sd[0], i
                    g_best[0], g_best[1], g_best[2] = sd[1], sd[2], sd[3]
            rho = s_best + organ_r[k]
            v_full[k] = k1 * np.exp(-k2 * rho * rho / organ_r[k] ** 2) * g_best
        if fade[k] > 0.0:
            v_full[k] = v_full[k] * fade_weight(P[i_best], fade_params)
        s_sum += np.sqrt(_dot3(v_full[k], v_full[k]))
        point_jacobian_into(J, Lu, _point_joint(i_best), P[i_best], J_obs[3 * k : 3 * k + 3])
        rec[t, 18 + 3 * k : 21 + 3 * k] = P[i_best]
        rec[t, 18 + 3 * n_org + 3 * k : 21 + 3 * n_org + 3 * k] = v_full[k]
    # --- QP box and joint-limit penalty (K = 10)
    lo_lim, hi_lim, vlim = lim[0], lim[1], lim[2]
    for i in range(N):
        lb[i] = np.maximum((lo_lim[i] - x[i]) / dt, -vlim[i])
        ub[i] = np.minimum((hi_lim[i] - x[i]) / dt, vlim[i])
        lb[i] = np.minimum(lb[i], ub[i])
    lo0, hi0 = lim[3], lim[4]
    r = (hi0 - x) * (x - lo0) / (hi0 - lo0) ** 2
    pen = (1.0 - np.exp(-40.0 * r)) / (1.0 - np.exp(-10.0))
    # --- level 1's QP (Z = I, from q̇ = clip(0))
    for i in range(N):
        qdot[i] = np.minimum(np.maximum(0.0, lb[i]), ub[i])
    np.dot(J_rcm.T, J_rcm, H1)
    np.dot(J_tip.T, J_tip, H2)
    np.dot(J_obs.T, J_obs, H3)
    for i in range(N):
        H1[i, i] += damp2[i]
        H2[i, i] += damp2[i]
        H3[i, i] += damp2[i]
    if posture:
        for i in POSTURE:
            H3[i, i] += gains[4]
    np.dot(J_rcm.T, v_rcm, t12a)
    np.dot(H1, qdot, t12b)
    np.dot(J_tip.T, v_p, g2)
    for i in range(N):
        g1[i] = -t12a[i] + t12b[i]
        l1[i] = lb[i] - qdot[i]
        u1[i] = ub[i] - qdot[i]
        g2[i] = -g2[i]
    # --- record
    rec[t, 0:12] = x
    rec[t, 12:15] = p
    rec[t, 15:18] = c_best
    base = 18 + 6 * n_org
    rec[t, base + 1] = _dexterity(J_rcm, J_tip, pen)
    rec[t, base + 2] = s_sum
    rec[t, base + 3] = np.sqrt(e @ e)
    rec[t, base + 4] = 1.0 if seg_best == 0 else 0.0
    for r in range(3):
        t3[r] = p_ref_t[r] - p[r]
    rec[t, base + 5] = np.sqrt(t3 @ t3)
    # The tool's centre line and the segment at the port, for the organ check after the
    # run (:mod:`..organ_check`); recorded only, no arithmetic of the step depends on it.
    for i in range(6):
        for r in range(3):
            rec[t, base + 6 + 3 * i + r] = verts[i, r]
    rec[t, base + 24] = seg_best
    # --- null spaces of levels 1 and 1–2, and the reduced Hessians (they do not depend
    # on the higher levels' solutions; only the linear terms and bounds do)
    z1 = _null_space(J_rcm)
    A12 = np.empty((8, N))
    A12[:2] = J_rcm
    A12[2:] = J_tip
    z2 = _null_space(A12)
    m1, m2 = z1.shape[1], z2.shape[1]
    Z1[: N * m1] = z1.ravel()
    Z2[: N * m2] = z2.ravel()
    np.dot(z1.T @ H2, z1, Hr2[: m1 * m1].reshape((m1, m1)))
    np.dot(z2.T @ H3, z2, Hr3[: m2 * m2].reshape((m2, m2)))
    return m1, m2


@njit(cache=True)
def stage_level2(V, w, ok, m1):
    """Level 1's solution w in (added when ``ok``); level 2's gr2, lo, hi written (V: the
    workspace's views, as in :func:`stage_tasks`).

    Level n+1 is min ½wᵀ(ZᵀHZ)w + (Zᵀ(H q̇ₙ + g))ᵀw s.t. lb − q̇ₙ ≤ Z w ≤ ub − q̇ₙ.
    """
    (_H1, _g1, _l1, _u1, qdot, H2, g2, _H3, Z1, _Hr2, gr2, lo, hi, _Z2, _Hr3, _gr3, lb, ub,
     _J_rcm, _v_rcm, _J_tip, _v_p, _x, _q, _Lu) = V  # fmt: skip
    if ok:
        qdot += w
    z1 = Z1[: N * m1].reshape((N, m1))
    t12 = H2 @ qdot
    for i in range(N):
        t12[i] = t12[i] + g2[i]
        lo[i] = lb[i] - qdot[i]
        hi[i] = ub[i] - qdot[i]
    np.dot(z1.T, t12, gr2[:m1])


@njit(cache=True)
def stage_level3(V, J_obs, v_full, w, ok, posture, gains, m1, m2):
    """Level 2's solution in; level 3's gr3, lo, hi written.

    Each organ's v_rep keeps only its part perpendicular to the nearest point's
    motion under the level-2 solution (when that point moves faster than 1e-9 m/s);
    during insertion the posture term pulls the IGES elbows and wrist to straight.
    """
    (_H1, _g1, _l1, _u1, qdot, _H2, _g2, H3, Z1, _Hr2, _gr2, lo, hi, Z2, _Hr3, gr3, lb, ub,
     _J_rcm, _v_rcm, _J_tip, _v_p, x, _q, _Lu) = V  # fmt: skip
    if ok:
        qdot += Z1[: N * m1].reshape((N, m1)) @ w
    n_org = v_full.shape[0]
    S = np.empty(3 * n_org + 2 * N + 6)  # v3, g3, H3 q̇ + g3, vel, d: one allocation
    v3, g3, t12 = S[: 3 * n_org], S[3 * n_org : 3 * n_org + N], S[3 * n_org + N : -6]
    vel, d = S[-6:-3], S[-3:]
    for k in range(n_org):
        np.dot(J_obs[3 * k : 3 * k + 3], qdot, vel)
        nv = np.sqrt(vel @ vel)
        vk = v3[3 * k : 3 * k + 3]
        vk[:] = v_full[k]
        if nv > 1e-9:
            for r in range(3):
                d[r] = vel[r] / nv
            vd = vk @ d
            for r in range(3):
                vk[r] = vk[r] - vd * d[r]
    np.dot(J_obs.T, v3, g3)
    for i in range(N):
        g3[i] = -g3[i]
    if posture:
        w_post, k_post = gains[4], gains[3]
        for i in POSTURE:
            g3[i] += w_post * k_post * x[i]
    z2 = Z2[: N * m2].reshape((N, m2))
    np.dot(H3, qdot, t12)
    for i in range(N):
        t12[i] = t12[i] + g3[i]
        lo[i] = lb[i] - qdot[i]
        hi[i] = ub[i] - qdot[i]
    np.dot(z2.T, t12, gr3[:m2])


@njit(cache=True)
def stage_finish(V, w, ok, dt, t, rec, map_params, m2):
    """Last level's solution in; records c, steps x (in V) forward; False if q̇* is not finite.

    With ``map_params`` = (ε, κ) of the default tendon map (see
    :mod:`portopt_core.robot.motor_map`) it also writes the next joint angles q and L into
    V (empty params: the caller evaluates its own map).
    """
    (_H1, _g1, _l1, _u1, qdot, _H2, _g2, _H3, _Z1, _Hr2, _gr2, _lo, _hi, Z2, _Hr3, _gr3,
     _lb, _ub, J_rcm, v_rcm, J_tip, v_p, x, q, Lu) = V  # fmt: skip
    if ok:
        qdot += Z2[: N * m2].reshape((N, m2)) @ w
    return finish_step(qdot, J_rcm, v_rcm, J_tip, v_p, x, dt, t, rec, map_params, q, Lu)


#: Beyond WS_LAYOUT, the whole step (:func:`step`) keeps in F: joint 7's placement M7
#: (4×4), the IGES chain (5, 4, 4), the QPs' solution (12,), daqp's work buffer
#: (:func:`.daqp_c.buffer`), then per organ J_obs (3k×12) and v_full (k×3).
STEP_M7 = WS_SIZE
STEP_CHAIN = STEP_M7 + 16
STEP_W = STEP_CHAIN + 80
STEP_QP = STEP_W + N
STEP_ORGANS = STEP_QP + daqp_c.BUFFER_SIZE
#: Columns of a step's plan row (:func:`pack_plan`): p_ref, R_ref, v_ref, w_ref, rcm_vel, posture.
PLAN_WIDTH = 22
#: Layout of the constants K (:func:`pack_constants`), then 3k organ centres, k radii, k fades.
K_SHAFT, K_TIP_OFF, K_TIP_ROT, K_LIM, K_GAINS, K_DAMP2 = 0, 84, 87, 96, 156, 164
K_PLACEMENTS, K_PORT, K_MAP, K_FADE_PARAMS, K_ORGANS = 176, 256, 259, 261, 266
#: Integer state KI: step t, organs k, tendon map (1) or the caller's (0), 5 axes, k kinds.
KI_T, KI_NORG, KI_TENDON, KI_AXES, KI_KINDS = 0, 1, 2, 3, 8
#: Bits of :func:`step`'s status: a level's QP failed (levels 1, 2, 3), q̇* not finite.
FAIL_L1, FAIL_L2, FAIL_L3, NOT_FINITE = 1, 2, 4, 8


def step_workspace(n_org: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A workspace for :func:`step` (n_org organs): WS_LAYOUT's views plus the step's own
    regions, daqp's settings written in."""
    F = np.zeros(STEP_ORGANS + 39 * n_org)
    views = {}
    for name, off, shape in WS_LAYOUT:
        views[name] = F[off : off + int(np.prod(shape))].reshape(shape)
    F[STEP_QP : STEP_QP + daqp_c.BUFFER_SIZE] = daqp_c.buffer()
    views["J_obs"] = F[STEP_ORGANS : STEP_ORGANS + 36 * n_org].reshape(3 * n_org, N)
    views["v_full"] = F[STEP_ORGANS + 36 * n_org :].reshape(n_org, 3)
    return F, views


def pack_plan(
    p_ref: np.ndarray,
    R_ref: np.ndarray,
    v_ref: np.ndarray,
    w_ref: np.ndarray,
    rcm_vel: np.ndarray,
    posture: np.ndarray,
) -> np.ndarray:
    """The plan's per-step arrays as one (N, PLAN_WIDTH) C array: one argument, not six.

    p_ref (N, 3) [m], R_ref (N, 3, 3), v_ref (N, 3) [m/s], w_ref (N, 3) [rad/s], rcm_vel
    (N, 3) [m/s], posture (N,) bool (the posture term on: insertion).
    """
    n = len(p_ref)
    return np.ascontiguousarray(
        np.hstack(
            [p_ref, R_ref.reshape(n, 9), v_ref, w_ref, rcm_vel, np.asarray(posture, float)[:, None]]
        ),
        dtype=np.float64,
    )


def pack_constants(
    shaft_off: np.ndarray, tip_off: np.ndarray, tip_rot: np.ndarray, lim: np.ndarray,
    gains: np.ndarray, damp2: np.ndarray, placements: np.ndarray, port: np.ndarray,
    map_params: Sequence[float], fade_params: np.ndarray, organ_c: np.ndarray,
    organ_r: np.ndarray, fade: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """The step's float constants as one array laid out as K_* says.

    Units and shapes as :func:`stage_tasks` takes them (port [m]; gains with dt [s] in
    slot 7); map_params: (ε, κ) of the tendon map, or empty for another motor map.
    """
    mp = np.zeros(2)
    mp[: len(map_params)] = map_params
    parts = [shaft_off, tip_off, tip_rot, lim, gains, damp2, placements, port, mp, fade_params,
             organ_c, organ_r, fade]  # fmt: skip
    return np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in parts])


def pack_ints(n_org: int, tendon: bool, axes: np.ndarray, organ_kind: np.ndarray) -> np.ndarray:
    """The step's integer state KI (t = 0) laid out as KI_* says."""
    return np.concatenate([[0, n_org, int(tendon)], axes, organ_kind]).astype(np.int64)


@njit(cache=True)
def step(F, K, KI, plan, rec, J, R7, p7, grid_meta, grid_data, A_av, b_av, m_av, S):
    """One whole control step t = KI[KI_T] in one compiled call; returns a status (0: done).

    The stages and the three QPs (daqp's C entry, the arguments ``daqp.solve`` would get), then
    t advances. Status bits: FAIL_L1/2/3 a level's QP failed (its solution not used),
    NOT_FINITE q̇* is not finite (the state is then not to be used). ``F``:
    :func:`step_workspace` (x, q, Lu); ``K``, ``KI``: :func:`pack_constants`,
    :func:`pack_ints`; ``plan``: :func:`pack_plan`; ``rec``: the record (N, K); ``J``:
    pinocchio's WORLD-frame joint Jacobian (6×12) at q; ``R7`` (3×3), ``p7`` (3,) [m]: joint
    7's placement (read in place); ``grid_meta``, ``grid_data``: the organs' packed grids;
    ``A_av`` (≥m_av × 12), ``b_av``: m_av avoidance rows A q̇ ≥ b held at every level beside
    the box (:mod:`.avoidance_kernel`; m_av = 0: none, the QPs are those without them),
    ``S`` :func:`rows_scratch` (their stacked constraints).
    """
    t = KI[KI_T]
    n_org = KI[KI_NORG]
    V = _views(F)  # once: each set of views costs ~0.3 µs (their reference counts)
    (H1, g1, l1, u1, _qdot, _H2, _g2, _H3, Z1, Hr2, gr2, lo, hi, Z2, Hr3, gr3, _lb, _ub,
     _J_rcm, _v_rcm, _J_tip, _v_p, _x, _q, _Lu) = V  # fmt: skip
    M7 = F[STEP_M7:STEP_CHAIN].reshape((4, 4))
    chain = F[STEP_CHAIN:STEP_W].reshape((5, 4, 4))
    wq = F[STEP_W:STEP_QP]
    D = F[STEP_QP:STEP_ORGANS]
    J_obs = F[STEP_ORGANS : STEP_ORGANS + 36 * n_org].reshape((3 * n_org, N))
    v_full = F[STEP_ORGANS + 36 * n_org : STEP_ORGANS + 39 * n_org].reshape((n_org, 3))
    shaft_off = K[K_SHAFT:K_TIP_OFF].reshape((N_SHAFT, 3))
    tip_off = K[K_TIP_OFF:K_TIP_ROT]
    tip_rot = K[K_TIP_ROT:K_LIM].reshape((3, 3))
    lim = K[K_LIM:K_GAINS].reshape((5, N))
    gains = K[K_GAINS:K_DAMP2]
    damp2 = K[K_DAMP2:K_PLACEMENTS]
    placements = K[K_PLACEMENTS:K_PORT].reshape((5, 4, 4))
    port = K[K_PORT:K_MAP]
    map_params = K[K_MAP : K_MAP + 2] if KI[KI_TENDON] else K[K_MAP:K_MAP]
    fade_params = K[K_FADE_PARAMS:K_ORGANS]
    organ_c = K[K_ORGANS : K_ORGANS + 3 * n_org].reshape((n_org, 3))
    organ_r = K[K_ORGANS + 3 * n_org : K_ORGANS + 4 * n_org]
    fade = K[K_ORGANS + 4 * n_org : K_ORGANS + 5 * n_org]
    axes = KI[KI_AXES:KI_KINDS]
    organ_kind = KI[KI_KINDS : KI_KINDS + n_org]
    for i in range(3):  # the homogeneous placement, as pinocchio's .homogeneous forms it
        for j in range(3):
            M7[i, j] = R7[i, j]
        M7[i, 3] = p7[i]
        M7[3, i] = 0.0
    M7[3, 3] = 1.0
    row = plan[t]
    posture = row[21] > 0.5
    m1, m2 = stage_tasks(
        V, J_obs, v_full, J, M7, chain, placements, axes, t, row[0:3],
        row[3:12].reshape((3, 3)), row[12:15], row[15:18], row[18:21], port, organ_c,
        organ_r, shaft_off, tip_off, tip_rot, lim, gains, damp2, rec, posture, organ_kind,
        grid_meta, grid_data, fade, fade_params,
    )  # fmt: skip
    status = 0
    # Level 1 (RCM): box bounds (A unused: mA = 0); with rows, they join as A only when
    # its solution breaks one (the level's QP is strictly convex: a solution that holds
    # them is the one with them, to the bit).
    ok = daqp_c.quadprog(H1, g1, H1, N, 0, u1, l1, D, wq) > 0
    if m_av > 0 and not (ok and _rows_hold(A_av, b_av, m_av, _qdot, None, wq, N)):
        Ar, bu, bl = _stack_rows(S, None, 0, A_av, b_av, m_av, u1, l1, _qdot)
        ok = daqp_c.quadprog(H1, g1, Ar, N, m_av, bu, bl, D, wq) > 0
    if not ok:
        status |= FAIL_L1
    stage_level2(V, wq, ok, m1)
    # Level 2 (tip) in the null space of level 1; m1 = 0 leaves nothing to solve (no failure).
    ok = False
    if m1 > 0:
        ok = _reduced_level(Hr2, gr2, Z1, m1, hi, lo, D, wq, S, A_av, b_av, m_av, _qdot)
        if not ok:
            status |= FAIL_L2
    stage_level3(V, J_obs, v_full, wq[:m1], ok, posture, gains, m1, m2)
    # Level 3 (obstacles, posture during insertion) in the null space of levels 1–2.
    ok = False
    if m2 > 0:
        ok = _reduced_level(Hr3, gr3, Z2, m2, hi, lo, D, wq, S, A_av, b_av, m_av, _qdot)
        if not ok:
            status |= FAIL_L3
    if not stage_finish(V, wq[:m2], ok, gains[7], t, rec, map_params, m2):
        status |= NOT_FINITE
    elif m_av > 0:  # the rows the final q̇* holds at their bound: they steered this step
        S[-1] = binding_rows(A_av, b_av, m_av, _qdot)
    KI[KI_T] = t + 1
    return status


#: Bound daqp reads as none (its DAQP_INF): the rows are one-sided.
QP_INF = 1e30


#: A row binds (steered the step) when q̇* holds it within this of its bound [m/s].
BINDING_TOL_MPS = 1e-7


def rows_scratch(max_rows: int) -> np.ndarray:
    """Scratch for :func:`step`'s stacked constraints with up to ``max_rows`` rows; its
    last slot receives the number of rows the step's q̇* binds."""
    return np.zeros((N + max_rows) * N + 2 * (N + max_rows) + 1)


@njit(cache=True)
def binding_rows(A_av, b_av, m_av, qdot) -> float:
    """How many rows A q̇ ≥ b the solution q̇ holds at their bound (within BINDING_TOL)."""
    n = 0
    for r in range(m_av):
        acc = 0.0
        for k in range(N):
            acc += A_av[r, k] * qdot[k]
        if acc - b_av[r] <= BINDING_TOL_MPS:
            n += 1
    return float(n)


@njit(cache=True)
def _reduced_level(Hr, gr, Zf, m, hi, lo, D, wq, S, A_av, b_av, m_av, qdot) -> bool:
    """Solve a level in the null space Z (m columns, flat in Zf) of the ones above:
    lo ≤ Z w ≤ hi, and with m_av rows A Z w ≥ b − A q̇ (:func:`_stack_rows`)."""
    z = Zf[: N * m].reshape((N, m))
    H = Hr[: m * m].reshape((m, m))
    ok = daqp_c.quadprog(H, gr[:m], z, m, N, hi, lo, D, wq) > 0
    if m_av == 0 or (ok and _rows_hold(A_av, b_av, m_av, qdot, z, wq, m)):
        return ok  # no row, or none that this solution breaks: the same solution
    Ar, bu, bl = _stack_rows(S, z, m, A_av, b_av, m_av, hi, lo, qdot)
    return daqp_c.quadprog(H, gr[:m], Ar, m, N + m_av, bu, bl, D, wq) > 0


@njit(cache=True)
def _rows_hold(A_av, b_av, m_av, qdot, Z, w, m) -> bool:
    """Whether q̇ + Z w (Z None: the identity) holds every row A q̇ ≥ b."""
    v = np.empty(N)
    for k in range(N):
        acc = qdot[k]
        if Z is None:
            acc += w[k]
        else:
            for c in range(m):
                acc += Z[k, c] * w[c]
        v[k] = acc
    for r in range(m_av):
        acc = 0.0
        for k in range(N):
            acc += A_av[r, k] * v[k]
        if acc < b_av[r]:
            return False
    return True


@njit(cache=True)
def _stack_rows(S, Z, m, A_av, b_av, m_av, hi, lo, qdot):
    """The constraints of a level with rows, in S: A = [Z; A_av Z] ((N + m_av) × m) and
    bounds [hi; ∞], [lo; b − A_av q̇] (q̇ the higher levels' solution), or for level 1
    (Z None, the variable q̇ − q̇₀ itself) A = A_av with the box as simple bounds first."""
    n_rows = m_av if Z is None else N + m_av
    width = N if Z is None else m
    Ar = S[: n_rows * width].reshape((n_rows, width))
    bu = S[n_rows * width : n_rows * width + N + m_av]
    bl = S[n_rows * width + N + m_av : n_rows * width + 2 * (N + m_av)]
    if Z is None:
        for r in range(m_av):
            for c in range(N):
                Ar[r, c] = A_av[r, c]
    else:
        for r in range(N):
            for c in range(m):
                Ar[r, c] = Z[r, c]
        for r in range(m_av):
            for c in range(m):
                acc = 0.0
                for k in range(N):
                    acc += A_av[r, k] * Z[k, c]
                Ar[N + r, c] = acc
    for i in range(N):
        bu[i] = hi[i]
        bl[i] = lo[i]
    for r in range(m_av):
        acc = 0.0
        for k in range(N):
            acc += A_av[r, k] * qdot[k]
        bu[N + r] = QP_INF
        bl[N + r] = b_av[r] - acc
    return Ar, bu, bl


@njit(cache=True)
def finish_step(qdot, J_rcm, v_rcm, J_tip, v_p, x, dt, t, rec, map_params, q, Lu):
    """Record c_t of the final q̇* and step x (in place) forward; False if q̇* is not finite."""
    for v in qdot:
        if not np.isfinite(v):
            return False
    r1 = v_rcm - J_rcm @ qdot
    r2 = v_p - J_tip @ qdot
    base = rec.shape[1] - 6 - TOOL_COLUMNS
    rec[t, base] = 0.5 * np.sqrt(r1 @ r1) + 0.5 * np.sqrt(r2 @ r2)
    x += qdot * dt
    if map_params.size == 2:
        tendon_map(x, map_params[0], map_params[1], q, Lu)
    return True


@njit(cache=True)
def tendon_map(x, eps, kappa, q, Lu):
    """The default TendonCouplingMap (ε, κ) evaluated at state x: writes q (12,) and L (5×5)."""
    q[:N_ARM] = x[:N_ARM]
    th = x[N_ARM:]
    g1 = th[1] + eps * np.sin(th[1])
    q[N_ARM] = th[0]
    q[N_ARM + 1] = g1
    q[N_ARM + 2] = th[2] + eps * np.sin(th[2]) - kappa * g1
    q[N_ARM + 3] = th[3] + eps * np.sin(th[3])
    q[N_ARM + 4] = th[4]
    Lu[:] = 0.0
    Lu[0, 0] = 1.0
    d1 = 1.0 + eps * np.cos(th[1])
    Lu[1, 1] = d1
    Lu[2, 1] = -kappa * d1
    Lu[2, 2] = 1.0 + eps * np.cos(th[2])
    Lu[3, 3] = 1.0 + eps * np.cos(th[3])
    Lu[4, 4] = 1.0


def record_layout(n_org: int) -> dict[str, slice | int]:
    """Columns of the per-step record written by the stages (n_org organs)."""
    b = 18 + 6 * n_org
    return {
        "x": slice(0, 12),
        "tip": slice(12, 15),
        "rcm_point": slice(15, 18),
        "nearest": slice(18, 18 + 3 * n_org),
        "v_rep": slice(18 + 3 * n_org, b),
        "c": b,
        "dex": b + 1,
        "s": b + 2,
        "rcm_error": b + 3,
        "on_shaft": b + 4,
        "tip_error": b + 5,
        "tool": slice(b + 6, b + 24),
        "rcm_segment": b + 24,
        "width": b + 6 + TOOL_COLUMNS,
    }


@njit(cache=True)
def reach_terms(
    J, M11, tip_off, tip_rot, port, direction, x7, seed, lo, hi,
    damping, posture_weight, max_step, tol, P, g, lb, ub,
):  # fmt: skip
    """One Gauss–Newton iteration's QP of the reach IK (see :mod:`.reach`), arm only.

    Writes P (7×7), g, lb, ub of min ½dqᵀP dq + gᵀdq, lb ≤ dq ≤ ub; returns True when
    the tip is on the port and the axis along ``direction`` (both errors < tol).
    J: pinocchio's WORLD-frame joint Jacobian; M11: placement of joint 11 (the tip's
    parent); x7: arm joints [rad]; lo, hi: arm limits with the margin [rad].
    """
    R11 = np.ascontiguousarray(M11[:3, :3])
    p = R11 @ tip_off + M11[:3, 3]
    R = R11 @ tip_rot
    z = np.ascontiguousarray(R[:, 2])
    A = np.empty((5, N_ARM))
    Nb = _perp_basis(z)
    for c in range(N_ARM):
        wx, wy, wz = J[3, c], J[4, c], J[5, c]
        A[0, c] = J[0, c] + wy * p[2] - wz * p[1]
        A[1, c] = J[1, c] + wz * p[0] - wx * p[2]
        A[2, c] = J[2, c] + wx * p[1] - wy * p[0]
        A[3, c] = Nb[0, 0] * wx + Nb[1, 0] * wy + Nb[2, 0] * wz
        A[4, c] = Nb[0, 1] * wx + Nb[1, 1] * wy + Nb[2, 1] * wz
    e_p = port - p
    e_w = np.empty(3)
    _cross(z, direction, e_w)
    if z @ direction < 0.0:  # beyond 90°: push at full strength along the same axis
        e_w = e_w / max(np.sqrt(e_w @ e_w), 1e-9)
    b = np.empty(5)
    b[:3] = e_p
    b[3:] = Nb.T @ e_w
    if np.sqrt(e_p @ e_p) < tol and np.sqrt(e_w @ e_w) < tol:
        return True
    w = posture_weight if np.sqrt(b @ b) > 1e-2 else 0.0
    P[:] = A.T @ A
    for i in range(N_ARM):
        P[i, i] += damping * damping + w * w
    g[:] = -(A.T @ b) - w * w * (seed - x7)
    lb[:] = np.maximum(lo - x7, -max_step)
    ub[:] = np.minimum(hi - x7, max_step)
    return False
