"""The Case panel's "Place the tumour" step: an upload with no tumour.

A segmentation with no tumour (TotalSegmentator never outputs one) stops at this step: its
organs are drawn from a preview import, and the surgeon gives the tumour as the command line
takes it (``--tumor-center R A S --tumor-radius R``): an organ dropdown (its centroid), the
centre R, A, S and radius [mm], or a click on an organ's surface; "Place tumour" imports
again with that tumour (the same function and options as the CLI). Frames: inputs in patient
RAS mm; the preview in the robot base frame [m]; p_base → RAS mm as ``1000 · to_base⁻¹ ·
p_base`` (:func:`base_to_ras_mm`). The controls in full: docs/method.md, ``app/tumour_step.py``.
"""

from __future__ import annotations

import html
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh

#: The tumour radius the step starts with [mm] (a small renal mass's resection circle).
DEFAULT_RADIUS_MM = 15.0
#: The largest tumour radius the import takes [mm] (``tumor.MAX_RADIUS_MM``).
MAX_RADIUS_MM = 50.0
#: Colour of the organs drawn for the step (clickable), RGB 0-255.
PREVIEW_RGB = (235, 140, 60)
#: Scene node under which the step draws its organs.
NODE = "/tumour_step"

LABEL_ORGAN = "tumour on organ"
LABEL_R, LABEL_A, LABEL_S = ("tumour centre R [mm]", "tumour centre A [mm]",
                             "tumour centre S [mm]")  # fmt: skip
LABEL_RADIUS = "tumour radius [mm]"
LABEL_PLACE = "Place tumour"


def base_to_ras_mm(p_base_m: np.ndarray, to_base: np.ndarray) -> np.ndarray:
    """A base-frame point [m] in the scan's RAS [mm]: 1000 · to_base⁻¹ · p."""
    T = np.asarray(to_base, dtype=float)
    return 1000.0 * (T[:3, :3].T @ (np.asarray(p_base_m, dtype=float) - T[:3, 3]))


def ras_mm_to_base(p_ras_mm: np.ndarray, to_base: np.ndarray) -> np.ndarray:
    """RAS [mm] → base [m]: to_base · (p / 1000) (the scene's frame change)."""
    T = np.asarray(to_base, dtype=float)
    return T[:3, :3] @ (np.asarray(p_ras_mm, dtype=float) / 1000.0) + T[:3, 3]


@dataclass(frozen=True)
class Preview:
    """What the step shows: the organs (name → base-frame mesh), the RAS mm → base frame
    change, and the upload's name."""

    organs: dict[str, trimesh.Trimesh]
    to_base: np.ndarray
    upload: str

    def centroid_ras_mm(self, name: str) -> np.ndarray:
        """Organ ``name``'s volume centroid in RAS [mm] (rounded to 0.1 mm)."""
        m = self.organs[name]
        c = m.center_mass if m.is_volume else m.centroid
        return np.round(base_to_ras_mm(c, self.to_base), 1)

    def hit(self, origin: np.ndarray, direction: np.ndarray) -> tuple[str, np.ndarray] | None:
        """The organ and the base-frame point [m] a ray first meets, or None."""
        best: tuple[float, str, np.ndarray] | None = None
        o = np.asarray(origin, dtype=float).reshape(1, 3)
        d = np.asarray(direction, dtype=float).reshape(1, 3)
        d = d / np.linalg.norm(d)
        for name, mesh in self.organs.items():
            locs, _rays, _tri = mesh.ray.intersects_location(o, d, multiple_hits=False)
            for p in locs:
                t = float((p - o[0]) @ d[0])
                if t > 0 and (best is None or t < best[0]):
                    best = (t, name, np.asarray(p, dtype=float))
        return None if best is None else (best[1], best[2])


class TumourStep:
    """The step's widgets in the Case panel and its organs in 3D.

    ``place(centre_ras_mm, radius_mm, organ, client)`` starts the import with that tumour
    and returns "" or why it could not start; ``say(text, ok)`` shows a line in the Case
    panel's message.
    """

    def __init__(
        self,
        server: Any,
        folder: Any,
        place: Callable[[tuple[float, float, float], float, str, Any], str],
        say: Callable[[str, bool], None],
    ) -> None:
        self.server = server
        self._place = place
        self._say = say
        self._lock = threading.Lock()
        self.preview: Preview | None = None
        self._nodes: list[Any] = []
        gui = server.gui
        with folder:
            self.folder = gui.add_folder("Place the tumour", visible=False)
        with self.folder:
            self.note = gui.add_html("")
            self.organ = gui.add_dropdown(LABEL_ORGAN, ["—"], hint="The organ the tumour is "
                                          "on: its centroid becomes the centre.")  # fmt: skip
            self.r = gui.add_number(LABEL_R, 0.0, step=0.1, hint="RAS, the scan's own frame")
            self.a = gui.add_number(LABEL_A, 0.0, step=0.1, hint="RAS, the scan's own frame")
            self.s = gui.add_number(LABEL_S, 0.0, step=0.1, hint="RAS, the scan's own frame")
            self.radius = gui.add_number(
                LABEL_RADIUS, DEFAULT_RADIUS_MM, step=0.5,
                hint=f"The resection contour's radius: > 0 and ≤ {MAX_RADIUS_MM:g} mm",
            )  # fmt: skip
            self.button = gui.add_button(LABEL_PLACE)
        self._syncing = False
        self.organ.on_update(self._organ_chosen)
        self.button.on_click(self._clicked)
        server.scene.on_click()(self._scene_click)

    # ------------------------------------------------------------------ public
    @property
    def open(self) -> bool:
        return self.preview is not None

    def show(self, preview: Preview) -> None:
        """Open the step for ``preview`` (its organs drawn, the first one chosen)."""
        with self._lock:
            self._clear_nodes()
            # ``open`` (preview set) is what callers wait on, so it is set last, once the
            # step is drawn and shown: a waiter never sees a half-built step.
            self.preview = None
            names = list(preview.organs)
            self._syncing = True
            try:
                self.organ.options = names
                self.organ.value = names[0]
                self._set_centre(preview.centroid_ras_mm(names[0]))
                self.radius.value = DEFAULT_RADIUS_MM
            finally:
                self._syncing = False
            self.note.content = (
                "<div style='font-size:0.78em;padding:0 4px 4px 4px'>"
                f"<b>{html.escape(preview.upload)}</b> has no tumour. Choose the organ it is "
                "on, or click the organ's surface in the view (drawn in orange), set the "
                "centre (RAS mm, the scan's frame) and the radius, then <b>Place tumour</b>: "
                "the case is imported as <code>portopt import segmentation … --tumor-center "
                "R A S --tumor-radius R</code> would write it.</div>"
            )
            for name, mesh in preview.organs.items():
                self._nodes.append(
                    self.server.scene.add_mesh_simple(
                        f"{NODE}/{name}",
                        np.asarray(mesh.vertices, np.float32),
                        np.asarray(mesh.faces, np.uint32),
                        color=PREVIEW_RGB,
                        opacity=0.85,
                    )  # fmt: skip
                )
            self.folder.visible = True
            self.preview = preview

    def close(self) -> None:
        """Close the step (the case was placed, or another one loaded)."""
        with self._lock:
            self.folder.visible = False
            self._clear_nodes()
            self.preview = None

    def pick(self, origin: np.ndarray, direction: np.ndarray) -> str:
        """A click's ray: the organ hit fills the organ and the centre; returns "" or why
        nothing changed (the click is on no organ)."""
        with self._lock:
            pv = self.preview
            if pv is None:
                return "no tumour to place"
            hit = pv.hit(origin, direction)
            if hit is None:
                return (
                    "the click is on no organ: click an organ's surface (drawn in orange), "
                    "or choose it in 'tumour on organ'"
                )
            name, p = hit
            self._syncing = True
            try:
                self.organ.value = name
                self._set_centre(np.round(base_to_ras_mm(p, pv.to_base), 1))
            finally:
                self._syncing = False
            return ""

    def values(self) -> tuple[tuple[float, float, float], float, str]:
        """The centre (RAS mm), the radius (mm) and the organ the inputs hold."""
        c = (float(self.r.value), float(self.a.value), float(self.s.value))
        return c, float(self.radius.value), str(self.organ.value)

    def refusal(self) -> str:
        """Why the inputs cannot be placed ("" when they can), in the CLI's words."""
        c, r, _organ = self.values()
        if not all(math.isfinite(v) for v in c):
            return f"--tumor-center must be finite numbers (RAS mm), got {list(c)}"
        if not (math.isfinite(r) and 0.0 < r <= MAX_RADIUS_MM):
            return f"--tumor-radius must be > 0 and <= {MAX_RADIUS_MM:g} mm, got {r:g}"
        return ""

    # --------------------------------------------------------------- internals
    def _set_centre(self, c: np.ndarray) -> None:
        self.r.value, self.a.value, self.s.value = (float(v) for v in c)

    def _clear_nodes(self) -> None:
        for h in self._nodes:
            h.remove()
        self._nodes = []

    def _organ_chosen(self, _event: Any) -> None:
        if self._syncing or self.preview is None or self.organ.value not in self.preview.organs:
            return
        self._set_centre(self.preview.centroid_ras_mm(self.organ.value))

    def _scene_click(self, event: Any) -> None:
        if self.preview is None:
            return
        why = self.pick(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        if why:
            self._say(f"Nothing changed: {why}.", False)
        else:
            c, _r, organ = self.values()
            self._say(
                f"Tumour centre set on the {organ}: R {c[0]:.1f}, A {c[1]:.1f}, S {c[2]:.1f} mm "
                "(RAS). Set the radius, then Place tumour.",
                True,
            )

    def _clicked(self, event: Any) -> None:
        why = self.refusal()
        if why:
            self._say(f"Not placed: {why}. Nothing was changed.", False)
            return
        c, r, organ = self.values()
        why = self._place(c, r, organ, getattr(event, "client", None))
        if why:
            self._say(f"Not placed: {why}. Nothing was changed.", False)
