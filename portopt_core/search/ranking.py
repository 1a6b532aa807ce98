"""Assembling a port's entry (its resilience block from its 12 neighbours), the two
rankings and the paper's Table I."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from ..metrics import Aggregates
from ..resilience import deltas, neighbours, resilient_fitness
from .summary import _finite


def _agg(summary: dict[str, Any]) -> Aggregates | None:
    m = summary.get("metrics")
    if m is None or any(
        m.get(k) is None for k in ("c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max")
    ):
        return None
    return Aggregates(m["c_mean"], m["c_max"], m["dex_mean"], m["dex_min"], m["s_mean"], m["s_max"])


def scored(summary: dict[str, Any]) -> bool:
    """A location that counts as feasible for resilience: feasible, with all six
    aggregates (an infeasible neighbour, or centre, leaves the port without F*)."""
    return bool(summary["feasible"]) and _agg(summary) is not None


def assemble_port(
    center: dict[str, Any], neigh: list[dict[str, Any] | None] | None
) -> dict[str, Any]:
    """A port's entry of the search JSON, with its resilience block from its 12 neighbours
    (in :func:`~portopt_core.resilience.neighbours` order).

    ``neigh`` None: no resilience block (``resilience`` null). An entry None is a
    neighbour not simulated (skipped because no answer depends on it, or not reached
    before a cancel). With every neighbour known the block is the paper's (Δ1..Δ6 and
    F* when the centre and all 12 are feasible). With some unknown:

    * if F* is already known not to exist (the centre, or a known neighbour, is
      infeasible) the block says so: ``F_star`` null, ``infeasible_neighbours`` counts the
      known infeasible ones (the true count is at least that and at most that plus
      ``unknown_neighbours``), each unknown neighbour is listed with ``"simulated":
      false`` and null ``feasible``, ``reason`` and ``metrics``;
    * otherwise F* is still open: ``resilience`` is null (not scored yet).
    """
    port = dict(center)
    if neigh is None:
        port["resilience"] = None
        return port
    unknown = sum(1 for n in neigh if n is None)
    known = [n for n in neigh if n is not None]
    infeasible = sum(1 for n in known if not scored(n))
    agg = _agg(center)
    centre_ok = agg is not None and bool(center["feasible"])
    if unknown and centre_ok and infeasible == 0:
        port["resilience"] = None  # F* still open
        return port
    where = neighbours(center["z_m"], center["alpha_deg"]) if unknown else []
    entries = []
    for i, n in enumerate(neigh):
        if n is None:
            z, a = where[i]
            entries.append(
                {
                    "z_m": z,
                    "alpha_deg": a,
                    "feasible": None,
                    "reason": None,
                    "metrics": None,
                    "simulated": False,
                }
            )
            continue
        entries.append(
            {
                "z_m": n["z_m"],
                "alpha_deg": n["alpha_deg"],
                "feasible": n["feasible"],
                "reason": n["reason"],
                "metrics": n["metrics"],
            }
        )
    block: dict[str, Any] = {
        "deltas": None,
        "F_star": None,
        "infeasible_neighbours": infeasible,
        "neighbours": entries,
    }
    if unknown:
        # Written only then: a search that knows every neighbour writes the same block
        # as before this key existed.
        block["unknown_neighbours"] = unknown
    if centre_ok and infeasible == 0 and not unknown:
        d = deltas(agg, [_agg(n) for n in known])  # type: ignore[misc]
        block["deltas"] = [float(v) for v in d]
        block["F_star"] = _finite(resilient_fitness(agg, d))
    port["resilience"] = block
    return port


def rank_key_plain(p: dict[str, Any]) -> tuple[int, float]:
    """Sort key of the plain ranking: min F; infeasible ports last."""
    F = (p.get("metrics") or {}).get("F")
    return (0, F) if p.get("feasible") and F is not None else (1, 0.0)


def rank_key_resilient(p: dict[str, Any]) -> tuple[int, float]:
    """Sort key of the resilient ranking: min F*; then ports without F* (an infeasible
    neighbour) by F; infeasible ports last."""
    r = p.get("resilience")
    if p.get("feasible") and r and r.get("F_star") is not None:
        return (0, r["F_star"])
    F = (p.get("metrics") or {}).get("F")
    if p.get("feasible") and F is not None:
        return (1, F)
    return (2, 0.0)


def best_by(
    ports: Iterable[dict[str, Any]], rank_key: Callable[[dict[str, Any]], tuple[int, float]]
) -> dict[str, Any] | None:
    """The first of ``ports`` by ``rank_key`` among those in its first class (a feasible
    port with F for :func:`rank_key_plain`, with a full F* for :func:`rank_key_resilient`),
    or None if there is none: the search's optimum."""
    ok = [p for p in ports if rank_key(p)[0] == 0]
    return min(ok, key=rank_key) if ok else None


TABLE_ROWS = (
    ("Optimal Average Cost", "c_mean", min),
    ("Optimal Maximum Cost", "c_max", min),
    ("Optimal Average Dexterity", "dex_mean", max),
    ("Optimal Minimum Dexterity", "dex_min", max),
    ("Optimal Average Field Strength", "s_mean", min),
    ("Optimal Maximum Field Strength", "s_max", min),
)


def _row(name: str, p: dict[str, Any]) -> dict[str, Any]:
    r = p.get("resilience") or {}
    return {
        "name": name,
        "z_m": p["z_m"],
        "alpha_deg": p["alpha_deg"],
        "metrics": dict(p["metrics"], F_star=r.get("F_star")),
        "deltas": r.get("deltas"),
    }


def table_one(ports: list[dict[str, Any]], resilience: bool) -> list[dict[str, Any]]:
    """The paper's Table I for this case (feasible ports only)."""
    ok = [p for p in ports if p["feasible"] and p.get("metrics")]
    if not ok:
        return []
    rows = []
    for name, k, pick in TABLE_ROWS:
        vals = [p for p in ok if p["metrics"][k] is not None]
        if vals:
            rows.append(_row(name, pick(vals, key=lambda p, k=k: p["metrics"][k])))
    if resilience:
        best = min(ports, key=rank_key_resilient)
        if rank_key_resilient(best)[0] == 0:
            rows.append(_row("Optimal Location", best))
    rows.append(_row("Optimal Location Not Resilient", min(ok, key=rank_key_plain)))
    return rows
