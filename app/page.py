"""Small scripts every page runs: its title, and guards for viser client races.

viser 1.1.1 has no public call to run JavaScript on the pages or to set the tab title
(its ``index.html`` says "Viser"). It ships plotly.js to the pages the same way this
module sends its scripts: a ``RunJavascriptMessage`` queued on the *server*, kept in
the broadcast buffer and replayed, in order, to every page that connects later.
"""

from __future__ import annotations

import json
from collections.abc import Callable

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


def run_on_page(client: viser.ClientHandle, source: str) -> None:
    """Run JavaScript ``source`` on one tab only (not replayed to other tabs)."""
    client._websock_connection.queue_message(_messages.RunJavascriptMessage(source=source))


#: The page counts the files the server has taken in this global (see
#: :func:`allow_multiple_files`); the server bumps it after each upload.
RECEIVED_GLOBAL = "__portoptUploadsReceived"


def allow_multiple_files(server: viser.ViserServer, upload: viser.GuiUploadButtonHandle) -> None:
    """Let ``upload``'s file chooser pick several files, and send them one by one.

    viser 1.1.1's upload button has a hidden ``<input type=file id=file_upload_<uuid>>``
    whose change handler uploads ``files[0]`` only, and one progress state per button:
    two uploads at once would leave one notification spinning. This script marks that
    input ``multiple``; a change with several files is stopped before React sees it
    (a capturing listener on the document) and the files are handed to the input one
    at a time (the scene JSON first), each as its own change event, the next only after
    the server has taken the previous one (it calls :func:`file_received` on that tab)
    or after 120 s.
    """
    uuid = json.dumps(upload._impl.uuid)
    source = f"""
(() => {{
  const uuid = {uuid}, inputId = "file_upload_" + {uuid}, key = {json.dumps(RECEIVED_GLOBAL)};
  window[key] = window[key] || 0;
  const mark = () => {{
    const input = document.getElementById(inputId);
    if (input && !input.multiple) input.multiple = true;
  }};
  new MutationObserver(mark).observe(document.documentElement, {{childList: true, subtree: true}});
  mark();
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const send = async (input, files) => {{
    input.dataset.portoptSending = "1";
    try {{
      for (const f of files) {{
        const before = window[key];
        const dt = new DataTransfer();
        dt.items.add(f);
        input.files = dt.files;
        input.dispatchEvent(new Event("change", {{bubbles: true}}));
        const t0 = Date.now();
        while (window[key] === before && Date.now() - t0 < 120000) await sleep(50);
      }}
    }} finally {{
      delete input.dataset.portoptSending;
    }}
  }};
  document.addEventListener("change", (e) => {{
    const input = e.target;
    if (!input || input.id !== inputId || !input.files || input.files.length < 2) return;
    e.stopImmediatePropagation();
    e.preventDefault();
    if (input.dataset.portoptSending) return;
    const files = Array.from(input.files);
    const isScene = (f) => f.name.toLowerCase().endsWith(".json") ? 0 : 1;
    files.sort((a, b) => isScene(a) - isScene(b));
    send(input, files);
  }}, true);
}})();
"""
    run_on_every_page(server, source)


def file_received(client: viser.ClientHandle | None) -> None:
    """Tell the tab that sent an upload that the server has it (its next file may go)."""
    if client is not None:
        run_on_page(client, f"window[{json.dumps(RECEIVED_GLOBAL)}] += 1;")


def refuse_before_upload(
    server: viser.ViserServer,
    upload: viser.GuiUploadButtonHandle,
    refusal: Callable[[str, int], str],
    on_refused: Callable[[viser.ClientHandle | None, str], None],
) -> None:
    """Refuse an upload to ``upload`` when it starts, from its announced name and size.

    viser 1.1.1 keeps every part of an upload in memory until the last one has come, and
    only then calls the button's callbacks: a 4 GB file chosen by mistake would be held
    whole by the server before any check. ``refusal(name, size_bytes)`` returns why a
    file is refused ("" to take it); a refused transfer is forgotten at its start (its
    parts are then dropped as they arrive, viser ignores parts of unknown transfers), the
    tab's button is told the transfer is over (so it is usable again) and
    ``on_refused(client, why)`` is called. A client that lies about the size is still
    bounded by the checks after the upload (:mod:`app.upload`).
    """
    gui = server.gui
    uuid = upload._impl.uuid

    def check(client_id: int, message: _messages.FileTransferStartUpload) -> None:
        if message.source_component_uuid != uuid:
            return
        why = refusal(str(message.filename), int(message.size_bytes))
        if not why:
            return
        gui._current_file_upload_states.pop(message.transfer_uuid, None)
        client = server.get_clients().get(client_id)
        if client is not None:
            client._websock_connection.queue_message(
                _messages.FileTransferPartAck(
                    source_component_uuid=uuid,
                    transfer_uuid=message.transfer_uuid,
                    transferred_bytes=int(message.size_bytes),
                    total_bytes=int(message.size_bytes),
                )
            )
        on_refused(client, why)

    # After viser's own handler (handlers run in the order they were registered).
    gui._websock_interface.register_handler(_messages.FileTransferStartUpload, check)
