"""Files for other tools: exported port (portopt.port/1), trajectory (portopt.trajectory/1)."""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import Any

import numpy as np

from .. import __version__
from ..case.scene import Scene
from ..clearance.check import collides
from ..clearance.summary import organ_infeasible
from ..errors import InputError
from ..search import key

PORT_SCHEMA = "portopt.port/1"
TRAJECTORY_SCHEMA = "portopt.trajectory/1"


def _num(v: Any) -> Any:
    if v is None:
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _list(a: np.ndarray) -> list:
    """Nested lists with NaN/inf as null (strict JSON)."""
    arr = np.asarray(a, dtype=float)
    out = arr.tolist()

    def fix(x: Any) -> Any:
        if isinstance(x, list):
            return [fix(y) for y in x]
        return x if math.isfinite(x) else None

    return fix(out)


def search_entry(search_doc: dict[str, Any], z_m: float, alpha_deg: float) -> dict[str, Any] | None:
    """The search's whole entry of the port at (z [m], α [deg]): one of its ``ports``, or
    its refined optimum ``best_refined`` (a 1 cm / 1° lattice port, kept whole only
    there); None if neither."""
    k = key(z_m, alpha_deg)
    for p in search_doc.get("ports") or []:
        if key(p["z_m"], p["alpha_deg"]) == k:
            return p
    r = search_doc.get("best_refined")
    if r is not None and key(r["z_m"], r["alpha_deg"]) == k:
        return r
    return None


def is_optimum(search_doc: dict[str, Any], port: dict[str, Any]) -> bool:
    """Whether ``port`` is the search's resilient optimum: ``best``, or ``best_refined``
    (the optimum of the refined lattice, with ``--refine``)."""
    k = key(port["z_m"], port["alpha_deg"])
    return any(
        b is not None and key(b["z_m"], b["alpha_deg"]) == k
        for b in (search_doc.get("best"), search_doc.get("best_refined"))
    )


def find_port(
    search_doc: dict[str, Any], z_m: float | None = None, alpha_deg: float | None = None
) -> tuple[dict[str, Any], bool]:
    """The port of a search at (z, α) (:func:`search_entry`), or its resilient optimum
    (``best``) when both are None.

    Returns (port, is_resilient_optimum: :func:`is_optimum`). Raises InputError if absent.
    """
    if z_m is None and alpha_deg is None:
        best = search_doc.get("best")
        if best is None:
            raise InputError("--run: the search has no feasible port to export")
        z_m, alpha_deg = best["z_m"], best["alpha_deg"]
    elif z_m is None or alpha_deg is None:
        raise InputError("--z and --alpha must be given together")
    p = search_entry(search_doc, z_m, alpha_deg)
    if p is None:
        k = key(z_m, alpha_deg)
        fine = (search_doc.get("refined") or {}).get("ports") or []
        if any(key(q["z_m"], q["alpha_deg"]) == k for q in fine):
            r = search_doc["best_refined"]
            raise InputError(
                f"--z/--alpha: z={z_m} m, alpha={alpha_deg} deg is a refined lattice port; "
                "only the refined optimum is kept whole: export it with "
                f"--z {r['z_m']:g} --alpha {r['alpha_deg']:g}"
            )
        raise InputError(f"--z/--alpha: no port at z={z_m} m, alpha={alpha_deg} deg in this search")
    if collides(p):
        raise InputError(
            f"--z/--alpha: the robot collides at z={z_m} m, alpha={alpha_deg} deg "
            f"({p['reason']}); such a port is not exported"
        )
    if organ_infeasible(p):
        raise InputError(
            f"--z/--alpha: the tool crosses an organ at z={z_m} m, alpha={alpha_deg} deg "
            f"({p['reason']}); such a port is not exported"
        )
    return p, is_optimum(search_doc, p)


def search_summary(search_doc: dict[str, Any], scene: Scene | None = None) -> dict[str, Any]:
    """How complete a ``portopt.search/1`` document is: the exported port's ``search``.

    ``ports_total`` is the region's candidate ports, ``ports_scored`` those with their
    ranking score (with resilience: the port and all 12 neighbours simulated);
    ``complete`` is False for a cancelled search or one that lacks ports (a reopened
    cancelled case), whose best is only the best so far.
    """
    from ..case.scene import scene_from_dict

    if scene is None:
        scene = scene_from_dict(search_doc["scene"])
    ports = search_doc.get("ports") or []
    resilience = bool(search_doc.get("resilience_enabled"))
    scored = sum(1 for p in ports if not resilience or p.get("resilience") is not None)
    total = scene.region.size
    cancelled = bool(search_doc.get("cancelled"))
    return {
        "complete": not cancelled and scored == total,
        "cancelled": cancelled,
        "ports_scored": scored,
        "ports_total": total,
    }


def port_document(
    port: dict[str, Any],
    scene: Scene,
    resilient: bool,
    created: str | None = None,
    search: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The ``portopt.port/1`` document of one port of a search.

    ``resilient`` says whether this port is the search's resilient optimum; ``search``
    (:func:`search_summary`) says whether that search was complete, so that the best
    of a cancelled search is not taken for the answer.
    """
    m = port.get("metrics") or {}
    r = port.get("resilience") or {}
    extra = {"search": dict(search)} if search is not None else {}
    return {
        "schema": PORT_SCHEMA,
        "scene": {"name": scene.name, "hash": scene.hash()},
        "z_m": port["z_m"],
        "alpha_deg": port["alpha_deg"],
        "position_base_m": port["position_m"],
        # A skin port's outward skin normal (the hole frame's z); absent for cylinder ports.
        **({"skin_normal": port["normal"]} if "normal" in port else {}),
        "insertion_direction": port["direction"],
        "resilient": bool(resilient),
        "feasible": port["feasible"],
        "reason": port["reason"],
        "metrics": {
            "c_mean": m.get("c_mean"),
            "c_max": m.get("c_max"),
            "dex_mean": m.get("dex_mean"),
            "dex_min": m.get("dex_min"),
            "s_mean": m.get("s_mean"),
            "s_max": m.get("s_max"),
            "F": m.get("F"),
            "F_star": r.get("F_star"),
            "deltas": r.get("deltas"),
            # The tool's least clearance to the organs it must not cross [m] (issue 18).
            **({"organ_clearance_m": m["organ_clearance_m"]} if "organ_clearance_m" in m else {}),
        },
        **({"warnings": list(port["warnings"])} if port.get("warnings") else {}),
        "errors": port.get("errors"),
        "robot": {
            "name": scene.robot.name,
            "base_pose": {
                "xyz_m": [float(v) for v in scene.robot.base_xyz_m],
                "rpy_deg": [float(v) for v in scene.robot.base_rpy_deg],
            },
        },
        "created": created or datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "software": __version__,
        **extra,
    }


def trajectory_document(run, lower: np.ndarray, upper: np.ndarray) -> dict[str, Any]:
    """The ``portopt.trajectory/1`` document of a recorded :class:`PortRun`."""
    tr = run.trajectory
    if tr is None:
        raise ValueError("run was not recorded")
    g = run.geometry
    from ..search import summarise

    summ = summarise(run)
    return {
        "schema": TRAJECTORY_SCHEMA,
        "software": __version__,
        "z_m": g.z_m,
        "alpha_deg": g.alpha_deg,
        "position_m": summ["position_m"],
        "direction": summ["direction"],
        "feasible": run.feasible,
        "reason": run.reason,
        "dt_s": tr.dt_s,
        "phases": [{"name": n, "start": a, "end": b} for n, a, b in tr.phases],
        "q": _list(tr.q),
        "x": _list(tr.x),
        "tip_m": _list(tr.tip),
        "tip_ref_m": _list(tr.tip_ref),
        "rcm_point_m": _list(tr.rcm_point),
        "rcm_error_m": _list(tr.rcm_error),
        "c": _list(tr.c),
        "dex": _list(tr.dex),
        "s": _list(tr.s),
        "nearest_points_m": _list(tr.nearest),
        "v_rep": _list(tr.v_rep),
        "metrics": summ["metrics"],
        "errors": summ["errors"],
        "joint_limits": {"lower": _list(lower), "upper": _list(upper)},
        # The robot's clearance to the table and the body at every step [m] and its
        # closest pair (robot point, obstacle point) [m], world frame (issue 11).
        **(
            {
                "clearance_m": _list(tr.clearance),
                "closest_pair_m": _list(tr.closest),
                "closest_link": list(tr.closest_link or []),
                "clearance": summ.get("clearance"),
            }
            if tr.clearance is not None
            else {}
        ),
    }
