"""Make the figures of docs/ct_to_plan.md: a synthetic segmentation from CT to plan.

    python scripts/screenshot_ct_to_plan.py [--out docs] [--spacing 4]

1. Writes a synthetic 3D Slicer segmentation (``patient.seg.nrrd``: tests/test_imaging.py's
   patient, LPS, ``--spacing`` mm voxels) and imports it with the command line
   (``portopt import segmentation ... --tumor Tumour``), printing what it says.
2. Starts a real app (a fresh store in a temp folder), opens it in headless Debian
   Chromium at 1600×1000 and uploads the same file through the page's upload button
   (the app's own import, in its helper process): ``ct_to_plan_imported.png``.
3. Runs the search from the page (the imported region, resilience on):
   ``ct_to_plan_map.png``; selects the best port: ``ct_to_plan_port.png``.
4. Exports the port as 3D Slicer markups from the page (Export format → 3D Slicer) and
   checks that its port, mapped back through ``to_base``, is the search's port; draws
   the markups over the segmentation's slices (what the team checks in Slicer, drawn
   with matplotlib: there is no Slicer here): ``ct_to_plan_slicer_check.png``.
5. Downloads the report from the page and opens it in Chromium with the network
   blocked: ``ct_to_plan_report.png``.

Prints the times (import in the app, search) and the files' sizes. Exits 1 if a page
reported an error.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def write_segmentation(path: Path, spacing_mm: float) -> None:
    """tests/test_imaging.py's synthetic patient as a 3D Slicer segmentation."""
    from test_imaging import _grid, _phantom, _write_seg_nrrd

    A, shape = _grid(spacing_mm)
    m = _phantom(A, shape)
    named = {  # one label layer, later segments over earlier ones: the skin first
        "Skin": m["body"],
        "Kidney right": m["kidney_right"],
        "Kidney left": m["kidney_left"],
        "Liver": m["liver"],
        "Tumour": m["tumour"],
    }
    _write_seg_nrrd(path, A, shape, named)


def slicer_check_figure(seg_path: Path, mrk: dict, out: Path) -> str:
    """The exported markups over the segmentation's slices, in the image's own LPS mm,
    oriented as 3D Slicer shows them (axial: the patient's right on the left, anterior
    up; sagittal: anterior on the left, superior up). Returns what the check found."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import slicerio
    from matplotlib.colors import ListedColormap

    seg = slicerio.read_segmentation(str(seg_path))
    vox = np.asarray(seg["voxels"])
    M = np.asarray(seg["ijkToLPS"], dtype=float)
    D = M[:3, :3]
    if np.abs(D - np.diag(np.diag(D))).max() > 1e-9:
        raise SystemExit("the figure needs an axis-aligned grid (this script's own)")
    to_ijk = np.linalg.inv(M)
    marks = {m["type"]: m for m in mrk["markups"]}
    pts = [np.asarray(p["position"], float) for p in marks["Fiducial"]["controlPoints"]]
    port, tumour = pts[0], pts[1]  # the exporter's order: port, tumour centre, RCM
    line = np.array([p["position"] for p in marks["Line"]["controlPoints"]], dtype=float)
    tip = np.array([p["position"] for p in marks["Curve"]["controlPoints"]], dtype=float)
    segs = sorted(seg["segments"], key=lambda s: int(s["labelValue"]))
    rgb = {"skin": "#f3d9c6", "kidney right": "#a0412f", "kidney left": "#d08a4a"}
    rgb.update({"liver": "#6e3327", "tumour": "#e8b320"})
    cmap = ListedColormap(["white"] + [rgb.get(s["name"].lower(), "#999") for s in segs])

    def ijk(p):
        return (to_ijk @ np.r_[p, 1.0])[:3]

    def coord(axis):  # LPS coordinate [mm] of every index along a voxel axis
        return M[axis, 3] + D[axis, axis] * np.arange(vox.shape[axis])

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), dpi=110, width_ratios=[1.25, 1.25, 1])
    panels = (
        (2, ijk(port)[2], "axial slice through the port"),
        (2, ijk(tumour)[2], "axial slice through the tumour centre"),
        (0, ijk(tumour)[0], "sagittal slice through the tumour centre"),
    )
    words = []
    for ax, (axis, index, title) in zip(axes, panels, strict=True):
        k = int(round(index))
        sl = np.take(vox, k, axis=axis)
        h, v = (0, 1) if axis == 2 else (1, 2)  # axial: L, P; sagittal: P, S
        xs, ys = coord(h), coord(v)
        img = sl.T if h < v else sl  # rows along v
        ax.pcolormesh(xs, ys, img, cmap=cmap, vmin=0, vmax=len(segs), shading="nearest")
        ax.plot(line[:, h], line[:, v], "--", color="#0a7d8c", lw=1.6, label="insertion line")
        ax.plot(tip[:, h], tip[:, v], "-", color="#c92a2a", lw=1.0, label="planned tip path")
        ax.plot(*port[[h, v]], "o", ms=8, mfc="none", mec="#0a7d8c", mew=2.0, label="port")
        ax.plot(*tumour[[h, v]], "+", ms=11, color="k", mew=2.0, label="tumour centre")
        ax.set_aspect("equal")
        ax.set_xlabel(f"{'LPS'[h]} [mm]")
        ax.set_ylabel(f"{'LPS'[v]} [mm]")
        slab = coord(axis)[k]
        ax.set_title(f"{title}\n({'LPS'[axis]} = {slab:.0f} mm; lines projected)", fontsize=9)
        if axis == 2:
            ax.invert_yaxis()  # anterior (−P) up, as Slicer's axial view
    from matplotlib.patches import Patch

    handles, labels = axes[2].get_legend_handles_labels()
    for s_ in segs:
        handles.append(Patch(color=rgb.get(s_["name"].lower(), "#999")))
        labels.append(f"segment {s_['name']}")
    fig.legend(handles, labels, fontsize=8, loc="center right", frameon=False)
    fig.suptitle(
        "The exported port.mrk.json over the segmentation, in the image's LPS mm "
        "(matplotlib; 3D Slicer shows the same points over the CT)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0, 0.86, 1))
    fig.savefig(out)
    plt.close(fig)
    # The checks the team makes by eye: the port on the skin, the line's end at the
    # tumour centre. On the image grid: the port's voxel and its outward neighbour.
    ip = np.round(ijk(port)).astype(int)
    skin = next(int(s["labelValue"]) for s in segs if s["name"].lower() == "skin")
    words.append(f"port voxel {ip.tolist()} label {int(vox[tuple(ip)])} (skin = {skin})")
    words.append(f"line end to tumour centre {np.linalg.norm(line[-1] - tumour):.3f} mm")
    return "; ".join(words)


def close_notifications(page) -> None:
    """Close the page's notifications (Chromium's "software WebGL" note, "Case ...")."""
    for b in page.locator("[class*=Notification] button").all():
        with contextlib.suppress(Exception):  # gone already
            b.click(timeout=2000)
    page.wait_for_timeout(500)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    ap.add_argument("--spacing", type=float, default=4.0, help="voxel size [mm]")
    args = ap.parse_args()

    from browser_util import PageErrors, launch, open_page
    from playwright.sync_api import sync_playwright
    from portopt_app.server import serve

    from portopt_core.case.io import default_scene, load_scene
    from portopt_core.outputs.slicer import lps_mm_to_base
    from portopt_core.search import key

    out = args.out
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        seg = tmp / "patient.seg.nrrd"
        write_segmentation(seg, args.spacing)
        print(f"{seg.name}: {seg.stat().st_size:,} bytes ({args.spacing:g} mm voxels)")
        t0 = time.perf_counter()
        cli = subprocess.run(
            [sys.executable, "-m", "portopt_core.cli", "import", "segmentation", str(seg),
             "--out", str(tmp / "case"), "--tumor", "Tumour"],
            capture_output=True, text=True, cwd=ROOT, check=True,
        )  # fmt: skip
        print(f"$ portopt import segmentation patient.seg.nrrd --out case --tumor Tumour "
              f"({time.perf_counter() - t0:.1f} s with Python's start)")  # fmt: skip
        print((cli.stderr + cli.stdout).replace(str(tmp) + "/", ""))
        cli_scene = load_scene(tmp / "case" / "scene.json")

        app = serve(default_scene(), host="127.0.0.1", port=0, block=False, test_mode=True,
                    store_path=tmp / "runs.db", workers=2)  # fmt: skip
        errors = PageErrors()
        try:
            with sync_playwright() as p:
                browser = launch(p)
                page = open_page(browser, app.url, errors, 1600, 1000)
                page.locator("canvas[data-engine]").wait_for(state="visible", timeout=120_000)
                app.wait_until(lambda: "reachable" in app.case.reach.content, 300)
                # 2. Upload the segmentation through the page's button.
                upload = page.get_by_role("button", name="Load scene JSON", exact=True)
                page.get_by_text("Case", exact=True).first.click()
                upload.wait_for(timeout=10_000)
                with page.expect_file_chooser() as chooser:
                    upload.click()
                t_up = time.perf_counter()
                chooser.value.set_files(str(seg))
                page.get_by_text("Imported patient.seg.nrrd").first.wait_for(timeout=300_000)
                print(
                    f"app: file chosen -> import reported in the page "
                    f"{time.perf_counter() - t_up:.1f} s (submitted -> case loaded "
                    f"{app.importer.last['total_s']:.2f} s, of which import_segmentation "
                    f"{app.importer.last['report']['wall_s']:.2f} s in the helper)"
                )
                scene = app.scene
                assert np.allclose(scene.tumor.center_m, cli_scene.tumor.center_m, atol=1e-12), (
                    "the app's import differs from the command line's"
                )
                client = next(iter(app.server.get_clients().values()))
                t = scene.torso
                centre = t.port(0.0, 150.0)
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(centre + np.array([-0.55, -0.45, 0.45]))
                client.camera.look_at = tuple(centre + np.array([0.08, 0.0, -0.06]))
                app.wait_until(lambda: "reachable" in app.case.reach.content, 300)
                app.skin.value = 0.35  # the View folder's slider: the organs in their colours
                page.get_by_text("Imported patient.seg.nrrd").first.scroll_into_view_if_needed()
                page.wait_for_timeout(4000)
                close_notifications(page)
                page.screenshot(path=str(out / "ct_to_plan_imported.png"))
                page.get_by_text("Case", exact=True).first.click()  # fold it again

                # 3. Search, then the map, then the best port.
                run = page.get_by_role("button", name="Run search", exact=True)
                app.runner.wait_warm(300)
                t_run = time.perf_counter()
                run.click()
                end = time.monotonic() + 3600
                while time.monotonic() < end and (app.state.running or app.state.document is None):
                    time.sleep(0.5)
                doc = app.state.document
                st = doc["stats"]
                n_feas = sum(1 for r in doc["ports"] if r.get("feasible"))
                print(
                    f"search in the app: {len(doc['ports'])} ports ({n_feas} feasible), "
                    f"{st['simulations']} simulations, wall {st['wall_s']:.1f} s (click -> "
                    f"result {time.perf_counter() - t_run:.1f} s)"
                )
                page.wait_for_timeout(3000)
                close_notifications(page)
                page.get_by_text("Map (Fig. 6)", exact=True).first.scroll_into_view_if_needed()
                page.wait_for_timeout(1500)
                page.screenshot(path=str(out / "ct_to_plan_map.png"))
                client.camera.position = (-0.75, -1.75, 1.45)
                client.camera.look_at = (0.32, 0.0, 0.38)
                page.get_by_role("button", name="Select best", exact=True).click()
                app.wait_until(lambda: app._replay_pending is None and app.selected, 120)
                app.wait_until(lambda: not app.replay.time.disabled, 60)
                # The replay's time slider to the middle of the cut (the page's own control;
                # the test mode does not autoplay).
                phases = {n: (a, b) for n, a, b in app.replay.traj["phases"]}
                a, b = phases.get("cut", (0, len(app.replay.traj["q"]) - 1))
                app.replay.time.value = round(0.5 * (a + b) * app.replay.traj["dt_s"], 6)
                page.wait_for_timeout(5000)
                close_notifications(page)
                page.get_by_text("Selected port", exact=True).first.scroll_into_view_if_needed()
                page.wait_for_timeout(1000)
                page.screenshot(path=str(out / "ct_to_plan_port.png"))

                # 4. Export to 3D Slicer from the page.
                fmt = page.get_by_label("Export format", exact=True)
                fmt.click()
                page.get_by_role("option", name="3D Slicer markups (.mrk.json)").click()
                with page.expect_download(timeout=60_000) as dl:
                    page.get_by_role("button", name="Export port", exact=True).click()
                mrk_path = tmp / "port.mrk.json"
                dl.value.save_as(mrk_path)
                mrk = json.loads(mrk_path.read_text())
                k = app.selected
                port_doc = next(
                    (r for r in doc["ports"] if key(r["z_m"], r["alpha_deg"]) == k), None
                )
                pts = mrk["markups"][0]["controlPoints"]
                back = lps_mm_to_base(np.asarray(pts[0]["position"]), scene)[0]
                if port_doc is not None:
                    err = np.linalg.norm(back - np.asarray(port_doc["position_m"]))
                    print(f"slicer export: {mrk_path.stat().st_size:,} bytes; port back "
                          f"through to_base is {err:.2e} m from the search's")  # fmt: skip
                kinds = [f"{m['type']}({len(m['controlPoints'])})" for m in mrk["markups"]]
                print(f"selected port z {k[0]:+.2f} m, alpha {k[1]:g} deg; {', '.join(kinds)}")
                print(slicer_check_figure(seg, mrk, out / "ct_to_plan_slicer_check.png"))

                # 5. The report, opened offline.
                with page.expect_download(timeout=300_000) as dl:
                    page.get_by_role("button", name="Download report", exact=True).click()
                rep = tmp / "report.html"
                dl.value.save_as(rep)
                print(f"report: {rep.stat().st_size:,} bytes")
                ctx = browser.new_context(viewport={"width": 900, "height": 1150})
                blocked: list[str] = []

                def route(r) -> None:
                    if r.request.url.startswith(("file:", "data:")):
                        r.continue_()
                    else:
                        blocked.append(r.request.url)
                        r.abort()

                ctx.route("**/*", route)
                rp = ctx.new_page()
                errors.watch(rp)
                rp.goto(rep.as_uri())
                rp.wait_for_function(
                    "document.querySelectorAll('.js-plotly-plot .main-svg').length >= 9",
                    timeout=120_000,
                )
                rp.wait_for_timeout(1000)
                rp.screenshot(path=str(out / "ct_to_plan_report.png"))
                print(f"report page: {len(blocked)} network requests (blocked)")
                errors.check()
                browser.close()
        finally:
            app.stop()
    for name in ("imported", "map", "port", "slicer_check", "report"):
        f = out / f"ct_to_plan_{name}.png"
        print(f"wrote {f.relative_to(ROOT) if f.is_relative_to(ROOT) else f} "
              f"({f.stat().st_size / 1024:.0f} KiB)")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
