"""Where the fast path's control step spends its time, part by part [µs per step].

    python benchmarks/profile_step.py [--repeats 3]
    PYTHONPATH=<checkout of daf364c> python benchmarks/profile_step.py --stagewise

The default case's 5 ports of bench_step.py, tracked ``--repeats`` times in one process
(clearance off: only the tracking is timed). Printed: the tracking's median per step
without instrumentation, then its parts.

Default (this tree's one-call step, :func:`portopt_core.sim.step_kernel.step`): the parts
inside the compiled call are timed by a copy of ``step`` that reads a monotonic clock
(clock_gettime, through ctypes) between its stages, substituted for it; the copy's
results are checked equal to the real step's before it is trusted. pinocchio's
kinematics are timed in place (a wrapper, its own cost taken off), numba's dispatch of
the call's 10 arguments apart (an empty compiled function of 10 arrays); the rest of
the plain loop is the remainder. Instrumented and plain runs alternate port by port;
medians over the runs. The clock reads add to the instrumented total (printed beside
the plain one), so the parts are a little high and the remainder a little low.

``--stagewise`` (trees before issue 13 §2, where Python called four stages and
``daqp.solve`` three times a step): each of those calls is wrapped with a timer (the
wrapper's own cost measured and subtracted); the remainder is the loop's Python glue.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

PORTS = ((0.10, 100.0), (0.0, 95.0), (-0.15, 165.0), (0.10, 120.0), (-0.05, 155.0))


def jobs() -> tuple[Any, list[tuple[Any, Any]]]:
    """A Simulator of the default case (clearance off) and each port's (plan, reach)."""
    from portopt_core.case.io import default_scene
    from portopt_core.sim.reach import solve_reach
    from portopt_core.sim.simulate import ControllerConfig, Simulator
    from portopt_core.sim.task_plan import build_plan, port_geometry

    sim = Simulator(default_scene(), ControllerConfig(clearance=False))
    sim.run(*PORTS[0])  # warm-up
    out = []
    for z, a in PORTS:
        geom = port_geometry(sim.scene, z, a)
        reach = solve_reach(sim.robot, geom.position_m, geom.direction)
        sim.robot.update(reach.x)
        out.append((build_plan(sim.scene, geom, sim.robot.tip_pose().rotation.copy()), reach))
    return sim, out


def tracked_us(sim: Any, work: list[tuple[Any, Any]], repeats: int) -> tuple[float, int]:
    """Median µs per step of ``sim._track_fast`` over the ports × repeats, and the steps."""
    per, steps = [], 0
    for _ in range(repeats):
        for plan, reach in work:
            t0 = time.perf_counter()
            sim._track_fast(plan, reach)
            per.append(1e6 * (time.perf_counter() - t0) / plan.n_steps)
            steps += plan.n_steps
    return statistics.median(per), steps


def stagewise(repeats: int) -> None:
    """Profile the per-stage loop of a tree before the one-call step (see module doc)."""
    import daqp
    import pinocchio as pin

    from portopt_core.sim import step_kernel as sk

    sim, work = jobs()
    acc: dict[str, float] = {}
    pc = time.perf_counter_ns
    originals: list[tuple[Any, str, Any]] = []
    wrapped: list[tuple[Any, str, Any]] = []

    def wrap(owner: Any, name: str, key: str | Callable[..., str]) -> Any:
        f = getattr(owner, name)

        def timed(*a: Any) -> Any:
            t0 = pc()
            r = f(*a)
            k = key(*a) if callable(key) else key
            acc[k] = acc.get(k, 0.0) + (pc() - t0) - wrapper_ns
            return r

        originals.append((owner, name, f))
        wrapped.append((owner, name, timed))
        return timed

    class Box:
        @staticmethod
        def noop(*a: Any) -> None:
            return None

    # The wrappers' own cost per call: a wrapped no-op (subtracted from every call).
    wrapper_ns = 0.0
    box = Box()
    box.noop = wrap(box, "noop", "_noop")  # type: ignore[method-assign]
    for _ in range(100_000):
        box.noop(1, 2, 3)
    wrapper_ns = acc.pop("_noop") / 100_000
    del originals[-1], wrapped[-1]
    for name in ("stage_tasks", "stage_level2", "stage_level3", "stage_finish"):
        wrap(sk, name, name)
    wrap(pin, "computeJointJacobians", "pinocchio computeJointJacobians")
    wrap(
        daqp,
        "solve",
        lambda H, f, A, *r: "daqp.solve level 1" if A.shape[0] == 0 else "daqp.solve levels 2-3",
    )
    for owner, name, f in originals:
        setattr(owner, name, f)
    plain: list[float] = []
    runs: list[dict[str, float]] = []
    for r in range(repeats + 1):
        for plan, reach in work:
            t0 = time.perf_counter()
            sim._track_fast(plan, reach)
            wall = 1e6 * (time.perf_counter() - t0) / plan.n_steps
            acc.clear()
            for owner, name, f in wrapped:
                setattr(owner, name, f)
            try:
                sim._track_fast(plan, reach)
            finally:
                for owner, name, f in originals:
                    setattr(owner, name, f)
            if r:  # the first round warms up
                plain.append(wall)
                runs.append({k: v / plan.n_steps / 1e3 for k, v in acc.items()})
    total = statistics.median(plain)
    print(f"# load {os.getloadavg()[0]:.2f}; tracking {total:.2f} µs/step (uninstrumented; "
          f"the wrappers' own {wrapper_ns:.0f} ns a call subtracted)")  # fmt: skip
    parts = 0.0
    for k in sorted(runs[0]):
        us = statistics.median(run.get(k, 0.0) for run in runs)
        parts += us
        print(f"{k:42s} {us:6.2f} µs/step")
    print(f"{'Python glue (the remainder)':42s} {total - parts:6.2f} µs/step")


def one_call(repeats: int) -> None:
    """Profile this tree's one-call step (see module doc)."""
    import pinocchio as pin
    from numba import njit

    from portopt_core.sim import daqp_c
    from portopt_core.sim import step_kernel as sk

    libc = ctypes.CDLL(None)
    clock = libc.clock_gettime
    clock.argtypes = [ctypes.c_int, ctypes.c_void_p]
    clock.restype = ctypes.c_int
    monotonic = 1  # CLOCK_MONOTONIC

    @njit
    def now(ts: np.ndarray) -> int:
        clock(monotonic, ts.ctypes)
        return ts[0] * 1_000_000_000 + ts[1]

    N, views = sk.N, sk._views
    st_tasks, st2, st3, st_fin, qp = (
        sk.stage_tasks, sk.stage_level2, sk.stage_level3, sk.stage_finish, daqp_c.quadprog
    )  # fmt: skip
    KI_T, KI_NORG, KI_TENDON = sk.KI_T, sk.KI_NORG, sk.KI_TENDON
    M7o, CHo, Wo, QPo, ORo = sk.STEP_M7, sk.STEP_CHAIN, sk.STEP_W, sk.STEP_QP, sk.STEP_ORGANS
    K_ = (sk.K_SHAFT, sk.K_TIP_OFF, sk.K_TIP_ROT, sk.K_LIM, sk.K_GAINS, sk.K_DAMP2,
          sk.K_PLACEMENTS, sk.K_PORT, sk.K_MAP, sk.K_FADE_PARAMS, sk.K_ORGANS)  # fmt: skip
    KSH, KTO, KTR, KLIM, KG, KD2, KPL, KPO, KMAP, KFP, KORG = K_
    KIAX, KIK = sk.KI_AXES, sk.KI_KINDS

    @njit
    def step_timed(F, K, KI, plan, rec, J, R7, p7, gm, gd, acc, ts):  # type: ignore[no-untyped-def]
        # A copy of step_kernel.step with clock reads between the stages (kept in step).
        T0 = now(ts)
        t, n_org = KI[KI_T], KI[KI_NORG]
        V = views(F)
        H1, g1, l1, u1 = V[0], V[1], V[2], V[3]
        Z1, Hr2, gr2, lo, hi, Z2, Hr3, gr3 = V[8], V[9], V[10], V[11], V[12], V[13], V[14], V[15]
        M7 = F[M7o:CHo].reshape((4, 4))
        chain = F[CHo:Wo].reshape((5, 4, 4))
        wq, D = F[Wo:QPo], F[QPo:ORo]
        J_obs = F[ORo : ORo + 36 * n_org].reshape((3 * n_org, N))
        v_full = F[ORo + 36 * n_org : ORo + 39 * n_org].reshape((n_org, 3))
        gains = K[KG:KD2]
        map_params = K[KMAP : KMAP + 2] if KI[KI_TENDON] else K[KMAP:KMAP]
        for i in range(3):
            for j in range(3):
                M7[i, j] = R7[i, j]
            M7[i, 3] = p7[i]
            M7[3, i] = 0.0
        M7[3, 3] = 1.0
        row = plan[t]
        posture = row[21] > 0.5
        T1 = now(ts)
        m1, m2 = st_tasks(
            V, J_obs, v_full, J, M7, chain, K[KPL:KPO].reshape((5, 4, 4)), KI[KIAX:KIK], t,
            row[0:3], row[3:12].reshape((3, 3)), row[12:15], row[15:18], row[18:21],
            K[KPO:KMAP], K[KORG : KORG + 3 * n_org].reshape((n_org, 3)),
            K[KORG + 3 * n_org : KORG + 4 * n_org], K[KSH:KTO].reshape((28, 3)), K[KTO:KTR],
            K[KTR:KLIM].reshape((3, 3)), K[KLIM:KG].reshape((5, N)), gains, K[KD2:KPL], rec,
            posture, KI[KIK : KIK + n_org], gm, gd, K[KORG + 4 * n_org : KORG + 5 * n_org],
            K[KFP:KORG],
        )  # fmt: skip
        T2 = now(ts)
        ok = qp(H1, g1, H1, N, 0, u1, l1, D, wq) > 0
        T3 = now(ts)
        st2(V, wq, ok, m1)
        T4 = now(ts)
        ok = False
        if m1 > 0:
            ok = qp(Hr2[: m1 * m1].reshape((m1, m1)), gr2[:m1], Z1[: N * m1].reshape((N, m1)),
                    m1, N, hi, lo, D, wq) > 0  # fmt: skip
        T5 = now(ts)
        st3(V, J_obs, v_full, wq[:m1], ok, posture, gains, m1, m2)
        T6 = now(ts)
        ok = False
        if m2 > 0:
            ok = qp(Hr3[: m2 * m2].reshape((m2, m2)), gr3[:m2], Z2[: N * m2].reshape((N, m2)),
                    m2, N, hi, lo, D, wq) > 0  # fmt: skip
        T7 = now(ts)
        st_fin(V, wq[:m2], ok, gains[7], t, rec, map_params, m2)
        KI[KI_T] = t + 1
        T8 = now(ts)
        for i, (a, b) in enumerate(((T0, T1), (T1, T2), (T2, T3), (T3, T4), (T4, T5),
                                    (T5, T6), (T6, T7), (T7, T8))):  # fmt: skip
            acc[i] += b - a
        return 0

    sim, work = jobs()
    acc = np.zeros(8, dtype=np.int64)
    ts = np.zeros(2, dtype=np.int64)
    real = sk.step

    def timed(*a: Any) -> int:
        return int(step_timed(*a, acc, ts))

    # pinocchio's kinematics timed in place (a wrapper; its own cost measured and taken off)
    jac = pin.computeJointJacobians
    kin_ns = [0.0]

    def jac_timed(*a: Any) -> None:
        t0 = time.perf_counter_ns()
        jac(*a)
        kin_ns[0] += time.perf_counter_ns() - t0

    def noop(*a: Any) -> None:
        return None

    t0 = time.perf_counter_ns()
    for _ in range(100_000):
        t1 = time.perf_counter_ns()
        noop(1, 2, 3)
        kin_ns[0] += time.perf_counter_ns() - t1
    wrapper_ns = kin_ns[0] / 100_000
    kins = []

    plain, timed_runs, parts = [], [], []
    for r in range(repeats + 1):
        for plan, reach in work:
            # Alternated, port by port, so that the machine's drift hits both alike.
            t0 = time.perf_counter()
            want = sim._track_fast(plan, reach)
            plain.append(1e6 * (time.perf_counter() - t0) / plan.n_steps)
            acc[:] = 0
            kin_ns[0] = 0.0
            sk.step = timed
            pin.computeJointJacobians = jac_timed
            try:
                t0 = time.perf_counter()
                got = sim._track_fast(plan, reach)
                timed_runs.append(1e6 * (time.perf_counter() - t0) / plan.n_steps)
            finally:
                sk.step = real
                pin.computeJointJacobians = jac
            kins.append((kin_ns[0] / plan.n_steps - wrapper_ns) / 1e3)
            if not (np.array_equal(got.xs, want.xs) and np.array_equal(got.c, want.c)):
                raise SystemExit("the instrumented copy differs from step_kernel.step: update it")
            parts.append(acc / plan.n_steps / 1e3)
            if r == 0:  # the first round compiles the copy
                plain.pop(), timed_runs.pop(), parts.pop(), kins.pop()
    total, timed_total = statistics.median(plain), statistics.median(timed_runs)
    part_us = np.median(np.array(parts), axis=0)
    kin = statistics.median(kins)
    n = 20_000

    @njit
    def empty(a, b, c, d, e, f, g, h, i, j):  # type: ignore[no-untyped-def]
        return 0

    args = [np.zeros(3)] * 10
    empty(*args)
    t0 = time.perf_counter()
    for _ in range(n):
        empty(*args)
    dispatch = 1e6 * (time.perf_counter() - t0) / n
    print(f"# load {os.getloadavg()[0]:.2f}; tracking {total:.2f} µs/step (uninstrumented), "
          f"{timed_total:.2f} instrumented")  # fmt: skip
    names = ("unpack the arguments, joint 7's placement", "stage_tasks",
             "daqp level 1 (C)", "stage_level2", "daqp level 2 (C)", "stage_level3",
             "daqp level 3 (C)", "stage_finish")  # fmt: skip
    for name, us in zip(names, part_us, strict=True):
        print(f"{name:42s} {us:6.2f} µs/step")
    print(f"{'pinocchio computeJointJacobians':42s} {kin:6.2f} µs/step")
    print(f"{'numba dispatch of the call (10 arrays)':42s} {dispatch:6.2f} µs/step")
    rest = total - float(np.sum(part_us)) - kin - dispatch
    print(f"{'the rest of the Python loop (remainder)':42s} {rest:6.2f} µs/step")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--stagewise", action="store_true", help="profile a tree before the one-call step"
    )
    args = ap.parse_args()
    (stagewise if args.stagewise else one_call)(args.repeats)


if __name__ == "__main__":
    main()
