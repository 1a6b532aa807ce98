"""The ``Stored cases`` folder: where the result store is, which cases it holds, reopen one.

The store (:class:`portopt_core.search.store.ResultStore`, SQLite) is opened per read and
closed again: SQLite connections must not cross threads, and the list is read from
callbacks and from the UI loop. Reading the list is a few milliseconds; opening a case
(all its summaries) is done by the app under its run lock (see ``App.open_stored_case``).
"""

from __future__ import annotations

import html
import threading
from collections.abc import Callable
from datetime import datetime
from pathlib import Path

import viser

from portopt_core.case.scene import Region
from portopt_core.errors import PortOptError
from portopt_core.search.store import CaseInfo, ResultStore

#: The dropdown's only option when the store holds no case.
NO_CASE = "(no stored case yet)"


def case_label(info: CaseInfo) -> str:
    """One line per case for the dropdown: name · last search (UTC) · simulations stored."""
    try:
        when = datetime.fromisoformat(info.updated).strftime("%Y-%m-%d %H:%M UTC")
    except ValueError:  # an older store's free-form time: show it as it is
        when = info.updated
    try:
        # The region alone: building the whole scene would read every mesh file of a /2
        # case at each refresh of the list.
        grid = f"{Region(**info.scene_doc['region']).size}-port region · "
    except (PortOptError, KeyError, TypeError):  # a region this version refuses: say nothing
        grid = ""
    return f"{info.name or 'unnamed case'} · {when} · {grid}{info.n_runs} simulations stored"


def case_labels(cases: list[CaseInfo]) -> dict[str, str]:
    """Dropdown label → case key; labels made unique with the key's start where needed."""
    out: dict[str, str] = {}
    for c in cases:
        label = case_label(c)
        if label in out:
            label = f"{label} · #{c.case_key[:8]}"
        out[label] = c.case_key
    return out


def _html(text: str, colour: str = "#333") -> str:
    return f"<div style='font-size:0.8em;color:{colour};padding:0 4px;line-height:1.4'>{text}</div>"


class StoredCases:
    """Widgets of the ``Stored cases`` folder (built in the current GUI folder).

    Args:
        store_path: the app's result store [file path].
        on_open: called with the chosen case key when ``Open case`` is pressed.
    """

    def __init__(
        self, server: viser.ViserServer, store_path: Path, on_open: Callable[[str], None]
    ) -> None:
        gui = server.gui
        self.store_path = store_path
        self._lock = threading.Lock()
        self._labels: dict[str, str] = {}
        self.where = gui.add_html(
            _html(
                f"Result store: <code>{html.escape(str(store_path))}</code><br>"
                "<span style='color:#666'>Every simulated port is kept here (patient case "
                "data); <code>portopt serve --store FILE.db</code> uses another file.</span>"
            )
        )
        self.dropdown = gui.add_dropdown(
            "Stored case",
            [NO_CASE],
            initial_value=NO_CASE,
            hint="Cases searched before (newest first): name, last search, simulations stored.",
        )
        self.open = gui.add_button(
            "Open case",
            icon=viser.Icon.FOLDER_OPEN,
            disabled=True,
            hint="Load this case and its stored results; nothing is recomputed.",
        )
        self.refresh_button = gui.add_button("Refresh list", icon=viser.Icon.REFRESH)
        self.status = gui.add_html(_html(""))
        self.open.on_click(lambda _e: self._open(on_open))
        self.refresh_button.on_click(lambda _e: self.refresh())

    def refresh(self) -> list[CaseInfo]:
        """Re-read the store's case list into the dropdown (keeps the choice if still there)."""
        try:
            with ResultStore(self.store_path) as store:
                cases = store.cases()
        except PortOptError as err:
            self.status.content = _html(f"Store unusable: {html.escape(str(err))}", "#c92a2a")
            cases = []
        labels = case_labels(cases)
        with self._lock:
            if labels == self._labels:
                return cases
            keep = self._labels.get(self.dropdown.value)
            self._labels = labels
            options = list(labels) or [NO_CASE]
            current = next((lb for lb, k in labels.items() if k == keep), options[0])
            self.dropdown.options = options
            self.dropdown.value = current
            self.open.disabled = not labels
        return cases

    def selected_key(self) -> str | None:
        """The case key of the dropdown's choice (None when the store holds no case)."""
        with self._lock:
            return self._labels.get(self.dropdown.value)

    def select(self, case_key: str) -> bool:
        """Choose a case in the dropdown by key (False if it is not listed)."""
        with self._lock:
            label = next((lb for lb, k in self._labels.items() if k == case_key), None)
            if label is None:
                return False
            self.dropdown.value = label
            return True

    def show(self, text: str, error: bool = False) -> None:
        """A line under the buttons (what was opened, or why not)."""
        self.status.content = _html(text, "#c92a2a" if error else "#333")

    def _open(self, on_open: Callable[[str], None]) -> None:
        k = self.selected_key()
        if k is None:
            self.show("The store holds no case yet: run a search first.", error=True)
            return
        on_open(k)
