"""Checking the search's shortcut against the exhaustive search.

:func:`shortcut_differences` lists what differs between a search document made with
the shortcut (:mod:`.needed`) and one made with ``exhaustive=True`` for the same case,
beyond what the shortcut documents: statistics aside, the two must have the same F, F*,
ranks, ``best``, ``best_plain`` and Table I, the same result at every neighbour both
simulated, and for a port without F* whose neighbours were not all simulated, a known
count of infeasible neighbours that bounds the exhaustive one from below (the exhaustive
count is at most the known count plus ``unknown_neighbours``). Used by
tests/test_search_skip.py and benchmarks/bench_skip.py.
"""

from __future__ import annotations

from typing import Any

from .bases import PROOF_PREFIX

#: Top-level keys that must be equal (``stats`` differs by design).
SAME_KEYS = ("best", "best_plain", "table", "scene", "scene_hash", "controller", "cancelled")


BESTS = ("best", "best_plain")


def _same_port(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """A best's copy equal but for a known count of infeasible neighbours that bounds the
    exhaustive one (``unknown_neighbours`` given)."""
    if a == b:
        return True
    ra, rb = a.get("resilience") or {}, b.get("resilience") or {}
    u = ra.get("unknown_neighbours", 0)
    rest = {k: v for k, v in a.items() if k != "resilience"}
    if not u or rest != {k: v for k, v in b.items() if k != "resilience"}:
        return False
    n = ra["infeasible_neighbours"]
    return (
        ra["F_star"] is None
        and rb.get("F_star") is None
        and n <= rb.get("infeasible_neighbours", -1) <= n + u
    )


#: Keys of a location's result that a proof of "out of reach" does not reproduce (the
#: simulation's reason names its IK's miss; the proof writes no reach error).
_PROOF_FREE = ("reason", "proved", "errors")


def _proved_same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Location ``a`` proven out of reach (a search over bases) and ``b`` simulated: the
    simulation found it out of reach too, and all else is equal."""
    if not str(a.get("reason", "")).startswith(PROOF_PREFIX):
        return False
    if b.get("feasible") or not str(b.get("reason", "")).startswith("reach:"):
        return False
    return {k: v for k, v in a.items() if k not in _PROOF_FREE} == {
        k: v for k, v in b.items() if k not in _PROOF_FREE
    }


def _same_but_proofs(pr: dict[str, Any] | None, qr: dict[str, Any] | None) -> bool:
    """Resilience blocks equal but for neighbours proven out of reach in ``pr``."""
    if pr is None or qr is None:
        return False
    na, nb = pr.get("neighbours") or [], qr.get("neighbours") or []
    if len(na) != len(nb):
        return False
    if any(a != b and not _proved_same(a, b) for a, b in zip(na, nb, strict=True)):
        return False
    return {k: v for k, v in pr.items() if k != "neighbours"} == {
        k: v for k, v in qr.items() if k != "neighbours"
    }


def shortcut_differences(fast: dict[str, Any], full: dict[str, Any]) -> list[str]:
    """What differs between a shortcut search ``fast`` and an exhaustive one ``full`` of
    the same case (``[]``: nothing beyond what the shortcut documents). A search over
    robot bases also skips locations proven out of reach (module .bases): each must be out
    of reach in ``full`` too; the bases' optima must be the same."""
    out: list[str] = [k for k in SAME_KEYS if fast.get(k) != full.get(k) and k not in BESTS]
    fb, ub = fast.get("bases"), full.get("bases")
    if (fb is None) != (ub is None) or (
        fb is not None
        and [(b["offset"], b["best"], b["best_plain"], b["feasible_ports"]) for b in fb]
        != [(b["offset"], b["best"], b["best_plain"], b["feasible_ports"]) for b in ub]
    ):
        out.append("bases")
    for k in BESTS:  # their copies of a port: its resilience block by the same rule
        a, b = fast.get(k), full.get(k)
        if (a is None) != (b is None) or (a is not None and not _same_port(a, b)):
            out.append(k)
    if len(fast["ports"]) != len(full["ports"]):
        return [*out, f"ports: {len(fast['ports'])} != {len(full['ports'])}"]
    for p, q in zip(fast["ports"], full["ports"], strict=True):
        where = f"z {p['z_m']:g} m, alpha {p['alpha_deg']:g} deg"
        if "base" in p:
            where += f" (base offset {p['base']['offset']})"
        own = {k: v for k, v in p.items() if k != "resilience"}
        other = {k: v for k, v in q.items() if k != "resilience"}
        if own != other and not _proved_same(own, other):
            out.append(f"{where}: its own result differs")
        pr, qr = p["resilience"], q["resilience"]
        if pr == qr or _same_but_proofs(pr, qr):
            continue
        u = (pr or {}).get("unknown_neighbours", 0)
        if not u or pr["F_star"] is not None or qr is None or qr["F_star"] is not None:
            out.append(f"{where}: resilience differs")
            continue
        known = pr["infeasible_neighbours"]
        if not known <= qr["infeasible_neighbours"] <= known + u:
            out.append(
                f"{where}: {known} known infeasible neighbours (+{u} unknown) but "
                f"{qr['infeasible_neighbours']} exhaustive"
            )
        for a, b in zip(pr["neighbours"], qr["neighbours"], strict=True):
            if (a["z_m"], a["alpha_deg"]) != (b["z_m"], b["alpha_deg"]):
                out.append(f"{where}: neighbours in another order")
                break
            if a.get("simulated", True) and a != b and not _proved_same(a, b):
                out.append(f"{where}: neighbour {a['z_m']:g}, {a['alpha_deg']:g} differs")
    return out
