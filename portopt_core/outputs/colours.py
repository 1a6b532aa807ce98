"""What a port can be coloured by, how values become colours, and the colour bar's HTML.

Pure functions, no viser: the page and the case report colour their maps with them. A port's
values come from its ``portopt.search/1`` entry (``metrics`` and ``resilience``). F and F*
span ~27 decades across a grid, so they are always shown as log10|F|; a single measure is
shown on a log scale when it is positive everywhere and spans more than two decades. With
enough values the colour range is the 5–95 % quantile range (one outlier must not flatten
every other colour); values beyond it take the end colours and the colour bar says how many.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..clearance.summary import collision_infeasible, organ_infeasible


@dataclass(frozen=True)
class Measure:
    """One choice of the ``Colour by`` dropdown.

    Attributes:
        label: the dropdown's text.
        key: ``F_star`` (resilience.F_star), else a key of the port's ``metrics``.
        symbol: short HTML name (``F*``, ``c̄``) for legends and tables.
        unit: unit text shown beside numbers ("" when dimensionless).
        higher_is_better: True for dexterity and for |F|, |F*|.
        always_log: plot log10|value| (F, F*).
    """

    label: str
    key: str
    symbol: str
    unit: str
    higher_is_better: bool
    always_log: bool = False


MEASURES: tuple[Measure, ...] = (
    Measure("F* resilient fitness", "F_star", "F*", "", True, always_log=True),
    Measure("F fitness", "F", "F", "", True, always_log=True),
    Measure("c̄ mean cost", "c_mean", "c̄", "", False),
    Measure("c_M max cost", "c_max", "c<sub>M</sub>", "", False),
    Measure("δ̄ mean dexterity", "dex_mean", "δ̄", "", True),
    Measure("δ_m min dexterity", "dex_min", "δ<sub>m</sub>", "", True),
    Measure("s̄ mean field", "s_mean", "s̄", "m/s", False),
    Measure("s_M max field", "s_max", "s<sub>M</sub>", "m/s", False),
)
BY_LABEL = {m.label: m for m in MEASURES}
BY_KEY = {m.key: m for m in MEASURES}

#: Marker colours (RGB 0-255) of ports without a colour-scale value.
PENDING_RGB = (236, 240, 245)  # not simulated yet
INFEASIBLE_RGB = (70, 70, 78)  # the task fails from this port
# Feasible, but no value for this measure (no F*: a neighbour is infeasible).
NO_VALUE_RGB = (232, 120, 160)
UNREACHABLE_RGB = INFEASIBLE_RGB
#: Infeasible because the robot comes closer than its margin to (or into) the operating
#: table or the patient's body (clearance.summary.collision_infeasible): crimson, unlike
#: the dark grey of the other infeasible ports and every colour of the scale.
COLLISION_RGB = (214, 22, 48)
#: Infeasible because the tool crosses an organ it must not (clearance.summary.
#: organ_infeasible): burnt orange, unlike the collisions' crimson, the no-value pink, the
#: grey and every colour of the scale.
ORGAN_RGB = (205, 100, 20)

# Matplotlib's viridis at 11 stops: perceptually uniform, readable in grey, colour-blind safe.
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [72, 36, 117],
        [65, 68, 135],
        [53, 95, 141],
        [42, 120, 142],
        [33, 145, 140],
        [34, 168, 132],
        [68, 191, 112],
        [122, 209, 81],
        [189, 223, 38],
        [253, 231, 37],
    ],
    dtype=float,
)


def colormap(t: np.ndarray | float) -> np.ndarray:
    """Viridis colours (…, 3) uint8 of t ∈ [0, 1] (clipped); t = 1 is the bright, better end."""
    t = np.clip(np.asarray(t, dtype=float), 0.0, 1.0)
    x = t * (len(_VIRIDIS) - 1)
    i = np.minimum(np.floor(x).astype(int), len(_VIRIDIS) - 2)
    f = (x - i)[..., None]
    return np.round(_VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f).astype(np.uint8)


def raw_value(port: dict[str, Any] | None, measure: Measure) -> float | None:
    """The port's value of ``measure`` (None when not simulated, infeasible or missing)."""
    if not port or not port.get("feasible"):
        return None
    if measure.key == "F_star":
        r = port.get("resilience") or {}
        v = r.get("F_star")
    else:
        v = (port.get("metrics") or {}).get(measure.key)
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class Scale:
    """A colour scale for one measure over a set of values.

    ``lo``/``hi`` are in display units: log10|v| when ``log`` else v. ``t`` maps a raw
    value to [0, 1] with 1 the better end. A robust scale (``robust``) spans the
    5–95 % quantiles of the display values; ``below``/``above`` count the values
    outside it (they are coloured as the nearer end).
    """

    measure: Measure
    log: bool
    lo: float
    hi: float
    count: int
    robust: bool = False
    below: int = 0
    above: int = 0

    def display(self, v: float) -> float:
        """A raw value in display units (log10|v| with |v| floored at 1e-300)."""
        if self.log:
            return math.log10(max(abs(v), 1e-300))
        return v

    def t(self, v: float) -> float:
        """Position in [0, 1] of raw value v on the bar, 1 = better."""
        d = self.display(v)
        span = self.hi - self.lo
        u = 0.5 if span <= 0 else (d - self.lo) / span
        u = min(1.0, max(0.0, u))
        return u if self.measure.higher_is_better else 1.0 - u


#: Quantiles [%] of the robust colour range, and the fewest values it is used for
#: (with fewer, the 5 % and 95 % quantiles are only interpolations between extremes).
ROBUST_QUANTILES = (5.0, 95.0)
ROBUST_MIN_COUNT = 10


def make_scale(measure: Measure, values: Sequence[float]) -> Scale | None:
    """The colour scale of ``measure`` over raw ``values`` (None when there are none).

    With at least :data:`ROBUST_MIN_COUNT` values the range is their 5–95 % quantile
    range (in display units), unless that would hide no value at all.
    """
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return None
    log = measure.always_log
    if not log:
        pos = [v for v in vals if v > 0]
        log = bool(len(pos) == len(vals) and max(pos) / min(pos) > 100.0)
    disp = np.array([math.log10(max(abs(v), 1e-300)) if log else v for v in vals])
    lo, hi = float(disp.min()), float(disp.max())
    if len(disp) >= ROBUST_MIN_COUNT:
        qlo, qhi = (float(q) for q in np.percentile(disp, ROBUST_QUANTILES))
        below, above = int(np.sum(disp < qlo)), int(np.sum(disp > qhi))
        if qhi > qlo and (below or above):
            return Scale(measure, log, qlo, qhi, len(vals), True, below, above)
    return Scale(measure, log, lo, hi, len(vals))


def port_colours(
    ports: Sequence[dict[str, Any] | None],
    measure: Measure,
    unreachable: Sequence[bool] | None = None,
) -> tuple[np.ndarray, Scale | None]:
    """(n, 3) uint8 marker colours of ``ports`` (None = not simulated) and the scale used.

    Infeasible ports are dark grey, crimson when the robot's clearance to the table or
    the body made them infeasible
    (:func:`portopt_core.clearance.summary.collision_infeasible`); feasible ports with no
    value (F* of a port with an infeasible neighbour) lilac; pending ports white, or dark
    grey when the reach pre-check says the arm cannot get there.
    """
    values = [raw_value(p, measure) for p in ports]
    scale = make_scale(measure, [v for v in values if v is not None])
    out = np.empty((len(ports), 3), dtype=np.uint8)
    for i, (p, v) in enumerate(zip(ports, values, strict=True)):
        if p is None:
            bad = unreachable is not None and unreachable[i]
            out[i] = UNREACHABLE_RGB if bad else PENDING_RGB
        elif not p.get("feasible"):
            out[i] = (
                COLLISION_RGB
                if collision_infeasible(p)
                else ORGAN_RGB
                if organ_infeasible(p)
                else INFEASIBLE_RGB
            )
        elif v is None or scale is None:
            out[i] = NO_VALUE_RGB
        else:
            out[i] = colormap(scale.t(v))
    return out, scale


def fmt(v: float | None, digits: int = 3) -> str:
    """A number for people: 3 significant digits, scientific outside [1e-3, 1e4)."""
    if v is None or not math.isfinite(v):
        return "—"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e4):
        m, e = f"{v:.{digits - 1}e}".split("e")
        return f"{m}·10<sup>{int(e)}</sup>"
    return _positional(v, digits)


def fmt_plain(v: float | None, digits: int = 3) -> str:
    """Like :func:`fmt` without HTML (for plots and file names)."""
    if v is None or not math.isfinite(v):
        return "—"
    a = abs(v)
    if a != 0 and (a < 1e-3 or a >= 1e4):
        return f"{v:.{digits - 1}e}"
    return _positional(v, digits)


def _positional(v: float, digits: int) -> str:
    """``digits`` significant digits without an exponent (420, 0.00831, 1.7)."""
    if v == 0:
        return "0"
    return np.format_float_positional(v, precision=digits, unique=False, fractional=False, trim="-")


def hex_rgb(rgb: Sequence[int]) -> str:
    """CSS ``#rrggbb`` of an RGB 0-255 triple."""
    r, g, b = (int(c) for c in rgb)
    return f"#{r:02x}{g:02x}{b:02x}"


_hex = hex_rgb


def _ticks(scale: Scale, n: int = 5) -> list[tuple[float, str]]:
    """(position 0..1 along the bar from the worse end, label) pairs.

    On a robust scale the end ticks read "≤ lo" / "≥ hi" on the side where values were
    clipped: the colour there stands for every value beyond it too.
    """
    lo, hi = scale.lo, scale.hi
    vals = [lo] if hi - lo <= 0 else list(np.linspace(lo, hi, n))
    out = []
    for j, d in enumerate(vals):
        u = 0.5 if hi - lo <= 0 else (d - lo) / (hi - lo)
        pos = u if scale.measure.higher_is_better else 1 - u
        if scale.log:
            sign = "−" if scale.measure.key in ("F", "F_star") else ""
            label = f"{sign}{fmt(10.0**d, 2)}" if abs(d) < 300 else f"{sign}10<sup>{d:.0f}</sup>"
        else:
            label = fmt(d)
        if len(vals) > 1 and j == 0 and scale.below:
            label = "≤ " + label
        if len(vals) > 1 and j == len(vals) - 1 and scale.above:
            label = "≥ " + label
        out.append((pos, label))
    return sorted(out)


def _tick_span(pos: float, label: str) -> str:
    """One tick label, kept inside the bar: the end ones align to the bar's ends."""
    if pos <= 0.001:
        place = "left:0"
    elif pos >= 0.999:
        place = "right:0"
    else:
        place = f"left:{pos * 100:.1f}%;transform:translateX(-50%)"
    return (
        f"<span class='portopt-tick' style='position:absolute;{place};white-space:nowrap'>"
        f"{label}</span>"
    )


#: What the colour bar says with no values and no search to explain it.
NO_VALUES_YET = "no values yet. Run a search."


def colour_bar_html(scale: Scale | None, measure: Measure, empty: str | None = None) -> str:
    """The colour bar of the current colouring, with its numbers, units and the better end.

    ``empty``: what to say when there is no value (``scale`` None), as plain text; None:
    :data:`NO_VALUES_YET` (before any search; after one the page says why instead).
    """
    unit = f" [{measure.unit}]" if measure.unit else ""
    if scale is None:
        say = html.escape(empty) if empty else NO_VALUES_YET
        return (
            f"<div class='portopt-colour-bar-empty' style='font-size:0.8em;color:#666'>"
            f"Colour by <b>{measure.symbol}</b>{unit}: {say}</div>"
        )
    stops = ", ".join(f"{_hex(colormap(u))} {u * 100:.0f}%" for u in np.linspace(0, 1, 11))
    ticks = "".join(_tick_span(p, lab) for p, lab in _ticks(scale))
    what = (
        f"log<sub>10</sub>|{measure.symbol}|"
        if scale.log and measure.always_log
        else (f"{measure.symbol}{unit}, log scale" if scale.log else f"{measure.symbol}{unit}")
    )
    robust = ""
    if scale.robust:
        q0, q1 = ROBUST_QUANTILES
        robust = (
            f"<div style='color:#555'>Colours span the middle {q1 - q0:.0f} % of the values "
            f"({q0:.0f}–{q1:.0f} % quantiles) so that an outlier does not wash them out: "
            f"{scale.below + scale.above} port(s) beyond it take the end colour.</div>"
        )
    return (
        "<div class='portopt-colour-bar' style='font-size:0.78em;line-height:1.25;"
        "padding:2px 6px 0 6px'>"
        f"<div style='display:flex;justify-content:space-between'><span>◀ worse</span>"
        f"<b>{what}</b><span>better ▶</span></div>"
        f"<div style='height:12px;border-radius:3px;margin-top:2px;"
        f"background:linear-gradient(to right, {stops})'></div>"
        f"<div class='portopt-ticks' style='position:relative;height:1.5em;margin:1px 0 0 0'>"
        f"{ticks}</div>{robust}"
        f"<div style='color:#555'>{scale.count} ports with a value · "
        f"<span style='color:{_hex(INFEASIBLE_RGB)}'>■</span> infeasible · "
        f"<span style='color:{_hex(COLLISION_RGB)}'>■</span> robot collides · "
        f"<span style='color:{_hex(ORGAN_RGB)}'>■</span> tool crosses an organ · "
        f"<span style='color:{_hex(NO_VALUE_RGB)}'>■</span> no value"
        f"{' (a neighbour is infeasible)' if measure.key == 'F_star' else ''} · "
        f"<span style='color:#999'>□</span> pending</div></div>"
    )
