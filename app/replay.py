"""Replay of one port's simulated motion: play/pause, a time slider, speed, and overlays.

Overlays per time step: the tip path (coloured by phase), the RCM point (the tool
point at the port), and per organ the nearest tool point with its repulsive
velocity v_rep (arrow; length proportional to |v_rep|, normalised by the run's
largest value). With the engine's whole-robot clearance recorded: the closest pair
between the robot and the table or the body, coloured by the clearance, and, with
*Show collision capsules*, the robot's collision capsules (app/clearance_view.py). A
playback thread advances time; the callbacks only set flags.
"""

from __future__ import annotations

import html
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from portopt_core.case.values import CLEARANCE_DEFAULT_M
from portopt_core.outputs.colours import hex_rgb
from portopt_core.outputs.figures import PHASE_RGB

from .clearance import (
    CLEAR_RGB,
    INSIDE_RGB,
    NEAR_RGB,
    clearance_rgb,
    cm,
    step_margins,
)
from .clearance_view import CAPSULE_RGB, ClearanceOverlay
from .port_panel import fmt_mm_s

RCM_RGB = (230, 30, 30)
NEAREST_RGB = (255, 120, 0)
ARROW_MAX_M = 0.05
FPS = 12.0
NO_REPLAY_HTML = (
    "<div class='portopt-replay-info' style='font-size:0.8em;color:#666;padding:0 4px'>"
    "No port selected: nothing to replay.</div>"
)


class Replay:
    """Widgets and 3D overlays of the selected port's replay."""

    def __init__(
        self,
        server: viser.ViserServer,
        pose_robot: Callable[[np.ndarray], None],
        autoplay: bool = True,
    ) -> None:
        self.server = server
        self._pose_robot = pose_robot
        self.autoplay = autoplay
        gui = server.gui
        self.play = gui.add_button(
            "Play",
            icon=viser.Icon.PLAYER_PLAY,
            disabled=True,
            hint="Play / pause the selected port's motion.",
        )
        self.time = gui.add_slider(
            "Time [s]", min=0.0, max=1.0, step=0.01, initial_value=0.0, disabled=True
        )
        self.speed = gui.add_slider("Speed ×", min=0.1, max=4.0, step=0.1, initial_value=1.0)
        self.field = gui.add_checkbox("Show repulsive field", True)
        self.capsules = gui.add_checkbox(
            "Show collision capsules",
            False,
            hint="Draw the robot's collision capsules (what the clearance check uses) at "
            "the current step; a part closer than its margin in orange, inside in red.",
        )
        self.info = gui.add_html(NO_REPLAY_HTML)
        self.play.on_click(lambda _e: self.toggle())
        self.time.on_update(lambda _e: self._seek())
        self.field.on_update(lambda _e: self._show_field())
        self.capsules.on_update(lambda _e: self._show_field())
        self.clearance = ClearanceOverlay(server)
        #: Margin [m] of the scene, and of each robot part by label (the port's block).
        self.margin_m = CLEARANCE_DEFAULT_M
        self.link_margins: dict[str, float] = {}
        self._margins = np.zeros(0)
        self.traj: dict[str, Any] | None = None
        self.organ_centres = np.zeros((0, 3))
        self.playing = False
        self._lock = threading.RLock()
        self._syncing = False
        self._frame = -1
        self._nodes: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="portopt-replay", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------- public
    def load(
        self,
        traj: dict[str, Any] | None,
        organ_centres: np.ndarray,
        margin_m: float = CLEARANCE_DEFAULT_M,
        link_margins: dict[str, float] | None = None,
    ) -> None:
        """Show trajectory ``traj`` (from :func:`app.worker.simulate_port`), or clear.

        ``margin_m`` [m]: the scene's clearance margin; ``link_margins``: each robot
        part's own margin by label (the port's clearance block; the tool shaft's is 0).
        """
        with self._lock:
            self.playing = False
            self.traj = traj
            self.organ_centres = np.asarray(organ_centres, dtype=float).reshape(-1, 3)
            self.margin_m = float(margin_m)
            self.link_margins = dict(link_margins or {})
            self._clear_nodes()
            self._frame = -1
            self.clearance.hide()
            self._margins = (
                step_margins(traj.get("closest_link"), self.link_margins, self.margin_m)
                if traj is not None and traj.get("clearance") is not None
                else np.zeros(0)
            )
            if traj is None:
                # Nothing to replay: the slider goes back to 0 on a blank 0–1 range (it
                # kept the last run's time and length, e.g. "9 s", with no port selected).
                self._syncing = True
                try:
                    self.time.value = 0.0
                    self.time.max = 1.0
                    self.time.step = 0.01
                finally:
                    self._syncing = False
                self.play.disabled = True
                self.time.disabled = True
                self.info.content = NO_REPLAY_HTML
                self._set_play_label()
                return
            n = len(traj["q"])
            dt = traj["dt_s"]
            self._syncing = True
            try:
                self.time.max = round((n - 1) * dt, 6)
                self.time.step = dt
                self.time.value = 0.0
            finally:
                self._syncing = False
            self.play.disabled = False
            self.time.disabled = False
            v = np.linalg.norm(np.nan_to_num(traj["v_rep"]), axis=-1)
            self._vmax = float(v.max()) if v.size else 0.0
            self._draw_static()
            self._show(0)
            if self.autoplay:
                self.playing = True
            self._set_play_label()

    def toggle(self) -> None:
        with self._lock:
            if self.traj is None:
                return
            if not self.playing and self._frame >= len(self.traj["q"]) - 1:
                self._show(0)
            self.playing = not self.playing
            self._set_play_label()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    # ------------------------------------------------------------ internals
    def _set_play_label(self) -> None:
        self.play.label = "Pause" if self.playing else "Play"
        self.play.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def _clear_nodes(self) -> None:
        for h in self._nodes.values():
            h.remove()
        self._nodes = {}

    def _draw_static(self) -> None:
        tr = self.traj
        s = self.server.scene
        tip = tr["tip"]
        seg_pts, seg_col, reach_pts = [], [], []
        for name, a, b in tr["phases"]:
            b = min(b + 1, len(tip))
            p = tip[a:b]
            if len(p) < 2:
                continue
            ok = np.all(np.isfinite(p), axis=1)
            seg = np.stack([p[:-1], p[1:]], axis=1)[ok[:-1] & ok[1:]]
            if name == "reach":  # unscored placement by the arm: a thin guide only
                reach_pts.append(seg)
                continue
            seg_pts.append(seg)
            seg_col.append(
                np.tile(np.array(PHASE_RGB.get(name, (200, 0, 200)), np.uint8), (len(seg), 2, 1))
            )
        if seg_pts:
            self._nodes["path"] = s.add_line_segments(
                "/replay/tip_path",
                np.concatenate(seg_pts).astype(np.float32),
                colors=np.concatenate(seg_col),
                thickness=3.0,
                thickness_units="screen",
            )
        if reach_pts:
            self._nodes["reach_path"] = s.add_line_segments(
                "/replay/reach_path",
                np.concatenate(reach_pts).astype(np.float32),
                colors=PHASE_RGB["reach"],
                thickness=1.0,
                thickness_units="screen",
            )
        self._nodes["rcm"] = s.add_icosphere(
            "/replay/rcm", radius=0.0035, color=RCM_RGB, visible=False, cast_shadow=False
        )
        self._nodes["tip"] = s.add_icosphere(
            "/replay/tip", radius=0.0025, color=(255, 255, 255), cast_shadow=False
        )
        n_org = tr["nearest"].shape[1]
        for k in range(n_org):
            self._nodes[f"near{k}"] = s.add_icosphere(
                f"/replay/nearest_{k}",
                radius=0.003,
                color=NEAREST_RGB,
                visible=False,
                cast_shadow=False,
            )
        self._nodes["arrows"] = s.add_arrows(
            "/replay/v_rep",
            np.zeros((n_org, 2, 3), np.float32),
            colors=NEAREST_RGB,
            shaft_radius=0.0012,
            head_radius=0.0032,
            head_length=0.007,
            visible=False,
        )
        self._nodes["links"] = s.add_line_segments(
            "/replay/nearest_links",
            np.zeros((n_org, 2, 3), np.float32),
            colors=(255, 170, 90),
            thickness=1.0,
            thickness_units="screen",
            visible=False,
        )

    def _show_field(self) -> None:
        with self._lock:
            if self.traj is not None:
                f = self._frame
                self._frame = -1
                self._show(max(f, 0))

    def _seek(self) -> None:
        if self._syncing:
            return
        with self._lock:
            if self.traj is None:
                return
            i = int(round(float(self.time.value) / self.traj["dt_s"]))
            self._show(i)

    def _phase(self, i: int) -> str:
        for name, a, b in self.traj["phases"]:
            if a <= i < b:
                return name
        return self.traj["phases"][-1][0] if self.traj["phases"] else ""

    def _show(self, i: int) -> None:
        tr = self.traj
        n = len(tr["q"])
        i = int(np.clip(i, 0, n - 1))
        if i == self._frame:
            return
        self._frame = i
        nodes = self._nodes
        with self.server.atomic():
            self._pose_robot(tr["q"][i])
            rcm = tr["rcm_point"][i]
            if "reach_path" in nodes:
                nodes["reach_path"].visible = self._phase(i) == "reach"
            nodes["rcm"].visible = bool(np.all(np.isfinite(rcm)))
            if nodes["rcm"].visible:
                nodes["rcm"].position = rcm
            if np.all(np.isfinite(tr["tip"][i])):
                nodes["tip"].position = tr["tip"][i]
            near = tr["nearest"][i]
            vrep = tr["v_rep"][i]
            show = bool(self.field.value) and bool(np.all(np.isfinite(near)))
            for k in range(len(near)):
                h = nodes[f"near{k}"]
                h.visible = show
                if show:
                    h.position = near[k]
            nodes["arrows"].visible = show
            nodes["links"].visible = show
            if show:
                mags = np.linalg.norm(vrep, axis=1)
                scale = ARROW_MAX_M / self._vmax if self._vmax > 0 else 0.0
                ends = near + vrep * scale
                # A vector too short to see still gets a 4 mm stub in its direction.
                short = np.linalg.norm(ends - near, axis=1) < 0.004
                unit = vrep / np.maximum(mags[:, None], 1e-300)
                ends[short] = near[short] + 0.004 * unit[short]
                nodes["arrows"].points = np.stack([near, ends], axis=1).astype(np.float32)
                oc = self.organ_centres[: len(near)]
                if len(oc) == len(near):
                    nodes["links"].points = np.stack([near, oc], axis=1).astype(np.float32)
            self._show_clearance(i)
        self._update_info(i)

    def has_clearance(self) -> bool:
        """Whether the loaded run carries the robot's clearance at every step."""
        tr = self.traj
        return (
            tr is not None
            and tr.get("clearance") is not None
            and tr.get("closest") is not None
            and len(tr["clearance"]) == len(tr["q"])
        )

    def step_margin(self, i: int) -> float:
        """The margin [m] of the robot part closest at step i (the scene's if unknown)."""
        return float(self._margins[i]) if i < len(self._margins) else self.margin_m

    def _has_parts(self) -> bool:
        tr = self.traj
        return (
            tr is not None
            and tr.get("binding_pair") is not None
            and tr.get("link_clearance") is not None
            and len(tr["binding_pair"]) == len(tr["q"])
        )

    def step_pair(self, i: int) -> tuple[np.ndarray, float, float, str, str | None]:
        """The robot–obstacle pair drawn at step i: (pair (2, 3) [m], clearance [m], its
        margin [m], the robot part, the obstacle or None).

        The part nearest its own margin (the one that decides the port, app.worker's
        ``binding_track``) when the run has every part's clearance, else the engine's
        nearest part (``closest``) with its margin.
        """
        tr = self.traj
        if self._has_parts():
            b = int(tr["binding_link"][i])
            labels = tr.get("link_labels") or tr.get("capsule_labels") or []
            obstacles = tr.get("binding_obstacle") or []
            return (
                np.asarray(tr["binding_pair"][i], dtype=float),
                float(tr["link_clearance"][i][b]),
                float(tr["link_margin"][b]),
                str(labels[b]) if b < len(labels) else "robot",
                str(obstacles[i]) if i < len(obstacles) else None,
            )
        links = tr.get("closest_link") or []
        return (
            np.asarray(tr["closest"][i], dtype=float),
            float(tr["clearance"][i]),
            self.step_margin(i),
            str(links[i]) if i < len(links) else "robot",
            None,
        )

    def capsule_colours(self, i: int) -> np.ndarray:
        """(n_capsules, 3) colours at step i: each part under its margin in the clearance
        colour (orange, red inside), the others plain; without every part's clearance,
        the nearest part in its colour."""
        tr = self.traj
        n = len(tr["capsules"][i])
        rgb = np.tile(np.array(CAPSULE_RGB, np.uint8), (n, 1))
        if self._has_parts() and len(tr["link_clearance"][i]) == n:
            for k, (d, m) in enumerate(
                zip(tr["link_clearance"][i], tr["link_margin"], strict=True)
            ):
                if d < m:
                    rgb[k] = clearance_rgb(float(d), float(m))
            return rgb
        labels = list(tr.get("capsule_labels") or [])
        links = tr.get("closest_link") or []
        if i < len(links) and links[i] in labels:
            rgb[labels.index(links[i])] = clearance_rgb(
                float(tr["clearance"][i]), self.step_margin(i)
            )
        return rgb

    def _show_clearance(self, i: int) -> None:
        """The deciding robot–obstacle pair at step i, and the capsules when asked for."""
        tr = self.traj
        if not self.has_clearance():
            self.clearance.hide()
            return
        pair, d, margin, _part, _obstacle = self.step_pair(i)
        self.clearance.show_pair(pair, d, margin)
        caps = tr.get("capsules")
        if not bool(self.capsules.value) or caps is None or len(caps) != len(tr["q"]):
            self.clearance.hide_capsules()
            return
        self.clearance.show_capsules(caps[i], tr.get("capsule_radius"), self.capsule_colours(i))

    def _update_info(self, i: int) -> None:
        tr = self.traj
        dt = tr["dt_s"]
        ph = self._phase(i)
        col = hex_rgb(PHASE_RGB.get(ph, (0, 0, 0)))
        err = tr["rcm_error"][i]
        vrep = np.linalg.norm(tr["v_rep"][i], axis=1) if tr["v_rep"].size else []
        parts = [
            f"t = <b>{i * dt:.2f} s</b> / {(len(tr['q']) - 1) * dt:.2f} s · step {i}",
            f"phase <b style='color:{col}'>{ph}</b>",
        ]
        if np.isfinite(err):
            parts.append(f"RCM error {err * 1e3:.2f} mm")
        if len(vrep) and np.all(np.isfinite(vrep)):
            parts.append("|v_rep| " + ", ".join(fmt_mm_s(float(v)) for v in vrep) + " mm/s")
        clear = ""
        if self.has_clearance():
            d = float(tr["clearance"][i])
            links = tr.get("closest_link") or []
            near = str(links[i]) if i < len(links) else "robot"
            _pair, bd, bm, part, obstacle = self.step_pair(i)
            text = (
                f"robot clearance <b style='color:{hex_rgb(clearance_rgb(bd, bm))}'>"
                f"{cm(bd)} cm</b> ({html.escape(part)}"
                + (f" to the {html.escape(obstacle)}" if obstacle else "")
                + (", margin: contact" if bm == 0 else f", margin {cm(bm, 0)} cm")
                + ")"
            )
            if part != near:  # the nearest part is another (the shaft, judged by contact)
                text += f"; nearest: {html.escape(near)} {cm(d)} cm"
            parts.append(f"<span class='portopt-step-clearance'>{text}</span>")
            clear = (
                " · robot–obstacle pair (the part nearest its margin): "
                f"<span style='color:{hex_rgb(CLEAR_RGB)}'>━</span> clear "
                f"<span style='color:{hex_rgb(NEAR_RGB)}'>━</span> under the margin "
                f"({cm(self.margin_m, 0)} cm; tool shaft: contact) "
                f"<span style='color:{hex_rgb(INSIDE_RGB)}'>━</span> inside"
            )
            if bool(self.capsules.value):
                clear += (
                    f" · <span style='color:{hex_rgb(CAPSULE_RGB)}'>▮</span> collision capsules"
                )
        legend = " ".join(
            f"<span style='color:{hex_rgb(c)}'>━</span> {n}" for n, c in PHASE_RGB.items()
        )
        self.info.content = (
            "<div class='portopt-replay-info' style='font-size:0.8em;line-height:1.35;"
            "padding:0 4px'>"
            + " · ".join(parts)
            + f"<br>tip path: {legend} · <span style='color:#e61e1e'>●</span> RCM point · "
            "<span style='color:#ff7800'>●→</span> nearest tool point and v_rep "
            f"(length ∝ |v_rep|, 5 cm = {fmt_mm_s(self._vmax)} mm/s){clear}</div>"
        )

    def _loop(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            time.sleep(1.0 / FPS)
            now = time.monotonic()
            wall = now - last
            last = now
            with self._lock:
                if not self.playing or self.traj is None:
                    continue
                dt = self.traj["dt_s"]
                n = len(self.traj["q"])
                step = max(1, int(round(wall * float(self.speed.value) / dt)))
                i = min(self._frame + step, n - 1)
                try:
                    self._show(i)
                    self._syncing = True
                    self.time.value = round(i * dt, 6)
                except Exception:  # a handle removed under us (case change): stop playing
                    self.playing = False
                    continue
                finally:
                    self._syncing = False
                if i >= n - 1:
                    self.playing = False
                    self._set_play_label()
