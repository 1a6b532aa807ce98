"""The ``Organs`` folder: every organ of the case, its kind, and a box to show or hide it.

Hiding is display only: the search, the reach check and the replay still avoid a hidden
organ (the folder says so). Moving is done in 3D with the case editor's drag handles
(*Drag organs and tumour* in the *Case* folder) or by typing a centre there.
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable
from typing import Any

import viser

from portopt_core.case.scene import Scene
from portopt_core.outputs.colours import hex_rgb

from .anatomy_view import OrganInfo, organ_infos


def organ_label(info: OrganInfo) -> str:
    """The checkbox's label: the organ in the page's words and its kind."""
    return f"{info.label} · {info.kind}"


def organ_table_html(infos: list[OrganInfo], hidden: set[str]) -> str:
    """One line per organ: its colour, name, kind, field extent δ and triangle count."""
    rows = []
    for o in infos:
        size = f"{o.triangles:,} triangles" if o.kind == "mesh" else "sphere of radius δ"
        shown = "hidden" if o.name in hidden else ""
        rows.append(
            f"<tr data-organ='{html.escape(o.name)}'><td style='color:{hex_rgb(o.colour)};"
            f"font-size:1.1em;text-shadow:0 0 1px #777'>●</td><td>{html.escape(o.label)}</td>"
            f"<td style='color:#555'>{o.kind}, δ {o.extent_m * 100:.1f} cm · {size}</td>"
            f"<td style='color:#c92a2a'>{shown}</td></tr>"
        )
    return (
        "<div style='font-size:0.76em;padding:0 4px'>"
        f"<table style='border-collapse:collapse;width:100%'>{''.join(rows)}</table>"
        "<div style='color:#666;margin-top:2px'>Untick to hide an organ in the view (the "
        "search still avoids it). To move one: <i>Case → Drag organs and tumour</i>, then "
        "drag its arrows (a mesh moves whole), or type its centre there.</div></div>"
    )


class OrganList:
    """Widgets of the ``Organs`` folder (built in the current GUI folder).

    ``on_visible(name, visible)`` shows or hides one organ in the 3D view.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scene: Scene,
        on_visible: Callable[[str, bool], None],
    ) -> None:
        self.server = server
        self._on_visible = on_visible
        self._lock = threading.RLock()
        self._folder = server.gui.add_folder("Organs", expand_by_default=False)
        self.hidden: set[str] = set()
        self.boxes: dict[str, Any] = {}
        self.table: Any = None
        self._names: tuple[tuple[str, str], ...] = ()
        self._infos: list[OrganInfo] = []
        #: Called with (the tab's client, what it did) when a tab toggles an organ.
        self.on_user_edit: Callable[[Any, str], None] | None = None
        self.set_scene(scene)

    def set_scene(self, scene: Scene) -> None:
        """List ``scene``'s organs (rebuilt when the names or kinds change; an organ
        hidden before stays hidden while the case keeps it)."""
        with self._lock:
            infos = organ_infos(scene)
            names = tuple((o.name, o.kind) for o in infos)
            self._infos = infos
            if names == self._names:
                self._refresh()
                return
            self._names = names
            self.hidden &= {o.name for o in infos}
            for box in self.boxes.values():
                box.remove()
            if self.table is not None:
                self.table.remove()
            self.boxes = {}
            gui = self.server.gui
            with self._folder:
                for o in infos:
                    box = gui.add_checkbox(
                        organ_label(o),
                        o.name not in self.hidden,
                        hint=f"Show {o.label} in the 3D view ({o.kind}; display only).",
                    )
                    box.on_update(lambda e, name=o.name, box=box: self._toggled(e, name, box))
                    self.boxes[o.name] = box
                self.table = gui.add_html(organ_table_html(infos, self.hidden))

    def set_visible(self, name: str, visible: bool) -> None:
        """Show or hide organ ``name`` (as its box would)."""
        box = self.boxes.get(name)
        if box is None:
            raise KeyError(name)
        box.value = bool(visible)  # runs the box's callback in this thread

    def _toggled(self, event: Any, name: str, box: Any) -> None:
        with self._lock:
            visible = bool(box.value)
            if visible:
                self.hidden.discard(name)
            else:
                self.hidden.add(name)
            self._refresh()
        self._on_visible(name, visible)
        client = getattr(event, "client", None)
        if client is not None and self.on_user_edit is not None:
            label = next((o.label for o in self._infos if o.name == name), name)
            self.on_user_edit(client, ("showed the " if visible else "hid the ") + label)

    def _refresh(self) -> None:
        if self.table is not None:
            self.table.content = organ_table_html(self._infos, self.hidden)
