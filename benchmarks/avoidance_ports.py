"""What the avoidance rows do on a case's whole region (issue 20 §3), in one run:

    python benchmarks/avoidance_ports.py [--scene SCENE.json] [--out RESULT.json]

Per port, four simulations: today's product (compiled, whole-robot check), the same
without the clearance check and without both checks (what physics and the organs allow
at all), and the avoidance rows (``ControllerConfig(avoidance=True)``, compiled, or with
``--implementation reference`` the reference path's), whose feasible runs are then
checked independently of the post-check's sweep: coal's exact distance of every capsule
at every recorded step. The same path without rows tells which feasible ports keep
their results to the bit. Prints the counts, the ports saved, changed and lost, and the
reasons of the infeasible ones; about 2 minutes on the default case (one core; 12 with
the reference path).
"""

from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np


def reason_kind(reason: str) -> str:
    """A port's infeasibility reason, in one of a few words."""
    if reason.startswith("reach"):
        return "reach IK"
    if " passes " in reason:
        return "organ check"
    if "RCM" in reason:
        return "RCM broken"
    if "QP level" in reason:
        return "QP level failed"
    if "(reach)" in reason:
        return "clearance, replayed reach"
    return "clearance, tracked phases"


def main() -> None:
    from portopt_core.case.io import default_scene, load_scene
    from portopt_core.sim.simulate import ControllerConfig, Simulator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--implementation", choices=("fast", "reference"), default="fast")
    ap.add_argument(
        "--no-organ-check", action="store_true", help="no organ check (the issue's 53 ports)"
    )
    args = ap.parse_args()
    impl = args.implementation
    scene = load_scene(args.scene) if args.scene else default_scene()
    organs = not args.no_organ_check
    sims = {
        "today": Simulator(scene, ControllerConfig(organ_check=organs)),
        "no clearance check": Simulator(
            scene, ControllerConfig(clearance=False, organ_check=organs)
        ),
        "no clearance or organ check": Simulator(
            scene, ControllerConfig(clearance=False, organ_check=False)
        ),
        "avoidance": Simulator(
            scene, ControllerConfig(implementation=impl, avoidance=True, organ_check=organs)
        ),
    }
    # The same path without rows: its runs are the bits a port keeps without a row.
    without = "today"
    if impl == "reference":
        sims["reference"] = Simulator(
            scene, ControllerConfig(implementation="reference", organ_check=organs)
        )
        without = "reference"
    av = sims["avoidance"]
    cm = av.collision
    shaft = cm.links.index("iges_shaft")
    rows = []
    t0 = time.perf_counter()
    t_av = 0.0
    for z, a in scene.region.ports():
        row: dict = {"z_m": z, "alpha_deg": a}
        for name, sim in sims.items():
            if name == "avoidance":
                continue
            r = sim.run(z, a)
            row[name] = {"feasible": r.feasible, "reason": r.reason,
                         "F": r.metrics.F if r.feasible else None}  # fmt: skip
            if name == without:
                row["_ref_metrics"] = r.metrics if r.feasible else None
        t = time.perf_counter()
        r = av.run(z, a, record=True)
        t_av += time.perf_counter() - t
        entry = {
            "feasible": r.feasible,
            "reason": r.reason,
            "F": r.metrics.F if r.feasible else None,
        }
        if r.feasible:
            traj = r.trajectory
            n_reach = next(stop - start for nm, start, stop in traj.phases if nm == "reach")
            port = r.geometry.position_m
            D = np.array([cm.per_link(av.robot.joint_config(x), None if i < n_reach else port)
                          for i, x in enumerate(traj.x)])  # fmt: skip
            entry["every_step_min_arm_m"] = float(np.delete(D, shaft, axis=1).min())
            entry["every_step_min_shaft_m"] = float(D[:, shaft].min())
            entry["same_bits_as_without_rows"] = bool(row["_ref_metrics"] == r.metrics)
        row["avoidance"] = entry
        del row["_ref_metrics"]
        rows.append(row)
    total = time.perf_counter() - t0

    def count(name: str) -> int:
        return sum(r[name]["feasible"] for r in rows)

    print(f"{len(rows)} ports, {total:.0f} s ({t_av:.0f} s in the avoidance runs)")
    for name in ("today", "no clearance check", "no clearance or organ check", "avoidance"):
        print(f"  feasible, {name}: {count(name)}")
    saved = [r for r in rows if r["avoidance"]["feasible"] and not r["today"]["feasible"]]
    lost = [r for r in rows if r["today"]["feasible"] and not r["avoidance"]["feasible"]]
    feas = [r["avoidance"] for r in rows if r["avoidance"]["feasible"]]
    changed = [r for r in rows if r["today"]["feasible"] and r["avoidance"]["feasible"]
               and not r["avoidance"]["same_bits_as_without_rows"]]  # fmt: skip
    print(f"  saved {len(saved)}, lost {len(lost)}, today's feasible with other results: "
          f"{len(changed)} {[(r['z_m'], r['alpha_deg']) for r in changed]}")  # fmt: skip
    if feas:
        print(f"  every step, exact: arm >= {min(e['every_step_min_arm_m'] for e in feas):.4f} m, "
              f"shaft >= {min(e['every_step_min_shaft_m'] for e in feas):.5f} m")  # fmt: skip
    kinds = collections.Counter(reason_kind(r["avoidance"]["reason"]) for r in rows
                                if not r["avoidance"]["feasible"])  # fmt: skip
    print(f"  infeasible with the rows, by reason: {dict(kinds)}")
    ceiling = [r for r in rows if r["no clearance check"]["feasible"]
               and not r["avoidance"]["feasible"]]  # fmt: skip
    for r in ceiling:
        print(f"  allowed without the check, lost: ({r['z_m']:+.2f}, {r['alpha_deg']:.0f}) "
              f"{r['avoidance']['reason'][:110]}")  # fmt: skip
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
