"""The permitted region: range sliders and grid steps, two drag handles on the skin, a patch.

The region is a rectangle in (z, α): on the skin mesh when the scene has one (each point
where the port ray of its (z, α) leaves the skin), else on the torso cylinder. The
surgeon moves its two corners by dragging handles on the skin (each drag is turned
back into (z, α) by its position about the torso axis) or
with the sliders; the highlighted patch and the candidate ports follow live. Every
change is validated by the engine (``Scene.with_region``); a refused one shows the
engine's message and leaves the last valid region in place.
"""

from __future__ import annotations

import html
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import viser.transforms as vtf

from portopt_core.case.scene import Scene
from portopt_core.errors import SceneError

from .messages import plain
from .scene_view import cylinder_patch
from .skin_surface import body_grid, body_point, grid_mesh

PATCH_RGB = (0, 200, 230)
#: The patch while the inputs hold a refused region (the markers still show the valid one).
REFUSED_RGB = (230, 40, 40)
HANDLE_LIFT_M = 0.004
#: Each handle sits this far beyond its corner (z [m], α [deg]) so that it never covers
#: the corner's port marker (which must stay clickable).
HANDLE_OFFSET = (0.012, 4.0)
#: Size of a handle's arrows (viser transform-controls scale, ~[m]).
HANDLE_SCALE = 0.04
#: Which of the handle's own axes (torso axis, round the skin, out of the skin) drag.
HANDLE_AXES = (True, True, False)


#: The patch floats this far [m] above the body so that the skin does not hide it.
PATCH_LIFT_M = 0.0008


def region_patch(
    scene: Scene, z0: float, z1: float, a0: float, a1: float
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [m] and faces of the region z ∈ [z0, z1] [m], α ∈ [a0, a1] [deg] on the body.

    On the torso cylinder directly; on a skin mesh it is sampled with the ports' own
    rays (every ~1 cm in z, every 2° in α), so the patch covers exactly the ports it
    holds; cells where a ray misses the skin stay open.
    """
    n_z = max(2, int((z1 - z0) / 0.02) + 2)
    if scene.skin is None:
        return cylinder_patch(scene, z0, z1, a0, a1, radius_offset_m=PATCH_LIFT_M, n_z=n_z)
    zs = np.linspace(z0, z1, max(2, int((z1 - z0) / 0.01) + 2))
    alphas = np.linspace(a0, a1, max(2, int(abs(a1 - a0) / 2.0) + 2))
    pts, nrm, hit = body_grid(scene, zs, alphas)
    return grid_mesh(pts, nrm, hit, PATCH_LIFT_M)


def _slider_step(step: float) -> float:
    """The slider's snap: the grid step (a step the engine refuses snaps to 0.1)."""
    return float(step) if math.isfinite(step) and step > 0 else 0.1


def _describe(r) -> str:
    """The region in the page's units, with its port count."""
    return (
        f"<b>{r.size}</b> candidate ports = {r.n_z} z × {r.n_alpha} α · "
        f"z {r.z_min_m * 100:+.4g} … {r.z_max_m * 100:+.4g} cm step {r.z_step_m * 100:.4g} cm, "
        f"α {r.alpha_min_deg:g} … {r.alpha_max_deg:g}° step {r.alpha_step_deg:g}°"
    )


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

    A value the engine refuses is never clamped and never applied: it stays where the
    surgeon typed or slid it (so that typing "0.5", which passes through "0", works),
    the patch turns red, the status line says what is wrong in cm and degrees and which
    region is still in effect, and :attr:`invalid` holds that message; the app keeps
    ``Run search`` disabled while it is set, so a search never runs a region other than
    the one shown. The number inputs have no min/max: the browser would clamp a typed
    value silently on blur.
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
        #: Called with (the tab's client, what it did) when a tab drags a handle.
        self.on_user_edit: Callable[[Any, str], None] | None = None
        #: The refused region values' message ("" when the inputs show the region in effect).
        self.invalid = ""
        gui = server.gui
        half_cm = scene.torso.half_length_m * 100
        r = scene.region
        a_lo = min(0.0, math.floor(r.alpha_min_deg))
        a_hi = max(360.0, math.ceil(r.alpha_max_deg))
        # The sliders snap to the grid step (a drag lands on 0, 5, 10 cm, not on -0.2);
        # the typed "from / to" boxes below each set an end exactly.
        self.z_range = gui.add_multi_slider(
            "z range [cm]",
            min=-round(half_cm, 1),
            max=round(half_cm, 1),
            step=_slider_step(r.z_step_m * 100),
            initial_value=(round(r.z_min_m * 100, 1), round(r.z_max_m * 100, 1)),
            hint="Along the torso axis from its centre; + towards the head. Snaps to z step.",
        )
        self.z_ends = gui.add_vector2(
            "z from / to [cm]",
            (round(r.z_min_m * 100, 4), round(r.z_max_m * 100, 4)),
            step=0.1,
            hint="The two ends of the z range, typed exactly [cm].",
        )
        self.a_range = gui.add_multi_slider(
            "α range [°]",
            min=a_lo,
            max=a_hi,
            step=_slider_step(r.alpha_step_deg),
            initial_value=(r.alpha_min_deg, r.alpha_max_deg),
            hint="Around the torso axis: 90° = top (anterior), 180° = flank facing the robot. "
            "Snaps to α step.",
        )
        self.a_ends = gui.add_vector2(
            "α from / to [°]",
            (float(r.alpha_min_deg), float(r.alpha_max_deg)),
            step=1.0,
            hint="The two ends of the α range, typed exactly [°].",
        )
        self.z_step = gui.add_number("z step [cm]", round(r.z_step_m * 100, 3), step=0.1)
        self.a_step = gui.add_number("α step [°]", float(r.alpha_step_deg), step=0.5)
        # The browser rounds a typed value to `precision` decimals: allow 0.001 cm / ° so
        # that what is typed is what is validated (viser derives 1 decimal from the step).
        for h in (self.z_ends, self.a_ends, self.z_step, self.a_step):
            h.precision = 3
        self.drag = gui.add_checkbox(
            "Drag region on the skin",
            True,
            hint="Show two handles at opposite corners of the region.",
        )
        self.status = gui.add_html("")
        self.z_range.on_update(lambda _e: self._from_gui("z_range"))
        self.a_range.on_update(lambda _e: self._from_gui("a_range"))
        self.z_ends.on_update(lambda _e: self._from_gui("z_ends"))
        self.a_ends.on_update(lambda _e: self._from_gui("a_ends"))
        for h in (self.z_step, self.a_step):
            h.on_update(lambda _e: self._from_gui("step"))
        self.drag.on_update(lambda _e: self._show_handles(self.drag.value))
        self.patch = None
        self.handles: list = []
        self._corners = [(r.z_min_m, r.alpha_min_deg), (r.z_max_m, r.alpha_max_deg)]
        self._draw_patch(r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg)
        self._make_handles()
        self._status_ok(scene)

    # ------------------------------------------------------------- public
    def set_scene(self, scene: Scene) -> None:
        """Adopt a new scene (upload, organ edit, reopened case): its region and torso."""
        with self._lock:
            self.scene = scene
            r = scene.region
            half_cm = round(scene.torso.half_length_m * 100, 1)
            self._syncing = True
            try:
                self.z_range.min, self.z_range.max = -half_cm, half_cm
                self.a_range.min = min(0.0, math.floor(r.alpha_min_deg))
                self.a_range.max = max(360.0, math.ceil(r.alpha_max_deg))
                self._show_values(r)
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
                self.z_ends.value = (round(z_min_m * 100, 4), round(z_max_m * 100, 4))
                self.a_ends.value = (float(alpha_min_deg), float(alpha_max_deg))
                self.z_step.value = round(z_step_m * 100, 4)
                self.a_step.value = alpha_step_deg
            finally:
                self._syncing = False
            return self._from_gui("z_ends")

    def set_enabled(self, enabled: bool) -> None:
        for h in (self.z_range, self.a_range, self.z_ends, self.a_ends, self.z_step, self.a_step):
            h.disabled = not enabled

    def revert(self) -> None:
        """Put the region in effect back into every input (drops refused values)."""
        with self._lock:
            self._syncing = True
            try:
                self._show_values(self.scene.region)
            finally:
                self._syncing = False
            r = self.scene.region
            self._draw_patch(r.z_min_m, r.z_max_m, r.alpha_min_deg, r.alpha_max_deg)
            self._status_ok(self.scene)

    # ------------------------------------------------------------ internals
    def _show_values(self, r) -> None:
        """All inputs show region ``r`` (call with ``_syncing`` set)."""
        self.z_range.step = _slider_step(r.z_step_m * 100)
        self.a_range.step = _slider_step(r.alpha_step_deg)
        self.z_range.value = (round(r.z_min_m * 100, 4), round(r.z_max_m * 100, 4))
        self.z_ends.value = (round(r.z_min_m * 100, 4), round(r.z_max_m * 100, 4))
        self.a_range.value = (float(r.alpha_min_deg), float(r.alpha_max_deg))
        self.a_ends.value = (float(r.alpha_min_deg), float(r.alpha_max_deg))
        self.z_step.value = round(r.z_step_m * 100, 4)
        self.a_step.value = float(r.alpha_step_deg)

    def _values(self) -> dict[str, float]:
        """The region the typed boxes hold (the sliders are mirrored into them)."""
        z0, z1 = (float(x) for x in self.z_ends.value)
        a0, a1 = (float(x) for x in self.a_ends.value)
        return {
            "z_min_m": round(z0 / 100, 6),
            "z_max_m": round(z1 / 100, 6),
            "z_step_m": round(float(self.z_step.value) / 100, 6),
            "alpha_min_deg": round(a0, 6),
            "alpha_max_deg": round(a1, 6),
            "alpha_step_deg": float(self.a_step.value),
        }

    def _from_gui(self, source: str = "z_ends") -> bool:
        if self._syncing:
            return False
        with self._lock:
            # Mirror the control that moved into its twin (slider <-> typed ends).
            self._syncing = True
            try:
                if source == "z_range":
                    self.z_ends.value = tuple(round(float(x), 4) for x in self.z_range.value)
                elif source == "a_range":
                    self.a_ends.value = tuple(round(float(x), 4) for x in self.a_range.value)
                elif source == "z_ends":
                    self.z_range.value = tuple(float(x) for x in self.z_ends.value)
                    self.a_range.value = tuple(float(x) for x in self.a_ends.value)
                elif source == "a_ends":
                    self.a_range.value = tuple(float(x) for x in self.a_ends.value)
            finally:
                self._syncing = False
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
            self._refused(str(err))
            return False
        self.scene = new
        self._syncing = True
        try:  # the sliders snap to the new steps
            self.z_range.step = _slider_step(new.region.z_step_m * 100)
            self.a_range.step = _slider_step(new.region.alpha_step_deg)
        finally:
            self._syncing = False
        self._status_ok(new)
        self._on_change(new)
        return True

    def _refused(self, engine_message: str) -> None:
        r = self.scene.region
        self.invalid = plain(engine_message, self.scene)
        if self.patch is not None:
            self.patch.color = REFUSED_RGB
        self.status.content = (
            "<div style='color:#c92a2a;font-size:0.82em'>⚠ <b>Refused, not applied</b>: "
            f"{html.escape(self.invalid)}<br><span style='color:#333'>Still in effect: "
            f"{_describe(r)}. Run search is off until the region is valid.</span></div>"
        )

    def _status_ok(self, scene: Scene) -> None:
        self.invalid = ""
        if self.patch is not None:
            self.patch.color = PATCH_RGB
        self.status.content = (
            f"<div style='font-size:0.82em;color:#333'>{_describe(scene.region)}</div>"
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
        V, F = region_patch(self.scene, lo_z, hi_z, lo_a, hi_a)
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
        p, n = body_point(self.scene, z, a)  # on the skin mesh when there is one
        return p + HANDLE_LIFT_M * n

    def _corner_wxyz(self, i: int, a: float) -> tuple[float, float, float, float]:
        """The handle's orientation at corner ``i`` of angle ``a`` [deg]: its x arrow along
        the torso axis, y along the skin round it, both pointing out of the region, z out
        of the skin.

        Only x and y are active (HANDLE_AXES): a drag moves the corner over the skin,
        and no arrow stands out of the skin where the optima's labels stand on their pins
        (an outward arrow drawn over everything caught clicks meant for a label)."""
        t = self.scene.torso
        sign = -1.0 if i == 0 else 1.0
        a = a + sign * HANDLE_OFFSET[1]
        n = t.normal(a)
        r = math.radians(a)
        R = t.frame()
        tangent = -math.sin(r) * R[:, 0] + math.cos(r) * R[:, 2]
        # The arrows point away from the region (outwards from this corner), so that they
        # never cover the corner's port. Columns [±axis, ±tangent, normal]: right-handed,
        # since (±axis) × (±tangent) = axis × tangent = normal.
        rot = np.column_stack([sign * t.axis, sign * tangent, n])
        return tuple(float(c) for c in vtf.SO3.from_matrix(rot).wxyz)  # type: ignore[return-value]

    def _make_handles(self) -> None:
        self.handles = []
        for i, (z, a) in enumerate(self._corners):
            h = self.server.scene.add_transform_controls(
                f"/region/handle_{i}",
                scale=HANDLE_SCALE,
                line_width=2.0,
                disable_rotations=True,
                active_axes=HANDLE_AXES,
                depth_test=False,
                opacity=0.9,
                position=self._corner_point(i, z, a),
                wxyz=self._corner_wxyz(i, a),
                visible=bool(self.drag.value),
            )
            h.on_update(lambda e, i=i: self._dragged(i, final=getattr(e, "phase", "") == "end"))
            # Handles are made again for every new case: report their drags from here, so
            # that the new ones tell the other tabs too (app/viewers.py).
            h.on_update(
                lambda e: (
                    self.on_user_edit is not None
                    and getattr(e, "client", None) is not None
                    and self.on_user_edit(e.client, "changed the region")
                )
            )
            self.handles.append(h)

    def _place_handles(self) -> None:
        with self.server.atomic():
            for i, (h, (z, a)) in enumerate(zip(self.handles, self._corners, strict=True)):
                h.position = self._corner_point(i, z, a)
                h.wxyz = self._corner_wxyz(i, a)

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
            # Snap to the grid steps, like the sliders: a corner lands on a round value.
            zs, as_ = self.scene.region.z_step_m, self.scene.region.alpha_step_deg
            z = round(round(z / zs) * zs, 6)
            if abs(z) > half:  # the snapped end must stay on the torso
                z = round(math.copysign(math.floor(half / zs + 1e-9) * zs, z), 6)
            a = round(round(a / as_) * as_, 6)
            corners = list(self._corners)
            corners[i] = (z, a)
            z0, z1 = sorted((corners[0][0], corners[1][0]))
            a0, a1 = sorted((corners[0][1], corners[1][1]))
            self._syncing = True
            try:
                self.z_range.value = (round(z0 * 100, 4), round(z1 * 100, 4))
                self.z_ends.value = (round(z0 * 100, 4), round(z1 * 100, 4))
                self.a_range.value = (a0, a1)
                self.a_ends.value = (a0, a1)
            finally:
                self._syncing = False
            self._draw_patch(z0, z1, a0, a1)
            v = self._values()
            if self._apply(v):
                self._corners = [(z0, a0), (z1, a1)]
            if final:
                self._place_handles()
