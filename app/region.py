"""The permitted region: range sliders and grid steps, two drag handles on the skin, a patch.

The region is a rectangle in (z, α) on the torso cylinder. The surgeon moves its two
corners by dragging handles on the skin (each drag is projected onto the cylinder) or
with the sliders; the highlighted patch and the candidate ports follow live. Every
change is validated by the engine (``Scene.with_region``); a refused one shows the
engine's message and leaves the last valid region in place.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable

import numpy as np
import viser

from portopt_core.errors import SceneError
from portopt_core.scene import Scene

from .scene_view import cylinder_patch

PATCH_RGB = (0, 200, 230)
HANDLE_LIFT_M = 0.004
#: Each handle sits this far beyond its corner (z [m], α [deg]) so that it never covers
#: the corner's port marker (which must stay clickable).
HANDLE_OFFSET = (0.012, 4.0)


def project_to_torso(scene: Scene, p: np.ndarray, alpha_ref_deg: float) -> tuple[float, float]:
    """(z [m], α [deg]) of the torso-surface point nearest p [m]; α taken within ±180° of
    ``alpha_ref_deg`` (so a region may run past 180° or below 0° without jumping)."""
    t = scene.torso
    R = t.frame()
    d = np.asarray(p, dtype=float) - t.center_m
    z = float(d @ t.axis)
    a = math.degrees(math.atan2(float(d @ R[:, 2]), float(d @ R[:, 0])))
    a += 360.0 * round((alpha_ref_deg - a) / 360.0)
    return z, a


class RegionEditor:
    """GUI controls and 3D handles of the permitted region.

    ``on_change(scene)`` is called with the scene carrying the new (valid) region.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scene: Scene,
        on_change: Callable[[Scene], None],
        lock: threading.RLock | None = None,
    ) -> None:
        self.server = server
        self.scene = scene
        self._on_change = on_change
        self._lock = lock or threading.RLock()
        self._syncing = False
        gui = server.gui
        half_cm = scene.torso.half_length_m * 100
        r = scene.region
        a_lo = min(0.0, math.floor(r.alpha_min_deg))
        a_hi = max(360.0, math.ceil(r.alpha_max_deg))
        self.z_range = gui.add_multi_slider(
            "z range [cm]",
            min=-round(half_cm, 1),
            max=round(half_cm, 1),
            step=0.1,
            initial_value=(round(r.z_min_m * 100, 1), round(r.z_max_m * 100, 1)),
            hint="Along the torso axis from its centre; + towards the head.",
        )
        self.a_range = gui.add_multi_slider(
            "α range [°]",
            min=a_lo,
            max=a_hi,
            step=1.0,
            initial_value=(r.alpha_min_deg, r.alpha_max_deg),
            hint="Around the torso axis: 90° = top (anterior), 180° = flank facing the robot.",
        )
        self.z_step = gui.add_number(
            "z step [cm]", round(r.z_step_m * 100, 3), min=0.1, max=50.0, step=0.1
        )
        self.a_step = gui.add_number(
            "α step [°]", float(r.alpha_step_deg), min=0.1, max=360.0, step=0.5
        )
        self.drag = gui.add_checkbox(
            "Drag region on the skin",
            True,
            hint="Show two handles at opposite corners of the region.",
        )
        self.status = gui.add_html("")
        for h in (self.z_range, self.a_range, self.z_step, self.a_step):
            h.on_update(lambda _e: self._from_gui())
        self.drag.on_update(lambda _e: self._show_handles(self.drag.value))
        self.patch = None
        self.handles: list = []
        self._corners = [(r.z_min_m, r.alpha_min_deg), (r.z_max_m, r.alpha_max_deg)]
        self._draw_patch(r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg)
        self._make_handles()
        self._status_ok(scene)

    # ------------------------------------------------------------- public
    def set_scene(self, scene: Scene) -> None:
        """Adopt a new scene (upload, organ edit): its region and its torso."""
        with self._lock:
            self.scene = scene
            r = scene.region
            half_cm = round(scene.torso.half_length_m * 100, 1)
            self._syncing = True
            try:
                self.z_range.min, self.z_range.max = -half_cm, half_cm
                self.z_range.value = (round(r.z_min_m * 100, 1), round(r.z_max_m * 100, 1))
                self.a_range.min = min(0.0, math.floor(r.alpha_min_deg))
                self.a_range.max = max(360.0, math.ceil(r.alpha_max_deg))
                self.a_range.value = (r.alpha_min_deg, r.alpha_max_deg)
                self.z_step.value = round(r.z_step_m * 100, 3)
                self.a_step.value = float(r.alpha_step_deg)
            finally:
                self._syncing = False
            self._corners = [(r.z_min_m, r.alpha_min_deg), (r.z_max_m, r.alpha_max_deg)]
            self._draw_patch(r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg)
            for h in self.handles:
                h.remove()
            self._make_handles()
            self._status_ok(scene)

    def set_region(
        self,
        z_min_m: float,
        z_max_m: float,
        z_step_m: float,
        alpha_min_deg: float,
        alpha_max_deg: float,
        alpha_step_deg: float,
    ) -> bool:
        """Set the region from the server side (as if typed); False if refused."""
        with self._lock:
            self._syncing = True
            try:
                self.z_range.value = (round(z_min_m * 100, 1), round(z_max_m * 100, 1))
                self.a_range.value = (alpha_min_deg, alpha_max_deg)
                self.z_step.value = round(z_step_m * 100, 4)
                self.a_step.value = alpha_step_deg
            finally:
                self._syncing = False
            return self._from_gui()

    def set_enabled(self, enabled: bool) -> None:
        for h in (self.z_range, self.a_range, self.z_step, self.a_step):
            h.disabled = not enabled

    # ------------------------------------------------------------ internals
    def _values(self) -> dict[str, float]:
        z0, z1 = self.z_range.value
        a0, a1 = self.a_range.value
        return {
            "z_min_m": round(z0 / 100, 6),
            "z_max_m": round(z1 / 100, 6),
            "z_step_m": round(float(self.z_step.value) / 100, 6),
            "alpha_min_deg": float(a0),
            "alpha_max_deg": float(a1),
            "alpha_step_deg": float(self.a_step.value),
        }

    def _from_gui(self) -> bool:
        if self._syncing:
            return False
        with self._lock:
            v = self._values()
            self._draw_patch(v["z_min_m"], v["z_max_m"], v["alpha_min_deg"], v["alpha_max_deg"])
            ok = self._apply(v)
            if ok:
                self._corners = [
                    (v["z_min_m"], v["alpha_min_deg"]),
                    (v["z_max_m"], v["alpha_max_deg"]),
                ]
                self._place_handles()
            return ok

    def _apply(self, v: dict[str, float]) -> bool:
        r = self.scene.region
        if all(abs(getattr(r, k) - x) < 1e-12 for k, x in v.items()):
            self._status_ok(self.scene)
            return True
        try:
            new = self.scene.with_region(**v)
        except SceneError as err:
            self.status.content = f"<div style='color:#c92a2a;font-size:0.82em'>⚠ {err}</div>"
            return False
        self.scene = new
        self._status_ok(new)
        self._on_change(new)
        return True

    def _status_ok(self, scene: Scene) -> None:
        r = scene.region
        self.status.content = (
            "<div style='font-size:0.82em;color:#333'>"
            f"<b>{r.size}</b> candidate ports = {r.n_z} z × {r.n_alpha} α · "
            f"z {r.z_min_m * 100:+.1f} … {r.z_max_m * 100:+.1f} cm, "
            f"α {r.alpha_min_deg:g} … {r.alpha_max_deg:g}°</div>"
        )

    def _draw_patch(self, z0: float, z1: float, a0: float, a1: float) -> None:
        lo_z, hi_z = sorted((z0, z1))
        lo_a, hi_a = sorted((a0, a1))
        half = self.scene.torso.half_length_m
        lo_z, hi_z = max(lo_z, -half), min(hi_z, half)
        if hi_z - lo_z < 1e-4:
            lo_z, hi_z = lo_z - 0.002, hi_z + 0.002
        if hi_a - lo_a < 0.5:
            lo_a, hi_a = lo_a - 1.0, hi_a + 1.0
        V, F = cylinder_patch(
            self.scene,
            lo_z,
            hi_z,
            lo_a,
            hi_a,
            radius_offset_m=0.0008,
            n_z=max(2, int((hi_z - lo_z) / 0.02) + 2),
        )
        if self.patch is None:
            self.patch = self.server.scene.add_mesh_simple(
                "/region/patch",
                V,
                F,
                color=PATCH_RGB,
                opacity=0.35,
                side="double",
                cast_shadow=False,
                receive_shadow=False,
            )
        else:
            with self.server.atomic():
                self.patch.vertices = V
                self.patch.faces = F

    def _corner_point(self, i: int, z: float, a: float) -> np.ndarray:
        sign = -1.0 if i == 0 else 1.0
        half = self.scene.torso.half_length_m
        z = float(np.clip(z + sign * HANDLE_OFFSET[0], -half, half))
        a = a + sign * HANDLE_OFFSET[1]
        t = self.scene.torso
        return t.port(z, a) + HANDLE_LIFT_M * t.normal(a)

    def _make_handles(self) -> None:
        self.handles = []
        for i, (z, a) in enumerate(self._corners):
            h = self.server.scene.add_transform_controls(
                f"/region/handle_{i}",
                scale=0.05,
                line_width=2.0,
                disable_rotations=True,
                depth_test=False,
                opacity=0.9,
                position=self._corner_point(i, z, a),
                visible=bool(self.drag.value),
            )
            h.on_update(lambda e, i=i: self._dragged(i, final=getattr(e, "phase", "") == "end"))
            self.handles.append(h)

    def _place_handles(self) -> None:
        with self.server.atomic():
            for i, (h, (z, a)) in enumerate(zip(self.handles, self._corners, strict=True)):
                h.position = self._corner_point(i, z, a)

    def _show_handles(self, visible: bool) -> None:
        for h in self.handles:
            h.visible = bool(visible)

    def _dragged(self, i: int, final: bool) -> None:
        with self._lock:
            if self._syncing:
                return
            h = self.handles[i]
            sign = -1.0 if i == 0 else 1.0
            z, a = project_to_torso(
                self.scene, np.asarray(h.position), self._corners[i][1] + sign * HANDLE_OFFSET[1]
            )
            z, a = z - sign * HANDLE_OFFSET[0], a - sign * HANDLE_OFFSET[1]
            half = self.scene.torso.half_length_m
            z = float(np.clip(round(z, 3), -half, half))
            a = round(a, 0)
            corners = list(self._corners)
            corners[i] = (z, a)
            z0, z1 = sorted((corners[0][0], corners[1][0]))
            a0, a1 = sorted((corners[0][1], corners[1][1]))
            self._syncing = True
            try:
                self.z_range.value = (round(z0 * 100, 1), round(z1 * 100, 1))
                self.a_range.value = (a0, a1)
            finally:
                self._syncing = False
            self._draw_patch(z0, z1, a0, a1)
            v = self._values()
            if self._apply(v):
                self._corners = [(z0, a0), (z1, a1)]
            if final:
                self._place_handles()
