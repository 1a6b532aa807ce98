"""The ``Selected port`` panel's numbers (HTML): where the port is, its scores, its Δs."""

from __future__ import annotations

from typing import Any

from portopt_core.search import Key

from .measures import fmt

_DELTA_NAMES = ("c̄", "c<sub>M</sub>", "δ̄", "δ<sub>m</sub>", "s̄", "s<sub>M</sub>")


def _vec(v: Any, digits: int = 3) -> str:
    if v is None:
        return "—"
    return "(" + ", ".join(f"{float(x):.{digits}f}" for x in v) + ")"


def _row(name: str, value: str, unit: str = "") -> str:
    u = f" <span style='color:#777'>{unit}</span>" if unit else ""
    return (
        f"<tr><td style='color:#555;padding:1px 8px 1px 0;white-space:nowrap'>{name}</td>"
        f"<td style='padding:1px 0'>{value}{u}</td></tr>"
    )


def port_html(
    k: Key | None,
    port: dict[str, Any] | None,
    *,
    rank: tuple[int | None, int],
    is_best: bool,
    is_best_plain: bool,
    resilience: bool,
    source: str,
    pending: bool = False,
) -> str:
    """The panel's HTML for port k.

    ``port`` is its search entry (or a replay's summary when no search covered it);
    ``source`` says which ("search", "live search", "single run", "").
    """
    if k is None:
        return (
            "<div style='font-size:0.82em;color:#666;padding:2px 4px'>No port selected. "
            "Click a port marker on the skin, or <b>Select best</b> after a search.</div>"
        )
    z, a = k
    badges = []
    if is_best:
        badges.append(
            "<span style='background:#ffbe00;color:#222;border-radius:3px;"
            "padding:0 4px'>★ resilient optimum (min F*)</span>"
        )
    if is_best_plain:
        badges.append(
            "<span style='background:#c8cdd7;color:#222;border-radius:3px;"
            "padding:0 4px'>◆ plain optimum (min F)</span>"
        )
    rows = [
        _row("z", f"<b data-z-m='{z:.9g}'>{z * 100:+.2f}</b>", "cm"),
        _row("α", f"<b data-alpha-deg='{a:.9g}'>{a:.1f}</b>", "°"),
    ]
    if port is None:
        msg = "simulating…" if pending else "not simulated yet"
        body = "".join(rows) + _row("status", msg)
        return _wrap(badges, body, source)
    rows.append(_row("position", _vec(port.get("position_m")), "m (world)"))
    rows.append(_row("direction", _vec(port.get("direction")), "(port → tumour)"))
    if port.get("feasible"):
        rows.append(_row("feasible", "<span style='color:#2b8a3e'>yes</span>"))
    else:
        reason = port.get("reason") or "—"
        rows.append(_row("feasible", f"<span style='color:#c92a2a'>no</span> — {reason}"))
    r, n = rank
    if r is not None and source != "single run":
        by = "F*" if resilience else "F"
        rows.append(_row("rank", f"{r} of {n}", f"(by {by})"))
    m = port.get("metrics") or {}
    res = port.get("resilience") or {}
    rows += [
        _row("c̄ / c<sub>M</sub>", f"{fmt(m.get('c_mean'))} / {fmt(m.get('c_max'))}", "cost"),
        _row(
            "δ̄ / δ<sub>m</sub>", f"{fmt(m.get('dex_mean'))} / {fmt(m.get('dex_min'))}", "dexterity"
        ),
        _row("s̄ / s<sub>M</sub>", f"{fmt(m.get('s_mean'))} / {fmt(m.get('s_max'))}", "m/s"),
        _row("F", f"<b>{fmt(m.get('F'))}</b>"),
    ]
    if res:
        rows.append(_row("F*", f"<b>{fmt(res.get('F_star'))}</b>"))
        d = res.get("deltas")
        if d:
            rows.append(
                _row(
                    "Δ1…Δ6",
                    " · ".join(f"{nm} {fmt(v, 2)}" for nm, v in zip(_DELTA_NAMES, d, strict=True)),
                )
            )
        inf = res.get("infeasible_neighbours")
        if inf is not None:
            rows.append(
                _row("neighbours", f"{12 - inf} of 12 feasible" + ("" if inf == 0 else " — no F*"))
            )
    elif resilience and source != "single run":
        rows.append(_row("F*", "— (neighbours not all simulated)"))
    err = port.get("errors") or {}
    if err.get("rcm_max_m") is not None:
        tip = err.get("tip_max_m")
        tip_s = f" · tip {err['tip_max_m'] * 1e3:.2f} mm" if tip is not None else ""
        rows.append(_row("worst error", f"RCM {err['rcm_max_m'] * 1e3:.2f} mm{tip_s}"))
    return _wrap(badges, "".join(rows), source)


def _wrap(badges: list[str], body: str, source: str) -> str:
    src = f"<div style='color:#777;font-size:0.9em'>from: {source}</div>" if source else ""
    head = f"<div style='margin-bottom:3px'>{' '.join(badges)}</div>" if badges else ""
    return (
        f"<div class='portopt-selected' style='font-size:0.8em;padding:0 4px'>{head}"
        f"<table style='border-collapse:collapse;width:100%'>{body}</table>{src}</div>"
    )
