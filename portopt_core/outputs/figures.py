"""Plotly figures of a search: the Fig. 6-style map over the (z, α) grid, and the
per-step cost / dexterity / field (and clearance) curves of one port with its phases.

Pure figure builders (no viser), shared by the app's page and the case report (moved
here from ``app/plots.py``, which re-exports them); the colours agree with the app's 3D
markers (viridis, bright = better).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from ..clearance.summary import collision_infeasible, organ_infeasible
from ..search import Key, key
from .colours import (
    COLLISION_RGB,
    INFEASIBLE_RGB,
    NO_VALUE_RGB,
    ORGAN_RGB,
    Measure,
    Scale,
    hex_rgb,
    raw_value,
)

#: Colours (RGB 0-255) of the task's phases: the replay's tip path and the curves' bands.
PHASE_RGB = {
    "reach": (150, 150, 160),
    "insert": (40, 120, 255),
    "orient": (255, 140, 0),
    "cut": (30, 200, 90),
}

_FONT = {"size": 10, "family": "DejaVu Sans, Arial, sans-serif"}
_VIRIDIS = "Viridis"


def _layout(fig: go.Figure, title: str, height: int) -> None:
    fig.update_layout(
        title={"text": title, "font": {"size": 11}, "x": 0.02, "y": 0.98},
        margin={"l": 48, "r": 8, "t": 28, "b": 34},
        font=_FONT,
        height=height,
        paper_bgcolor="white",
        plot_bgcolor="#f4f5f7",
        showlegend=False,
    )


def empty_figure(text: str, height: int = 260) -> go.Figure:
    fig = go.Figure()
    fig.add_annotation(
        text=text,
        showarrow=False,
        x=0.5,
        y=0.5,
        xref="paper",
        yref="paper",
        font={"size": 11, "color": "#666"},
    )
    fig.update_xaxes(visible=False)
    fig.update_yaxes(visible=False)
    _layout(fig, "", height)
    return fig


def grid_map(
    z_values: Sequence[float],
    alpha_values: Sequence[float],
    ports: dict[Key, dict[str, Any]],
    measure: Measure,
    scale: Scale | None,
    best: Key | None,
    best_plain: Key | None,
    selected: Key | None,
) -> go.Figure:
    """The chosen measure over the (z, α) grid, as the paper's Fig. 6.

    Cells: the measure's colour (log10|·| when the scale is logarithmic), dark grey when
    the port is infeasible (crimson when the robot collides there, burnt orange when the
    tool crosses an organ), lilac when feasible without a value, blank when not run.
    """
    zs = [float(z) for z in z_values]
    al = [float(a) for a in alpha_values]
    Z = np.full((len(zs), len(al)), np.nan)
    bad = np.full_like(Z, np.nan)
    for i, z in enumerate(zs):
        for j, a in enumerate(al):
            p = ports.get(key(z, a))
            if p is None:
                continue
            v = raw_value(p, measure)
            if not p.get("feasible"):
                bad[i, j] = 2.0 if collision_infeasible(p) else 3.0 if organ_infeasible(p) else 0.0
            elif v is None or scale is None:
                bad[i, j] = 1.0
            else:
                Z[i, j] = scale.display(v)
    y = [z * 100 for z in zs]
    fig = go.Figure()
    if scale is not None:
        what = (
            f"log10|{measure.key.replace('_star', '*')}|"
            if scale.log and measure.always_log
            else measure.label.split(" ", 1)[0] + (" (log10)" if scale.log else "")
        )
        fig.add_trace(
            go.Heatmap(
                x=al,
                y=y,
                z=Z,
                zmin=scale.lo,
                zmax=scale.hi,
                colorscale=_VIRIDIS,
                reversescale=not measure.higher_is_better,
                hoverongaps=False,
                colorbar={
                    "title": {"text": what, "side": "right", "font": {"size": 10}},
                    "thickness": 10,
                    "len": 0.9,
                    "tickfont": {"size": 9},
                },
                hovertemplate="α %{x}°<br>z %{y} cm<br>" + what + " %{z:.3g}<extra></extra>",
            )
        )
    g = hex_rgb(INFEASIBLE_RGB)
    lil = hex_rgb(NO_VALUE_RGB)
    col = hex_rgb(COLLISION_RGB)
    org = hex_rgb(ORGAN_RGB)
    fig.add_trace(
        go.Heatmap(
            x=al,
            y=y,
            z=bad,
            zmin=0,
            zmax=3,
            colorscale=[
                [0, g],
                [1 / 4, g],
                [1 / 4, lil],
                [2 / 4, lil],
                [2 / 4, col],
                [3 / 4, col],
                [3 / 4, org],
                [1, org],
            ],
            showscale=False,
            hoverongaps=False,
            hovertemplate="α %{x}°<br>z %{y} cm<br>%{z}"
            "<extra>0 infeasible, 1 no value, 2 robot collides, 3 tool crosses an organ"
            "</extra>",
        )
    )
    marks = (
        (best_plain, "diamond", "#c8cdd7", "best F" if best_plain != best else ""),
        (best, "star", "#ffbe00", "best F*"),
        (selected, "circle-open", "#00dcff", ""),
    )
    for k, sym, col, name in marks:
        if k is not None:
            fig.add_trace(
                go.Scatter(
                    x=[k[1]],
                    y=[k[0] * 100],
                    mode="markers+text" if name else "markers",
                    text=[name],
                    textposition="top center",
                    textfont={"size": 9, "color": "#222"},
                    marker={
                        "symbol": sym,
                        "size": 13,
                        "color": col,
                        "line": {
                            "width": 2 if sym == "circle-open" else 1,
                            "color": col if sym == "circle-open" else "#333",
                        },
                    },
                    hoverinfo="skip",
                )
            )
    fig.update_xaxes(title={"text": "α [°]", "standoff": 2}, ticks="outside")
    fig.update_yaxes(title={"text": "z [cm]", "standoff": 2}, ticks="outside")
    _layout(fig, f"Map of {measure.label} over the grid (Fig. 6)", 300)
    return fig


#: The clearance curve's y-axis title and its trace's name (tests look for it), and the
#: name of the curve of the parts held to the margin (every part but the tool shaft).
CLEARANCE_LABEL = "clearance [cm]"


HELD_LABEL = "arm and motor pack"


def step_curves(traj: dict[str, Any], title: str, margin_m: float | None = None) -> go.Figure:
    """c_t, δ_t and s_t of one run against time [s], phases shaded; with the robot's
    clearance recorded (``traj["clearance"]`` [m]) a fourth row: the robot's clearance [cm]
    to the table and the body at every step (reach included; its nearest part, often the
    tool shaft, which is judged by contact: read it against the dotted 0), the parts held
    to the margin (``link_clearance`` with ``link_margin`` > 0: the arm and the motor
    pack; read against the margin ``margin_m`` [m], dashed)."""
    dt = traj["dt_s"]
    t = np.arange(len(traj["c"])) * dt
    clear = traj.get("clearance")
    has_clear = clear is not None and len(clear) == len(t)
    steer = traj.get("avoidance_rows")
    has_steer = steer is not None and len(steer) == len(t)
    n_rows = 3 + int(has_clear) + int(has_steer)
    fig = make_subplots(rows=n_rows, cols=1, shared_xaxes=True, vertical_spacing=0.04)
    rows = (
        ("c", "cost c", "#1c7ed6", False),
        ("dex", "dexterity δ", "#2b8a3e", False),
        ("s", "field s [m/s]", "#e8590c", True),
    )
    for r, (name, label, colour, log) in enumerate(rows, start=1):
        y = np.asarray(traj[name], dtype=float)
        ok = np.isfinite(y)
        if log:
            ok &= y > 0
        yy = np.where(ok, y, np.nan)
        fig.add_trace(
            go.Scatter(
                x=t,
                y=yy,
                mode="lines",
                line={"color": colour, "width": 1.4},
                name=label,
                connectgaps=False,
                hovertemplate="t %{x:.2f} s<br>" + label + " %{y:.3g}<extra></extra>",
            ),
            row=r,
            col=1,
        )
        fig.update_yaxes(
            title={"text": label, "font": {"size": 9}, "standoff": 2},
            type="log" if log and np.any(ok) else "linear",
            row=r,
            col=1,
            exponentformat="power",
        )
    if has_clear:
        _clearance_row(fig, t, traj, 4, margin_m)
    if has_steer:
        _avoidance_row(fig, t, np.asarray(steer, dtype=float), n_rows)
    for name, start, end in traj["phases"]:
        red, green, blue = PHASE_RGB.get(name, (128, 128, 128))
        col = f"rgba({red},{green},{blue},0.13)"
        fig.add_vrect(x0=start * dt, x1=end * dt, fillcolor=col, line_width=0, layer="below")
        fig.add_annotation(
            x=(start + end) / 2 * dt,
            y=1.0,
            yref="paper",
            text=name,
            showarrow=False,
            yanchor="bottom",
            font={"size": 9},
        )
    fig.update_xaxes(title={"text": "time [s]", "standoff": 2}, row=n_rows, col=1)
    _layout(fig, title, 360 + 90 * (n_rows - 3))
    fig.update_layout(margin={"t": 40})
    return fig


#: The avoidance row's y-axis title and trace name (tests look for it).
AVOIDANCE_LABEL = "avoidance active"


def _avoidance_row(fig: go.Figure, t: np.ndarray, rows: np.ndarray, row: int) -> None:
    """The avoidance rows binding at each step (0: none steered the arm), as steps."""
    fig.add_trace(
        go.Scatter(
            x=t,
            y=rows,
            mode="lines",
            line={"color": "#2b8a3e", "width": 1.2, "shape": "hv"},
            fill="tozeroy",
            name=AVOIDANCE_LABEL,
            hovertemplate="t %{x:.2f} s<br>%{y:.0f} avoidance rows binding<extra></extra>",
        ),
        row=row,
        col=1,
    )
    fig.update_yaxes(
        title={"text": AVOIDANCE_LABEL, "font": {"size": 9}, "standoff": 2},
        rangemode="tozero",
        dtick=1,
        row=row,
        col=1,
    )


def _clearance_row(fig: go.Figure, t: np.ndarray, traj: dict[str, Any], row: int, margin_m):
    """The clearance curve [cm] (hover: the closest robot part), the margin dashed and
    contact dotted. Lines are traces, not shapes: the figure's shapes are the phases."""
    y = np.asarray(traj["clearance"], dtype=float) * 100.0
    links = traj.get("closest_link")
    custom = list(links) if links is not None and len(links) == len(t) else None
    fig.add_trace(
        go.Scatter(
            x=t,
            y=np.where(np.isfinite(y), y, np.nan),
            mode="lines",
            line={"color": "#c92a2a", "width": 1.4},
            name=CLEARANCE_LABEL,
            customdata=custom,
            connectgaps=False,
            hovertemplate="t %{x:.2f} s<br>clearance %{y:.2f} cm"
            + ("<br>%{customdata}" if custom is not None else "")
            + "<extra></extra>",
        ),
        row=row,
        col=1,
    )
    parts = traj.get("link_clearance")
    margins = traj.get("link_margin")
    if parts is not None and margins is not None and len(parts) == len(t):
        # The parts held to the margin (the arm, the motor pack; not the shaft): the
        # curve to read against the dashed line.
        held = np.asarray(margins, dtype=float) > 0
        if np.any(held):
            y2 = np.min(np.asarray(parts, dtype=float)[:, held], axis=1) * 100.0
            fig.add_trace(
                go.Scatter(
                    x=t,
                    y=y2,
                    mode="lines",
                    line={"color": "#5c3c92", "width": 1.0},
                    name=HELD_LABEL,
                    hovertemplate="t %{x:.2f} s<br>arm and motor pack %{y:.2f} cm<extra></extra>",
                ),
                row=row,
                col=1,
            )
    t0, t1 = (float(t[0]), float(t[-1])) if len(t) else (0.0, 1.0)
    if margin_m is not None and math.isfinite(margin_m) and margin_m > 0:
        fig.add_trace(
            go.Scatter(
                x=[t0, t1],
                y=[margin_m * 100.0] * 2,
                mode="lines",
                line={"color": "#e8590c", "width": 1.0, "dash": "dash"},
                name=f"margin {margin_m * 100:g} cm",
                hovertemplate=f"margin {margin_m * 100:g} cm (arm, motor pack; "
                "tool shaft: contact)<extra></extra>",
            ),
            row=row,
            col=1,
        )
    fig.add_trace(
        go.Scatter(
            x=[t0, t1],
            y=[0.0, 0.0],
            mode="lines",
            line={"color": "#555", "width": 0.8, "dash": "dot"},
            name="contact",
            hoverinfo="skip",
        ),
        row=row,
        col=1,
    )
    fig.update_yaxes(
        title={"text": CLEARANCE_LABEL, "font": {"size": 9}, "standoff": 2}, row=row, col=1
    )
