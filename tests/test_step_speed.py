"""The one-call compiled step (issue 13 §2) gives the same bits as the glue it replaced.

:func:`.step_kernel.step` runs the stages and calls daqp's C entry directly
(:mod:`portopt_core.sim.daqp_c`). Each mechanism is checked on its own: the direct C call
against ``daqp.solve``; the whole step against the per-stage loop with ``daqp.solve``
that the fast path ran before (written out here); pinocchio's arrays read in place;
the status bits' accounting in :meth:`.Simulator._track_fast`.
"""

from __future__ import annotations

import daqp
import numpy as np
import pinocchio as pin
import pytest

from portopt_core.case.io import default_scene
from portopt_core.errors import SolverError
from portopt_core.robot.motor_map import TendonCouplingMap
from portopt_core.sim import daqp_c
from portopt_core.sim import step_kernel as sk
from portopt_core.sim.reach import solve_reach
from portopt_core.sim.simulate import Simulator
from portopt_core.sim.task_plan import build_plan, port_geometry

RNG = np.random.default_rng(13)
N = sk.N


def _step_like_qp(m: int, general: bool, scale: float) -> tuple[np.ndarray, ...]:
    """A QP shaped like the step's: ill-conditioned H (rank-deficient task + Λ²), a box
    of half-width ``scale`` on x (level 1) or on Z w (levels 2–3, Z orthonormal 12×m)."""
    J = RNG.normal(size=(6, m))
    H = J.T @ J + 4e-4 * np.eye(m)
    f = RNG.normal(size=m)
    lo = -RNG.uniform(0.2, 1.0, N if general else m) * scale
    hi = RNG.uniform(0.2, 1.0, N if general else m) * scale
    A = np.linalg.qr(RNG.normal(size=(N, m)))[0] if general else np.zeros((0, m))
    return H, f, np.ascontiguousarray(A), hi, lo


@pytest.mark.parametrize("general,m", [(False, 12), (True, 10), (True, 6), (True, 4)])
def test_direct_daqp_call_equals_daqp_solve_bit_for_bit(general: bool, m: int) -> None:
    D = daqp_c.buffer()
    x = np.empty(N)
    active = 0
    # Wide boxes (the unconstrained minimum is feasible), tight ones (many active
    # bounds), and an empty box (infeasible: daqp's negative exit flag).
    for scale in (1e3, 1.0, 0.05, 1e-3):
        for _ in range(40):
            H, f, A, hi, lo = _step_like_qp(m, general, scale)
            want, _, flag, info = daqp.solve(H, f, A, hi, lo, np.zeros(len(hi), np.int32))
            active += int(np.any(info["lam"] != 0))
            x[:] = np.nan
            got = daqp_c.quadprog(H, f, A if general else H, m, N if general else 0, hi, lo, D, x)
            assert got == flag
            if flag > 0:
                assert np.array_equal(x[:m], want)
    assert active > 40  # the comparison covered active constraints
    H, f, A, hi, lo = _step_like_qp(m, general, 1.0)
    lo[0], hi[0] = 1.0, -1.0  # lower above upper
    want_flag = daqp.solve(H, f, A, hi, lo, np.zeros(len(hi), np.int32))[2]
    got = daqp_c.quadprog(H, f, A if general else H, m, N if general else 0, hi, lo, D, x)
    assert got == want_flag < 0


def test_direct_daqp_settings_are_the_wrapper_defaults() -> None:
    s = daqp_c.settings()
    assert (s.primal_tol, s.dual_tol, s.iter_limit, s.eps_prox) == (1e-6, 1e-12, 10000, -1e-6)
    assert s.fval_bound == 1e30 and s.presolve == 1 and s.eq_reduction == 0
    daqp_c.self_check()


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator(default_scene())


def _plan(sim: Simulator, z: float, a: float):
    geom = port_geometry(sim.scene, z, a)
    reach = solve_reach(sim.robot, geom.position_m, geom.direction)
    sim.robot.update(reach.x)
    return build_plan(sim.scene, geom, sim.robot.tip_pose().rotation.copy()), reach


def _stagewise(sim: Simulator, plan, reach) -> tuple[np.ndarray, np.ndarray]:
    """The fast path as it was before the one-call step: the stages called one by one
    from Python, the QPs by ``daqp.solve`` (per-step record, final state)."""
    k = sim._kernel_constants()
    robot, fld = sim.robot, sim.fields
    model, data = robot.model, robot.data
    mm = robot.motor_map
    assert type(mm) is TendonCouplingMap
    n_org = len(sim._organ_c)
    rec = np.zeros((plan.n_steps, int(sk.record_layout(n_org)["width"])))
    gains = k["gains"].copy()
    gains[7] = plan.dt_s
    F, v = sk.workspace()
    V = sk._views(F)
    x, q, Lu = v["x"], v["q"], v["Lu"]
    x[:] = reach.x
    sk.tendon_map(x, mm.epsilon, mm.kappa, q, Lu)
    J_obs, v_full, chain = np.zeros((3 * n_org, N)), np.zeros((n_org, 3)), np.empty((5, 4, 4))
    sense = np.zeros(N, dtype=np.int32)
    port = np.ascontiguousarray(plan.rcm_m, dtype=float)
    for t in range(plan.n_steps):
        pin.computeJointJacobians(model, data, q)
        posture = bool(plan.phase[t] == 1)
        m1, m2 = sk.stage_tasks(
            V, J_obs, v_full, data.J, data.oMi[7].homogeneous, chain, k["placements"],
            k["axes"], t, plan.p_ref[t], plan.R_ref[t], plan.v_ref[t], plan.w_ref[t],
            plan.rcm_velocity[t], port, sim._organ_c, sim._organ_r, k["shaft_off"],
            k["tip_off"], k["tip_rot"], k["lim"], gains, k["damp2"], rec, posture, fld.kind,
            fld.grid_meta, fld.grid_data, fld.fade, fld.fade_params,
        )  # fmt: skip
        w, _, flag, _ = daqp.solve(v["H1"], v["g1"], np.zeros((0, N)), v["u1"], v["l1"], sense)
        sk.stage_level2(V, w, flag > 0, m1)
        Z1 = v["Z1"][: N * m1].reshape(N, m1)
        Hr2 = v["Hr2"][: m1 * m1].reshape(m1, m1)
        w, _, flag, _ = daqp.solve(Hr2, v["gr2"][:m1], Z1, v["hi"], v["lo"], sense)
        assert flag > 0
        sk.stage_level3(V, J_obs, v_full, w, True, posture, gains, m1, m2)
        Z2 = v["Z2"][: N * m2].reshape(N, m2)
        Hr3 = v["Hr3"][: m2 * m2].reshape(m2, m2)
        w, _, flag, _ = daqp.solve(Hr3, v["gr3"][:m2], Z2, v["hi"], v["lo"], sense)
        assert flag > 0
        params = np.array([mm.epsilon, mm.kappa])
        assert sk.stage_finish(V, w, True, plan.dt_s, t, rec, params, m2)
    return rec, x.copy()


@pytest.mark.parametrize("port", [(0.10, 100.0), (-0.15, 165.0)])
def test_one_call_step_equals_the_stagewise_loop_bit_for_bit(sim: Simulator, port) -> None:
    plan, reach = _plan(sim, *port)
    rec, x_end = _stagewise(sim, plan, reach)
    lay = sk.record_layout(len(sim._organ_c))
    ser = sim._track_fast(plan, reach)
    assert np.array_equal(ser.xs[:-1], rec[:, lay["x"]]) and np.array_equal(ser.xs[-1], x_end)
    for name, col in (("c", "c"), ("dex", "dex"), ("s", "s"), ("rcm_err", "rcm_error")):
        assert np.array_equal(getattr(ser, name), rec[:, lay[col]]), name
    assert np.array_equal(ser.tip_err, rec[:, lay["tip_error"]])
    assert np.array_equal(ser.vreps[:-1].reshape(len(rec), -1), rec[:, lay["v_rep"]])


def test_pinocchio_arrays_read_in_place_follow_the_kinematics(sim: Simulator) -> None:
    """The step reads data.J and joint 7's placement through arrays fetched once a run:
    they must be views that computeJointJacobians updates, not copies."""
    model, data = sim.robot.model, sim.robot.data
    J, R7, p7 = data.J, data.oMi[7].rotation, data.oMi[7].translation
    for _ in range(3):
        q = RNG.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        before = (J.copy(), R7.copy(), p7.copy())
        pin.computeJointJacobians(model, data, q)
        assert not np.array_equal(J, before[0]) and not np.array_equal(p7, before[2])
        assert np.array_equal(J, data.J)
        assert np.array_equal(R7, data.oMi[7].rotation)
        assert np.array_equal(p7, data.oMi[7].translation)


def test_step_workspace_regions_fit(sim: Simulator) -> None:
    for n_org in (1, 2, 7):
        F, v = sk.step_workspace(n_org)
        assert v["J_obs"].shape == (3 * n_org, N) and v["v_full"].shape == (n_org, 3)
        assert v["v_full"].__array_interface__["data"][0] + 24 * n_org == (
            F.__array_interface__["data"][0] + 8 * len(F)
        )
        D = F[sk.STEP_QP : sk.STEP_ORGANS]
        assert np.array_equal(D, daqp_c.buffer())


def test_failed_levels_are_counted_and_make_the_port_infeasible(sim, monkeypatch) -> None:
    """The status bits of the compiled step become the counts and the reason, as the
    per-level glue reported them (levels 1–2 make the port infeasible, level 3 not)."""
    real = sk.step
    calls = {"t": 0}

    def failing(*args):
        status = real(*args)
        t = calls["t"]
        calls["t"] += 1
        return status | (sk.FAIL_L3 if t == 2 else 0) | (sk.FAIL_L2 if t == 5 else 0)

    monkeypatch.setattr(sk, "step", failing)
    run = sim.run(0.10, 100.0)
    assert not run.feasible and run.reason == "QP level 2 failed at step 5"
    assert run.qp_failures == 2 and run.qp_fallbacks == 2

    def not_finite(*args):
        return real(*args) | sk.NOT_FINITE

    monkeypatch.setattr(sk, "step", not_finite)
    with pytest.raises(SolverError, match="non-finite"):
        sim.run(0.10, 100.0)


def test_another_motor_map_takes_the_python_branch_with_the_same_result(sim, monkeypatch) -> None:
    """A motor map that is not the kernel's tendon map is evaluated in Python each step
    (q and L written into the workspace before the call): the default map's subclass
    takes that branch and must track like the compiled map (numpy's sin/cos against
    numba's: last digits at most)."""

    class SameTendons(TendonCouplingMap):
        pass

    want = sim.run(0.10, 100.0)
    mm = sim.robot.motor_map
    monkeypatch.setattr(sim.robot, "motor_map", SameTendons(mm.epsilon, mm.kappa))
    got = sim.run(0.10, 100.0)
    assert got.feasible == want.feasible and got.steps == want.steps
    np.testing.assert_allclose(got.metrics.as_tuple(), want.metrics.as_tuple(), rtol=1e-9)
    assert got.rcm_max_m == pytest.approx(want.rcm_max_m, rel=1e-6)
