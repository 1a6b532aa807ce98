"""Assembling a port's entry (its resilience block from its 12 neighbours), the two
rankings and the paper's Table I."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from ..sim.scores import Aggregates
from .resilience import deltas, neighbours, resilient_fitness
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
    (in :func:`~.resilience.neighbours` order).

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
        entry = {
            "z_m": n["z_m"],
            "alpha_deg": n["alpha_deg"],
            "feasible": n["feasible"],
            "reason": n["reason"],
            "metrics": n["metrics"],
        }
        if n.get("extrapolated"):  # on skin beyond a short scan (written only then)
            entry["extrapolated"] = True
        entries.append(entry)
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


#: What makes a neighbour (or a port) unscored, from the engine's reason text: the order
#: is the order of the checks' wording (an off-skin ray first: it is not simulated).
_REASON_KINDS = (
    ("off the skin", lambda r: "no skin there" in r),
    ("reach", lambda r: r.startswith("reach:")),
    ("collision", lambda r: " comes within " in r or (" comes " in r and " inside the " in r)),
    ("organ", lambda r: " passes " in r and " through the " in r),
    ("RCM", lambda r: r.startswith("RCM")),
    ("QP", lambda r: r.startswith("QP")),
    ("fault", lambda r: r.startswith("simulation error") or "worker" in r or "timed out" in r),
)


def reason_kind(reason: str | None) -> str:
    """A short name for why a location is infeasible: "off the skin", "reach",
    "collision", "organ", "RCM", "QP", "fault" or "other" (from the engine's reason)."""
    r = (reason or "").strip()
    for name, test in _REASON_KINDS:
        if test(r):
            return name
    return "other"


def _count(n: int, of: int, what: str) -> str:
    return f"{n} of {of} {'has' if n == 1 else 'have'} {what}"


def no_resilient_reason(ports: Iterable[dict[str, Any]]) -> str | None:
    """Why no port of a resilient search has an F*, in one line with counts, or None when
    some port has one.

    ``ports``: the search document's ``ports`` (grid ports with their resilience blocks).
    Each port without F* is counted by what is known of it: infeasible itself; a
    neighbour off the skin (the ray misses the skin mesh: "no skin there"); a neighbour
    infeasible for another reason (named with its kinds: reach, collision, organ, RCM,
    QP, fault); neighbours not simulated (the search ended before its F* was decided).
    A port whose neighbours fail for both reasons counts under both. For example
    "no resilient port: 25 of 25 have a neighbour off the skin".
    """
    ports = list(ports)
    if any(p.get("feasible") and (p.get("resilience") or {}).get("F_star") is not None
           for p in ports):  # fmt: skip
        return None
    n = len(ports)
    if n == 0:
        return "no resilient port: no port was simulated"
    itself = off = bad = open_ = other = 0
    kinds: dict[str, int] = {}
    for p in ports:
        if not p.get("feasible"):
            itself += 1
            continue
        r = p.get("resilience")
        if not r:
            open_ += 1  # F* still open: its neighbours were not all simulated
            continue
        seen: set[str] = set()
        for e in r.get("neighbours") or []:
            if e.get("simulated") is False:
                continue
            if e.get("feasible") and e.get("metrics") is not None:
                continue
            k = reason_kind(e.get("reason")) if not e.get("feasible") else "no scores"
            seen.add(k)
        if "off the skin" in seen:
            off += 1
        rest = sorted(seen - {"off the skin"})
        if rest:
            bad += 1
            for k in rest:
                kinds[k] = kinds.get(k, 0) + 1
        if not seen:
            # Every known neighbour scored and still no F*: neighbours not simulated
            # (a cancelled search), else a non-finite F*.
            if int(r.get("unknown_neighbours") or 0):
                open_ += 1
            else:
                other += 1
    parts = []
    if off:
        parts.append(_count(off, n, "a neighbour off the skin"))
    if bad:
        order = sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0]))
        detail = ", ".join(f"{k} {v}" for k, v in order)
        parts.append(_count(bad, n, f"an infeasible neighbour ({detail})"))
    if open_:
        parts.append(_count(open_, n, "neighbours not simulated (the search did not finish)"))
    if other:
        parts.append(_count(other, n, "no finite F*"))
    if itself:
        what = "is infeasible itself" if itself == 1 else "are infeasible themselves"
        parts.append(f"{itself} of {n} {what}")
    return "no resilient port: " + "; ".join(parts)


def document_no_resilient_reason(doc: dict[str, Any] | None) -> str:
    """The one-line reason of a search document with resilience and no resilient optimum:
    its ``stats.no_resilient_reason`` (a document written before that key: the same rule
    on its ports); "" when it has a resilient optimum or ran without resilience. The
    CLI, the page and the case report all say this line."""
    if not doc or not doc.get("resilience_enabled") or doc.get("best") is not None:
        return ""
    why = (doc.get("stats") or {}).get("no_resilient_reason")
    return why or no_resilient_reason(doc.get("ports") or []) or ""
