"""Importing a segmentation from the page (issue 12 §1, "from the CLI and the app").

The upload button takes a ``.seg.nrrd``, a multi-label NIfTI (with a label-table JSON
sent before it), or a zip of a TotalSegmentator folder or of Slicer models; the import
runs in the app's helper process and the imported case becomes the current one. First
the logic on a real viser server (the upload's staging, the helper's import, the private
content-named folder, the page's report, refusals that load nothing), then one upload
through the page's file chooser in real headless Chromium.

The synthetic patient and its files come from tests/test_imaging.py's generators (an
elliptic-cylinder body, two kidneys, a liver and a tumour at known RAS points), on an
8 mm grid here so that each import takes about a second.
"""

from __future__ import annotations

import html
import json
import os
import stat
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nibabel")
pytest.importorskip("skimage")
pytest.importorskip("slicerio")
pytest.importorskip("fast_simplification")

import nibabel as nib  # noqa: E402
from browser_util import (  # noqa: E402
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    open_ready_tab,
    start_app,
    wait_canvas_settled,
    zipped,
)
from portopt_app.upload import MAX_SEGMENTATION_FILES, MAX_VOLUME_BYTES, upload_refusal  # noqa: E402
from test_imaging import BLOBS, _grid, _phantom, _write_seg_nrrd  # noqa: E402

from portopt_core.case.io import default_scene

needs_chromium = pytest.mark.skipif(not HAVE_CHROMIUM, reason="needs /usr/bin/chromium")
ERRORS = PageErrors()
SPACING_MM = 8.0
#: The supine placement of the synthetic body (what the CLI's import of it gives).
IMPORT_TIMEOUT_S = 120.0


def seg_nrrd_bytes(
    tmp: Path, with_skin: bool = True, tumour: str | None = "Tumour", second: str = ""
) -> bytes:
    """A 3D Slicer segmentation of the synthetic patient (LPS, as Slicer writes it)."""
    A, shape = _grid(SPACING_MM)
    m = _phantom(A, shape)
    # One label layer, later segments over earlier ones: the skin first.
    named = {"Skin": m["body"]} if with_skin else {}
    named.update({"Kidney right": m["kidney_right"], "Kidney left": m["kidney_left"]})
    named["Liver"] = m["liver"]
    if tumour:
        named[tumour] = m["tumour"]
    if second:  # a second tumour-like segment (the tumour shifted 2 cm anterior)
        named[second] = np.roll(m["tumour"], int(20 / SPACING_MM), axis=1)
    path = tmp / "made.seg.nrrd"
    _write_seg_nrrd(path, A, shape, named)
    return path.read_bytes()


def nifti_bytes(data: np.ndarray, A: np.ndarray, tmp: Path) -> bytes:
    path = tmp / "made.nii.gz"
    nib.save(nib.Nifti1Image(data, A), path)
    return path.read_bytes()


#: Two more structures for a case without a body mask: an anterior colon and a
#: posterior spine (RAS centre, semi-axes [mm]), so that the hull of the segmented
#: structures, the importer's stand-in skin, surrounds the torso axis along the ports'
#: z range (without them the importer refuses the case: the axis leaves that skin).
HULL_EXTRAS = {
    "colon": ((0.0, 50.0, 0.0), (110.0, 40.0, 150.0)),
    "vertebrae_L1": ((0.0, -70.0, 0.0), (25.0, 25.0, 100.0)),
}


def ts_folder_entries(tmp: Path, prefix: str = "ts/") -> dict[str, bytes]:
    """A TotalSegmentator output folder (one mask per structure), no body mask."""
    A, shape = _grid(SPACING_MM)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    P = ijk @ A[:3, :3].T + A[:3, 3]
    masks = {n: m for n, m in _phantom(A, shape).items() if n != "body"}
    for name, (c, r) in HULL_EXTRAS.items():
        masks[name] = (((P - np.array(c)) / np.array(r)) ** 2).sum(-1) <= 1.0
    return {
        f"{prefix}{name}.nii.gz": nifti_bytes(m.astype(np.uint8), A, tmp)
        for name, m in masks.items()
    }


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    a = start_app(tmp_path_factory.mktemp("store") / "runs.db")
    # The helper's warm-up and first reach check done: an import then waits for nothing.
    assert a.wait_until(lambda: "reachable" in a.case.reach.content, 300), a.case.reach.content
    yield a
    a.stop()


@pytest.fixture
def fresh(app):
    """The app on the default case, no import running, no pending upload."""
    assert app.wait_until(lambda: app.importer.running is None, IMPORT_TIMEOUT_S)
    app.uploads.discard()
    if app.scene != default_scene():
        app.set_case(default_scene(), "reset for the test")
    app.case.show_message("", True)
    return app


def pending_folders(app) -> list[str]:
    root = app.uploads.root
    if not root.exists():
        return []
    return [p.name for p in root.iterdir() if p.name.startswith(".pending")]


def case_folders(app) -> set[str]:
    root = app.uploads.root
    if not root.exists():
        return set()
    return {p.name for p in root.iterdir() if p.name.startswith("case-")}


def wait_imported(app, name: str) -> None:
    """Wait for the case ``name`` and the page's report of its import."""
    upload = name.removeprefix("import of ")
    app.wait_until(
        lambda: (
            (app.scene.name == name and f"Imported {upload}" in app.case.message.content)
            or f"{upload} refused" in app.case.message.content
        ),
        IMPORT_TIMEOUT_S,
    )
    assert app.scene.name == name and f"Imported {upload}" in app.case.message.content, (
        app.scene.name,
        app.case.message.content,
    )


def wait_refused(app, upload: str) -> str:
    """The refusal the page shows once the import of ``upload`` ended (one line)."""
    assert app.wait_until(
        lambda: app.importer.running is None and f"{upload} refused" in app.case.message.content,
        IMPORT_TIMEOUT_S,
    ), app.case.message.content
    return app.case.message.content


def base_point(scene, p_ras_mm) -> np.ndarray:
    T = np.asarray(scene.frame_to_base, dtype=float)
    return T[:3, :3] @ (np.asarray(p_ras_mm) / 1000.0) + T[:3, 3]


# ============================================================================ logic
def test_a_seg_nrrd_upload_is_imported_in_the_helper_and_becomes_the_case(fresh, tmp_path):
    """The upload call returns at once (the import runs in the helper process); the case
    then loads from a private content-named folder, organs, tumour and ports placed."""
    app = fresh
    data = seg_nrrd_bytes(tmp_path)
    before = app.scene
    t0 = time.perf_counter()
    out = app.case.receive("patient.seg.nrrd", data)
    took = time.perf_counter() - t0
    print(f"receive returned in {took * 1e3:.0f} ms ({len(data)} bytes)")
    assert out.job is not None and out.error == "" and out.scene is None
    assert app.scene is before and "Importing it" in app.case.message.content
    wait_imported(app, "import of patient.seg.nrrd")
    print(f"import in the app: {app.importer.last['total_s']:.2f} s")
    s = app.scene
    assert [o.name for o in s.organs] == ["kidney_right", "kidney_left", "liver"]
    assert s.organ("kidney_right").hosts_tumor and s.skin is not None
    assert "from patient.seg.nrrd (slicer-seg-nrrd)" in s.description, s.description
    # The tumour lands where the CLI's import puts it: to_base · p within one voxel.
    err = np.linalg.norm(np.asarray(s.tumor.center_m) - base_point(s, BLOBS["tumour"][0]))
    assert err < SPACING_MM / 1000.0, err
    # The case folder: private, named by its content, nothing left pending.
    folder = s.base_dir
    assert folder.parent == app.uploads.root and folder.name.startswith("case-")
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700
    assert stat.S_IMODE(os.stat(app.uploads.root).st_mode) == 0o700
    assert pending_folders(app) == []
    # The page: what was imported, in a surgeon's words.
    msg = app.case.message.content
    for words in (
        "Imported patient.seg.nrrd (a 3D Slicer segmentation) in ",
        "Organs to avoid (3): right kidney (",
        "Tumour: the structure &#x27;tumour&#x27;, on the right kidney.",
        "Patient placed supine on the table",
        "Not in the segmentation, so not avoided: spleen, aorta, inferior vena cava",
    ):
        assert words in msg, (words, msg)
    # The ports: markers on the imported region (the paper's 175), the organ list.
    assert s.region.size == 175 and len(app.markers.keys) == 175
    assert np.count_nonzero(np.asarray(app.markers.handle.batched_scales)) == 175  # drawn
    assert set(app.organs.boxes) == {"kidney_right", "kidney_left", "liver"}
    # The same file again: the same folder (content-hashed), still one.
    n = len(case_folders(app))
    app.set_case(default_scene(), "back")
    assert app.case.receive("patient.seg.nrrd", data).job is not None
    wait_imported(app, "import of patient.seg.nrrd")
    assert app.scene.base_dir == folder and len(case_folders(app)) == n


def test_a_zipped_totalsegmentator_folder_without_a_body_mask_says_the_skin_is_a_hull(
    fresh, tmp_path
):
    app = fresh
    out = app.case.receive("ts_output.zip", zipped(ts_folder_entries(tmp_path)))
    assert out.job is not None, out.error
    wait_imported(app, "import of ts_output.zip")
    msg = app.case.message.content
    assert "from ts (totalsegmentator-folder)" in app.scene.description
    assert "(a TotalSegmentator output folder)" in msg
    assert "Check: no body mask (body_trunc, body or skin): the skin is the convex hull" in msg
    names = {o.name for o in app.scene.organs}
    assert names == {"kidney_right", "kidney_left", "liver", "colon", "vertebrae"}, names
    assert pending_folders(app) == []


def test_a_multilabel_nifti_uses_the_label_table_sent_before_it(fresh, tmp_path):
    """Without a table the TotalSegmentator classes name no tumour: the tumour step opens
    and says a table may be sent; with the table sent first, imported by its names."""
    app = fresh
    A, shape = _grid(SPACING_MM)
    m = _phantom(A, shape)
    labels = np.zeros(shape, dtype=np.uint8)
    table = {"1": "body", "2": "kidney_right", "3": "kidney_left", "4": "liver", "5": "tumor"}
    for value, name in table.items():
        labels[m["tumour" if name == "tumor" else name]] = int(value)
    data = nifti_bytes(labels, A, tmp_path)
    before, cases = app.scene, case_folders(app)
    assert app.case.receive("labels.nii.gz", data).job is not None
    assert app.wait_until(lambda: app.case.tumour.open, IMPORT_TIMEOUT_S)
    msg = app.case.message.content
    assert "labels.nii.gz has no tumour structure" in msg and "label-table JSON" in msg
    assert app.scene is before and case_folders(app) == cases
    # The page sends JSON files first: the table waits, the NIfTI uses it (the step and
    # its staged files are let go).
    out = app.case.receive("labels.json", json.dumps(table).encode())
    assert out.job is None and out.error == "", out.error
    assert not app.case.tumour.open
    assert "a label table of 5 structures" in app.case.message.content
    assert app.case.receive("labels.nii.gz", data).job is not None
    wait_imported(app, "import of labels.nii.gz")
    assert [o.name for o in app.scene.organs] == ["kidney_right", "kidney_left", "liver"]
    assert "(a multi-label NIfTI)" in app.case.message.content
    assert app.uploads.pending is None and pending_folders(app) == []


def test_a_zipped_folder_of_slicer_models_is_imported(fresh, tmp_path):
    import trimesh

    app = fresh
    lps = np.array([-1.0, -1.0, 1.0])
    entries = {}
    for name, (c, r) in BLOBS.items():
        mesh = trimesh.creation.icosphere(subdivisions=3)
        mesh.apply_scale(r)
        mesh.apply_translation(np.asarray(c) * lps)  # LPS mm, Slicer's default
        entries[f"models/{name}.stl"] = mesh.export(file_type="stl")
    body = trimesh.creation.cylinder(radius=1.0, height=400.0, sections=64)
    body.apply_scale([160.0, 110.0, 1.0])
    entries["models/skin.stl"] = body.export(file_type="stl")
    assert app.case.receive("models.zip", zipped(entries)).job is not None
    wait_imported(app, "import of models.zip")
    s = app.scene
    assert "(a folder of 3D Slicer models)" in app.case.message.content
    err = np.linalg.norm(np.asarray(s.tumor.center_m) - base_point(s, BLOBS["tumour"][0]))
    assert err < 1e-3, err


def test_an_import_that_ends_before_its_start_returns_keeps_its_refusal(fresh, monkeypatch):
    """A file the helper refuses at once can end before the upload's own call returns: its
    refusal must stay the page's message ("Importing it …" is said before, never after)."""
    app = fresh
    start = app.case.on_import

    def start_and_let_it_end(job, client):
        why = start(job, client)
        assert app.wait_until(
            lambda: "broken.seg.nrrd refused" in app.case.message.content, IMPORT_TIMEOUT_S
        ), app.case.message.content
        return why

    monkeypatch.setattr(app.case, "on_import", start_and_let_it_end)
    out = app.case.receive("broken.seg.nrrd", b"NRRD0004\nnot a header\n")
    assert out.job is not None and app.importer.running is None
    msg = app.case.message.content
    assert "broken.seg.nrrd refused" in msg and "Importing it" not in msg, msg


def test_bad_segmentations_are_refused_in_one_line_and_load_nothing(fresh, tmp_path):
    app = fresh
    before, cases = app.scene, case_folders(app)
    A, shape = _grid(SPACING_MM)

    def refused(name: str, data: bytes) -> str:
        app.case.show_message("", True)
        out = app.case.receive(name, data)
        if out.error:  # refused at the upload, before any import
            text = app.case.message.content
        else:
            assert out.job is not None
            text = wait_refused(app, name)
        assert app.scene is before and case_folders(app) == cases, text
        assert pending_folders(app) == [], pending_folders(app)
        assert text.count("refused") == 1 and "<br>" not in text, text
        assert str(app.uploads.root) not in text, text  # the upload's name, not our folder
        return text

    # (No tumour segment: the tumour step opens, tested below.) Two: keep one.
    t = refused("two.seg.nrrd", seg_nrrd_bytes(tmp_path, second="Lesion 2"))
    assert "two.seg.nrrd holds 2 structures named as a tumour (lesion_2, tumour): keep" in t, t
    # Not a segmentation at all (the importer's reader's own words).
    t = refused("broken.seg.nrrd", b"NRRD0004\nnot a header\n")
    assert "broken.seg.nrrd: not a readable NRRD file" in t, t
    # A probability map, not a mask (the importer's rule), named by its zip path.
    prob = np.random.default_rng(7).random(shape).astype(np.float32)  # seed 7
    entries = ts_folder_entries(tmp_path)
    entries["ts/liver.nii.gz"] = nifti_bytes(prob, A, tmp_path)
    t = refused("prob.zip", zipped(entries))
    assert "prob.zip: ts/liver.nii.gz" in t and "fractional" in t, t
    # Masks in two folders; more files than a segmentation zip may hold.
    two = {**ts_folder_entries(tmp_path, "a/"), "b/spleen.nii.gz": entries["ts/tumour.nii.gz"]}
    t = refused("two.zip", zipped(two))
    assert "two.zip holds NIfTI masks in 2 folders (a, b): zip one TotalSegmentator" in t, t
    many = {f"ts/m{k}.nii.gz": b"x" for k in range(MAX_SEGMENTATION_FILES + 1)}
    t = refused("many.zip", zipped(many))
    assert f"more than a segmentation zip may ({MAX_SEGMENTATION_FILES})" in t, t
    # Over the volume size limit: refused before it is sent.
    why = upload_refusal("huge.nii.gz", MAX_VOLUME_BYTES + 1)
    assert why.startswith("huge.nii.gz is 200.0 MiB, more than the command line's limit"), why


#: A PNG file's first bytes (a real PNG header and an IHDR chunk): a file renamed
#: ``x.nii.gz`` that is not a NIfTI file (issue 18 §7).
PNG_BYTES = (
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x10\x00\x00\x00\x10\x08\x02"
    b"\x00\x00\x00\x90\x91h6" + bytes(64)
)


def _cli_import_error(path: Path, tmp: Path, capsys) -> str:
    """The command line's one ``error:`` line for importing ``path`` (with a tumour given,
    as the page finds one), the path replaced by the file's name."""
    from portopt_core.cli import main

    capsys.readouterr()
    code = main(["import", "segmentation", str(path), "--out", str(tmp / "cli-out"),
                 "--tumor", "tumour"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.startswith("error: ") and "\n" not in err, (code, err)
    return err.removeprefix("error: ").replace(str(path), path.name)


def test_a_png_named_nii_gz_is_described_as_the_cli_describes_it(tmp_path, capsys):
    """The helper's import of a staged PNG renamed .nii.gz (no app): the CLI's words,
    never TotalSegmentator's class list (the page once said "adrenal_gland_left, ...
    (117 in all)"); also a TotalSegmentator zip holding such a file."""
    from portopt_app.import_case import ImportJob, run_import, structure_names

    from portopt_core.errors import InputError

    path = tmp_path / "x.nii.gz"
    path.write_bytes(PNG_BYTES)
    cli = _cli_import_error(path, tmp_path, capsys)
    assert cli.startswith("x.nii.gz: not a readable NIfTI file ("), cli
    work = tmp_path / "work"
    work.mkdir()
    staged = work / "staged.nii.gz"
    staged.write_bytes(PNG_BYTES)
    report = run_import(ImportJob(source=staged, work=work, upload="x.nii.gz"))
    assert report == {"error": cli}, report
    with pytest.raises(InputError, match="not a readable NIfTI file"):
        structure_names(staged, "multilabel-nifti", None)
    # A folder of masks with one PNG among them: refused by that file's name.
    folder = tmp_path / "ts"
    folder.mkdir()
    for name, data in ts_folder_entries(tmp_path, "").items():
        (folder / name).write_bytes(data)
    (folder / "spleen.nii.gz").write_bytes(PNG_BYTES)
    with pytest.raises(InputError, match=r"spleen\.nii\.gz: not a readable NIfTI file"):
        structure_names(folder, "totalsegmentator-folder", None)


def test_a_png_named_nii_gz_uploaded_is_refused_in_the_cli_words(fresh, tmp_path, capsys):
    app = fresh
    before = app.scene
    path = tmp_path / "x.nii.gz"
    path.write_bytes(PNG_BYTES)
    cli = _cli_import_error(path, tmp_path, capsys)
    out = app.case.receive("x.nii.gz", PNG_BYTES)
    text = app.case.message.content if out.error else wait_refused(app, "x.nii.gz")
    assert cli in text, (cli, text)
    assert "in all" not in text and "adrenal" not in text and "tumour" not in text, text
    assert app.scene is before and pending_folders(app) == []


def test_a_second_import_while_one_runs_is_refused_and_the_first_completes(fresh, tmp_path):
    app = fresh
    data = seg_nrrd_bytes(tmp_path)
    assert app.case.receive("first.seg.nrrd", data).job is not None
    app.case.receive("second.seg.nrrd", data)
    assert (
        "second.seg.nrrd not imported: an import of first.seg.nrrd is running"
        in app.case.message.content
    )
    wait_imported(app, "import of first.seg.nrrd")
    assert pending_folders(app) == []


# ========================================================================== browser
def choose_file(page, path: Path) -> None:
    """Upload ``path`` through the Case panel's own button and the browser's file chooser."""
    upload = button(page, "Load scene JSON")
    if not upload.is_visible():
        page.get_by_text("Case", exact=True).first.click()
    upload.wait_for(timeout=STATE_TIMEOUT_MS)
    with page.expect_file_chooser() as chooser:
        upload.click()
    chooser.value.set_files(str(path))


@pytest.fixture
def watched():
    yield
    ERRORS.check()


@needs_chromium
@pytest.mark.browser
def test_a_seg_nrrd_chosen_in_the_page_is_imported_and_shown(fresh, browser, tmp_path, watched):
    """Through the page's own upload button: the imported organs in the legend and the
    Organs folder, the report in the Case folder, the markers on the new region."""
    app = fresh
    page = open_ready_tab(browser, app, ERRORS, clients=1, width=1280, height=800)
    try:
        path = tmp_path / "patient.seg.nrrd"
        path.write_bytes(seg_nrrd_bytes(tmp_path))
        choose_file(page, path)
        wait_imported(app, "import of patient.seg.nrrd")
        page.get_by_text("Imported patient.seg.nrrd (a 3D Slicer segmentation)").first.wait_for(
            timeout=STATE_TIMEOUT_MS
        )
        page.get_by_text("Organs to avoid (3): right kidney").first.wait_for(
            timeout=STATE_TIMEOUT_MS
        )
        legend = page.locator(".portopt-legend").first
        legend.wait_for(timeout=STATE_TIMEOUT_MS)
        page.wait_for_function(
            "() => [...document.querySelectorAll('.portopt-legend')]"
            ".some(e => e.textContent.includes('liver'))",
            timeout=STATE_TIMEOUT_MS,
        )
        text = legend.text_content()
        assert "right kidney" in text and "left kidney" in text and "liver" in text, text
        assert page.get_by_label("right kidney · mesh", exact=True).count() == 1
        # The imported kidneys are drawn where they are (a sphere case's organ replaced by
        # a mesh under the same name once kept the sphere's position in the page).
        from portopt_app.anatomy_view import organ_colours
        from portopt_app.markers import project
        from test_app_mesh import canvas_image, chroma, look_at

        app.case_view.set_skin_opacity(0.0)
        try:
            i = 1  # the left kidney (the tumour lies on the right one's anterior face)
            c = np.asarray(app.scene.organs[i].center_m)
            look_at(app, c, c + np.array([0.0, -0.05, 0.30]))
            wait_canvas_settled(page, app)  # the skin hidden and the view from there drawn
            img = canvas_image(page)
            cam = next(iter(app.server.get_clients().values())).camera
            box = page.locator("canvas[data-engine]").bounding_box()
            u, v = project(c, cam)
            u1, v1 = project(c + np.array([0.012, 0.0, 0.0]), cam)  # 12 mm: inside it
            r_px = np.hypot((u1 - u) * box["width"], (v1 - v) * box["height"])
            yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
            px = img[(xx - u * box["width"]) ** 2 + (yy - v * box["height"]) ** 2 <= r_px**2]
            ref = chroma(np.asarray(organ_colours(app.scene)))
            near = np.argmin(np.linalg.norm(chroma(px)[:, None] - ref[None], axis=2), axis=1)
            share = float(np.mean(near == i))
            print(f"left kidney's colour round its centre: {share:.2f} of {len(px)} pixels")
            assert share > 0.8, share
        finally:
            app.case_view.set_skin_opacity(app.skin.value)
        # The markers sent to the page stand on the imported region's ports.
        from portopt_core.sim.task_plan import port_geometry

        s = app.scene
        pos = np.asarray(app.markers.drawn_positions, dtype=float)
        assert len(pos) == s.region.size == len(app.markers.keys)
        k = app.markers.keys[len(app.markers.keys) // 2]
        g = port_geometry(s, *k)
        i = app.markers.keys.index(k)
        assert np.linalg.norm(pos[i] - g.position_m) < 0.01
    finally:
        page.context.close()


@needs_chromium
@pytest.mark.browser
def test_a_png_named_nii_gz_chosen_in_the_page_is_refused_in_the_cli_words(
    fresh, browser, tmp_path, watched, capsys
):
    """Through the page's file chooser: the Case panel says what the CLI says."""
    app = fresh
    path = tmp_path / "x.nii.gz"
    path.write_bytes(PNG_BYTES)
    cli = _cli_import_error(path, tmp_path, capsys)
    page = open_ready_tab(browser, app, ERRORS, clients=1, width=1280, height=800)
    try:
        choose_file(page, path)
        wait_refused(app, "x.nii.gz")
        page.get_by_text(cli, exact=False).first.wait_for(timeout=STATE_TIMEOUT_MS)
        body = page.locator("body").text_content()
        assert "(117 in all)" not in body and "adrenal" not in body, body
    finally:
        page.context.close()


# ===================================================================== the tumour step
def _cli_case(path: Path, out: Path, centre, radius: float) -> dict:
    from portopt_core.cli import main

    code = main(["import", "segmentation", str(path), "--out", str(out), "--tumor-center",
                 *(f"{v:g}" for v in centre), "--tumor-radius", f"{radius:g}"])  # fmt: skip
    assert code == 0
    return json.loads((out / "scene.json").read_text())


def _without_created(doc: dict) -> dict:
    return {k: v for k, v in doc.items() if k != "created"}


class _Click:
    client = None


def test_an_upload_with_no_tumour_places_it_in_the_page_as_the_cli_would(fresh, tmp_path):
    """TotalSegmentator gives no tumour: the upload opens "Place the tumour" (organs drawn,
    the inputs in RAS mm), a refusal changes nothing, and the case placed equals the CLI's
    ``--tumor-center … --tumor-radius …`` import of the same file."""
    from portopt_app.tumour_step import ras_mm_to_base

    app = fresh
    before = app.scene
    data = seg_nrrd_bytes(tmp_path, tumour=None)
    out = app.case.receive("plain.seg.nrrd", data)
    assert out.job is not None and not out.error
    step = app.case.tumour
    assert app.wait_until(lambda: step.open, IMPORT_TIMEOUT_S), app.case.message.content
    assert app.scene is before  # nothing loaded yet
    assert "has no tumour structure: place the tumour" in app.case.message.content
    pv = step.preview
    assert sorted(pv.organs) == ["kidney_left", "kidney_right", "liver"]
    assert step.organ.value == "kidney_right" and step.folder.visible
    # Choosing an organ puts the centre at its centroid (RAS mm): the liver's blob centre.
    step.organ.value = "liver"
    assert app.wait_until(
        lambda: abs(step.r.value - BLOBS["liver"][0][0]) < SPACING_MM, STATE_TIMEOUT_S
    )
    c, _r, _o = step.values()
    assert np.linalg.norm(np.subtract(c, BLOBS["liver"][0])) < SPACING_MM, c
    # A click straight down (base −z) onto the liver's top: the point is on its surface,
    # at R and S of its centre, A = its centre's + its anterior semi-axis (a known place).
    (cr, ca, cs), (_sr, sa, _ss) = BLOBS["liver"]
    top = ras_mm_to_base([cr, ca + sa, cs], pv.to_base)
    assert step.pick(top + np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, -1.0])) == ""
    c, _r, organ = step.values()
    assert organ == "liver"
    assert np.linalg.norm(np.subtract(c, [cr, ca + sa, cs])) < SPACING_MM, c
    # A click on no organ changes nothing.
    why = step.pick(top + np.array([0.0, 0.0, 0.3]), np.array([0.0, 0.0, 1.0]))
    assert why.startswith("the click is on no organ") and step.values()[0] == c
    # Bad radii: one line, nothing imported.
    for bad in (0.0, 60.0):
        step.radius.value = bad
        step._clicked(_Click())
        said = html.unescape(app.case.message.content)
        assert f"Not placed: --tumor-radius must be > 0 and <= 50 mm, got {bad:g}." in said
        assert app.importer.running is None and app.scene is before
    # A centre outside the body: the importer's refusal, the step stays for a correction.
    step.r.value, step.a.value, step.s.value = 400.0, 0.0, 0.0
    step.radius.value = 14.0
    step._clicked(_Click())
    text = wait_refused(app, "plain.seg.nrrd")
    assert text.count("refused") == 1 and app.scene is before and step.open, text
    # The tumour where the CLI would put it: the same case as the CLI's.
    centre, radius = BLOBS["tumour"][0], 14.0
    step.r.value, step.a.value, step.s.value = centre
    step.radius.value = radius
    step._clicked(_Click())
    wait_imported(app, "import of plain.seg.nrrd")
    assert not step.open and not step.folder.visible
    page_doc = json.loads((app.scene.base_dir / "scene.json").read_text())
    path = tmp_path / "plain.seg.nrrd"
    path.write_bytes(data)
    cli_doc = _cli_case(path, tmp_path / "cli", centre, radius)
    assert _without_created(page_doc) == _without_created(cli_doc)
    assert "placed in the page at R 55.0, A -2.0, S 25.0 mm" in app.case.message.content
    assert pending_folders(app) == []


@needs_chromium
def test_the_tumour_step_says_open_only_once_it_is_drawn_and_shown(fresh, monkeypatch):
    """Whoever waits on ``step.open`` (the page, a test) must find the folder shown and the
    organs drawn: open is set last in show(), and cleared last in close(). The landing CI
    once saw open with the folder still hidden."""
    import trimesh
    from portopt_app.tumour_step import Preview

    step = fresh.case.tumour
    step.close()
    seen: list[tuple[bool, bool]] = []
    scene = step.server.scene
    real = scene.add_mesh_simple

    def spy(*args, **kwargs):  # the real call, noting what a waiter would see meanwhile
        seen.append((step.open, step.folder.visible))
        return real(*args, **kwargs)

    monkeypatch.setattr(scene, "add_mesh_simple", spy)
    organs = {"liver": trimesh.creation.icosphere(radius=0.05), "spleen": trimesh.creation.box()}
    step.show(Preview(organs, np.eye(4), "spy.seg.nrrd"))
    try:
        assert seen == [(False, False), (False, False)]
        assert step.open and step.folder.visible and step.organ.value == "liver"
    finally:
        monkeypatch.undo()
        step.close()
    assert not step.open and not step.folder.visible


@pytest.mark.browser
def test_the_tumour_is_placed_in_the_page_by_a_click_on_an_organ(fresh, browser, tmp_path, watched):
    """The whole path in the page: a segmentation with no tumour chosen in the file
    chooser, the step's inputs by their labels, a click on the liver in the 3D view fills
    the centre, the radius typed, Place tumour, and the case imported."""
    from portopt_app.markers import project
    from portopt_app.tumour_step import LABEL_A, LABEL_ORGAN, LABEL_R, LABEL_RADIUS, LABEL_S
    from test_app_mesh import look_at

    app = fresh
    page = open_ready_tab(browser, app, ERRORS, clients=1, width=1280, height=800)
    try:
        path = tmp_path / "ts_plain.seg.nrrd"
        path.write_bytes(seg_nrrd_bytes(tmp_path, tumour=None))
        choose_file(page, path)
        page.get_by_text("Place the tumour", exact=True).first.wait_for(timeout=120_000)
        for label in (LABEL_ORGAN, LABEL_R, LABEL_A, LABEL_S, LABEL_RADIUS):
            page.get_by_label(label, exact=True).first.wait_for(timeout=STATE_TIMEOUT_MS)
        # Click the liver's top in the canvas, seen from above.
        step = app.case.tumour
        assert app.wait_until(lambda: step.open, STATE_TIMEOUT_S)  # its preview is set
        (cr, ca, cs), (_sr, sa, _ss) = BLOBS["liver"]
        from portopt_app.tumour_step import ras_mm_to_base

        top = ras_mm_to_base([cr, ca + sa, cs], step.preview.to_base)
        app.case_view.set_skin_opacity(0.0)
        look_at(app, top, top + np.array([0.0, -0.05, 0.45]))
        wait_canvas_settled(page, app)  # the page has the camera and has drawn the view
        cam = next(iter(app.server.get_clients().values())).camera
        u, v = project(top, cam)
        box = page.locator("canvas[data-engine]").bounding_box()
        page.mouse.click(box["x"] + u * box["width"], box["y"] + v * box["height"])
        assert app.wait_until(lambda: step.organ.value == "liver", STATE_TIMEOUT_S), step.values()
        field = page.get_by_label(LABEL_S, exact=True).first
        page.wait_for_function(
            "([el, want]) => Math.abs(parseFloat(el.value) - want) < 8",
            arg=[field.element_handle(), cs],
            timeout=STATE_TIMEOUT_MS,
        )
        c, _r, _o = step.values()
        assert np.linalg.norm(np.subtract(c, [cr, ca + sa, cs])) < 2 * SPACING_MM, c
        page.get_by_text("Place the tumour", exact=True).first.scroll_into_view_if_needed()
        page.screenshot(path="/tmp/portopt_tumour_step.png")
        radius = page.get_by_label(LABEL_RADIUS, exact=True).first
        radius.fill("12")
        radius.press("Enter")
        assert app.wait_until(lambda: step.radius.value == 12.0, STATE_TIMEOUT_S)
        page.get_by_role("button", name="Place tumour").first.click()
        wait_imported(app, "import of ts_plain.seg.nrrd")
        page.get_by_text("placed in the page at R").first.wait_for(timeout=STATE_TIMEOUT_MS)
        assert not step.open
        page.screenshot(path="/tmp/portopt_tumour_placed.png")
    finally:
        app.case_view.set_skin_opacity(app.skin.value)
        page.context.close()


def test_a_zip_with_its_ct_and_a_registration_is_imported_as_the_cli_would(fresh, tmp_path):
    """The page's import takes what the CLI takes (issue 18 §2): a zipped TotalSegmentator
    folder with the CT it was made from (``ct.nii.gz``: --ct) and a ``{"to_base": …}``
    JSON (--to-base) gives the case ``portopt import segmentation … --ct … --to-base …``
    writes; a CT or a registration sent alone before the segmentation is held for it."""
    from test_imaging_ct import _grid as ct_grid
    from test_imaging_ct import _save_ct, _seg_folder

    from portopt_core.cli import main

    app = fresh
    seg = _seg_folder(tmp_path / "ts", *ct_grid(8.0))
    ct = _save_ct(tmp_path / "ct.nii.gz", *ct_grid(6.0))
    T = [[0.0, -1.0, 0.0, 0.40], [1.0, 0.0, 0.0, -0.20], [0.0, 0.0, 1.0, 0.05], [0, 0, 0, 1.0]]
    reg = tmp_path / "registration.json"
    reg.write_text(json.dumps({"to_base": T}))
    entries = {f"ts/{p.name}": p.read_bytes() for p in sorted(seg.iterdir())}
    entries["ct.nii.gz"] = ct.read_bytes()
    entries["registration.json"] = reg.read_bytes()
    out = app.case.receive("ts_output.zip", zipped(entries))
    assert out.job is not None and out.job.ct is not None and out.job.to_base is not None
    wait_imported(app, "import of ts_output.zip")
    msg = app.case.message.content
    assert "Skin and table from the CT ts_output.zip: ct.nii.gz" in msg, msg
    assert "placed by the registration ts_output.zip: registration.json" in msg, msg
    page_doc = json.loads((app.scene.base_dir / "scene.json").read_text())
    cli_out = tmp_path / "cli"
    code = main(["import", "segmentation", str(seg), "--tumor", "tumour", "--ct", str(ct),
                 "--to-base", str(reg), "--out", str(cli_out)])  # fmt: skip
    assert code == 0
    cli_doc = json.loads((cli_out / "scene.json").read_text())
    # The description names the inputs as each saw them (the zip's folder, the file).
    for doc in (page_doc, cli_doc):
        doc.pop("description", None)
        doc.pop("name", None)
    assert page_doc == cli_doc
    assert "table" in page_doc and page_doc["frame"]["to_base"] == T
    # Sent one by one (the uploads' own staging, no import started): the CT and the
    # registration wait for the segmentation, which takes them.
    up = app.uploads
    out = up.receive("ct.nii.gz", ct.read_bytes())
    assert out.job is None and "the CT (the command line's --ct)" in out.note
    out = up.receive("registration.json", reg.read_bytes())
    assert out.job is None and "a registration (the command line's --to-base)" in out.note
    out = up.receive("patient.seg.nrrd", seg_nrrd_bytes(tmp_path))
    assert out.job is not None and out.job.ct is not None and out.job.ct.is_file()
    assert out.job.ct_source == "ct.nii.gz" and out.job.to_base_source == "registration.json"
    assert np.allclose(out.job.to_base, T)
    up.drop_job(out.job)
    assert pending_folders(app) == []
