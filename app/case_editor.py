"""Case files in the page: load a scene JSON, edit the organs and the tumour, save it.

An uploaded file goes through the engine's own reader
(:func:`portopt_core.scene.scene_from_json`: size and depth limits, strict JSON, then the
scene's validation), exactly as ``portopt --scene FILE`` reads one. Every edit builds a
new scene document from the case in effect (its permitted region included: an edit
never resets the region) and passes it through the engine's own validation
(:func:`portopt_core.scene.scene_from_dict`). Nothing is clamped: the number boxes
have no min/max (the browser would clamp a typed value on blur), so a refused value
reaches that validation and is refused with the engine's message said in the page's
words (:func:`app.messages.plain`), the value still in effect beside it; the box keeps
what was typed (a box that jumped back while typing "0.5" would turn it into "5.5"),
and :attr:`CaseEditor.invalid` holds the message, which keeps ``Run search`` off until
the value is fixed. Organs and the tumour can also be dragged in 3D (transform
handles); a drag is validated when it ends and snaps back if refused.
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

from portopt_core.errors import SceneError
from portopt_core.files import safe_filename
from portopt_core.scene import Scene, scene_from_dict, scene_from_json

from .messages import case_changes, plain

ERROR_STYLE = "color:#c92a2a;font-size:0.82em;padding:0 4px"
OK_STYLE = "color:#2b8a3e;font-size:0.82em;padding:0 4px"


def parse_scene_upload(name: str, content: bytes) -> Scene:
    """A scene from an uploaded file's bytes; SceneError with one clear line otherwise.

    The messages name the upload by its file name, as the command line names a file.
    """
    return scene_from_json(content, source=str(name))


def _in_effect(scene: Scene, path: tuple) -> str:
    """The value at a document path of ``scene``, as the boxes show it (metres)."""
    node: Any = scene.to_dict()
    for p in path:
        node = node[p]
    if isinstance(node, (list, tuple)):
        return (
            "("
            + ", ".join(f"{float(x):.4g}" for x in node)
            + ")"
            + ("" if path[-1] == "plane_normal" else " m")
        )
    return f"{float(node):.4g} m"


def edited_scene(scene: Scene, path: tuple, value: Any) -> Scene:
    """``scene`` with one document field replaced, e.g. ``("organs", 0, "center_m")``.

    Raises SceneError (naming the field) when the result is not a valid scene.
    """
    doc = scene.to_dict()
    node = doc
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return scene_from_dict(doc)


class CaseEditor:
    """The ``Case`` folder: upload / save / reset, organ and tumour fields, drag handles.

    ``on_change(scene, why)`` adopts a valid new case (a loaded file, the default);
    an edit calls ``on_change(scene, why, keep_results=True)``: the app keeps the
    results on screen and marks them stale. ``current()`` is the case in effect, region
    included (default: the last scene this editor was given).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        folder,
        scene: Scene,
        on_change: Callable[[Scene, str], None],
        default: Callable[[], Scene],
        lock: threading.RLock | None = None,
        current: Callable[[], Scene] | None = None,
    ) -> None:
        self.server = server
        self.folder = folder
        self.scene = scene
        self._current = current or (lambda: self.scene)
        #: Refused values still shown in their boxes: field path → message.
        self._refused: dict[tuple, str] = {}
        self._on_change = on_change
        self._default = default
        self._lock = lock or threading.RLock()
        self._syncing = False
        #: Called with (the tab's client, what it did) when a tab edits the case; the app
        #: tells the other tabs (app/viewers.py). Set after construction.
        self.on_user_edit: Callable[[Any, str], None] | None = None
        gui = server.gui
        with folder:
            self.upload = gui.add_upload_button(
                "Load scene JSON",
                icon=viser.Icon.UPLOAD,
                mime_type="application/json",
                hint="A portopt.scene/1 document (see docs/scene.md).",
            )
            self.save = gui.add_button("Save scene JSON", icon=viser.Icon.DOWNLOAD)
            self.reset = gui.add_button("Reset to default case", icon=viser.Icon.REFRESH)
            self.drag = gui.add_checkbox(
                "Drag organs and tumour",
                False,
                hint="Show 3D handles on the kidneys and the tumour.",
            )
            self.message = gui.add_html("")
            self.reach = gui.add_html("")
        self.upload.on_upload(self._uploaded)
        self.save.on_click(self._save)
        self.reset.on_click(lambda _e: self._apply(self._default(), "reset to the default case"))
        self._tell(self.reset)
        self.upload.on_upload(
            lambda e: (
                self.on_user_edit is not None
                and getattr(e, "client", None) is not None
                and self.on_user_edit(e.client, "changed the case")
            )
        )
        self.drag.on_update(lambda _e: self._show_handles())
        self.fields: list = []
        self.handles: list = []
        self._build_fields()

    # ------------------------------------------------------------- public
    def set_scene(self, scene: Scene) -> None:
        """Show ``scene``'s values (rebuilding the fields when its organs changed)."""
        with self._lock:
            old = self.scene
            self.scene = scene
            if [o.name for o in old.organs] != [o.name for o in scene.organs] or not self.fields:
                self._build_fields()
            else:
                self._sync_fields()

    def show_message(self, text: str, ok: bool) -> None:
        style = OK_STYLE if ok else ERROR_STYLE
        icon = "✓" if ok else "⚠"
        # Messages quote the user's file names, keys and values: escape them, or an
        # uploaded scene could inject markup into the page.
        body = html.escape(text)
        self.message.content = f"<div style='{style}'>{icon} {body}</div>" if text else ""

    @property
    def invalid(self) -> str:
        """Why a box holds a value not in effect ("" when every box shows the case)."""
        with self._lock:
            return next(iter(self._refused.values()), "")

    def show_reach(self, html: str) -> None:
        self.reach.content = html

    # ------------------------------------------------------------ internals
    def _apply(self, scene: Scene, why: str) -> None:
        self._on_change(scene, why)  # the app calls set_scene back
        self.show_message(f"Case {why}: {scene.name}", True)

    def _try(self, path: tuple, value: Any, why: str, box: bool = True) -> bool:
        old = self._current()
        try:
            new = edited_scene(old, path, value)
        except SceneError as err:
            said = plain(str(err), old)
            if box:  # the box keeps the refused value: say so, and hold Run search
                self._refused[path] = said
                tail = "Run search is off until this box holds a valid value."
            else:  # a drag snaps back: nothing refused stays on screen
                tail = "It is back where it was."
            self.show_message(
                f"Refused, not applied: {said} The case keeps {_in_effect(old, path)}. {tail}",
                False,
            )
            return False
        self._refused.pop(path, None)
        changes = case_changes(old, new)
        if not changes:  # the value in effect typed back (e.g. after a refusal)
            self.show_message(
                f"The box shows the value in effect again ({_in_effect(old, path)}).", True
            )
            return True
        self._on_change(new, why, keep_results=True)  # the app calls set_scene back
        r = new.region
        self.show_message(
            f"Case edited: {'; '.join(changes)}. The permitted region is kept "
            f"({r.size} candidate ports). Results searched before this edit are stale: "
            "Run search to score the edited case.",
            True,
        )
        return True

    def _uploaded(self, event) -> None:
        f = self.upload.value
        try:
            scene = parse_scene_upload(f.name, f.content)
        except SceneError as err:
            self.show_message(f"{f.name} refused: {err}", False)
            return
        with self._lock:
            self._apply(scene, f"loaded from {f.name}")

    def _save(self, event) -> None:
        client = event.client
        if client is None:
            return
        data = (self.scene.to_json() + "\n").encode("utf-8")
        name = safe_filename(f"{self.scene.name}.scene.json")
        client.send_file_download(name, data, save_immediately=True)

    def _tell(self, handle: Any, what: str = "changed the case") -> None:
        """Report a tab's use of ``handle`` to :attr:`on_user_edit` (values the server sets
        itself come with no client and are nobody's change)."""

        def report(event: Any) -> None:
            client = getattr(event, "client", None)
            if client is not None and self.on_user_edit is not None:
                self.on_user_edit(client, what)

        if hasattr(handle, "on_click"):
            handle.on_click(report)
        else:
            handle.on_update(report)

    def _build_fields(self) -> None:
        for h in self.fields:
            h.remove()
        for h in self.handles:
            h.remove()
        self.fields, self.handles = [], []
        self._refused.clear()
        gui = self.server.gui
        s = self.scene
        with self.folder:
            for i, o in enumerate(s.organs):
                c = gui.add_vector3(
                    f"{o.name} centre [m]",
                    tuple(o.center_m),
                    step=0.001,
                    hint="Centre of the organ's bounding sphere, world frame.",
                )
                r = gui.add_number(
                    f"{o.name} δ [m]",
                    float(o.radius_m),
                    step=0.001,
                    hint="Bounding sphere radius (the field's δ).",
                )
                c.on_update(
                    lambda _e, i=i, c=c: self._field(
                        ("organs", i, "center_m"), [float(x) for x in c.value]
                    )
                )
                r.on_update(
                    lambda _e, i=i, r=r: self._field(("organs", i, "radius_m"), float(r.value))
                )
                self.fields += [c, r]
                self._tell(c)
                self._tell(r)
            t = s.tumor
            c = gui.add_vector3("tumour centre [m]", tuple(t.center_m), step=0.001)
            r = gui.add_number("contour radius [m]", float(t.contour_radius_m), step=0.001)
            n = gui.add_vector3("cutting plane normal", tuple(t.plane_normal), step=0.01)
            c.on_update(
                lambda _e, c=c: self._field(("tumor", "center_m"), [float(x) for x in c.value])
            )
            r.on_update(lambda _e, r=r: self._field(("tumor", "contour_radius_m"), float(r.value)))
            n.on_update(
                lambda _e, n=n: self._field(("tumor", "plane_normal"), [float(x) for x in n.value])
            )
            self.fields += [c, r, n]
            for h in (c, r, n):
                self._tell(h)
        points = [o.center_m for o in s.organs] + [t.center_m]
        for j, p in enumerate(points):
            h = self.server.scene.add_transform_controls(
                f"/case/drag_{j}",
                scale=0.06,
                line_width=2.0,
                disable_rotations=True,
                depth_test=False,
                position=p,
                visible=bool(self.drag.value),
            )
            h.on_update(lambda e, j=j: getattr(e, "phase", "") == "end" and self._dragged(j))
            self._tell(h)
            self.handles.append(h)

    def _sync_fields(self) -> None:
        s = self.scene
        vals: list[Any] = []
        for o in s.organs:
            vals += [tuple(o.center_m), float(o.radius_m)]
        vals += [
            tuple(s.tumor.center_m),
            float(s.tumor.contour_radius_m),
            tuple(s.tumor.plane_normal),
        ]
        self._syncing = True
        try:
            for h, v in zip(self.fields, vals, strict=True):
                h.value = v
        finally:
            self._syncing = False
        self._refused.clear()  # every box shows the case in effect again
        points = [o.center_m for o in s.organs] + [s.tumor.center_m]
        for h, p in zip(self.handles, points, strict=True):
            h.position = p

    def _field(self, path: tuple, value: Any) -> None:
        if self._syncing:
            return
        with self._lock:
            self._try(path, value, f"edited ({'.'.join(str(p) for p in path)})")

    def _dragged(self, j: int) -> None:
        with self._lock:
            p = [round(float(x), 4) for x in np.asarray(self.handles[j].position)]
            n_org = len(self.scene.organs)
            path = ("organs", j, "center_m") if j < n_org else ("tumor", "center_m")
            if self._try(path, p, "edited by dragging", box=False):
                self._sync_fields()
            else:
                old = self.scene.organs[j].center_m if j < n_org else self.scene.tumor.center_m
                self.handles[j].position = old

    def _show_handles(self) -> None:
        for h in self.handles:
            h.visible = bool(self.drag.value)
