"""Case files in the page: load a scene (with its meshes), edit the organs and the tumour,
save it.

An upload goes through the engine's own reader, as ``portopt --scene FILE`` does (a JSON
through :func:`portopt_core.case.io.scene_from_json`, a case with meshes through
:mod:`app.upload`). Every edit builds a new scene from the case in effect (region included)
and passes the engine's validation (:func:`edited_scene`); nothing is clamped: a refused
value is refused in the page's words, the box keeps what was typed and
:attr:`CaseEditor.invalid` keeps ``Run search`` off. Organs and the tumour can be dragged
in 3D (a mesh organ translated whole), validated when the drag ends. Why the boxes are not
clamped: docs/method.md, ``app/case_editor.py``.
"""

from __future__ import annotations

import dataclasses
import html
import io
import json
import threading
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import viser

from portopt_core.case.anatomy import MeshOrgan
from portopt_core.case.io import scene_from_json
from portopt_core.case.meshes import MESH_SUFFIXES
from portopt_core.case.scene import Organ, Scene, Tumor, scene_from_dict
from portopt_core.case.values import as_positive, as_vector
from portopt_core.errors import SceneError
from portopt_core.files import safe_filename

from .messages import case_changes, plain, pretty_name
from .page import allow_multiple_files, file_received, refuse_before_upload
from .tumour_step import Preview, TumourStep
from .upload import VOLUME_SUFFIXES, CaseUploads, Outcome, UploadToasts, upload_refusal

#: What the file chooser offers for a segmentation (".gz": some browsers match only the
#: last suffix of ".nii.gz").
IMPORT_SUFFIXES = (*VOLUME_SUFFIXES, ".gz")
ERROR_STYLE = "color:#c92a2a;font-size:0.82em;padding:0 4px"
OK_STYLE = "color:#2b8a3e;font-size:0.82em;padding:0 4px"


def parse_scene_upload(name: str, content: bytes) -> Scene:
    """A scene from an uploaded file's bytes; SceneError with one clear line otherwise.

    The messages name the upload by its file name, as the command line names a file.
    """
    return scene_from_json(content, source=str(name))


def _value_at(scene: Scene, path: tuple) -> Any:
    """The value at a document path of ``scene``, read from its parts (a mesh organ's
    ``offset_m`` is shown as its centre, which is what the page's box holds)."""
    if path[0] == "organs" and len(path) == 3:
        o = scene.organs[path[1]]
        if path[2] == "offset_m":
            return o.center_m.tolist()
        return getattr(o, path[2]).tolist() if path[2] == "center_m" else getattr(o, path[2])
    if path[0] == "tumor" and len(path) == 2:
        v = getattr(scene.tumor, path[1])
        return v.tolist() if isinstance(v, np.ndarray) else v
    node: Any = scene.to_dict()
    for p in path:
        node = node[p]
    return node


def _in_effect(scene: Scene, path: tuple) -> str:
    """The value at a document path of ``scene``, as the boxes show it (metres)."""
    node = _value_at(scene, path)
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

    A case without mesh files goes through its document (``scene_from_dict``: exactly
    the file reader's validation). A case with meshes is rebuilt from its parts instead
    (the organ ``moved``, the tumour rebuilt; then the scene's own validation): its
    mesh files are not read again at every drag, and an edit keeps the skin's ray
    caster and its cached ports. A mesh organ is moved by its ``offset_m`` [m].

    Raises SceneError (naming the field) when the result is not a valid scene.
    """
    if not scene.meshes():
        doc = scene.to_dict()
        node = doc
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
        if tuple(path) == ("tumor", "center_m") and scene.tumor.contour_m is not None:
            # A polyline margin moves with its tumour (as in _edited_parts).
            shift = as_vector(value, "tumor.center_m") - scene.tumor.center_m
            doc["tumor"]["contour_m"] = (scene.tumor.contour_m + shift).tolist()
        return scene_from_dict(doc, scene.base_dir)
    return _edited_parts(scene, path, value)


def _edited_parts(scene: Scene, path: tuple, value: Any) -> Scene:
    """:func:`edited_scene` of a case with mesh files (see there)."""
    organs = list(scene.organs)
    tumor = scene.tumor
    if path[0] == "organs" and len(path) == 3:
        i, what = int(path[1]), path[2]
        o = organs[i]
        where = f"organs[{i}]"
        if isinstance(o, MeshOrgan):
            if what == "offset_m":
                organs[i] = o.moved(as_vector(value, f"{where}.offset_m"))
            elif what == "field_extent_m":
                delta = as_positive(value, f"{where}.field_extent_m")
                organs[i] = dataclasses.replace(o, field_extent_m=delta)
            else:
                raise SceneError(f"{where}.{what} cannot be edited for a mesh organ")
        else:
            centre = value if what == "center_m" else o.center_m
            radius = value if what == "radius_m" else o.radius_m
            if what not in ("center_m", "radius_m"):
                raise SceneError(f"{where}.{what} cannot be edited here")
            organs[i] = Organ(o.name, centre, radius, where, o.hosts_tumor, o.displaceable)
    elif path[0] == "tumor" and len(path) == 2:
        what = path[1]
        if what == "center_m":
            c = as_vector(value, "tumor.center_m")
            # A polyline margin moves with its tumour.
            contour = None if tumor.contour_m is None else tumor.contour_m + (c - tumor.center_m)
            tumor = Tumor(c, tumor.contour_radius_m, tumor.plane_normal, contour)
        elif what == "contour_radius_m" and tumor.contour_m is None:
            tumor = Tumor(tumor.center_m, value, tumor.plane_normal)
        elif what == "plane_normal" and tumor.contour_m is None:
            tumor = Tumor(tumor.center_m, tumor.contour_radius_m, value)
        else:
            raise SceneError(f"tumor.{what} cannot be edited for this tumour")
    else:
        raise SceneError(f"{'.'.join(map(str, path))} cannot be edited here")
    return dataclasses.replace(scene, organs=tuple(organs), tumor=tumor)


def case_zip(scene: Scene) -> bytes:
    """A case with mesh files as one zip: ``scene.json`` naming each mesh by its file
    name, and the files (as read: their sha256 stays in the JSON). The page's upload
    takes it back as it is."""
    doc = scene.to_dict(mesh_paths="as_written")
    absolute = scene.to_dict()
    out = io.BytesIO()
    used: set[str] = {"scene.json"}

    def arcname(path: str) -> str:
        stem, suffix = Path(path).stem, Path(path).suffix.lower()
        name, k = f"{safe_filename(stem, 'mesh')}{suffix}", 2
        while name.lower() in used:
            name, k = f"{safe_filename(stem, 'mesh')}_{k}{suffix}", k + 1
        used.add(name.lower())
        return name

    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        entries = []
        if "skin" in doc:
            entries.append((doc["skin"], absolute["skin"]["mesh"]))
        for o, a in zip(doc["organs"], absolute["organs"], strict=True):
            if "mesh" in o:
                entries.append((o, a["mesh"]))
        for entry, path in entries:
            entry["mesh"] = arcname(path)
            zf.write(path, entry["mesh"])
        zf.writestr("scene.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return out.getvalue()


class CaseEditor:
    """The ``Case`` folder: upload / save / reset, organ and tumour fields, drag handles.

    ``on_change(scene, why)`` adopts a valid new case (a loaded file, the default);
    an edit calls ``on_change(scene, why, keep_results=True)``: the app keeps the
    results on screen and marks them stale. ``current()`` is the case in effect, region
    included (default: the last scene this editor was given). ``uploads`` takes the
    uploaded files (a scene with its meshes, or a zip; :mod:`app.upload`); without it
    only a scene JSON without meshes is taken.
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
        uploads: CaseUploads | None = None,
    ) -> None:
        self.server = server
        self.folder = folder
        self.scene = scene
        self.uploads = uploads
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
        #: Names of the organs hidden in the view: their drag handles are hidden too.
        self.hidden: set[str] = set()
        #: Starts a staged segmentation import (app/import_case.py ``CaseImporter.start``:
        #: returns "" or why not); the result comes back through :meth:`import_done`.
        self.on_import: Callable[[Any, Any], str] | None = None
        gui = server.gui
        with folder:
            self.upload = gui.add_upload_button(
                "Load scene JSON",
                icon=viser.Icon.UPLOAD,
                mime_type=",".join([".json", ".zip", *MESH_SUFFIXES, *IMPORT_SUFFIXES]),
                hint="A scene file (docs/scene.md). A case with meshes: choose scene.json and "
                "its mesh files together (or one after the other), or one .zip of them. A "
                "segmentation (.seg.nrrd, .nii.gz, or a .zip of a TotalSegmentator or Slicer "
                "models folder) is imported (docs/ct_to_plan.md).",
            )
            gui.add_html(
                "<div style='font-size:0.72em;color:#666;padding:0 4px 4px 4px'>Takes a "
                "<code>scene.json</code>; for a case with meshes choose it <b>with its mesh "
                "files</b> (several at once) or one <b>.zip</b> of them. A <b>segmentation</b> "
                "(<code>.seg.nrrd</code>, <code>.nii.gz</code>, a zipped TotalSegmentator "
                "or Slicer models folder) is imported as a new case.</div>"
            )
            self.save = gui.add_button(
                "Save scene JSON",
                icon=viser.Icon.DOWNLOAD,
                hint="The case as a scene file; a case with meshes as a .zip of scene.json "
                "and its mesh files (the upload takes it back).",
            )
            self.reset = gui.add_button("Reset to default case", icon=viser.Icon.REFRESH)
            self.drag = gui.add_checkbox(
                "Drag organs and tumour",
                False,
                hint="Show 3D handles on the organs and the tumour; a drag moves a mesh organ "
                "whole.",
            )
            self.message = gui.add_html("")
            self.reach = gui.add_html("")
        # An upload with no tumour stops at "Place the tumour" (app/tumour_step.py).
        self.tumour = TumourStep(server, folder, self._place_tumour, self.show_message)
        #: The staged import waiting for the tumour step (None: no step open).
        self._tumour_job: Any = None
        #: viser's "uploaded successfully" toast, rewritten as the refusal for a refused file.
        self.toasts = UploadToasts(server, self.upload)
        allow_multiple_files(server, self.upload)
        refuse_before_upload(server, self.upload, upload_refusal, self._refused_upload)
        self.upload.on_upload(self._uploaded)
        self.save.on_click(self._save)
        self.reset.on_click(lambda _e: self._apply(self._default(), "reset to the default case"))
        self._tell(self.reset)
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
            if _layout(old) != _layout(scene) or not self.fields:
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

    def set_hidden(self, name: str, hidden: bool) -> None:
        """Hide (or show again) organ ``name``'s drag handle with the organ."""
        with self._lock:
            if hidden:
                self.hidden.add(name)
            else:
                self.hidden.discard(name)
            self._show_handles()

    def receive(self, name: str, content: bytes, client: Any = None) -> Outcome:
        """Take one uploaded file (what the upload button does; tests call it directly)."""
        self._close_tumour_step(drop=True)  # a new file: the waiting segmentation is let go
        if self.uploads is None:
            try:
                scene = parse_scene_upload(name, content)
            except SceneError as err:
                out = Outcome(error=str(err), source=name)
            else:
                out = Outcome(scene=scene, source=name)
        else:
            out = self.uploads.receive(name, content)
        if out.error:
            self.show_message(
                f"{out.source or name} refused: {out.error}"
                + (" Nothing was changed: the case on screen stays." if out.source else ""),
                False,
            )
            self.toasts.refused(client, name, out.error)
        elif out.scene is not None:
            with self._lock:
                self._apply(out.scene, f"loaded from {out.source}", out.warnings)
        elif out.job is not None:
            # Said before the import starts: a file the helper refuses at once ends (and
            # says so) before on_import returns, and must not be overwritten by this.
            self.show_message(
                f"{out.source}: a segmentation. Importing it (the default organs to "
                "avoid, the patient supine on the table); this takes a few seconds. The "
                "case on screen stays until it is done.",
                True,
            )
            why = self.on_import(out.job, client) if self.on_import else "no import here"
            if why:
                if self.uploads is not None and not self.on_import:
                    self.uploads.drop_job(out.job)
                self.show_message(f"{out.source} not imported: {why}.", False)
        elif out.note:
            self.show_message(out.note, True)
        elif out.waiting:
            self.show_message(
                f"{out.source} received; waiting for {len(out.waiting)} mesh file"
                f"{'s' if len(out.waiting) > 1 else ''} it names: {', '.join(out.waiting)}. "
                "Upload them with the same button (several at once), or the whole case as "
                "one .zip. The case on screen stays until then.",
                True,
            )
        else:
            self.show_message(
                f"{out.source} received ({len(out.held)} file(s) waiting): now upload the "
                "scene JSON that names it.",
                True,
            )
        return out

    def import_done(self, out: Outcome, lines: list[str], client: Any = None) -> None:
        """An import ended: load its case and say what was imported (``lines``), open the
        tumour step (a segmentation with no tumour), or say why it was refused (nothing
        loaded)."""
        if out.preview is not None and out.job is not None:
            self._open_tumour_step(out)
            return
        if out.scene is None:
            self.show_message(
                f"{out.source} refused: {out.error or 'nothing imported'} Nothing was "
                "changed: the case on screen stays.",
                False,
            )
            self.toasts.refused(client, out.source, out.error or "nothing imported")
            return
        self._close_tumour_step(drop=False)  # its job ended with this import
        with self._lock:
            self._on_change(out.scene, f"imported from {out.source}")
            body = "<br>".join(html.escape(x) for x in lines)
            self.message.content = f"<div style='{OK_STYLE}'>✓ {body}</div>"
        if client is not None and self.on_user_edit is not None:
            self.on_user_edit(client, "changed the case")

    # ------------------------------------------------------------ the tumour step
    def _open_tumour_step(self, out: Outcome) -> None:
        """Show the organs of a segmentation with no tumour and the step's inputs."""
        import trimesh

        from portopt_core.case.io import load_scene

        self._close_tumour_step(drop=True)  # an older step's staged files
        try:
            preview = load_scene(out.preview)
        except SceneError as err:
            self.uploads.drop_job(out.job)
            self.show_message(f"{out.source} refused: {err}", False)
            return
        organs = {
            o.name: trimesh.Trimesh(o.vertices_m, o.faces, process=False)
            for o in preview.organs
            if isinstance(o, MeshOrgan)
        }
        self._tumour_job = out.job
        table = (
            " If the NIfTI's labels are not TotalSegmentator's, upload its label-table JSON "
            "first, then the NIfTI again."
            if out.source.lower().endswith((".nii", ".nii.gz")) and out.job.label_table is None
            else ""
        )
        self.show_message(
            f"{out.source} has no tumour structure: place the tumour below (Case panel, "
            "'Place the tumour'), then the case is imported. The case on screen stays until "
            f"then.{table}",
            True,
        )
        # The step opens after its message is shown: whoever sees it open (the page, a
        # test waiting on `tumour.open`) also sees why it opened.
        self.tumour.show(Preview(organs, preview.frame_to_base, out.source))

    def _close_tumour_step(self, drop: bool) -> None:
        job, self._tumour_job = self._tumour_job, None
        if job is not None and drop and self.uploads is not None:
            self.uploads.drop_job(job)
        if self.tumour.open:
            self.tumour.close()

    def _place_tumour(
        self, centre: tuple[float, float, float], radius: float, organ: str, client: Any
    ) -> str:
        """'Place tumour': import the staged segmentation with the tumour the step holds
        (the CLI's --tumor-center/--tumor-radius); "" or why it did not start."""
        job = self._tumour_job
        if job is None or self.on_import is None:
            return "no segmentation waits for a tumour"
        placed = dataclasses.replace(job, tumor_center_ras_mm=centre, tumor_radius_mm=radius)
        why = self.on_import(placed, client)
        if not why:
            self._tumour_job = placed
            self.show_message(
                f"Importing {job.upload} with the tumour on the {organ} at R {centre[0]:.1f}, "
                f"A {centre[1]:.1f}, S {centre[2]:.1f} mm, radius {radius:g} mm …",
                True,
            )
        return why

    # ------------------------------------------------------------ internals
    def _apply(self, scene: Scene, why: str, warnings: tuple[str, ...] = ()) -> None:
        self._close_tumour_step(drop=True)
        self._on_change(scene, why)  # the app calls set_scene back
        note = "".join(f" Repaired on reading: {w}." for w in warnings)
        self.show_message(f"Case {why}: {scene.name}.{note}", True)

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
        client = getattr(event, "client", None)
        try:
            out = self.receive(f.name, f.content, client)
        finally:
            file_received(client)  # the page may send its next file
        if out.scene is not None and client is not None and self.on_user_edit is not None:
            self.on_user_edit(client, "changed the case")

    def _refused_upload(self, client: Any, why: str) -> None:
        """A file refused from its announced size or kind, before it was sent."""
        self.show_message(f"{why} Nothing was changed: the case on screen stays.", False)
        self.toasts.refused(client, None, why)
        file_received(client)  # the page may send its next file

    def _save(self, event) -> None:
        client = event.client
        if client is None:
            return
        if self.scene.meshes():
            data = case_zip(self.scene)
            name = safe_filename(f"{self.scene.name}.case.zip")
        else:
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
                if isinstance(o, MeshOrgan):
                    c = gui.add_vector3(
                        f"{o.name} position [m]",
                        tuple(o.center_m),
                        step=0.001,
                        hint=f"Centre (volume centroid) of {pretty_name(o.name)}'s mesh, world "
                        "frame; a new value moves the whole mesh.",
                    )
                    r = gui.add_number(
                        f"{o.name} δ [m]",
                        float(o.field_extent_m),
                        step=0.001,
                        hint="Extent δ of the organ's repulsive field beyond its surface.",
                    )
                    c.on_update(lambda _e, i=i, c=c: self._mesh_position(i, c.value))
                    r.on_update(
                        lambda _e, i=i, r=r: self._field(
                            ("organs", i, "field_extent_m"), float(r.value)
                        )
                    )
                else:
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
            c.on_update(
                lambda _e, c=c: self._field(("tumor", "center_m"), [float(x) for x in c.value])
            )
            self.fields.append(c)
            self._tell(c)
            if t.contour_m is None:  # a polyline's plane is fitted to it: nothing to type
                r = gui.add_number("contour radius [m]", t.size_m, step=0.001)
                n = gui.add_vector3("cutting plane normal", tuple(t.plane_normal), step=0.01)
                r.on_update(
                    lambda _e, r=r: self._field(("tumor", "contour_radius_m"), float(r.value))
                )
                n.on_update(
                    lambda _e, n=n: self._field(
                        ("tumor", "plane_normal"), [float(x) for x in n.value]
                    )
                )
                self.fields += [r, n]
                for h in (r, n):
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
                visible=self._handle_visible(j),
            )
            h.on_update(lambda e, j=j: getattr(e, "phase", "") == "end" and self._dragged(j))
            self._tell(h)
            self.handles.append(h)

    def _sync_fields(self) -> None:
        s = self.scene
        vals: list[Any] = []
        for o in s.organs:
            vals += [tuple(o.center_m), float(o.field_extent_m)]
        vals.append(tuple(s.tumor.center_m))
        if s.tumor.contour_m is None:
            vals += [s.tumor.size_m, tuple(s.tumor.plane_normal)]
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

    def _mesh_position(self, i: int, value: Any) -> None:
        """A typed centre of mesh organ i: the mesh moves by the change."""
        if self._syncing:
            return
        with self._lock:
            o = self._current().organs[i]
            if not isinstance(o, MeshOrgan):  # the case changed under the box
                return
            try:
                typed = np.array([float(x) for x in value], dtype=float)
            except (TypeError, ValueError):
                typed = np.full(3, np.nan)
            # The box shows 3 decimals: a coordinate sent back as shown is not an edit (it
            # would move the organ by the rounding when another coordinate is typed).
            delta = np.where(np.abs(typed - o.center_m) <= 0.0005 + 1e-12, 0.0, typed - o.center_m)
            offset = (o.offset_m + delta).tolist()
            self._try(("organs", i, "offset_m"), offset, f"edited (organs.{i}.position)")

    def _dragged(self, j: int) -> None:
        with self._lock:
            raw = np.asarray(self.handles[j].position, dtype=float)
            p = np.array([round(float(x), 4) for x in raw])
            n_org = len(self.scene.organs)
            o = self._current().organs[j] if j < n_org else None
            if isinstance(o, MeshOrgan):
                # A mesh's centre is no round number: the move is rounded to 0.1 mm, and
                # an axis the drag did not move (the handle's float32 echo) stays put.
                delta = np.round(raw - o.center_m, 4)
                delta[np.abs(raw - o.center_m) < 1e-5] = 0.0
                path: tuple = ("organs", j, "offset_m")
                value: Any = (o.offset_m + delta).tolist()
            elif j < n_org:
                path, value = ("organs", j, "center_m"), p.tolist()
            else:
                path, value = ("tumor", "center_m"), p.tolist()
            if self._try(path, value, "edited by dragging", box=False):
                self._sync_fields()
            else:
                old = self.scene.organs[j].center_m if j < n_org else self.scene.tumor.center_m
                self.handles[j].position = old

    def _handle_visible(self, j: int) -> bool:
        organs = self.scene.organs
        hidden = j < len(organs) and organs[j].name in self.hidden
        return bool(self.drag.value) and not hidden

    def _show_handles(self) -> None:
        for j, h in enumerate(self.handles):
            h.visible = self._handle_visible(j)


def _layout(scene: Scene) -> tuple:
    """What the editor's boxes depend on: the organs' names and kinds, the contour's kind."""
    return (
        tuple((o.name, isinstance(o, MeshOrgan)) for o in scene.organs),
        scene.tumor.contour_m is None,
    )
