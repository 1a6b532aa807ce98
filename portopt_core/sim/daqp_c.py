"""daqp's C entry point ``daqp_quadprog``, called from compiled (numba) code.

The compiled step (:func:`.step_kernel.step`) calls the very C function ``daqp.solve``
wraps, in the wrapper's own shared library, with the same problem, settings and buffers:
the same bits (tested on recorded QPs, ``tests/test_step_speed.py``), without the wrapper's
~4–9 µs a call. The structs mirror daqp 0.11's ``types.h`` and ``api.h``; another daqp
version is refused at import (:data:`SUPPORTED`), and :func:`self_check` compares this
path with ``daqp.solve`` bit for bit before a Simulator uses it.
Costs and the structs' sources: docs/method.md, ``sim/daqp_c.py``.
"""

from __future__ import annotations

import ctypes
import inspect
from importlib.metadata import version

import daqp
import llvmlite.binding as llvm
import numpy as np
from numba import njit, types

from .. import numba_cache  # noqa: F401  (a writable cache before any @njit(cache=True))

#: daqp versions whose struct layout is the one written here (checked at import).
SUPPORTED = ("0.11.",)
DAQP_VERSION = version("daqp")
if not DAQP_VERSION.startswith(SUPPORTED):
    raise ImportError(
        f"portopt's compiled step calls daqp {', '.join(SUPPORTED)}x's C structs directly; "
        f"daqp {DAQP_VERSION} is installed (pin daqp or update portopt_core/sim/daqp_c.py)"
    )
#: The wrapper as imported: its defaults and the self-check come from it even while a
#: test hook stands in for ``daqp.solve`` (search's ``qpfail`` fault replaces it).
_SOLVE = daqp.solve


class DAQPProblem(ctypes.Structure):
    """``DAQPProblem`` (types.h): min ½xᵀHx + fᵀx s.t. blower ≤ [x_ms; A x] ≤ bupper."""

    _fields_ = [
        ("n", ctypes.c_int),
        ("m", ctypes.c_int),
        ("ms", ctypes.c_int),
        ("H", ctypes.c_void_p),
        ("f", ctypes.c_void_p),
        ("A", ctypes.c_void_p),
        ("bupper", ctypes.c_void_p),
        ("blower", ctypes.c_void_p),
        ("sense", ctypes.c_void_p),
        ("break_points", ctypes.c_void_p),
        ("nh", ctypes.c_int),
        ("problem_type", ctypes.c_int),
    ]


class DAQPSettings(ctypes.Structure):
    """``DAQPSettings`` (types.h), field order as in daqp 0.11."""

    _fields_ = [
        ("primal_tol", ctypes.c_double),
        ("dual_tol", ctypes.c_double),
        ("zero_tol", ctypes.c_double),
        ("pivot_tol", ctypes.c_double),
        ("progress_tol", ctypes.c_double),
        ("cycle_tol", ctypes.c_int),
        ("iter_limit", ctypes.c_int),
        ("fval_bound", ctypes.c_double),
        ("eps_prox", ctypes.c_double),
        ("eta_prox", ctypes.c_double),
        ("rho_soft", ctypes.c_double),
        ("rel_subopt", ctypes.c_double),
        ("abs_subopt", ctypes.c_double),
        ("sing_tol", ctypes.c_double),
        ("refactor_tol", ctypes.c_double),
        ("time_limit", ctypes.c_double),
        ("w_soft", ctypes.c_double),
        ("eq_reduction", ctypes.c_int),
        ("presolve", ctypes.c_int),
    ]


class DAQPResult(ctypes.Structure):
    """``DAQPResult`` (api.h)."""

    _fields_ = [
        ("x", ctypes.c_void_p),
        ("lam", ctypes.c_void_p),
        ("fval", ctypes.c_double),
        ("soft_slack", ctypes.c_double),
        ("exitflag", ctypes.c_int),
        ("iter", ctypes.c_int),
        ("nodes", ctypes.c_int),
        ("solve_time", ctypes.c_double),
        ("setup_time", ctypes.c_double),
    ]


#: The work buffer (float64 slots): the problem, the result, the settings, ``sense``
#: (MAX_ROWS int32, all 0: plain inequalities, as the wrapper passes them) and the multipliers.
_PROB, _RES, _SET = 0, 10, 18
_SENSE, _LAM = 35, 49
BUFFER_SIZE = 77
#: Most constraints of one QP (the sense and multiplier regions' size): the 12 joints'
#: bounds and up to 16 avoidance rows (:mod:`.avoidance_kernel`).
MAX_ROWS = 28
if (
    ctypes.sizeof(DAQPProblem) != 8 * (_RES - _PROB)
    or ctypes.sizeof(DAQPResult) != 8 * (_SET - _RES)
    or ctypes.sizeof(DAQPSettings) != 8 * (_SENSE - _SET)
    or 4 * MAX_ROWS != 8 * (_LAM - _SENSE)
):  # pragma: no cover  (a platform with another ABI)
    raise ImportError(
        "daqp's structs do not have the x86-64 sizes portopt_core/sim/daqp_c.py assumes"
    )
# Field offsets in the units the compiled code indexes with (int32 or int64/float64 slots).
_P_N = DAQPProblem.n.offset // 4
_P_M = DAQPProblem.m.offset // 4
_P_MS = DAQPProblem.ms.offset // 4
_P_H = DAQPProblem.H.offset // 8
_P_F = DAQPProblem.f.offset // 8
_P_A = DAQPProblem.A.offset // 8
_P_BU = DAQPProblem.bupper.offset // 8
_P_BL = DAQPProblem.blower.offset // 8
_P_SENSE = DAQPProblem.sense.offset // 8
_P_BP = DAQPProblem.break_points.offset // 8
_P_NH = DAQPProblem.nh.offset // 4
_P_TYPE = DAQPProblem.problem_type.offset // 4
_R_X = DAQPResult.x.offset // 8
_R_LAM = DAQPResult.lam.offset // 8
_R_FLAG = DAQPResult.exitflag.offset // 4

# The symbol under a name of ours, resolved by address in daqp's already loaded library
# (ctypes.CDLL of the same path returns that library): compiled code refers to it by
# name, so numba's on-disk cache stays valid across processes (a ctypes function
# pointer would be baked in as an address and make the callers uncacheable).
_lib = ctypes.CDLL(daqp.__file__)
llvm.add_symbol(
    "portopt_daqp_quadprog", ctypes.cast(_lib.daqp_quadprog, ctypes.c_void_p).value or 0
)
_quadprog = types.ExternalFunction(
    "portopt_daqp_quadprog", types.void(types.voidptr, types.voidptr, types.voidptr)
)


def settings() -> DAQPSettings:
    """The settings ``daqp.solve`` uses when called without keywords (its own defaults,
    read from the installed wrapper's signature, so the two paths cannot drift apart)."""
    params = inspect.signature(_SOLVE).parameters
    s = DAQPSettings()
    for name, ctype in DAQPSettings._fields_:
        setattr(s, name, ctype(params[name].default).value)
    return s


def buffer() -> np.ndarray:
    """A work buffer for :func:`quadprog`: the settings filled in, everything else 0."""
    D = np.zeros(BUFFER_SIZE)
    D[_SET:_SENSE] = np.frombuffer(bytes(settings()), dtype=np.float64)
    return D


@njit(cache=True)
def quadprog(H, f, A, n, mA, bu, bl, D, x):
    """Solve min ½xᵀHx + fᵀx s.t. bl ≤ [x_(m−mA); A x] ≤ bu with daqp; returns its exit flag.

    Exactly ``daqp.solve(H, f, A, bu, bl, zeros(m, int32))`` (the same C call): H (n×n),
    f (n,), A (mA×n, C order; ignored when mA = 0: then the m = len(bu) ≤ MAX_ROWS
    rows are simple bounds on x), D a :func:`buffer`, x (≥ n,) receives the solution.
    Every array must be C-contiguous float64 (pointers are passed as they are).
    """
    m = bu.shape[0]
    P = D[_PROB:_RES].view(np.int64)
    Pi = D[_PROB:_RES].view(np.int32)
    Pi[_P_N] = n
    Pi[_P_M] = m
    Pi[_P_MS] = m - mA
    P[_P_H] = H.ctypes.data
    P[_P_F] = f.ctypes.data
    P[_P_A] = A.ctypes.data if mA > 0 else 0
    P[_P_BU] = bu.ctypes.data
    P[_P_BL] = bl.ctypes.data
    P[_P_SENSE] = D[_SENSE:_LAM].ctypes.data
    P[_P_BP] = 0
    Pi[_P_NH] = 0
    Pi[_P_TYPE] = 0
    R = D[_RES:_SET].view(np.int64)
    R[_R_X] = x.ctypes.data
    R[_R_LAM] = D[_LAM : _LAM + MAX_ROWS].ctypes.data
    _quadprog(D[_RES:_SET].ctypes, D[_PROB:_RES].ctypes, D[_SET:_SENSE].ctypes)
    return D[_RES:_SET].view(np.int32)[_R_FLAG]


def self_check() -> None:
    """Raise RuntimeError unless :func:`quadprog` equals ``daqp.solve`` bit for bit on a
    bounded and a general-constraint QP (a wrong struct layout would show here)."""
    rng = np.random.default_rng(0)
    D = buffer()
    for mA in (0, 6):
        n = 5
        G = rng.normal(size=(n, n))
        H = G @ G.T + 0.1 * np.eye(n)
        f = rng.normal(size=n)
        A = rng.normal(size=(mA, n)) if mA else np.zeros((0, n))
        m = mA if mA else n
        bu = rng.uniform(0.05, 0.2, m)
        bl = -rng.uniform(0.05, 0.2, m)
        want, _, flag, _ = _SOLVE(H, f, A, bu, bl, np.zeros(m, dtype=np.int32))
        x = np.full(n, np.nan)
        got = quadprog(H, f, A if mA else np.zeros((1, n)), n, mA, bu, bl, D, x)
        if got != flag or not np.array_equal(x, want):
            raise RuntimeError(
                f"daqp {DAQP_VERSION}: the direct C call differs from daqp.solve "
                f"(flag {got} vs {flag}, x {x} vs {want}); its struct layout has changed"
            )
