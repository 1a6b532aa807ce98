"""Make docs/app_clearance.png: ports the robot collides at, and one replayed at its worst step.

    python scripts/screenshot_app_clearance.py [--out docs/app_clearance.png]

Starts a real server on a free loopback port (a fresh store in a temp folder), opens it
in headless Debian Chromium at 1440×900, searches z -10…10 cm step 5, α 100…190° step 15
without resilience (35 simulations, under a minute here), selects the port z 0, α 190°
(its IGES motor pack goes into the operating table), moves its replay to the step of its
smallest clearance with *Show collision capsules* on, looks at it from the head end on
the robot's side (the flank ports, crimson, face the robot) and saves the page. Exits 1
if the page reported an error.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

REGION = (-0.10, 0.10, 0.05, 100.0, 190.0, 15.0)
PORT = (0.0, 190.0)
#: The camera: where it looks [m, world] and from how far off it stands [m].
TARGET = np.array([0.40, 0.0, 0.0])
OFFSET = np.array([-0.45, 0.75, 0.35])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "app_clearance.png")
    args = ap.parse_args()

    from browser_util import PageErrors, launch, open_ready_tab, start_app, wait_for
    from playwright.sync_api import sync_playwright

    from portopt_core.search import key

    with tempfile.TemporaryDirectory() as tmp:
        app = start_app(Path(tmp) / "runs.db", workers=2)
        errors = PageErrors()
        try:
            with sync_playwright() as p:
                browser = launch(p)
                page = open_ready_tab(browser, app, errors, 1, 1440, 900)
                assert app.region.set_region(*REGION)
                app.search_panel.resilience.value = False
                app.run_search(resilience=False)
                wait_for(
                    lambda: app.state.document is not None and not app.state.running, 600, "search"
                )
                k = key(*PORT)
                app.select(k)
                wait_for(lambda: app.replay.has_clearance(), 120, "the replay")
                tr = app.replay.traj
                i = int(np.argmin(tr["clearance"]))
                app.region.drag.value = False  # the region's handles would sit over the ports
                app.skin.value = 0.3
                app.replay.capsules.value = True
                app.replay.time.value = round(i * tr["dt_s"], 6)
                client = next(iter(app.server.get_clients().values()))
                client.camera.up_direction = (0.0, 0.0, 1.0)
                client.camera.position = tuple(TARGET + OFFSET)
                client.camera.look_at = tuple(TARGET)
                page.get_by_text("Selected port", exact=True).first.scroll_into_view_if_needed()
                time.sleep(4)  # a few frames of software WebGL, the plots
                with contextlib.suppress(Exception):  # the "software WebGL" notice
                    page.locator("button.mantine-Notification-closeButton").first.click(
                        timeout=2000, force=True
                    )
                    time.sleep(1)
                page.screenshot(path=str(args.out))
                errors.check()
                browser.close()
        finally:
            app.stop()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
