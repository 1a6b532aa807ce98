"""Who is looking: the tabs connected to the one shared session, and who changed what last.

Every tab sees and controls the same session (docs/app.md, "One shared planning
session"), so a change made in one tab would not show as such in the others without
this module. Each tab gets its own line at the top of the panel (a per-client GUI
element): how many tabs are connected, which one it is, and what the last change was
and which tab made it ("you" or "tab 2"). Starting or cancelling a search, or changing
the case, in one tab also shows a notification in the others.
"""

from __future__ import annotations

import html
import threading
import time
from typing import Any

import viser

#: Changes the other tabs are notified of (a toast), not only told in the line.
NOTIFY = ("started a search", "cancelled the search", "changed the case", "opened a stored case")


class Viewers:
    """The connected tabs (numbered from 1 in order of connection) and the last change."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        self._lock = threading.Lock()
        self._number: dict[int, int] = {}  # client id -> tab number
        self._lines: dict[int, Any] = {}  # client id -> its GUI html handle
        self._next = 1
        #: (client id, tab number, what, wall time) of the last change, or None.
        self.last: tuple[int, int, str, float] | None = None

    # ------------------------------------------------------------- connections
    def connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._number[client.client_id] = self._next
            self._next += 1
        # order -1: above the panel's first element (viser sorts by order).
        line = client.gui.add_html(self.line_html(client.client_id), order=-1.0)
        with self._lock:
            self._lines[client.client_id] = line
        self.refresh()

    def disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._number.pop(client.client_id, None)
            self._lines.pop(client.client_id, None)
        self.refresh()

    def number(self, client_id: int) -> int | None:
        with self._lock:
            return self._number.get(client_id)

    # ------------------------------------------------------------- changes
    def changed(self, client: viser.ClientHandle | None, what: str) -> None:
        """Record that ``client``'s tab did ``what`` ("changed the region", …)."""
        if client is None:  # the server itself (a value set from code): nobody's change
            return
        n = self.number(client.client_id)
        if n is None:
            return
        with self._lock:
            self.last = (client.client_id, n, what, time.time())
        self.refresh()
        if what in NOTIFY:
            for cid, other in list(self.server.get_clients().items()):
                if cid == client.client_id:
                    continue
                try:
                    other.add_notification(
                        f"Tab {n} {what}",
                        "Every tab shares this planning session.",
                        auto_close_seconds=6,
                    )
                except Exception:  # noqa: S112 - a tab that just left
                    continue

    def track(self, handle: Any, what: str) -> None:
        """Record ``what`` whenever a tab uses GUI or scene ``handle`` (button or input)."""
        if hasattr(handle, "on_click"):
            handle.on_click(lambda e: self.changed(e.client, what))
        elif hasattr(handle, "on_update"):
            handle.on_update(lambda e: self.changed(getattr(e, "client", None), what))

    # ------------------------------------------------------------- display
    def line_html(self, client_id: int) -> str:
        """The line tab ``client_id`` shows."""
        with self._lock:
            me = self._number.get(client_id)
            others = sorted(n for c, n in self._number.items() if c != client_id)
            last = self.last
        if others:
            who = ", ".join(f"tab {n}" for n in others)
            count = (
                f"<b class='portopt-viewers' style='color:#b35c00'>{len(others) + 1} tabs "
                f"connected</b> (you are tab {me}; also {who})"
            )
        else:
            count = f"<span class='portopt-viewers'>Only this tab is connected</span> (tab {me})"
        change = ""
        if last is not None:
            cid, n, what, t = last
            by = "you" if cid == client_id else f"tab {n}"
            change = (
                f"<br><span class='portopt-last-change'>Last change: {html.escape(what)}, "
                f"by <b>{by}</b> at {time.strftime('%H:%M:%S', time.localtime(t))}</span>"
            )
        return (
            "<div style='font-size:0.76em;line-height:1.35;color:#444;padding:2px 4px;"
            "background:#f4f6f8;border-radius:4px'>"
            f"{count}{change}</div>"
        )

    def refresh(self) -> None:
        with self._lock:
            lines = dict(self._lines)
        for cid, line in lines.items():
            try:
                line.content = self.line_html(cid)
            except Exception:  # noqa: S112 - a tab that just left
                continue
