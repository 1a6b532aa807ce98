"""The case report: one self-contained HTML page for a search and its chosen
port, to open offline and print.

It holds the case (scene summary, hashes, versions, dates), the permitted region, the
paper's Fig. 6 maps of F, F* and the six measures, Table Ia/Ib, the chosen port's numbers,
errors, clearance and 12 neighbours, its per-step c, δ, s (and clearance) curves, and
static 3D pictures of the case with the port and the robot. Nothing is loaded from the
network: plotly.js is inlined once and the pictures are PNG data URIs.

The figures are the app's own (:mod:`.figures`), at fixed sizes that fit an A4
page (plotly does not re-lay a figure out for print). Units: lengths in the page are cm
or mm as labelled; the API takes z in m and α in degrees.
"""

from __future__ import annotations

import base64
import html
import math
import time
from collections.abc import Sequence
from datetime import datetime, timezone
from typing import Any

import numpy as np

from .. import __version__
from ..case.scene import Organ, Scene
from ..errors import InputError
from ..search import SCHEMA as SEARCH_SCHEMA
from ..search import Key, key
from ..search.document import (
    ErrorsBlock,
    MetricsBlock,
    OrgansBlock,
    PortEntry,
    ResilienceBlock,
    SearchDocument,
    StatsBlock,
    as_port_entry,
)
from ..search.ranking import document_no_resilient_reason
from .bedside import bedside, bedside_words

#: Width [px] of one Fig. 6 map (two per row) and of the full-width figures: an A4 page at
#: 12 mm margins is ~700 CSS px wide.
MAP_WIDTH_PX = 340
WIDE_WIDTH_PX = 690
#: Relative difference between the re-simulated port's F and the search's beyond which the
#: report warns that the search is stale (a deterministic engine gives ~1e-12).
STALE_REL_TOL = 1e-6

_MEASURE_ORDER = ("F_star", "F", "c_mean", "c_max", "dex_mean", "dex_min", "s_mean", "s_max")


def _e(text: Any) -> str:
    """HTML-escaped text (scene names, reasons and file names come from users)."""
    return html.escape(str(text), quote=True)


def _num(v: Any, digits: int = 4) -> str:
    """A number as Table I prints it (report.py's format), '—' for None/NaN."""
    from .table import _g

    if v is None:
        return "—"
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    return _g(f, digits) if math.isfinite(f) else "—"


def _cm(v_m: Any, digits: int = 1) -> str:
    if v_m is None or not math.isfinite(float(v_m)):
        return "—"
    return f"{float(v_m) * 100:.{digits}f}"


def _mm(v_m: Any, digits: int = 2) -> str:
    if v_m is None or not math.isfinite(float(v_m)):
        return "—"
    return f"{float(v_m) * 1000:.{digits}f}"


def _vec(v: Any, scale: float = 1.0, digits: int = 1) -> str:
    if v is None:
        return "—"
    return "(" + ", ".join(f"{float(x) * scale:.{digits}f}" for x in v) + ")"


def _or(v: Any, absent: Any = "—") -> Any:
    """``v``, or ``absent`` for a value the search did not record."""
    return absent if v is None else v


# ------------------------------------------------------------------ checks
def check_search_document(doc: Any, where: str = "--run") -> dict[str, Any]:
    """``doc`` if it is a ``portopt.search/1`` document with a scene and ports, else
    :class:`InputError` naming ``where``."""
    if not isinstance(doc, dict) or doc.get("schema") != SEARCH_SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"{where}: expected a {SEARCH_SCHEMA!r} document, got schema {got!r}")
    if not isinstance(doc.get("scene"), dict):
        raise InputError(f"{where}: the search document has no 'scene'")
    if not isinstance(doc.get("ports"), list):
        raise InputError(f"{where}: the search document has no 'ports' list")
    return doc


def choose_port(
    doc: SearchDocument,
    scene: Scene,
    port: tuple[float, float] | None,
    base: tuple[float, float, float] | None = None,
) -> PortEntry:
    """The search's entry of ``port`` (z [m], α [deg]); None: its ``best`` (the resilient
    optimum), else ``best_plain``. In a search over robot bases, ``base`` (its offset)
    picks the pair's base; None: the best pair's, or the best-ranked pair at ``port``.
    InputError when the port is not one of the search's region, was not simulated (a
    cancelled search), or has no result (metrics None)."""
    if port is None:
        best = doc.best or doc.best_plain
        if best is None:
            raise InputError("--run: the search has no feasible port to report on")
        port = (float(best.z_m), float(best.alpha_deg))
    z, a = float(port[0]), float(port[1])
    k = key(z, a)
    # A grid port, or the refined optimum; in a search over bases the best's own pair, or
    # the best-ranked pair at --z/--alpha.
    if base is None:
        best = doc.best or doc.best_plain
        base = best.pair[1] if best is not None and best.key == k else None
    p = doc.entry(z, a, base)
    if p is not None:
        if not p.metrics:
            raise InputError(
                f"--z/--alpha: the port at z={z:g} m, alpha={a:g} deg has no result "
                f"({p.reason or 'not scored'}); choose a port with metrics"
            )
        return p
    in_region = k in {key(zz, aa) for zz, aa in scene.region.ports()}
    if in_region:
        raise InputError(
            f"--z/--alpha: the port at z={z:g} m, alpha={a:g} deg has no result in this "
            "search (it was not simulated: the search was cancelled before it)"
        )
    raise InputError(f"--z/--alpha: no port at z={z:g} m, alpha={a:g} deg in this search")


# ------------------------------------------------------------- trajectory
def _phases(raw: Any) -> list[tuple[str, int, int]]:
    out = []
    for ph in raw or []:
        if isinstance(ph, dict):
            out.append((str(ph["name"]), int(ph["start"]), int(ph["end"])))
        else:
            n, a, b = ph
            out.append((str(n), int(a), int(b)))
    return out


def curves_input(trajectory: dict[str, Any]) -> dict[str, Any]:
    """A trajectory in the form :func:`.figures.step_curves` draws: from a
    ``portopt.trajectory/1`` document (phases as objects, ``clearance_m`` per step) or the
    app's recorded trajectory (phases as tuples, ``clearance`` per step)."""
    out: dict[str, Any] = {
        "dt_s": float(trajectory["dt_s"]),
        "phases": _phases(trajectory.get("phases")),
    }
    for name in ("c", "dex", "s"):
        out[name] = np.array([np.nan if v is None else v for v in trajectory[name]], dtype=float)
    per_step = trajectory.get("clearance_m")
    if per_step is None and not isinstance(trajectory.get("clearance"), dict):
        per_step = trajectory.get("clearance")
    if per_step is not None:
        out["clearance"] = np.array([np.nan if v is None else v for v in per_step], dtype=float)
    for name in ("closest_link", "link_clearance", "link_margin"):
        if trajectory.get(name) is not None:
            out[name] = trajectory[name]
    return out


def simulate_trajectory(
    scene: Scene, port: PortEntry | dict[str, Any]
) -> tuple[dict[str, Any], Any, Any]:
    """Simulate ``port`` (its z [m], α [deg]) with the trajectory recorded.

    Returns (trajectory for the curves, the run's summary as in a search, the robot's
    collision capsules at the start of the cut [(label, a, b, radius) m] or None).
    """
    from ..clearance.check import step_clearance
    from ..search import summarise
    from ..sim.simulate import Simulator

    p = as_port_entry(port)
    sim = Simulator(scene)
    run = sim.run(float(p.z_m), float(p.alpha_deg), record=True)
    tr = run.trajectory
    if tr is None:
        raise InputError(
            f"--z/--alpha: the port at z={p.z_m:g} m, alpha={p.alpha_deg:g} deg "
            f"gives no trajectory ({run.reason})"
        )
    traj: dict[str, Any] = {
        "dt_s": float(tr.dt_s),
        "phases": [(str(n), int(a), int(b)) for n, a, b in tr.phases],
        "c": np.asarray(tr.c, dtype=float),
        "dex": np.asarray(tr.dex, dtype=float),
        "s": np.asarray(tr.s, dtype=float),
        "q": np.asarray(tr.q, dtype=float),
    }
    capsules = None
    port_m = np.asarray(run.geometry.position_m, dtype=float)
    if tr.clearance is not None:
        traj["clearance"] = np.asarray(tr.clearance, dtype=float)
        traj["closest_link"] = [str(v) for v in (tr.closest_link or [])]
        n_free = tr.phases[0][2] if tr.phases and tr.phases[0][0] == "reach" else 0
        # The curve of the parts held to the margin (arm, motor pack), as the replay's.
        held = step_clearance(
            sim.collision, traj["q"], port_m, min(int(n_free), len(traj["q"])),
            scene.safety.clearance_m,
        )  # fmt: skip
        traj["link_clearance"], traj["link_margin"] = held.distance_m, held.margin_m
    capsules = robot_capsules(scene, traj, port_m, sim.collision)
    return traj, summarise(run), capsules


def robot_capsules(scene: Scene, traj: dict[str, Any], port_m: np.ndarray, cm=None):
    """The robot's collision capsules [(label, a, b, radius) m] at the first step of the cut
    (the pose a surgeon checks), or None without joint angles in ``traj``."""
    q = traj.get("q")
    if q is None or len(q) == 0:
        return None
    if cm is None:
        from ..clearance.collision import CollisionModel
        from ..robot.model import Robot

        cm = CollisionModel(Robot(base_transform=scene.robot.base_transform()), scene)
    phases = _phases(traj.get("phases"))
    step = next((a for n, a, _b in phases if n == "cut"), len(q) - 1)
    qi = np.asarray(q[min(int(step), len(q) - 1)], dtype=float)
    return cm.capsules_world(qi, np.asarray(port_m, dtype=float))


# ------------------------------------------------------------------ pieces
def _figure_html(fig, first: bool, width: int) -> str:
    fig.update_layout(width=width, autosize=False)
    return fig.to_html(
        full_html=False,
        include_plotlyjs=bool(first),
        include_mathjax=False,
        config={"displayModeBar": False, "responsive": False, "displaylogo": False},
    )


def _kv_table(rows: Sequence[tuple[str, str]], cls: str = "kv") -> str:
    body = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows)
    return f"<table class='{cls}'>{body}</table>"


def _organ_text(o: Any) -> str:
    if isinstance(o, Organ):
        return f"sphere, centre {_vec(o.center_m, 100)} cm, radius {_cm(o.radius_m)} cm" + (
            " (hosts the tumour)" if o.hosts_tumor else ""
        )
    return (
        f"mesh {_e(o.mesh)} ({len(o.faces)} triangles, {o.units}), centroid "
        f"{_vec(o.center_m, 100)} cm, field extent {_cm(o.field_extent_m)} cm"
        + (" (hosts the tumour)" if o.hosts_tumor else "")
    )


def sentence_case(text: str) -> str:
    """``text`` with its first letter capitalised."""
    return text[:1].upper() + text[1:]


def _docking_rows(doc: SearchDocument, scene: Scene, port: PortEntry) -> list[tuple[str, str]]:
    """Where to dock the robot for ``port`` (its base: the pair's, in a search over bases),
    in the table's terms; and, in a search over bases, how the bases compared."""
    from .docking import docking, docking_words
    from .export import port_base

    xyz, rpy = port_base(scene, port)
    d = docking(scene, xyz, rpy)
    rows = [
        ("Robot base (this port)", f"at {_vec(xyz, 100)} cm, rpy {_vec(rpy, 1, 1)}° (world "
                                   "frame)" + ("" if port.base is None else
                                   f"; offset {_e(dict(port.base.offset or {}))}")),
        ("Docking", f"<b>{_e(docking_words(d))}</b>"),
    ]  # fmt: skip
    if doc.bases:
        lines = []
        for b in doc.bases:
            o, best = b.get("offset") or {}, b.get("best") or None
            fs = "no resilient port" if best is None else (
                f"best F* {best['F_star']:.3g} at z {best['z_m'] * 100:+.1f} cm, "
                f"α {best['alpha_deg']:g}°")  # fmt: skip
            lines.append(
                f"dx {o.get('dx_m', 0) * 100:+.0f} cm, dy {o.get('dy_m', 0) * 100:+.0f} cm, "
                f"yaw {o.get('dyaw_deg', 0):+g}°: {b.get('feasible_ports', 0)} feasible, {fs}"
            )
        rows.append(("Bases searched", "<br>".join(_e(x) for x in lines)))
    return rows


def _case_section(
    doc: SearchDocument, scene: Scene, now: str, port: PortEntry | None = None
) -> str:
    t = scene.torso
    tu = scene.tumor
    st = doc.stats or StatsBlock()
    ctrl = doc.controller or {}
    contour = (
        f"circle of radius {_cm(tu.contour_radius_m)} cm"
        if tu.contour_radius_m is not None
        else f"polyline of {len(tu.contour_m)} points"
    )
    recorded = doc.scene_hash
    rows = [
        ("Case", f"<b>{_e(scene.name)}</b>"
                 + (f"<br>{_e(scene.description)}" if scene.description else "")),
        ("Scene hash", f"<code>{_e(scene.hash())}</code>" + (
            f" (recorded in the search: <code>{_e(recorded)}</code>)" if recorded else "")),
        ("Torso (cylinder)", f"centre {_vec(t.center_m, 100)} cm, axis {_vec(t.axis, 1, 3)}, "
                             f"radius {_cm(t.radius_m)} cm, length {_cm(t.length_m)} cm"),
        ("Skin", _e(scene.skin.mesh) if scene.skin is not None else "none (ports on the cylinder)"),
        *((f"Organ: {_e(o.name)}", _organ_text(o)) for o in scene.organs),
        ("Tumour", f"centre {_vec(tu.center_m, 100)} cm, contour {contour}, plane normal "
                   f"{_vec(tu.plane_normal, 1, 3)}"),
        ("Robot", f"{_e(scene.robot.name)}, base at {_vec(scene.robot.base_xyz_m, 100)} cm, "
                  f"rpy {_vec(scene.robot.base_rpy_deg, 1, 1)}°"
                  + (" (the scene's; candidate bases round it)"
                     if scene.robot.base_grid is not None else "")),
        *(_docking_rows(doc, scene, port) if port is not None else ()),
        ("Safety margin", f"{_cm(scene.safety.clearance_m)} cm (arm links and motor pack to "
                          "the table and the body; the tool shaft: contact)"),
        ("Task timing", f"dt {scene.task.dt_s * 1000:g} ms; insertion {scene.task.insert_s:g} s, "
                        f"orientation {scene.task.orient_s:g} s, cut {scene.task.cut_s:g} s"),
        ("Controller", f"QP {_e(ctrl.get('qp_backend', '—'))}, damping "
                       f"{_e(_or(None if st.damping is None else list(st.damping)))}, "
                       f"k₁ {_e(ctrl.get('k1', '—'))}, k₂ {_e(ctrl.get('k2', '—'))}"),
        ("Software", f"portopt {_e(_or(doc.software))} (search), "
                     f"portopt {_e(__version__)} (this report)"),
        ("Search run", f"{_e(_or(st.simulations))} simulations, "
                       f"{_e(_or(st.steps))} control steps, "
                       f"{float(st.wall_s or 0):.1f} s on {_e(_or(st.workers))} "
                       f"{_e(_or(st.backend, ''))} workers, {_e(_or(st.reused, 0))} reused"),
        ("Search date", _e(doc.created or "not recorded in the search file")),
        ("Report date", _e(now)),
    ]  # fmt: skip
    return "<section id='case'><h2>1. The case</h2>" + _kv_table(rows) + "</section>"


def _counts(ports: Sequence[PortEntry], raw: Sequence[dict[str, Any]]) -> dict[str, int]:
    """Feasible, colliding, organ-crossing, warned and other ports (``raw``: the same
    ports as JSON, for the clearance rules of :mod:`portopt_core.clearance.summary`)."""
    from ..clearance.summary import collision_infeasible, organ_infeasible

    feas = sum(1 for p in ports if p.feasible)
    coll = sum(1 for p in raw if collision_infeasible(p))
    organ = sum(1 for p in raw if organ_infeasible(p))
    warned = sum(1 for p in ports if p.feasible and p.warnings)
    return {
        "feasible": feas, "collides": coll, "crosses": organ, "warned": warned,
        "other": len(ports) - feas - coll - organ,
    }  # fmt: skip


def _region_section(doc: SearchDocument, raw: dict[str, Any], scene: Scene) -> str:
    r = scene.region
    ports = doc.ports or ()
    c = _counts(ports, raw["ports"])
    rows = [
        ("z (along the torso axis)",
         f"{_cm(r.z_min_m)} … {_cm(r.z_max_m)} cm, step {_cm(r.z_step_m)} cm ({r.n_z} values)"),
        ("α (round the axis)",
         f"{r.alpha_min_deg:g} … {r.alpha_max_deg:g}°, step {r.alpha_step_deg:g}° "
         f"({r.n_alpha} values)"),
        ("Candidate ports", f"{r.size} ({r.n_z} × {r.n_alpha})"),
        ("Simulated", f"{len(ports)}: {c['feasible']} feasible "
                      f"({c['warned']} with a warning), "
                      f"{c['collides']} infeasible because the robot collides, "
                      f"{c['crosses']} because the tool crosses an organ, "
                      f"{c['other']} infeasible otherwise"),
        ("Resilience (Algorithm 1)",
         "on: 12 neighbours per port at ±1, ±3, ±5 cm / °" if doc.resilience_enabled
         else "off: no F*, the best port is the plain optimum"),
    ]  # fmt: skip
    why = document_no_resilient_reason(raw)
    if why:
        rows.append(("No F*", _e(why[:1].upper() + why[1:])))
    return "<section id='region'><h2>2. The permitted region</h2>" + _kv_table(rows) + "</section>"


def _maps_section(doc: SearchDocument, raw: dict[str, Any], scene: Scene, chosen: Key) -> str:
    from .colours import BY_KEY, make_scale, raw_value
    from .figures import grid_map

    # The maps colour the ports' JSON entries (the page's own colours and figures).
    ports = {p.key: q for p, q in zip(doc.ports or (), raw["ports"], strict=True)}
    best = doc.best
    plain = doc.best_plain
    res = bool(doc.resilience_enabled)
    figs = []
    for i, mk in enumerate(_MEASURE_ORDER):
        m = BY_KEY[mk]
        scale = make_scale(m, [raw_value(p, m) for p in ports.values()])
        fig = grid_map(
            scene.region.z_values(),
            scene.region.alpha_values(),
            ports,
            m,
            scale,
            best.key if best and res else None,
            plain.key if plain else None,
            chosen,
        )
        fig.update_layout(title={"text": m.label}, height=260, margin={"t": 34})
        # The best/chosen labels sit above their cells: not clipped at the grid's top row.
        fig.update_traces(cliponaxis=False, selector={"type": "scatter"})
        body = _figure_html(fig, i == 0, MAP_WIDTH_PX)
        figs.append(f"<div class='fig map' data-measure='{mk}'>{body}</div>")
    legend = (
        "<p class='note'>Colours: viridis, bright = better (F and F* as log<sub>10</sub>|·|; a "
        "measure spanning more than two decades on a log scale; the 5–95 % range when there "
        "are ten values or more). <span class='sw' style='background:#46464e'></span> "
        "infeasible, <span class='sw' style='background:#d61630'></span> infeasible because "
        "the robot collides with the table or the body, <span class='sw' "
        "style='background:#e878a0'></span> feasible without this value (F*: a neighbour is "
        "infeasible). ★ best F* (resilient optimum), ◆ best F, ○ the chosen port.</p>"
    )
    return (
        "<section id='maps' class='page'><h2>3. Maps over the region (the paper's Fig. 6)</h2>"
        + legend
        + "<div class='grid2'>"
        + "".join(figs)
        + "</div></section>"
    )


def _table_section(doc: SearchDocument, chosen: Key) -> str:
    rows = doc.table or ()
    head = (
        "<tr><th>Name</th><th>z [cm]</th><th>α [°]</th><th>c̄</th><th>c<sub>M</sub></th>"
        "<th>δ̄</th><th>δ<sub>m</sub></th><th>s̄</th><th>s<sub>M</sub></th><th>|F|</th>"
        "<th>|F*|</th></tr>"
    )
    body = []
    for r in rows:
        m = r.metrics or MetricsBlock()
        F, Fs = m.F, m.F_star
        mine = " class='chosen'" if key(r.z_m, r.alpha_deg) == chosen else ""
        body.append(
            f"<tr{mine}><td>{_e(r.name)}</td><td>{float(r.z_m) * 100:.0f}</td>"
            f"<td>{float(r.alpha_deg):.0f}</td>"
            + "".join(
                f"<td>{_num(v)}</td>"
                for v in (m.c_mean, m.c_max, m.dex_mean, m.dex_min, m.s_mean, m.s_max)
            )
            + f"<td>{_num(None if F is None else abs(F), 3)}</td>"
            f"<td>{_num(None if Fs is None else abs(Fs), 3)}</td></tr>"
        )
    t1a = (
        f"<table class='num' id='table-ia'><caption>Table Ia</caption>{head}{''.join(body)}</table>"
    )
    hb = "<tr><th>Name</th>" + "".join(f"<th>Δ{i}</th>" for i in range(1, 7)) + "</tr>"
    bb = []
    for r in rows:
        if r.name in ("Optimal Location", "Optimal Location Not Resilient"):
            d = r.deltas or [None] * 6
            bb.append(
                f"<tr><td>{_e(r.name)}</td>" + "".join(f"<td>{_num(v)}</td>" for v in d) + "</tr>"
            )
    t1b = f"<table class='num' id='table-ib'><caption>Table Ib</caption>{hb}{''.join(bb)}</table>"
    note = (
        "<p class='note'>Table Ia: the ports that optimise each measure and the two optima; "
        "Table Ib: the deviations Δ1…Δ6 of the six measures over each optimum's 12 "
        "neighbours (— without resilience or with an infeasible neighbour). The chosen "
        "port's rows are shaded. Dexterity in metres (δ = det(H)<sup>−1/12</sup>), field "
        "s in m/s.</p>"
    )
    return (
        "<section id='table' class='page'><h2>4. Table I of this case</h2>"
        + t1a + t1b + note + "</section>"
    )  # fmt: skip


def _port_section(
    doc: SearchDocument, port: PortEntry, scene: Scene, resim: PortEntry | None
) -> str:
    from ..clearance.summary import collision_infeasible, organ_infeasible

    m = port.metrics or MetricsBlock()
    r = port.resilience or ResilienceBlock()
    err = port.errors or ErrorsBlock()
    entry = port.to_dict()  # the clearance rules read the port's JSON entry
    status = (
        "<span class='ok'>feasible</span>"
        if port.feasible
        else "<span class='bad'>infeasible"
        + (" (the robot collides)" if collision_infeasible(entry) else "")
        + (" (the tool crosses an organ)" if organ_infeasible(entry) else "")
        + f": {_e(port.reason)}</span>"
    )
    is_best = doc.best is not None and doc.best.key == port.key
    is_refined = doc.best_refined is not None and doc.best_refined.key == port.key
    rows = [
        ("Port", f"<b>z = {float(port.z_m) * 100:.1f} cm, α = {float(port.alpha_deg):g}°</b>"
                 + (" — the search's resilient optimum" if is_best and doc.resilience_enabled
                    else " — the search's best port" if is_best
                    else " — the refined optimum (--refine: the 1 cm / 1° lattice round the "
                         "grid's best ports)" if is_refined else "")),
        ("Status", status),
        *(() if port.position_m is None or port.direction is None else (
            ("At the bedside", _e(sentence_case(bedside_words(bedside(
                scene, port.position_m, port.direction, port.normal))))),)),
        ("Position", f"{_vec(port.position_m, 100, 2)} cm (robot base frame)"),
        ("Insertion direction", _vec(port.direction, 1, 4)),
        ("Rank", _e(_or(port.rank))),
        ("F", f"{_num(m.F)} (|F| = {_num(abs(m.F) if m.F is not None else None, 3)})"),
        ("F*", _num(r.F_star) if r else "— (resilience off)"),
        ("c̄, c<sub>M</sub> (cost)", f"{_num(m.c_mean)}, {_num(m.c_max)}"),
        ("δ̄, δ<sub>m</sub> (dexterity)", f"{_num(m.dex_mean)}, {_num(m.dex_min)}"),
        ("s̄, s<sub>M</sub> (field) [m/s]", f"{_num(m.s_mean)}, {_num(m.s_max)}"),
        ("Δ1 … Δ6", ", ".join(_num(v) for v in (r.deltas or ())) or "—"),
        ("RCM error (worst)", f"{_mm(err.rcm_max_m, 3)} mm"),
        ("Tip tracking error (worst; in the cut)",
         f"{_mm(err.tip_max_m)} mm; {_mm(err.tip_cut_max_m)} mm"),
        ("Reach accuracy", f"{_mm(err.rcm_reach_m, 4)} mm"),
    ]  # fmt: skip
    if r.unknown_neighbours:
        rows.append(
            (
                "Infeasible neighbours",
                f"{int(r.infeasible_neighbours)} known of 12, "
                f"{int(r.unknown_neighbours)} not simulated (not needed: no F*)",
            )
        )
    elif r.infeasible_neighbours:
        rows.append(("Infeasible neighbours", f"{int(r.infeasible_neighbours)} of 12 (no F*)"))
    if resim is not None:
        rm = resim.metrics or MetricsBlock()
        rows.append(
            ("Re-simulated for this report",
             f"F = {_num(rm.F)}, RCM {_mm((resim.errors or ErrorsBlock()).rcm_max_m, 3)} mm"
             + (", feasible" if resim.feasible else f", infeasible: {_e(resim.reason)}"))
        )  # fmt: skip
    clear = port.clearance
    ctext = "not checked"
    if clear:
        ctext = (
            f"{_cm(clear.min_m)} cm: {_e(clear.link)} to the {_e(clear.obstacle)} "
            f"({_e(_or(clear.part, ''))}), at t = {_num(clear.t_s)} s in the {_e(clear.phase)}"
        )
    rows.append(("Robot clearance (binding part)", ctext))
    organs = port.organs or OrgansBlock()
    otext = "not checked"
    if organs.min_m is not None:
        near = organs.binding()
        otext = (
            f"{_cm(organs.min_m)} cm: {_e('tool' if near is None else _or(near.part, 'tool'))} "
            f"to the {_e(organs.organ)} in the {_e(None if near is None else near.phase)} "
            f"(negative: inside by that depth; tolerance "
            f"{float(organs.tolerance_m or 0) * 1e3:g} mm; every organ but the tumour's host)"
        )
    rows.append(("Organ clearance (tool inside the body)", otext))
    for w in port.warnings or ():
        rows.append(("Warning", f"<span class='bad'>{_e(w)}</span>"))
    n_ext = sum(1 for n in r.neighbours or () if n.extrapolated)
    if port.extrapolated or n_ext:
        rows.append((
            "Extrapolated skin",
            "<span class='bad'>"
            + ("this port lies on skin swept beyond the short scan's end; " if
               port.extrapolated else "")
            + (f"{n_ext} of its 12 neighbours do; " if n_ext else "")
            + "the body there is a guess and organs beyond the scan are unknown</span>",
        ))  # fmt: skip
    links = (clear.links if clear else None) or ()
    ltab = ""
    if links:
        lrows = "".join(
            f"<tr{' class=bad' if float(lc.min_m) < float(lc.margin_m) else ''}>"
            f"<td>{_e(lc.label)}</td><td>{_cm(lc.min_m)}</td>"
            f"<td>{_cm(lc.margin_m)}</td><td>{_e(lc.phase)}</td></tr>"
            for lc in links
        )
        ltab = (
            "<table class='num small' id='clearance-links'><caption>Clearance per robot part "
            "(smallest over the run)</caption><tr><th>Part</th><th>min [cm]</th>"
            f"<th>margin [cm]</th><th>phase</th></tr>{lrows}</table>"
        )
    return (
        "<section id='port' class='page'><h2>5. The chosen port</h2>"
        + _kv_table(rows) + ltab + _neighbours_table(port) + "</section>"
    )  # fmt: skip


def _neighbours_table(port: PortEntry) -> str:
    nb = (port.resilience.neighbours if port.resilience else None) or ()
    if not nb:
        return "<p class='note'>No neighbours: the search ran without resilience.</p>"
    z0, a0 = float(port.z_m), float(port.alpha_deg)
    rows = []
    for n in nb:
        m = n.metrics or MetricsBlock()
        ok = n.feasible
        # A neighbour the search skipped (the port's F* was decided without it).
        skipped = n.simulated is False
        said = "not simulated (not needed)" if skipped else "yes" if ok else "no: " + _e(n.reason)
        rows.append(
            f"<tr{'' if ok or skipped else ' class=bad'}>"
            f"<td>{(float(n.z_m) - z0) * 100:+.0f}</td>"
            f"<td>{float(n.alpha_deg) - a0:+.0f}</td><td>{float(n.z_m) * 100:.0f}</td>"
            f"<td>{float(n.alpha_deg):g}</td>"
            f"<td>{said}</td>"
            + "".join(
                f"<td>{_num(v)}</td>"
                for v in (m.c_mean, m.c_max, m.dex_mean, m.dex_min, m.s_mean, m.s_max, m.F)
            )
            + "</tr>"
        )
    return (
        "<table class='num small' id='neighbours'><caption>The 12 neighbours (placement errors "
        "of Algorithm 1)</caption><tr><th>Δz [cm]</th><th>Δα [°]</th><th>z [cm]</th>"
        "<th>α [°]</th><th>feasible</th><th>c̄</th><th>c<sub>M</sub></th><th>δ̄</th>"
        "<th>δ<sub>m</sub></th><th>s̄</th><th>s<sub>M</sub></th><th>F</th></tr>"
        + "".join(rows)
        + "</table>"
    )


def _curves_section(traj: dict[str, Any] | None, port: PortEntry, scene: Scene) -> str:
    from .figures import step_curves

    if traj is None:
        return ""
    title = f"Per step at z {float(port.z_m) * 100:+.1f} cm, α {float(port.alpha_deg):g}°"
    fig = step_curves(curves_input(traj), title, scene.safety.clearance_m)
    return (
        "<section id='curves' class='page'><h2>6. The chosen port's run, step by step</h2>"
        "<p class='note'>Cost c, dexterity δ and field strength s at each control step "
        "(the reach is not scored), the phases shaded; with the clearance check, the robot's "
        "clearance to the table and the body [cm]: its nearest part (often the tool shaft, "
        "judged by contact: read it against the dotted 0) and the arm and motor pack "
        "(read against the dashed margin).</p>"
        f"<div class='fig wide'>{_figure_html(fig, False, WIDE_WIDTH_PX)}</div></section>"
    )


def _views_section(scene: Scene, raw: dict[str, Any], port: PortEntry, capsules) -> str:
    from .case_pictures import render_views

    imgs = render_views(scene, raw["ports"], port.to_dict(), capsules)
    tags = []
    for i, (title, png) in enumerate(imgs):
        uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
        cls = "view wide" if i == len(imgs) - 1 and len(imgs) % 2 else "view"
        tags.append(
            f"<figure class='{cls}'><img src='{uri}' alt='{_e(title)}'>"
            f"<figcaption>{_e(title)}</figcaption></figure>"
        )
    return (
        "<section id='views' class='page'><h2>7. The case in 3D</h2>"
        "<p class='note'>The torso model (the search's cylinder, or the skin mesh), the "
        "organs to avoid, the tumour and its contour, the region's ports (green feasible, "
        "grey infeasible, crimson the robot collides), the chosen port ★ with its insertion "
        "axis to the tumour (dashed: outside the body, along the tool), the operating "
        "table's top, and the robot's collision capsules at the start of the cut. Base "
        "frame, cm.</p><div class='views'>" + "".join(tags) + "</div></section>"
    )


def _warnings(
    doc: SearchDocument,
    raw: dict[str, Any],
    scene: Scene,
    port: PortEntry,
    resim: PortEntry | None,
) -> list[str]:
    from .export import search_summary

    out = []
    summ = search_summary(doc, scene)
    if summ["cancelled"]:
        out.append(
            f"The search was <b>cancelled</b>: {summ['ports_scored']} of "
            f"{summ['ports_total']} ports scored. Its best port is only the best so far."
        )
    elif not summ["complete"]:
        out.append(
            f"The search is <b>incomplete</b>: {summ['ports_scored']} of "
            f"{summ['ports_total']} ports scored. Its best port is only the best so far."
        )
    recorded = doc.scene_hash
    if recorded and recorded != scene.hash():
        out.append(
            f"<b>Stale</b>: the search was made for scene <code>{_e(recorded)}</code>, this "
            f"case is <code>{_e(scene.hash())}</code>. Re-run the search."
        )
    if doc.software and doc.software != __version__:
        out.append(
            f"The search was made with portopt {_e(doc.software)}; this report with "
            f"{_e(__version__)}."
        )
    if not doc.resilience_enabled:
        out.append("The search ran <b>without resilience</b>: no F*, no neighbours.")
    why = document_no_resilient_reason(raw)
    if why:
        # One line with counts (stats.no_resilient_reason), as the CLI and the page say it.
        out.append(
            f"<b>{_e(why[:1].upper() + why[1:])}</b>. The best port is the plain optimum "
            "(min F), not a resilient one."
        )
    if not port.feasible:
        out.append(f"The chosen port is <b>infeasible</b>: {_e(port.reason)}.")
    elif doc.resilience_enabled and not why and port.F_star is None:
        out.append("The chosen port is <b>not resilient</b>: a neighbour is infeasible.")
    if resim is not None:
        f0 = (port.metrics or MetricsBlock()).F
        f1 = (resim.metrics or MetricsBlock()).F
        same = (
            f0 is not None
            and f1 is not None
            and abs(f1 - f0) <= STALE_REL_TOL * max(abs(f0), 1e-300)
        )
        if not same or bool(resim.feasible) != bool(port.feasible):
            out.append(
                f"<b>Stale</b>: re-simulated for this report the port gives F = {_num(f1)}"
                f"{'' if resim.feasible else ' (infeasible)'}, the search recorded "
                f"F = {_num(f0)}: the engine or the case changed since the search."
            )
    return out


CSS = """
:root { --ink:#1d2330; --muted:#5b6472; --line:#d5d9e0; --brand:#007a8c; }
* { box-sizing: border-box; }
body { font-family: "DejaVu Sans", Arial, sans-serif; color: var(--ink); margin: 0 auto;
       max-width: 760px; padding: 16px; font-size: 12px; line-height: 1.35; }
h1 { font-size: 20px; margin: 0 0 2px; color: var(--brand); }
h2 { font-size: 15px; border-bottom: 2px solid var(--brand); padding-bottom: 2px;
     margin: 18px 0 8px; }
.sub { color: var(--muted); margin: 0 0 10px; }
.warn { border: 1px solid #e0a100; background: #fff7e0; padding: 6px 10px; margin: 8px 0;
        border-radius: 3px; }
.warn li { margin: 2px 0; }
table { border-collapse: collapse; margin: 6px 0 10px; }
table.kv { width: 100%; }
table.kv th { text-align: left; vertical-align: top; width: 29%; color: var(--muted);
              font-weight: normal; padding: 2px 8px 2px 0; }
table.kv td { padding: 2px 0; }
table.num { width: 100%; font-variant-numeric: tabular-nums; }
table.num th, table.num td { border: 1px solid var(--line); padding: 2px 4px;
                             text-align: right; white-space: nowrap; }
table.num td:first-child, table.num th:first-child { text-align: left; white-space: normal; }
#table-ia td:first-child { min-width: 9.5em; }
#table-ia { font-size: 11px; }
table.small { font-size: 10.5px; }
caption { text-align: left; font-weight: bold; padding: 2px 0; }
tr.chosen td { background: #e3f4f6; font-weight: bold; }
tr.bad td { color: #a4161a; }
.ok { color: #2b8a3e; font-weight: bold; } .bad { color: #a4161a; font-weight: bold; }
.note { color: var(--muted); font-size: 11px; }
.sw { display: inline-block; width: 10px; height: 10px; vertical-align: middle; }
.grid2 { display: flex; flex-wrap: wrap; gap: 6px; }
.fig { break-inside: avoid; page-break-inside: avoid; }
.views { display: flex; flex-wrap: wrap; gap: 6px; justify-content: space-between; }
figure.view { margin: 0; width: 49%; break-inside: avoid; page-break-inside: avoid; }
figure.view.wide { width: 78%; margin: 0 auto; }
figure.view img { width: 100%; height: auto; border: 1px solid var(--line); }
figcaption { font-size: 10.5px; color: var(--muted); text-align: center; }
footer { margin-top: 16px; color: var(--muted); font-size: 10.5px;
         border-top: 1px solid var(--line); padding-top: 4px; }
@page { size: A4; margin: 12mm; }
@media print {
  body { max-width: none; padding: 0; font-size: 10.5px; }
  section.page { break-before: page; page-break-before: always; }
  h2 { break-after: avoid; page-break-after: avoid; }
  table { break-inside: auto; } tr { break-inside: avoid; page-break-inside: avoid; }
  .warn { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
  tr.chosen td, .sw { -webkit-print-color-adjust: exact; print-color-adjust: exact; }
}
"""


def render_report(
    search_doc: SearchDocument | dict[str, Any],
    scene: Scene,
    *,
    port: tuple[float, float] | None = None,
    trajectory: dict[str, Any] | None = None,
    base: tuple[float, float, float] | None = None,
) -> str:
    """The case report of ``search_doc`` (``portopt.search/1``) as one self-contained HTML page.

    Args:
        search_doc: the search result (as ``portopt search`` writes it).
        scene: the case (usually ``scene_from_dict(search_doc["scene"])``; another scene is
            reported as stale when its hash differs from the search's).
        port: (z [m], α [deg]) of the port to report on; None: the search's ``best`` (the
            resilient optimum; ``best_plain`` when there is none).
        trajectory: that port's recorded run, a ``portopt.trajectory/1`` document or the
            app's trajectory dict; None: the port is simulated here (~2–3 s), which also
            checks that the search's numbers still hold.
        base: in a search over robot bases, the offset of the pair's base (None: the
            best pair's, or the best-ranked pair at ``port``).

    Raises:
        InputError: not a search document, a port not in the search or without a result.
    """
    t0 = time.perf_counter()
    raw = search_doc.to_dict() if isinstance(search_doc, SearchDocument) else search_doc
    check_search_document(raw, "search")
    doc = SearchDocument.from_dict(raw)
    chosen = choose_port(doc, scene, port, base)
    ck = chosen.key
    # A search over robot bases: the port's own base simulates it, and its base's ports
    # make the maps and the region's counts (the other bases' are listed in section 1).
    scene_at, raw_at, doc_at = scene, raw, doc
    if chosen.base is not None:
        from ..search.bases import offset_of
        from .export import port_scene

        scene_at = port_scene(scene, chosen)
        same = chosen.base.offset_key
        raw_at = dict(raw, ports=[p for p in raw["ports"] if offset_of(p) == same])
        doc_at = SearchDocument.from_dict(raw_at)
    resim = None
    capsules = None
    if trajectory is None:
        trajectory, summary, capsules = simulate_trajectory(scene_at, chosen)
        resim = PortEntry.from_dict(summary)
    else:
        capsules = robot_capsules(scene_at, trajectory, np.asarray(chosen.position_m))
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    warn = _warnings(doc, raw, scene, chosen, resim)
    warn_html = (
        "<div class='warn' id='warnings'><b>Read before use</b><ul>"
        + "".join(f"<li>{w}</li>" for w in warn)
        + "</ul></div>"
        if warn
        else ""
    )
    title = f"portopt case report — {scene.name}"
    head = (
        f"<h1>{_e(title)}</h1><p class='sub'>Port z = {float(chosen.z_m) * 100:.1f} cm, "
        f"α = {float(chosen.alpha_deg):g}° · scene {_e(scene.hash())} · "
        f"portopt {_e(__version__)} · {_e(now)}</p>"
    )
    parts = [
        head,
        warn_html,
        _case_section(doc, scene, now, chosen),
        _region_section(doc_at, raw_at, scene),
        _maps_section(doc_at, raw_at, scene, ck),
        _table_section(doc_at, ck),
        _port_section(doc_at, chosen, scene_at, resim),
        _curves_section(trajectory, chosen, scene_at),
        _views_section(scene_at, raw_at, chosen, capsules),
    ]
    foot = (
        f"<footer>Made by portopt {_e(__version__)} in {time.perf_counter() - t0:.1f} s. "
        "Method: the paper's hierarchical QP, scores and Algorithm 1 as docs/method.md "
        "states them; F = −f<sub>c</sub>·f<sub>d</sub>·f<sub>s</sub>, F* penalised by the "
        "neighbours' deviations. A planning aid: the surgeon decides.</footer>"
    )
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{_e(title)}</title><meta name='generator' content='portopt {_e(__version__)}'>"
        f"<style>{CSS}</style></head><body>" + "".join(parts) + foot + "</body></html>"
    )
