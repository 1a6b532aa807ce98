"""The app on a portopt.scene/2 case: mesh organs, a skin mesh, uploads with meshes.

A small /2 case is built in a temp folder (issue 10 §5): two icosphere kidneys as STL
mesh organs (the right one hosts the tumour), one sphere organ, and a tessellated torso
cylinder as the skin. First the logic on a real viser server (what is sent to the page,
markers and region on the skin, moves, hides, uploads and their refusals, stored cases
whose meshes changed), then the page in real headless Chromium: the organs drawn in
their colours, the legend, hiding one, dragging a mesh organ with the mouse, uploads
through the file chooser. Every browser test fails on a page or console error.
"""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import stat
import subprocess
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
import viser
from browser_util import (  # noqa: E402
    HAVE_CHROMIUM,
    STATE_TIMEOUT_MS,
    STATE_TIMEOUT_S,
    PageErrors,
    button,
    open_ready_tab,
    start_app,
    wait_canvas_settled,
    wait_for,
    zipped,
)
from portopt_app.anatomy_view import MIN_COLOUR_DISTANCE, PALETTE, organ_colours
from portopt_app.markers import LIFT_M
from portopt_app.region import PATCH_LIFT_M
from portopt_app.upload import MAX_UPLOAD_FILES

from portopt_core.case.io import default_scene, load_scene
from portopt_core.case.meshes import MAX_MESH_BYTES

ROOT = Path(__file__).resolve().parent.parent
needs_chromium = pytest.mark.skipif(not HAVE_CHROMIUM, reason="needs /usr/bin/chromium")
ERRORS = PageErrors()
#: The case's 12-port region: z −5…5 cm, α 150…180°.
REGION = dict(
    z_min_m=-0.05, z_max_m=0.05, z_step_m=0.05, alpha_min_deg=150.0, alpha_max_deg=180.0,
    alpha_step_deg=10.0,
)  # fmt: skip
KIDNEY_RADIUS_M = 0.045
SKIN_RADIUS_M = 0.115


def build_case(folder: Path, *, skin: trimesh.Trimesh | None = None) -> Path:
    """Write the test case into ``folder``; returns its scene.json (meshes beside it)."""
    folder.mkdir(parents=True, exist_ok=True)
    base = default_scene().to_dict()
    t = base["torso"]
    if skin is None:
        skin = trimesh.creation.cylinder(radius=SKIN_RADIUS_M, height=0.56, sections=96)
        skin.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))
        skin.apply_translation(t["center_m"])
    skin.export(folder / "skin.stl")
    organs = []
    for o in base["organs"]:  # the default case's kidneys, as meshes
        ico = trimesh.creation.icosphere(subdivisions=3, radius=KIDNEY_RADIUS_M)
        ico.apply_translation(o["center_m"])
        ico.export(folder / f"{o['name']}.stl")
        organs.append({"name": o["name"], "mesh": f"{o['name']}.stl", "field_extent_m": 0.05})
    organs[0]["hosts_tumor"] = True
    organs.append({"name": "gallbladder", "center_m": [0.56, 0.08, 0.12], "radius_m": 0.02})
    doc = {**base, "schema": "portopt.scene/2", "name": "mesh test", "skin": {"mesh": "skin.stl"}}
    doc["organs"] = organs
    doc["region"] = dict(REGION)
    (folder / "scene.json").write_text(json.dumps(doc, indent=2))
    return folder / "scene.json"


def case_files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def cli_error(scene_file: Path) -> str:
    """The one line ``portopt scene --check`` prints for a bad case (without "error: ")."""
    out = subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "scene", "--check", str(scene_file)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, out.stderr
    return lines[0].removeprefix("error: ")


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory) -> Path:
    return build_case(tmp_path_factory.mktemp("case") / "mesh_case").parent


@pytest.fixture(scope="module")
def app(case_dir, tmp_path_factory):
    a = start_app(
        tmp_path_factory.mktemp("store") / "runs.db", scene=load_scene(case_dir / "scene.json")
    )
    assert a.wait_until(lambda: "reachable" in a.case.reach.content, 300), a.case.reach.content
    yield a
    a.stop()


@pytest.fixture
def fresh(app, case_dir):
    """The app back on the test case, every organ shown, the drag handles off."""
    scene = load_scene(case_dir / "scene.json")
    if app.scene != scene:
        app.set_case(scene, "reset for the test")
    for name in list(app.organs.hidden):
        app.organs.set_visible(name, True)
    app.case.drag.value = False
    return app


def skin_mesh(scene) -> trimesh.Trimesh:
    return trimesh.Trimesh(scene.skin.data.vertices, scene.skin.data.faces, process=False)


def distance_to(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Unsigned distance [m] from points to the mesh (trimesh's exact closest point: an
    independent check of the engine's Embree ray caster)."""
    _closest, dist, _tri = trimesh.proximity.closest_point(mesh, np.asarray(points, dtype=float))
    return np.asarray(dist)


# ============================================================================ logic
def test_organ_colours_are_distinct_for_sixteen_organs_and_anatomical_by_name(case_dir):
    scene = load_scene(case_dir / "scene.json")
    colours = organ_colours(scene)
    assert colours[0] == (196, 98, 78) and colours[1] == (232, 152, 72)  # the kidneys
    # Sixteen organs (the most a scene holds), all but one of unknown names: sixteen
    # distinct colours.
    sphere = scene.organs[2]
    organs = [scene.organs[0]] + [
        type(sphere)(f"organ_{k}", sphere.center_m, 0.01, f"organs[{k}]") for k in range(15)
    ]
    many = organ_colours(SimpleNamespace(organs=organs))
    d = [math.dist(a, b) for i, a in enumerate(many) for b in many[i + 1 :]]
    assert len(set(many)) == 16 and min(d) >= MIN_COLOUR_DISTANCE, min(d)
    assert set(many[1:]) <= set(PALETTE)


def test_mesh_organs_and_the_skin_are_sent_with_their_triangles(fresh, case_dir):
    app = fresh
    view = app.case_view
    scene = app.scene
    for i, o in enumerate(scene.organs):
        node = view.organ_handles[2 * i]
        if o.name == "gallbladder":
            assert isinstance(node, viser.IcosphereHandle)
            continue
        assert isinstance(node, viser.MeshHandle), o.name
        # The node holds the file's triangles (trimesh reads the file independently;
        # merged vertices, as the engine reads STL).
        ref = trimesh.load(case_dir / o.mesh, force="mesh")
        ref.merge_vertices()
        assert len(node.vertices) == len(ref.vertices) == 642, (o.name, len(node.vertices))
        assert len(node.faces) == len(ref.faces) == 1280
        assert np.allclose(np.sort(node.vertices, axis=0), np.sort(ref.vertices, axis=0), atol=1e-6)
    skin = view.skin_handle
    ref = trimesh.load(case_dir / "skin.stl", force="mesh")
    ref.merge_vertices()
    assert skin is not None and len(skin.vertices) == len(ref.vertices) == 2 * 96 + 2
    assert 0.0 < skin.opacity < 1.0
    # The generic human is not drawn around a patient's own skin; the legend and the
    # organ list name every organ.
    assert view.body_handles == []
    from portopt_app.server import legend_html

    text = legend_html(2, scene)
    for label in ("right kidney", "left kidney", "gallbladder (sphere δ)"):
        assert label in text
    assert sorted(app.organs.boxes) == sorted(o.name for o in scene.organs)
    assert app.organs.boxes["kidney_left"].label == "left kidney · mesh"
    assert app.organs.boxes["gallbladder"].label == "gallbladder · sphere"


def test_markers_and_the_region_lie_on_the_skin(fresh):
    app = fresh
    scene = app.scene
    mesh = skin_mesh(scene)
    pos = np.asarray(app.markers.drawn_positions, dtype=float)
    normals = app.markers.normals
    assert len(pos) == scene.region.size == 12
    # Each disc stands on its port: its centre minus the documented lift along the
    # normal lies on the skin (< 1 mm), and the port is the engine's own.
    foot = pos - LIFT_M * normals
    assert distance_to(mesh, foot).max() < 1e-3, distance_to(mesh, foot).max()
    from portopt_core.sim.task_plan import port_geometry

    for k, p, n in zip(app.markers.keys, foot, normals, strict=True):
        g = port_geometry(scene, *k)
        assert np.allclose(p, g.position_m, atol=1e-6) and np.allclose(n, g.normal, atol=1e-9)
        # On this skin (a 96-sided cylinder of radius 11.5 cm) the port is 11.5 cm out.
        _z, radial = scene.torso.axial_radial(p)
        assert abs(radial - SKIN_RADIUS_M) < 1e-3
    # The region's patch is drawn on the skin too (0.8 mm above it), not on the 11 cm
    # cylinder 5 mm inside it.
    V = np.asarray(app.region.patch.vertices, dtype=float)
    F = np.asarray(app.region.patch.faces)
    used = V[np.unique(F)]
    dist = distance_to(mesh, used)
    assert len(used) > 50 and dist.max() < PATCH_LIFT_M + 0.5e-3, dist.max()
    # And the rings of a selected port.
    k = app.markers.keys[5]
    app.markers.mark("selected", scene, k)
    ring = app.markers._rings["selected"]
    assert distance_to(mesh, np.asarray(ring.position)[None])[0] < 3e-3
    app.markers.mark("selected", scene, None)


def test_moving_a_mesh_organ_makes_a_new_case_and_sends_no_triangles(fresh):
    app = fresh
    before = app.scene
    node = app.case_view.organ_handles[2]  # kidney_left's mesh node
    sent = []
    original = app.server.scene.add_mesh_simple

    def counting(*args, **kwargs):
        sent.append(args[0] if args else kwargs.get("name"))
        return original(*args, **kwargs)

    app.server.scene.add_mesh_simple = counting
    try:
        o = before.organs[1]
        target = o.center_m + np.array([0.0, 0.01, 0.0])
        app.case.handles[1].position = tuple(target)  # where a drag leaves the handle
        app.case._dragged(1)
    finally:
        del app.server.scene.add_mesh_simple
    moved = app.scene.organs[1]
    assert moved is not o and np.allclose(moved.center_m, target, atol=1e-9)
    assert np.allclose(moved.offset_m, o.offset_m + (target - o.center_m))
    assert moved.data is o.data  # MeshOrgan.moved: the file is not read again
    assert app.scene.hash() != before.hash()
    # The same node, moved: no triangles sent again (the tumour's plane disc and the
    # region patch are the only meshes re-added).
    assert app.case_view.organ_handles[2] is node
    assert np.allclose(node.position, moved.offset_m)
    assert not [n for n in sent if n.startswith("/case/organs")], sent
    assert "left kidney moved by (0.0, 10.0, 0.0) mm" in app.case.message.content
    # The reach check reruns for the new case (its hash differs) and reports.
    assert app.wait_until(lambda: "reachable" in app.case.reach.content, 120)
    assert app._reach_hash != "" and len(app._reach) == app.scene.region.size


def test_a_mesh_organ_dragged_out_of_the_skin_snaps_back_with_a_plain_reason(fresh):
    app = fresh
    o = app.scene.organs[1]
    app.case.handles[1].position = tuple(o.center_m + np.array([0.5, 0.0, 0.0]))
    app.case._dragged(1)
    assert app.scene.organs[1] == o
    assert np.allclose(app.case.handles[1].position, o.center_m)
    text = app.case.message.content
    assert "left kidney would lie outside the patient&#x27;s skin" in text, text
    assert "It is back where it was." in text


def test_hiding_an_organ_hides_its_node_label_and_drag_handle(fresh):
    app = fresh
    app.case.drag.value = True
    app.organs.set_visible("kidney_right", False)
    assert not app.case_view.organ_handles[0].visible
    assert not app.case_view.organ_handles[1].visible  # its label
    assert not app.case.handles[0].visible and app.case.handles[1].visible
    assert "hidden" in app.organs.table.content
    # An edit keeps it hidden (display only; the case is the same organ).
    app.case._try(("organs", 1, "offset_m"), [0.0, 0.002, 0.0], "test")
    assert not app.case_view.organ_handles[0].visible
    app.organs.set_visible("kidney_right", True)
    assert app.case_view.organ_handles[0].visible and app.case.handles[0].visible


def test_a_zip_of_the_case_loads_into_a_private_folder_and_the_same_zip_reuses_it(fresh, case_dir):
    app = fresh
    files = case_files(case_dir)
    out = app.case.receive("case.zip", zipped({f"case/{n}": b for n, b in files.items()}))
    assert out.error == "" and out.scene is not None, out.error
    s = app.scene
    assert s.name == "mesh test" and s == out.scene
    folder = s.base_dir.parent  # the zip held the folder "case/"
    assert s.base_dir.name == "case"
    assert folder.parent == app.uploads.root and folder.name.startswith("case-")
    assert stat.S_IMODE(os.stat(app.uploads.root).st_mode) == 0o700
    # The store keeps absolute paths into that folder, with each file's sha256.
    doc = s.to_dict()
    assert doc["skin"]["mesh"] == str(folder / "case" / "skin.stl")
    assert doc["organs"][1]["sha256"] == s.organs[1].data.sha256
    assert "Case loaded from case.zip" in app.case.message.content
    again = app.case.receive("case.zip", zipped({f"case/{n}": b for n, b in files.items()}))
    assert again.scene.base_dir.parent == folder
    assert [p.name for p in app.uploads.root.iterdir() if p.name.startswith(".pending")] == []


def test_a_zip_without_a_mesh_says_what_the_command_line_says_and_keeps_the_case(
    fresh, case_dir, tmp_path
):
    app = fresh
    before = app.scene
    files = case_files(case_dir)
    del files["kidney_left.stl"]
    partial = tmp_path / "partial"
    partial.mkdir()
    for n, b in files.items():
        (partial / n).write_bytes(b)
    want = cli_error(partial / "scene.json")
    assert want.startswith("organs[1].mesh kidney_left.stl: no such file")
    out = app.case.receive("case.zip", zipped(files))
    assert out.error == want
    assert app.scene is before
    assert html_text(app.case.message.content) == (
        f"⚠ case.zip refused: {want} Nothing was changed: the case on screen stays."
    )
    # Nothing of the refused zip stays on disk.
    assert not [p for p in app.uploads.root.iterdir() if p.name.startswith(".pending")]


def html_text(content: str) -> str:
    import html
    import re

    return html.unescape(re.sub(r"<[^>]+>", "", content)).strip()


@pytest.mark.parametrize(
    ("entry", "why"),
    [
        ("../x.stl", "it holds '..'"),
        ("/etc/x.stl", "it holds an absolute path"),
        ("C:/x.stl", "it holds an absolute path"),
        ("a\\..\\x.stl", "it holds a backslash"),
    ],
)
def test_a_zip_entry_that_leaves_the_case_is_refused(fresh, case_dir, entry, why):
    app = fresh
    before = app.scene
    files = {**case_files(case_dir), entry: b"solid x\nendsolid x\n"}
    out = app.case.receive("case.zip", zipped(files))
    assert out.error.startswith(f"case.zip: entry {entry} is refused: {why}"), out.error
    assert app.scene is before
    root = app.uploads.root
    assert not (root.parent / "x.stl").exists() and not list(root.rglob("x.stl"))


def test_hostile_zips_are_refused_by_name(fresh, case_dir, tmp_path):
    app = fresh
    files = case_files(case_dir)
    # A symbolic link entry.
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for n, b in files.items():
            zf.writestr(n, b)
        link = zipfile.ZipInfo("liver.stl")
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(link, "/etc/passwd")
    assert (
        "entry liver.stl is a symbolic link: refused"
        in app.case.receive("l.zip", buf.getvalue()).error
    )
    # More files than a case holds.
    many = {**files, **{f"m{k}.stl": b"x" for k in range(MAX_UPLOAD_FILES)}}
    assert (
        f"more than a case has ({MAX_UPLOAD_FILES}" in app.case.receive("m.zip", zipped(many)).error
    )
    # A mesh over the command line's 50 MiB (zeros: the zip itself is small).
    big = zipped({**files, "kidney_left.stl": bytes(MAX_MESH_BYTES + 1)})
    assert len(big) < 2**20
    err = app.case.receive("big.zip", big).error
    assert (
        err
        == "big.zip: entry kidney_left.stl is 50 MiB, more than the command line's limit (50 MiB)"
    )
    # Not a zip; a scene whose mesh path leaves the case; another kind of file.
    assert app.case.receive("n.zip", b"PK not really").error.startswith("n.zip is not a zip file")
    doc = json.loads(files["scene.json"])
    doc["organs"][1]["mesh"] = "../kidney_left.stl"
    out = app.case.receive("up.zip", zipped({**files, "scene.json": json.dumps(doc).encode()}))
    assert out.error.startswith("organs[1].mesh ../kidney_left.stl is refused: it holds '..'")
    assert app.case.receive("notes.txt", b"hello").error.startswith("notes.txt: not a scene")
    assert app.scene == load_scene(case_dir / "scene.json")


def test_several_files_make_one_case_in_any_order(fresh, case_dir):
    app = fresh
    up = app.case
    files = case_files(case_dir)
    before = app.scene
    out = up.receive("kidney_left.stl", files["kidney_left.stl"])
    assert out.held == ("kidney_left.stl",) and app.scene is before
    out = up.receive("scene.json", files["scene.json"])
    assert out.waiting == ("skin.stl", "kidney_right.stl"), out
    assert "waiting for 2 mesh files it names: skin.stl, kidney_right.stl" in up.message.content
    out = up.receive("skin.stl", files["skin.stl"])
    assert out.waiting == ("kidney_right.stl",) and app.scene is before
    out = up.receive("kidney_right.stl", files["kidney_right.stl"])
    assert out.scene is not None and app.scene == out.scene and app.uploads.pending is None
    # A bad mesh of a pending case is refused alone: the case keeps waiting for it.
    up.receive("scene.json", files["scene.json"])
    bad = up.receive("skin.stl", b"\x00" * 50)
    assert bad.error == "", bad  # held: the reader judges it once the case is complete
    up.receive("kidney_left.stl", files["kidney_left.stl"])
    out = up.receive("kidney_right.stl", files["kidney_right.stl"])
    assert out.error.startswith("skin.mesh skin.stl: "), out.error
    assert app.scene == load_scene(case_dir / "scene.json")


def test_a_saved_mesh_case_is_a_zip_the_upload_takes_back(fresh):
    from portopt_app.case_editor import case_zip

    app = fresh
    assert app.case._try(("organs", 1, "offset_m"), [0.0, 0.004, 0.0], "test")
    scene = app.scene
    data = case_zip(scene)
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        names = sorted(zf.namelist())
        doc = json.loads(zf.read("scene.json"))
    assert names == ["kidney_left.stl", "kidney_right.stl", "scene.json", "skin.stl"]
    left = doc["organs"][1]
    assert left["mesh"] == "kidney_left.stl" and left["offset_m"] == [0.0, 0.004, 0.0]
    assert left["sha256"] == scene.organs[1].data.sha256
    out = app.case.receive("saved.zip", data)
    # The same case (the moved organ too), now read from the uploaded copy.
    assert out.error == "" and out.scene.hash() == scene.hash()
    assert out.scene.skin.data.path.parent.parent == app.uploads.root


def test_a_scene_without_meshes_loads_as_before(fresh):
    app = fresh
    doc = default_scene().to_dict()
    doc["name"] = "plain sphere case"
    out = app.case.receive("plain.json", json.dumps(doc).encode())
    assert out.scene is not None and app.scene.name == "plain sphere case"
    assert app.case_view.skin_handle is None and len(app.case_view.body_handles) == 2
    assert app.show_torso.value is True


def test_a_stored_mesh_case_reopens_and_a_changed_mesh_is_explained(fresh, case_dir, tmp_path):
    app = fresh
    # A copy of the case in its own folder, searched (2 ports, no resilience): stored.
    copy = tmp_path / "stored"
    shutil.copytree(case_dir, copy)
    scene = load_scene(copy / "scene.json").with_region(
        z_min_m=0.0, z_max_m=0.0, alpha_min_deg=150.0, alpha_max_deg=160.0
    )
    app.set_case(scene, "loaded for the store test")
    app.run_search(resilience=False)
    assert app.wait_until(lambda: app.state.document is not None, 300)
    key_ = next(c.case_key for c in app.stored.refresh() if c.name == "mesh test")
    app.set_case(load_scene(case_dir / "scene.json"), "another case")
    run = app.open_stored_case(key_)
    assert run is not None and app.scene.skin is not None
    # The stored document names its meshes by absolute path (and sha256).
    assert app.scene.skin.data.path == copy / "skin.stl" and len(app.state.ports) == 2
    assert "2 stored simulations shown, 0 new" in app.stored.status.content
    # A mesh file edited on disk: the case cannot be opened, and the line says why.
    app.set_case(load_scene(case_dir / "scene.json"), "another case")
    before = app.scene
    mesh = copy / "kidney_left.stl"
    mesh.write_bytes(mesh.read_bytes()[:-50] + bytes(50))
    assert app.open_stored_case(key_) is None and app.scene is before
    text = html_text(app.stored.status.content)
    assert "Cannot open this case: organs[1].mesh kidney_left.stl" in text, text
    assert "not as they were when it was stored" in text
    mesh.unlink()
    assert app.open_stored_case(key_) is None
    assert "organs[1].mesh kidney_left.stl: no such file" in html_text(app.stored.status.content)


def test_a_port_whose_ray_misses_the_skin_is_infeasible_with_its_reason(fresh, tmp_path):
    app = fresh
    # A skin whose torso axis leaves it for 2 cm at z = −12.5 cm (two blocks joined by a
    # bar beside the axis): the region's own checks sample the axis at its 7 z values
    # −15…15 cm, so a grid with z step 2.5 cm has ports whose ray starts outside it.
    t = default_scene().torso
    lo = trimesh.creation.box(extents=[0.22, 0.18, 0.22])
    lo.apply_translation(t.center_m + [0, -0.135 - 0.09, 0])
    hi = trimesh.creation.box(extents=[0.22, 0.4, 0.22])
    hi.apply_translation(t.center_m + [0, -0.115 + 0.2, 0])
    bar = trimesh.creation.box(extents=[0.05, 0.04, 0.05])
    bar.apply_translation(t.center_m + [0.07, -0.125, 0.07])
    skin = trimesh.boolean.union([lo, hi, bar], engine="manifold")
    scene_file = build_case(tmp_path / "gap", skin=skin)
    scene = load_scene(scene_file).with_region(
        z_min_m=-0.15, z_max_m=0.15, z_step_m=0.025, alpha_min_deg=150.0, alpha_max_deg=170.0
    )
    app.set_case(scene, "loaded for the off-skin test")
    off = [k for k in app.markers.keys if app.markers.off_skin[k]]
    assert off and {k[0] for k in off} == {-0.125}, off
    assert app.wait_until(lambda: len(app._reach) == scene.region.size, 300)
    assert app._reach[off[0]].startswith("skin: the ray from the torso axis at z -12.5 cm")
    app.select(off[0])
    text = html_text(app.port_info.content)
    assert "feasibleno — no skin here: the line out from the torso axis at z -12.5 cm" in text
    # Its disc is drawn as infeasible (dark grey, smaller) before any search.
    app._touch()
    i = app.markers.index(off[0])
    assert app.wait_until(
        lambda: (
            np.asarray(app.markers.handle.batched_scales)[i]
            < np.asarray(app.markers.handle.batched_scales).max()
        ),
        STATE_TIMEOUT_S,
    )


# ========================================================================== browser
@pytest.fixture(scope="module")
def page(app, browser):
    pg = open_ready_tab(browser, app, ERRORS, clients=1, width=1280, height=800)
    yield pg
    pg.context.close()


@pytest.fixture
def watched():
    yield
    ERRORS.check()


def canvas_image(page) -> np.ndarray:
    from PIL import Image

    shot = page.locator("canvas[data-engine]").screenshot()
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(int)


def look_at(app, target: np.ndarray, eye: np.ndarray) -> None:
    """Point the (first) tab's camera at ``target`` from ``eye`` [m]; the caller waits for
    the page to draw it (:func:`browser_util.wait_canvas_settled`)."""
    client = next(iter(app.server.get_clients().values()))
    client.camera.up_direction = (0.0, 0.0, 1.0)
    client.camera.position = tuple(eye)
    client.camera.look_at = tuple(target)


def chroma(rgb) -> np.ndarray:
    """Chromaticity (r, g, b) / (r + g + b): the hue of a lit surface, not its shading."""
    c = np.asarray(rgb, dtype=float)
    return c / np.maximum(c.sum(axis=-1, keepdims=True), 1.0)


def organ_share(page, app, i: int, colours) -> float:
    """Share of the pixels round organ i's projected centre whose hue is nearest its own
    colour among every organ's (the lights shade a colour; they do not change its hue)."""
    from portopt_app.markers import project

    img = canvas_image(page)
    cam = next(iter(app.server.get_clients().values())).camera
    box = page.locator("canvas[data-engine]").bounding_box()
    o = app.scene.organs[i]
    u, v = project(o.center_m, cam)
    x, y = u * box["width"], v * box["height"]
    u1, v1 = project(o.center_m + np.array([KIDNEY_RADIUS_M, 0.0, 0.0]), cam)
    r_px = 0.5 * math.hypot((u1 - u) * box["width"], (v1 - v) * box["height"])
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    px = img[(xx - x) ** 2 + (yy - y) ** 2 <= r_px**2]
    ref = chroma(np.asarray(colours))
    nearest = np.argmin(np.linalg.norm(chroma(px)[:, None, :] - ref[None], axis=2), axis=1)
    return float(np.mean(nearest == i))


def open_folder(page, title: str, inside) -> None:
    """Expand the panel folder ``title`` unless ``inside`` (a locator in it) shows."""
    if not inside.is_visible():
        page.get_by_text(title, exact=True).first.click()
    inside.wait_for(timeout=STATE_TIMEOUT_MS)


@needs_chromium
@pytest.mark.browser
def test_the_page_draws_each_mesh_organ_in_its_colour_and_hides_one(fresh, page, watched):
    app = fresh
    app.case_view.set_skin_opacity(0.0)  # the organs' own colours, not through the skin
    try:
        t = app.scene.torso
        look_at(app, t.center_m + [0.0, 0.0, 0.06], t.center_m + [0.0, 0.0, 0.6])
        wait_canvas_settled(page, app)  # the skin hidden and the view from above drawn
        colours = organ_colours(app.scene)
        for i in (0, 1):  # the two mesh kidneys, each in its own colour
            share = organ_share(page, app, i, colours)
            assert share > 0.8, (app.scene.organs[i].name, share)
        legend = page.locator(".portopt-legend").first.text_content()
        assert "right kidney" in legend and "left kidney" in legend and "gallbladder" in legend
        # Untick the left kidney in the Organs folder: it leaves the view.
        box = page.get_by_label("left kidney · mesh", exact=True)
        open_folder(page, "Organs", box)
        box.click()
        wait_for(
            lambda: not app.case_view.organ_handles[2].visible, STATE_TIMEOUT_S, "the hidden kidney"
        )
        wait_canvas_settled(page, app)  # the page has hidden it and drawn the view without
        assert organ_share(page, app, 1, colours) < 0.1
        assert organ_share(page, app, 0, colours) > 0.8
        box.click()
        wait_for(lambda: app.case_view.organ_handles[2].visible, STATE_TIMEOUT_S, "the kidney back")
    finally:
        app.case_view.set_skin_opacity(app.skin.value)


@needs_chromium
@pytest.mark.browser
def test_dragging_a_mesh_organ_in_the_page_moves_it_and_reruns_the_reach(fresh, page, watched):
    from portopt_app.markers import project

    app = fresh
    o = app.scene.organs[1]
    hash0, reach0 = app.scene.hash(), app._reach_hash
    t = app.scene.torso
    look_at(app, o.center_m, o.center_m + np.array([0.0, -0.05, 0.35]))
    drag = page.get_by_label("Drag organs and tumour", exact=True)
    open_folder(page, "Case", drag)
    drag.check()
    wait_for(lambda: app.case.handles[1].visible, STATE_TIMEOUT_S, "the drag handles")
    wait_canvas_settled(page, app)  # the camera and the handles drawn before they are grabbed
    cam = next(iter(app.server.get_clients().values())).camera
    box = page.locator("canvas[data-engine]").bounding_box()

    def px(p):
        u, v = project(p, cam)
        return box["x"] + u * box["width"], box["y"] + v * box["height"]

    # Grab the handle's x arrow (world x here) two thirds along and pull it 4 cm.
    x0, y0 = px(o.center_m + np.array([0.04, 0.0, 0.0]))
    x1, y1 = px(o.center_m + np.array([0.08, 0.0, 0.0]))
    page.mouse.move(x0, y0)
    page.mouse.down()
    for f in (0.3, 0.7, 1.0):
        page.mouse.move(x0 + f * (x1 - x0), y0 + f * (y1 - y0))
    page.mouse.up()
    wait_for(lambda: app.scene.hash() != hash0, STATE_TIMEOUT_S, "the moved kidney")
    moved = app.scene.organs[1]
    shift = moved.center_m - o.center_m
    assert 0.01 < shift[0] < 0.07 and abs(shift[1]) < 0.005 and abs(shift[2]) < 0.005, shift
    assert moved.data is o.data
    # The scene changes first, the 3D handle follows on the same update (not atomically
    # with it): wait for it rather than read it in between.
    wait_for(
        lambda: np.allclose(app.case_view.organ_handles[2].position, moved.offset_m),
        STATE_TIMEOUT_S,
        "the kidney's mesh at its new place",
    )
    wait_for(lambda: app._reach_hash != reach0, STATE_TIMEOUT_S, "a new reach check")
    wait_for(lambda: "reachable" in app.case.reach.content, 120, "the reach result")
    page.get_by_text("Case edited: left kidney moved by").first.wait_for(timeout=STATE_TIMEOUT_MS)
    del t


@needs_chromium
@pytest.mark.browser
def test_uploads_in_the_page_several_files_a_zip_and_refusals(
    fresh, page, case_dir, tmp_path, watched
):
    app = fresh
    upload = button(page, "Load scene JSON")
    open_folder(page, "Case", upload)

    def choose(*paths):
        with page.expect_file_chooser() as chooser:
            upload.click()
        assert chooser.value.is_multiple()
        chooser.value.set_files([str(p) for p in paths])

    # A zip-slip entry: refused in the page's own words, the case stays.
    files = case_files(case_dir)
    slip = tmp_path / "slip.zip"
    slip.write_bytes(zipped({**files, "../x.stl": b"x"}))
    before = app.scene
    choose(slip)
    page.get_by_text("slip.zip refused: slip.zip: entry ../x.stl is refused").first.wait_for(
        timeout=60_000
    )
    assert app.scene is before
    # A mesh over the command line's 50 MiB is refused when its upload starts (viser would
    # hold it whole in memory first), and the button stays usable.
    big = tmp_path / "big.stl"
    big.write_bytes(bytes(MAX_MESH_BYTES + 1))
    choose(big)
    page.get_by_text(
        "big.stl is 50.0 MiB, more than the command line's limit for a .stl file (50 MiB): "
        "refused before it was sent."
    ).first.wait_for(timeout=60_000)
    wait_for(lambda: upload.is_enabled(), STATE_TIMEOUT_S, "the upload button usable again")
    assert app.server.gui._current_file_upload_states == {}
    assert app.scene is before and app.uploads.pending is None
    # A zip without a mesh: the command line's line.
    partial = tmp_path / "partial.zip"
    partial.write_bytes(zipped({n: b for n, b in files.items() if n != "skin.stl"}))
    choose(partial)
    page.get_by_text(
        "partial.zip refused: skin.mesh skin.stl: no such file (check the path"
    ).first.wait_for(timeout=60_000)
    assert app.scene is before
    # Several files at once (scene.json with its meshes), chosen in one dialog.
    other = tmp_path / "several"
    build_case(other)
    doc = json.loads((other / "scene.json").read_text())
    doc["name"] = "several files"
    (other / "scene.json").write_text(json.dumps(doc))
    choose(*sorted(p for p in other.iterdir() if p.is_file()))
    wait_for(lambda: app.scene.name == "several files", 60, "the case from several files")
    page.get_by_text("Case loaded from scene.json").first.wait_for(timeout=STATE_TIMEOUT_MS)
    assert app.scene.skin is not None and app.scene.base_dir.parent == app.uploads.root
    # A whole case as one zip.
    doc["name"] = "zipped case"
    whole = tmp_path / "whole.zip"
    whole.write_bytes(zipped({**case_files(other), "scene.json": json.dumps(doc).encode()}))
    choose(whole)
    wait_for(lambda: app.scene.name == "zipped case", 60, "the zipped case")
    page.get_by_text("Case loaded from whole.zip").first.wait_for(timeout=STATE_TIMEOUT_MS)
