"""Plain-text reports of a search: the paper's Table I (a and b) as Markdown."""

from __future__ import annotations

from typing import Any


def _g(v: float | None, digits: int = 4) -> str:
    if v is None:
        return "—"
    a = abs(v)
    if a != 0 and (a < 1e-2 or a >= 1e4):
        return f"{v:.{digits - 1}e}"
    return f"{v:.{digits}g}"


def table_one_markdown(search_doc: dict[str, Any]) -> str:
    """Table Ia (values per optimal location) and Ib (deltas of the two optima)."""
    rows = search_doc.get("table") or []
    out = [
        "| Name | z (cm) | α (°) | c̄ | c_M | δ̄ | δ_m | s̄ | s_M | abs(F) | abs(F*) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        m = r["metrics"]
        F, Fs = m.get("F"), m.get("F_star")
        out.append(
            f"| {r['name']} | {r['z_m'] * 100:.0f} | {r['alpha_deg']:.0f} | {_g(m['c_mean'])} | "
            f"{_g(m['c_max'])} | {_g(m['dex_mean'])} | {_g(m['dex_min'])} | {_g(m['s_mean'])} | "
            f"{_g(m['s_max'])} | {_g(None if F is None else abs(F), 3)} | "
            f"{_g(None if Fs is None else abs(Fs), 3)} |"
        )
    out += ["", "| Name | Δ1 | Δ2 | Δ3 | Δ4 | Δ5 | Δ6 |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["name"] in ("Optimal Location", "Optimal Location Not Resilient"):
            d = r.get("deltas") or [None] * 6
            out.append(f"| {r['name']} | " + " | ".join(_g(v) for v in d) + " |")
    st = search_doc.get("stats", {})
    out += [
        "",
        f"{st.get('grid_ports')} ports, {st.get('feasible_ports')} feasible; "
        f"{st.get('simulations')} simulations in {st.get('wall_s', 0):.0f} s on "
        f"{st.get('workers')} workers.",
    ]
    return "\n".join(out)
