"""Make docs/app_mesh.png: the page on the shipped mesh phantom after a small search.

    python scripts/screenshot_app_mesh.py [--out docs/app_mesh.png] [--subdivide N]

Writes the phantom with ``portopt scene --example mesh-phantom --out TMP`` (the command
line itself), starts a real server on it (a fresh store in a temp folder), opens it in
headless Debian Chromium at 1680×1050 and reports how long the page takes to show the
phantom: from the page's request to the first canvas where the skin and every organ's
colour are drawn (polled every 0.25 s). Then it searches z −10…10 cm step 5, α 140…200°
step 10 with resilience from the page, selects the best port, lets the replay run and
saves the page. ``--subdivide N`` splits every skin triangle into 4, N times, before
serving (9,474 → 151,584 faces for N = 2: a skin near the 200k-face limit) to time a big
skin; the screenshot is then not written. Exits 1 if the page reported an error.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

REGION = dict(
    z_min_m=-0.10,
    z_max_m=0.10,
    z_step_m=0.05,
    alpha_min_deg=140.0,
    alpha_max_deg=200.0,
    alpha_step_deg=10.0,
)


def write_phantom(folder: Path, subdivide: int, example: str = "mesh-phantom") -> Path:
    """The shipped case in ``folder`` (by the command line); its skin subdivided."""
    subprocess.run(
        [sys.executable, "-m", "portopt_core.cli", "scene", "--example", example,
         "--out", str(folder)],
        check=True,
        cwd=ROOT,
    )  # fmt: skip
    if subdivide:
        import trimesh

        scene = json.loads((folder / "scene.json").read_text())
        skin = trimesh.load(folder / scene["skin"]["mesh"], force="mesh")
        for _ in range(subdivide):
            skin = skin.subdivide()
        skin.export(folder / "skin_fine.stl")
        scene["skin"]["mesh"] = "skin_fine.stl"
        (folder / "scene.json").write_text(json.dumps(scene, indent=2))
    return folder / "scene.json"


def canvas(page) -> np.ndarray:
    from PIL import Image

    shot = page.locator("canvas[data-engine]").screenshot()
    return np.asarray(Image.open(io.BytesIO(shot)).convert("RGB")).astype(float)


def time_to_drawn(page, t0: float, still_s: float = 1.5) -> float:
    """Seconds from ``t0`` to the first canvas that stays unchanged from then on (for
    ``still_s``): the case's nodes are all drawn (they arrive in the order they were made:
    body, organs, ports, region, robot)."""
    first_same, last = None, None
    end = time.perf_counter() + 300
    while time.perf_counter() < end:
        img = canvas(page)
        now = time.perf_counter()
        if last is not None and np.array_equal(img, last):
            if now - first_same[0] >= still_s:
                return first_same[1] - t0
        else:
            first_same = (now, now)
        last = img
        page.wait_for_timeout(100)
    return float("nan")


def frame_rate(page, seconds: float = 3.0) -> float:
    """Frames per second the page draws [1/s] (requestAnimationFrame count)."""
    n = page.evaluate(
        """(ms) => new Promise((done) => {
            let n = 0;
            const t0 = performance.now();
            const tick = () => {
                n += 1;
                if (performance.now() - t0 < ms) requestAnimationFrame(tick);
                else done(n);
            };
            requestAnimationFrame(tick);
        })""",
        seconds * 1000,
    )
    return n / seconds


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "app_mesh.png")
    ap.add_argument("--subdivide", type=int, default=0)
    ap.add_argument(
        "--time-only", action="store_true", help="time the page, no search, no screenshot"
    )
    ap.add_argument(
        "--full-region", action="store_true", help="search the case's own region (175 ports)"
    )
    ap.add_argument(
        "--example",
        default="mesh-phantom",
        help="the shipped case to serve (default: mesh-phantom; 'default' for a comparison)",
    )
    args = ap.parse_args()

    from browser_util import PageErrors, launch, open_page
    from playwright.sync_api import sync_playwright
    from portopt_app.server import serve

    from portopt_core.case.io import load_scene

    with tempfile.TemporaryDirectory() as tmp:
        t_load = time.perf_counter()
        scene = load_scene(write_phantom(Path(tmp) / "case", args.subdivide, args.example))
        if scene.skin is not None:
            print(
                f"{scene.name}: skin {len(scene.skin.data.faces):,} faces, {len(scene.organs)} "
                f"organs ({sum(len(d.faces) for w, d in scene.meshes() if w != 'skin.mesh'):,} "
                f"faces); read in {time.perf_counter() - t_load:.2f} s"
            )
        if not args.full_region:
            scene = scene.with_region(**REGION)
        app = serve(
            scene,
            host="127.0.0.1",
            port=0,
            block=False,
            test_mode=True,
            store_path=Path(tmp) / "runs.db",
        )
        errors = PageErrors()
        try:
            with sync_playwright() as p:
                browser = launch(p)
                t0 = time.perf_counter()
                page = open_page(browser, app.url, errors, 1680, 1050)
                page.locator("canvas[data-engine]").wait_for(state="visible", timeout=60_000)
                print(f"page open -> phantom drawn (canvas final): {time_to_drawn(page, t0):.1f} s")
                # Does the big skin stall the page? Frames drawn, and a control's round trip.
                print(f"frames per second with the phantom shown: {frame_rate(page):.1f}")
                box = page.get_by_label("Show torso cylinder", exact=True)
                page.get_by_text("View", exact=True).first.click()
                was = app.show_torso.value
                t_click = time.perf_counter()
                box.click()
                while app.show_torso.value == was and time.perf_counter() - t_click < 30:
                    time.sleep(0.02)
                print(
                    f"a checkbox click reaches the server in {time.perf_counter() - t_click:.2f} s"
                )
                box.click()  # back as it was
                page.get_by_text("View", exact=True).first.click()
                if args.subdivide or args.time_only:
                    errors.check()
                    browser.close()
                    return 0
                run = page.get_by_role("button", name="Run search", exact=True)
                run.wait_for(timeout=60_000)
                app.runner.wait_warm(300)
                t_run = time.perf_counter()
                run.click()
                end = time.monotonic() + 1800
                while time.monotonic() < end and (app.state.running or app.state.document is None):
                    time.sleep(0.5)
                stats = app.state.document["stats"]
                print(
                    f"search in the app: {stats['simulations']} simulations, wall "
                    f"{stats['wall_s']:.1f} s (page click -> result "
                    f"{time.perf_counter() - t_run:.1f} s)"
                )
                # A view of the region, the kidneys and the tumour from the robot's side.
                client = next(iter(app.server.get_clients().values()))
                t = scene.torso
                centre = t.port(0.0, 165.0)
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(centre + np.array([-0.40, -0.36, 0.40]))
                client.camera.look_at = tuple(centre + np.array([0.07, 0.02, -0.05]))
                page.get_by_role("button", name="Select best", exact=True).click()
                time.sleep(6)  # the replay's first frames and the plots
                page.screenshot(path=str(args.out))
                errors.check()
                browser.close()
        finally:
            app.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
