"""Small scripts every page runs: its title, and guards for viser client races.

viser 1.1.1 has no public call to run JavaScript on the pages or to set the tab title
(its ``index.html`` says "Viser"). It ships plotly.js to the pages the same way this
module sends its scripts: a ``RunJavascriptMessage`` queued on the *server*, kept in
the broadcast buffer and replayed, in order, to every page that connects later.
"""

from __future__ import annotations

import json

import viser
from viser import _messages

#: The browser tab's title.
PAGE_TITLE = "portopt"


def run_on_every_page(server: viser.ViserServer, source: str) -> None:
    """Run JavaScript ``source`` on every page, open now or opened later, in queue order."""
    server._websock_server.queue_message(_messages.RunJavascriptMessage(source=source))


def set_page_title(server: viser.ViserServer, title: str = PAGE_TITLE) -> None:
    """Name the browser tab ``title`` on every page."""
    run_on_every_page(server, f"document.title = {json.dumps(title)};")
