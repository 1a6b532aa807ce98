"""Make docs/app_short_scan.png: a 9 cm scan imported and shown in the page.

    python scripts/screenshot_short_scan.py

Builds tests/test_imaging.py's synthetic patient cut to S −45 … +45 mm (a short scan, no
liver), imports it with ``import_segmentation`` (the skin swept 15 cm beyond each end),
serves it in a real app, opens it in headless Chromium and saves the page: the
extrapolated skin is the blue wireframe. Raises if the page reported an error.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import nibabel as nib
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from browser_util import PageErrors, launch, open_ready_tab, start_app  # noqa: E402
from playwright.sync_api import sync_playwright  # noqa: E402
from test_imaging import _grid, _phantom  # noqa: E402

from portopt_core.case.io import load_scene  # noqa: E402
from portopt_core.imaging import ImportOptions, import_segmentation  # noqa: E402


def short_case(root: Path) -> Path:
    """The synthetic patient on a 6 mm grid, its slices cut to |S| ≤ 45 mm, imported."""
    A, shape = _grid(6.0)
    masks = _phantom(A, shape)
    s = A[2, 2] * np.arange(shape[2]) + A[2, 3]  # S [mm] of each slice (an axial grid)
    keep = np.flatnonzero(np.abs(s) <= 45.0)
    k0, k1 = int(keep[0]), int(keep[-1]) + 1
    A2 = A.copy()
    A2[:3, 3] = A[:3, :3] @ np.array([0.0, 0.0, k0]) + A[:3, 3]  # the first kept slice
    (root / "ts").mkdir()
    for name, m in masks.items():
        if name != "liver":  # above the scan
            img = nib.Nifti1Image(m[:, :, k0:k1].astype(np.uint8), A2)
            nib.save(img, root / "ts" / f"{name}.nii.gz")
    res = import_segmentation(root / "ts", root / "case", ImportOptions(tumor_label="tumour"))
    return res.scene_path


def main() -> None:
    root = Path(tempfile.mkdtemp(prefix="portopt-short-"))
    scene = load_scene(short_case(root))
    app = start_app(root / "runs.db", scene=scene)
    errors = PageErrors()
    try:
        with sync_playwright() as p:
            browser = launch(p)
            page = open_ready_tab(browser, app, errors, 1, 1280, 800)
            cam = next(iter(app.server.get_clients().values())).camera
            c = np.asarray(scene.torso.center_m)
            cam.up_direction = (0.0, 0.0, 1.0)
            cam.position = tuple(c + np.array([-0.55, -0.75, 0.55]))
            cam.look_at = tuple(c)
            time.sleep(6)  # a few frames of software WebGL (a picture, not a test)
            page.screenshot(path=str(ROOT / "docs" / "app_short_scan.png"))
            browser.close()
    finally:
        app.stop()
    errors.check()
    print(f"wrote docs/app_short_scan.png (skin scanned over z {scene.skin.scanned_z_m} m)")


if __name__ == "__main__":
    main()
