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


#: How long after the last sign of change [ms] a frame nobody asked for is still drawn.
QUIET_MS = 1000
#: However quiet the page, one unrequested frame is drawn this often [ms] (the safety net
#: that viser's heartbeat is, at a rate that costs nothing).
SAFETY_FRAME_MS = 30_000
#: The page's frame counters (drawn, skipped), for tests and benchmarks.
FRAMES_GLOBAL = "__portoptFrames"

#: Run on every page (see :func:`skip_idle_frames`).
IDLE_FRAMES_JS = r"""
(() => {
  if (window.__portoptIdleFrames) return;
  window.__portoptIdleFrames = true;
  const QUIET_MS = %(quiet)d, SAFETY_MS = %(safety)d;
  const stats = (window[%(key)s] = {drawn: 0, skipped: 0, suppressed: 0});
  let lastActive = performance.now(), lastDrawn = performance.now();
  // The frame running now: its callback, whether it draws, and for a frame that does
  // not, how many frames its loop has run without drawing.
  let frame = null, skipping = false;
  const active = () => { lastActive = performance.now(); };
  for (const type of ["pointerdown", "pointermove", "pointerup", "wheel", "keydown",
                      "keyup", "touchstart", "touchmove", "resize", "focus",
                      "visibilitychange"]) {
    window.addEventListener(type, active, {capture: true, passive: true});
  }
  // Only the 3D view's context (three.js marks its canvas data-engine); plots keep theirs.
  const isView = (gl) => gl.canvas && gl.canvas.hasAttribute &&
                         gl.canvas.hasAttribute("data-engine");
  const mute = (proto, names) => {
    for (const name of names) {
      const real = proto && proto[name];
      if (typeof real !== "function") continue;
      proto[name] = function (...args) {
        if (skipping && isView(this)) { stats.suppressed++; return; }
        return real.apply(this, args);
      };
    }
  };
  const draws = ["clear", "drawArrays", "drawElements", "drawArraysInstanced",
                 "drawElementsInstanced", "drawRangeElements", "blitFramebuffer"];
  mute(window.WebGL2RenderingContext && WebGL2RenderingContext.prototype, draws);
  mute(window.WebGLRenderingContext && WebGLRenderingContext.prototype, draws);
  mute(window.WEBGL_multi_draw && WEBGL_multi_draw.prototype,
       ["multiDrawArraysWEBGL", "multiDrawElementsWEBGL",
        "multiDrawArraysInstancedWEBGL", "multiDrawElementsInstancedWEBGL"]);
  const raf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = (cb) => {
    // A change: asked for during an event (a server message, input), or by a loop from
    // its own frame that drew (the render loop continuing a change: viser's 250 ms
    // settle window, camera damping, a label rebuild). No known change: asked for by a
    // timer (viser's 1 s heartbeat), or by another rAF user inside a frame.
    const own = frame !== null && frame.cb === cb;
    const asked = window.event !== undefined || (own && frame.draws);
    // A loop that goes on from frames that drew nothing: the heartbeat's frame is
    // followed by one more; a change that came while such a frame was pending (viser
    // then keeps frames coming for 250 ms) makes a longer run, which draws.
    const depth = own && !frame.draws ? frame.depth + 1 : 0;
    if (asked) active();
    return raf((t) => {
      const now = performance.now();
      const quiet = now - lastActive > QUIET_MS && now - lastDrawn < SAFETY_MS;
      const drawing = asked || !quiet || depth >= 2;
      frame = {cb, draws: drawing, depth};
      skipping = !drawing;
      try {
        cb(t);
      } finally {
        frame = null;
        skipping = false;
        if (drawing) { stats.drawn++; lastDrawn = now; }
        else stats.skipped++;
      }
    });
  };
})();
"""


def skip_idle_frames(server: viser.ViserServer) -> None:
    """Let every page's 3D view stop redrawing when nothing changes.

    viser 1.1.1's client redraws the whole scene once a second (a heartbeat) and for 250 ms
    after every change; with software WebGL one frame costs 0.3–0.8 s of CPU. This script lets
    a frame's GL draws through only when something may have changed (a frame asked for during
    an event or by the frame before, or within QUIET_MS of one); other frames draw nothing, one
    every SAFETY_FRAME_MS excepted. Counts in ``window.__portoptFrames`` (drawn, skipped,
    suppressed GL calls). Measurements: docs/method.md, ``app/page.py``.
    """
    source = IDLE_FRAMES_JS % {
        "quiet": QUIET_MS,
        "safety": SAFETY_FRAME_MS,
        "key": json.dumps(FRAMES_GLOBAL),
    }
    run_on_every_page(server, source)
