"""Time from clicking `Run search` in a real browser to the first result on the page.

    python benchmarks/bench_first_result_browser.py [--runs 5]

Starts the app in this process (loopback, free port, test mode, a fresh store), opens it
in headless Chromium (software WebGL, as on these machines), waits until the worker pool
is warm, then per run clicks `Run search` and measures *inside the page*, from the
click's mousedown event to the moment the progress bar first shows a finished
simulation (the running status line "Simulations: n / N" with n ≥ 1; the progress bar
moves in the same update): that is the first port's score reaching the UI, the page's
redraw included. Each run uses a new empty store (nothing reused) and is then
cancelled. Goal: < 1 s. Needs /usr/bin/chromium and playwright (the [test] extra).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

# The real-browser tests' Chromium launch and page-error watch (tests/browser_util.py).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from browser_util import PageErrors, launch, open_page  # noqa: E402

GOAL_S = 1.0

#: Installed before each click: records performance.now() of the Run search mousedown.
ARM = """() => {
  window.__t_click = null;
  const btn = [...document.querySelectorAll('button')]
    .find(b => b.innerText.trim() === 'Run search');
  btn.addEventListener('mousedown', () => { window.__t_click = performance.now(); }, {once: true});
}"""
FIRST = r"""() => {
  // The running search's status line reads "Simulations: done / total · N s ..."; a
  // finished or cancelled one says "· search done|cancelled" instead.
  if (window.__t_click === null) return false;
  const m = document.body.innerText.match(/Simulations:\s*(\d+)\s*\/\s*(\d+)\s*·\s*\d+ s/);
  if (m && parseInt(m[1]) >= 1) return performance.now() - window.__t_click;
  return false;
}"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright
    from portopt_app.server import serve

    from portopt_core.case.io import default_scene

    tmp = Path(tempfile.mkdtemp(prefix="portopt-bench-browser-"))
    app = serve(default_scene(), port=0, block=False, test_mode=True, workers=args.workers,
                store_path=tmp / "app.db")  # fmt: skip
    times = []
    errors = PageErrors()
    try:
        if not app.runner.wait_warm(300):
            raise SystemExit("the app's worker pool did not get warm in 300 s")
        with sync_playwright() as p:
            browser = launch(p)
            page = open_page(browser, f"http://127.0.0.1:{app.server.get_port()}", errors)
            run = page.get_by_role("button", name="Run search", exact=True)
            run.wait_for(timeout=60_000)
            time.sleep(5.0)  # let the first frames and the environment settle
            for i in range(args.runs):
                app.runner.store_path = tmp / f"run{i}.db"  # empty: nothing to reuse
                page.evaluate(ARM)
                run.click()
                ms = page.wait_for_function(FIRST, polling=5, timeout=60_000).json_value()
                times.append(ms / 1e3)
                print(f"  run {i + 1}: first result on the page {ms:.0f} ms after the click",
                      flush=True)  # fmt: skip
                app.cancel_search()
                app.wait_until(lambda: not app.runner.running, 60)
                # The page must show the cancelled state before the next click.
                page.wait_for_function(
                    "() => document.body.innerText.includes('search cancelled')",
                    timeout=30_000,
                )
                time.sleep(1.5)
            browser.close()
    finally:
        app.stop()
    med = statistics.median(times)
    print(
        f"browser: click → first result on the page, median {med * 1e3:.0f} ms "
        f"(min {min(times) * 1e3:.0f}, max {max(times) * 1e3:.0f}, {len(times)} runs); "
        f"goal < {GOAL_S:g} s: {'met' if med < GOAL_S else 'MISSED'}"
    )
    if errors.errors:  # uncaught page errors and console errors during the runs
        print(f"the page reported {len(errors.errors)} error(s):", *errors.errors, sep="\n  ")
        raise SystemExit(1)


if __name__ == "__main__":
    main()
