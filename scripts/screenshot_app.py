"""Make docs/app.png: the page after a small search, the resilient optimum selected.

    python scripts/screenshot_app.py [--out docs/app.png]

Starts a real server on a free loopback port (a fresh store in a temp folder, so
nothing of the user's is reused), opens it in headless Debian Chromium at 1680×1050,
searches z -10…10 cm step 5, α 90…130° step 10 with resilience (25 ports, at most ~270
simulations, about a minute here), selects the best port and saves the page. Exits 1
if the page reported an error.
"""

from __future__ import annotations

import argparse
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
    alpha_min_deg=90.0,
    alpha_max_deg=130.0,
    alpha_step_deg=10.0,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "app.png")
    args = ap.parse_args()

    from browser_util import PageErrors, launch, open_page
    from playwright.sync_api import sync_playwright
    from portopt_app.server import serve

    from portopt_core.case.io import default_scene

    scene = default_scene().with_region(**REGION)
    with tempfile.TemporaryDirectory() as tmp:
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
                page = open_page(browser, app.url, errors, 1680, 1050)
                page.locator("canvas[data-engine]").wait_for(state="visible", timeout=60_000)
                run = page.get_by_role("button", name="Run search", exact=True)
                run.wait_for(timeout=60_000)
                app.runner.wait_warm(120)
                run.click()
                end = time.monotonic() + 600
                while time.monotonic() < end and (app.state.running or app.state.document is None):
                    time.sleep(0.5)
                # A closer look than the default camera: the region, the kidneys and the
                # tumour from above the robot's side (world frame, metres).
                client = next(iter(app.server.get_clients().values()))
                t = scene.torso
                centre = t.port(0.0, 170.0)
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(centre + np.array([-0.30, -0.28, 0.36]))
                client.camera.look_at = tuple(centre + np.array([0.0, 0.0, -0.03]))
                page.get_by_role("button", name="Select best", exact=True).click()
                time.sleep(4)  # the replay's first frames and the plots
                page.screenshot(path=str(args.out))
                errors.check()
                browser.close()
        finally:
            app.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
