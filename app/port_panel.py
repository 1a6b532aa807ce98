"""The ``Selected port`` panel's numbers (HTML): where the port is, its scores, its Δs."""

from __future__ import annotations

import html
import math
from typing import Any

from portopt_core.outputs.colours import fmt
from portopt_core.search import Key
from portopt_core.search.document import ErrorsBlock, MetricsBlock, PortEntry, ResilienceBlock

from .clearance import clearance_info, clearance_text, cm

_DELTA_NAMES = ("c̄", "c<sub>M</sub>", "δ̄", "δ<sub>m</sub>", "s̄", "s<sub>M</sub>")


def _vec(v: Any, scale: float = 1.0, digits: int = 1) -> str:
    if v is None:
        return "—"
    return "(" + ", ".join(f"{float(x) * scale:.{digits}f}" for x in v) + ")"


def _row(name: str, value: str, unit: str = "") -> str:
    u = f" <span style='color:#777'>{unit}</span>" if unit else ""
    return (
        f"<tr><td style='color:#555;padding:1px 8px 1px 0;white-space:nowrap'>{name}</td>"
        f"<td style='padding:1px 0'>{value}{u}</td></tr>"
    )


def _section(title: str) -> str:
    return (
        "<tr><td colspan='2' style='padding:5px 0 1px 0;color:#777;font-size:0.92em;"
        f"border-bottom:1px solid #e3e6ea'>{title}</td></tr>"
    )


def ordinal(n: int) -> str:
    """1st, 2nd, 3rd, 4th, 11th, 12th, 13th, 21st…"""
    if 10 <= n % 100 <= 20:
        return f"{n}th"
    suffix = {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def percentile(rank: int, n: int) -> int:
    """The share [%] of the other ranked ports that port number ``rank`` of ``n`` beats."""
    if n <= 1:
        return 100
    return int(round(100.0 * (n - rank) / (n - 1)))


def fmt_mm_s(v_m_s: float | None) -> str:
    """A speed given in m/s, written in mm/s; below 0.001 mm/s it is "≈ 0" (the field
    is then far from every organ: 10⁻³² m/s is a number, not a motion)."""
    if v_m_s is None or not math.isfinite(v_m_s):
        return "—"
    v = abs(v_m_s) * 1e3
    return "≈ 0" if v < 1e-3 else fmt(v)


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
    off_skin: str = "",
    is_refined: bool = False,
    without_avoidance: dict[str, Any] | None = None,
) -> str:
    """The panel's HTML for port k.

    What a surgeon compares comes first: the port's rank in this search and the share
    of the other ports it beats (a percentile), with where it is (cm, °) and whether
    the task can be done from it. The engine's raw values (F, F* in scientific
    notation, the six measures, Δs) follow under *Raw values*. Lengths are cm or mm,
    angles degrees, speeds mm/s.

    ``port`` is its search entry (or a replay's summary when no search covered it);
    ``source`` says which ("search", "live search", "single run", ""). ``off_skin``: why
    the port has no place on the skin mesh (its ray misses it), said before any run.
    ``without_avoidance``: the replay's run of this port without the avoidance rows
    (:func:`app.worker.simulate_port`), for a port they steered: saved by them or not.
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
    if is_refined:
        badges.append(
            "<span style='background:#ffe08a;color:#222;border-radius:3px;"
            "padding:0 4px'>✦ refined optimum (min F* on the 1 cm / 1° lattice)</span>"
        )
    where = [
        _row("z", f"<b data-z-m='{z:.9g}'>{z * 100:+.1f}</b>", "cm along the torso"),
        _row("α", f"<b data-alpha-deg='{a:.9g}'>{a:.1f}</b>", "° around it"),
    ]
    if port is None:
        msg = "simulating…" if pending else "not simulated yet"
        head = []
        if off_skin:  # known without a run: the port has no place on the skin
            head.append(
                _row(
                    "feasible",
                    f"<span style='color:#c92a2a'>no</span> — {html.escape(off_skin)} (not ranked)",
                )
            )
        body = "".join(head) + "".join(where) + _row("status", msg)
        return _wrap(badges, body, source)
    p = PortEntry.from_dict(port)
    head: list[str] = []
    r, n = rank
    feasible = bool(p.feasible)
    if r is not None and source != "single run" and feasible:
        by = "F*" if resilience else "F"
        pct = percentile(r, n)
        head.append(
            _row(
                "rank",
                f"<b class='portopt-rank' style='font-size:1.15em'>{ordinal(r)}</b> of {n} "
                "ports simulated",
                f"(by {by})",
            )
        )
        head.append(
            _row(
                "score",
                f"<b class='portopt-percentile' style='font-size:1.15em'>{pct} %</b> "
                f"<span style='color:#555'>better than {pct} % of the other ports "
                "in this search</span>",
            )
        )
    if feasible:
        head.append(_row("feasible", "<span style='color:#2b8a3e'>yes</span>"))
    else:
        reason = html.escape(str(p.reason or "—"))
        head.append(
            _row("feasible", f"<span style='color:#c92a2a'>no</span> — {reason} (not ranked)")
        )
    clear = clearance_row(port)
    if clear:
        head.append(clear)
    steered = avoidance_row(p.avoidance_steps, without_avoidance if feasible else None)
    if steered:
        head.append(steered)
    organ = organ_row(port)
    if organ:
        head.append(organ)
    if p.extrapolated:
        head.append(
            _row("skin", "<span class='portopt-extrapolated' style='color:#b35c00'>⚠ "
                 "extrapolated: this port lies on skin swept beyond the short scan's end; "
                 "the body there is a guess and organs beyond the scan are unknown</span>")
        )  # fmt: skip
    res = p.resilience or ResilienceBlock()
    n_ext = sum(1 for nb in res.neighbours or () if nb.extrapolated)
    if n_ext:
        head.append(_row("skin", f"⚠ {n_ext} of its 12 neighbours lie on extrapolated skin"))
    for w in p.warnings or ():
        head.append(
            _row("warning", f"<span class='portopt-warning' style='color:#b35c00'>⚠ "
                 f"{html.escape(str(w))}</span>")
        )  # fmt: skip
    err = p.errors or ErrorsBlock()
    if err.rcm_max_m is not None:
        tip = err.tip_max_m
        tip_s = f" · tip {tip * 1e3:.2f} mm" if tip is not None else ""
        head.append(_row("worst error", f"RCM {err.rcm_max_m * 1e3:.2f} mm{tip_s}"))
    inf = res.infeasible_neighbours
    unknown = int(res.unknown_neighbours or 0)
    if inf is not None and unknown:
        # The search skipped the rest (no F* whatever they give): say what is known.
        if not feasible:
            text = f"{unknown} of 12 not simulated (not needed: this port is infeasible)"
        else:
            text = f"{inf} of 12 infeasible, {unknown} not simulated (not needed) — no F*"
        head.append(_row("neighbours", text))
    elif inf is not None:
        head.append(
            _row("neighbours", f"{12 - inf} of 12 feasible" + ("" if inf == 0 else " — no F*"))
        )
    where.append(_row("position", _vec(p.position_m, 100.0), "cm (world)"))
    where.append(_row("direction", _vec(p.direction, 1.0, 3), "(port → tumour)"))
    m = p.metrics or MetricsBlock()
    raw = [
        _section("Raw values (the engine's scores)"),
        _row("F", f"{fmt(m.F)}", "fitness, more negative is better"),
    ]
    if res:
        raw.append(_row("F*", f"{fmt(res.F_star)}", "resilient fitness"))
    elif resilience and source != "single run":
        raw.append(_row("F*", "— (neighbours not all simulated)"))
    raw += [
        _row("c̄ / c<sub>M</sub>", f"{fmt(m.c_mean)} / {fmt(m.c_max)}", "cost"),
        _row("δ̄ / δ<sub>m</sub>", f"{fmt(m.dex_mean)} / {fmt(m.dex_min)}", "dexterity"),
        _row(
            "s̄ / s<sub>M</sub>", f"{fmt_mm_s(m.s_mean)} / {fmt_mm_s(m.s_max)}", "mm/s organ field"
        ),
    ]
    per_link = clearance_links_row(port)
    if per_link:
        raw.append(per_link)
    d = res.deltas
    if d:
        raw.append(
            _row(
                "Δ1…Δ6",
                " · ".join(f"{nm} {fmt(v, 2)}" for nm, v in zip(_DELTA_NAMES, d, strict=True)),
            )
        )
    body = "".join(head) + _section("Where") + "".join(where) + "".join(raw)
    return _wrap(badges, body, source)


def avoidance_row(steps: int | None, without: dict[str, Any] | None) -> str:
    """The panel's "avoidance" row: on how many steps the rows steered the arm, and
    whether that saved the port (its run without them infeasible, with that reason)."""
    if not steps:
        return ""
    text = f"steered the arm clear on {steps} steps"
    if without is not None and not without.get("feasible"):
        reason = html.escape(str(without.get("reason") or ""))
        text = (
            "<span class='portopt-avoidance-saved' style='color:#2b8a3e'>✓ saved by "
            f"avoidance</span>: {text}; without it, {reason}"
        )
    elif without is not None:
        text += " (feasible without it too)"
    return _row("avoidance", text)


def clearance_row(port: dict[str, Any] | None) -> str:
    """The panel's "Robot clearance" row: the robot's closest approach to the operating
    table or the patient's body over the whole run ("1.4 cm (tool shaft to the patient's
    body)"), with the part's margin and when; red when it is under the margin. "" when
    the port has no clearance numbers."""
    info = clearance_info(port)
    if info is None:
        return ""
    text = html.escape(clearance_text(info))
    colour = "#c92a2a" if info["min_m"] < 0 or info["violated"] else "#2b8a3e"
    extra = []
    margin = info.get("margin_m")
    if margin is not None:
        extra.append("margin: contact" if margin == 0 else f"margin {cm(margin, 0)} cm")
    if info.get("t_s") is not None:
        ph = f", {html.escape(str(info['phase']))}" if info.get("phase") else ""
        extra.append(f"at t = {float(info['t_s']):.2f} s{ph}")
    tail = f" <span style='color:#555'>· {' · '.join(extra)}</span>" if extra else ""
    return _row(
        "clearance",
        f"<span class='portopt-clearance' style='color:{colour}'>Robot clearance: "
        f"<b>{text}</b></span>{tail}",
    )


def organ_row(port: dict[str, Any] | None) -> str:
    """The panel's "Organ clearance" row: the tool's closest approach to the organs it must
    not cross ("1.5 cm (tool tip to the kidney_right)"; negative: inside by that depth),
    red when it crosses one beyond the tolerance. "" when the port was not checked."""
    block = PortEntry.from_dict(port).organs if port else None
    if block is None or block.min_m is None:
        return ""
    d = float(block.min_m)
    tol = float(block.tolerance_m or 0.0)
    nearest = block.binding()
    part = str((nearest.part if nearest else None) or "tool")
    name = html.escape(str(block.organ))
    where = f"{part} inside the {name}" if d < 0 else f"{part} to the {name}"
    colour = "#c92a2a" if d < -tol else "#2b8a3e"
    tail = f" <span style='color:#555'>· tolerance {tol * 1e3:g} mm"
    if nearest and nearest.phase:
        tail += f", {html.escape(str(nearest.phase))}"
    tail += "</span>"
    return _row(
        "organs",
        f"<span class='portopt-organ-clearance' style='color:{colour}'>Organ clearance: "
        f"<b>{cm(d)} cm ({where})</b></span>{tail}",
    )


def clearance_links_row(port: dict[str, Any] | None) -> str:
    """Each robot part's smallest clearance [cm] over the run (Raw values), "" without."""
    block = PortEntry.from_dict(port).clearance if port else None
    cells = []
    for lc in (block.links if block else None) or ():
        d, m = lc.min_m, lc.margin_m
        if d is None:
            continue
        bad = m is not None and float(d) < float(m)
        v = f"{cm(float(d))}"
        v = f"<b style='color:#c92a2a'>{v}</b>" if bad else v
        name = lc.label if lc.label is not None else lc.link if lc.link is not None else "?"
        cells.append(f"{html.escape(str(name))} {v}")
    if not cells:
        return ""
    return _row("clearance per part", " · ".join(cells), "cm")


def _wrap(badges: list[str], body: str, source: str) -> str:
    src = f"<div style='color:#777;font-size:0.9em'>from: {source}</div>" if source else ""
    head = f"<div style='margin-bottom:3px'>{' '.join(badges)}</div>" if badges else ""
    return (
        f"<div class='portopt-selected' style='font-size:0.8em;padding:0 4px'>{head}"
        f"<table style='border-collapse:collapse;width:100%'>{body}</table>{src}</div>"
    )
