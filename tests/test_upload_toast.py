"""viser's "File uploaded successfully." toast of a refused upload says it was refused
(issue 18 §2: "viser's 'uploaded successfully' toast does not appear for a file that is
refused").

viser's client shows that toast when the server has acknowledged the file's last part,
before the server has looked at the content; :class:`app.upload.UploadToasts` rewrites
that notification (by its id, ``upload-<transfer uuid>``) with the refusal. A bare viser
server with one upload button, in real headless Chromium: the refused file's toast ends
up saying "<file> refused" and the reason, and no "uploaded successfully" is left on the
page; the control, a file taken, keeps viser's own toast.
"""

from __future__ import annotations

import threading

import pytest
from browser_util import (
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    open_page,
    sync_page,
    wait_for,
    wait_frames,
)
from portopt_app.upload import UploadToasts

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not HAVE_CHROMIUM, reason="needs /usr/bin/chromium"),
]
ERRORS = PageErrors()
SUCCESS = "File uploaded successfully."
WHY = "x.nii.gz: not a readable NIfTI file (File x.nii.gz is not a gzip file)"


@pytest.fixture(scope="module")
def server():
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    srv.scene.configure_environment_map(None)
    upload = srv.gui.add_upload_button("Upload a file")
    toasts = UploadToasts(srv, upload)
    got: list[str] = []
    seen = threading.Event()
    #: The timers that send a refusal's later rewrites (REFUSED_TOAST_DELAYS_S).
    rewrites: list[threading.Timer] = []

    @upload.on_upload
    def _(event) -> None:
        name = upload.value.name
        got.append(name)
        if name.endswith(".nii.gz"):  # refused, as the page refuses a PNG renamed .nii.gz
            before = set(threading.enumerate())
            toasts.refused(event.client, name, WHY)
            rewrites.extend(
                t
                for t in threading.enumerate()
                if isinstance(t, threading.Timer) and t not in before
            )
        seen.set()

    yield srv, got, seen, toasts, rewrites
    srv.stop()


def _upload(page, path) -> None:
    with page.expect_file_chooser() as chooser:
        button(page, "Upload a file").click()
    chooser.value.set_files(str(path))


def _notes(page) -> str:
    return page.evaluate(
        "() => [...document.querySelectorAll('.mantine-Notification-root')]"
        ".map(e => e.textContent).join(' | ')"
    )


def test_a_refused_upload_toast_says_refused_and_a_taken_one_keeps_viser_toast(
    server, browser, tmp_path
):
    srv, got, seen, toasts, rewrites = server
    page = open_page(browser, f"http://127.0.0.1:{srv.get_port()}", ERRORS)
    try:
        button(page, "Upload a file").wait_for(timeout=STATE_TIMEOUT_MS)
        # A file taken: viser's own toast (the control: what a refused one showed before).
        ok = tmp_path / "case.json"
        ok.write_text("{}")
        seen.clear()
        _upload(page, ok)
        wait_for(seen.is_set, STATE_TIMEOUT_S, "the server to get case.json")
        page.wait_for_function(
            f"() => document.body.textContent.includes({SUCCESS!r})", timeout=STATE_TIMEOUT_MS
        )
        page.evaluate(
            "() => document.querySelectorAll('.mantine-Notification-root button')"
            ".forEach(b => b.click())"
        )
        page.wait_for_function(
            f"() => !document.body.textContent.includes({SUCCESS!r})", timeout=STATE_TIMEOUT_MS
        )
        # A refused file: its toast ends up saying so, with the reason.
        bad = tmp_path / "x.nii.gz"
        bad.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
        seen.clear()
        _upload(page, bad)
        wait_for(seen.is_set, STATE_TIMEOUT_S, "the server to get x.nii.gz")
        page.wait_for_function(
            "() => document.body.textContent.includes('x.nii.gz refused')", timeout=STATE_TIMEOUT_MS
        )
        # After the last rewrite (its timer has sent it and the page has applied it, then
        # drawn a few frames for React's effects): nothing puts viser's back.
        wait_for(
            lambda: not any(t.is_alive() for t in rewrites),
            STATE_TIMEOUT_S,
            "the refused toast's last rewrite to be sent",
        )
        sync_page(page, srv)
        wait_frames(page, 5)
        notes = _notes(page)
        assert "x.nii.gz refused" in notes and WHY in notes, notes
        assert SUCCESS not in notes, notes
        assert got == ["case.json", "x.nii.gz"]
        client_id = next(iter(srv.get_clients()))
        assert toasts.transfer_of(client_id, "x.nii.gz") is not None
        assert toasts.transfer_of(client_id, "never.sent") is None
    finally:
        page.context.close()
    ERRORS.check()
