"""What the app's page costs: an idle page, and the full default search with the page open.

    python benchmarks/bench_page.py [--baseline /tmp/x/wt_page] [--repeats 3] [--workers 2]

For each checkout (this one, and ``--baseline``, e.g. a ``git worktree`` of an older
commit, run from its own folder with ``PYTHONPATH`` set to it):

(a) **Idle page.** The app runs as its own process (``serve`` on the default case, a
    fresh store, loopback, a free port); headless Chromium opens its page (software
    WebGL, as on these machines) and the page is left alone. After it has settled, the
    CPU of Chromium's process tree (every Chromium process this script started: the
    browser, the renderer, the GPU process) and of the server's process (its worker
    processes apart) are read with psutil over ``--windows`` windows of ``--idle-s``
    seconds; the median is reported, in cores.
(b) **The full default resilient search**, from the CLI (``portopt search --workers N``:
    the process's wall time, start-up included) and in the app with its page open in
    headless Chromium on the same machine (from the click on ``Run search`` in the page
    to the page saying "search done"; the app's worker pool is warm, a fresh store every
    time so nothing is reused), alternately, ``--repeats`` times each; the medians and
    their ratio app / CLI, with the page's and the server's CPU during the app's runs.

Needs /usr/bin/chromium and playwright (the [test] extra). The machine is shared: the
1-minute load is printed with every figure; rerun when it is quiet.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
# The real-browser tests' Chromium launch and page-error watch (tests/browser_util.py).
sys.path.insert(0, str(ROOT / "tests"))
from browser_util import PageErrors, button, launch, open_page  # noqa: E402

#: The app process: ``serve`` of the checkout in its cwd (argv: store path, workers).
SERVER_CODE = (
    "import sys\n"
    "from app.server import serve\n"
    "from portopt_core.case.io import default_scene\n"
    "serve(default_scene(), host='127.0.0.1', port=0, workers=int(sys.argv[2]),"
    " store_path=sys.argv[1])\n"
)
#: The CLI of the checkout (argv: the ``portopt`` arguments).
CLI_CODE = "import sys\nfrom portopt_core.cli import main\nsys.exit(main(sys.argv[1:]))\n"
#: The page's status line once the search has ended.
DONE = re.compile(r"search done")


def load() -> float:
    """The 1-minute load average."""
    return os.getloadavg()[0]


def cpu_s(procs: list[psutil.Process]) -> float:
    """User + system CPU time [s] of ``procs`` (those still alive)."""
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
    return total


def chromium_procs() -> list[psutil.Process]:
    """Every Chromium process this script started (through playwright's driver)."""
    me = psutil.Process()
    return [p for p in me.children(recursive=True) if "chrom" in p.name().lower()]


@dataclass
class Server:
    """The app of one checkout, running as its own process."""

    tree: Path
    workers: int
    proc: subprocess.Popen = field(init=False)
    url: str = field(init=False)
    tmp: tempfile.TemporaryDirectory = field(init=False)

    def __post_init__(self) -> None:
        self.tmp = tempfile.TemporaryDirectory(prefix="portopt-bench-page-")
        env = dict(os.environ, PYTHONPATH=str(self.tree))
        store = str(Path(self.tmp.name) / "store.db")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SERVER_CODE, store, str(self.workers)],
            cwd=self.tree,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            m = re.search(r"portopt app: open (http\S+)", line)
            if m:
                self.url = m.group(1)
                break
        else:
            raise RuntimeError(f"the app of {self.tree} did not start")

    def main(self) -> psutil.Process:
        return psutil.Process(self.proc.pid)

    def settle(self, quiet_core: float = 0.1, timeout: float = 90.0) -> None:
        """Wait until the app's whole process tree (workers warm) uses < quiet_core."""
        end = time.monotonic() + timeout
        tree = [self.main(), *self.main().children(recursive=True)]
        while time.monotonic() < end:
            c0 = cpu_s(tree)
            time.sleep(2.0)
            if (cpu_s(tree) - c0) / 2.0 < quiet_core:
                return

    def stop(self) -> None:
        self.proc.terminate()  # SIGTERM: the app stops its workers and itself
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.tmp.cleanup()


def open_app_page(browser, server: Server, errors: PageErrors):
    pg = open_page(browser, server.url, errors)
    pg.locator("canvas[data-engine]").wait_for(state="visible", timeout=90_000)
    button(pg, "Run search").wait_for(timeout=90_000)
    return pg


def idle(browser, tree: Path, workers: int, windows: int, secs: float) -> dict:
    """Median CPU [cores] of Chromium and of the server over idle windows of ``secs``."""
    server = Server(tree, workers)
    errors = PageErrors()
    try:
        pg = open_app_page(browser, server, errors)
        server.settle()
        pg.wait_for_timeout(5000)  # the page's own first frames and plots
        chrome, srv = [], []
        for _ in range(windows):
            procs = chromium_procs()
            c0, s0, t0 = cpu_s(procs), cpu_s([server.main()]), time.monotonic()
            pg.wait_for_timeout(secs * 1000)  # playwright's wait: events keep flowing
            dt = time.monotonic() - t0
            chrome.append((cpu_s(procs) - c0) / dt)
            srv.append((cpu_s([server.main()]) - s0) / dt)
        errors.check()
        pg.context.close()
        return {
            "chromium_cores": statistics.median(chrome),
            "server_cores": statistics.median(srv),
            "windows": [round(c, 3) for c in chrome],
        }
    finally:
        server.stop()


def cli_search(tree: Path, workers: int) -> float:
    """Wall time [s] of ``portopt search`` of the default case from ``tree``."""
    with tempfile.TemporaryDirectory(prefix="portopt-bench-cli-") as tmp:
        env = dict(os.environ, PYTHONPATH=str(tree))
        args = ["search", "--workers", str(workers), "--out", f"{tmp}/s.json", "--quiet"]
        t0 = time.monotonic()
        subprocess.run([sys.executable, "-c", CLI_CODE, *args], cwd=tree, env=env, check=True)
        return time.monotonic() - t0


def app_search(browser, tree: Path, workers: int, screenshot: Path | None = None) -> dict:
    """The default search started in the page: wall time [s] from the click to the page
    saying it is done, and the CPU [cores] of Chromium and the server meanwhile."""
    server = Server(tree, workers)
    errors = PageErrors()
    try:
        pg = open_app_page(browser, server, errors)
        server.settle()
        procs = chromium_procs()
        c0, s0 = cpu_s(procs), cpu_s([server.main()])
        t0 = time.monotonic()
        button(pg, "Run search").click()
        while not DONE.search(pg.inner_text("body")):
            pg.wait_for_timeout(200)
        dt = time.monotonic() - t0
        out = {
            "wall_s": dt,
            "chromium_cores": (cpu_s(procs) - c0) / dt,
            "server_cores": (cpu_s([server.main()]) - s0) / dt,
        }
        if screenshot is not None:
            pg.wait_for_timeout(3000)  # the last colours drawn
            pg.screenshot(path=str(screenshot))
        errors.check()
        pg.context.close()
        return out
    finally:
        server.stop()


def measure(browser, tree: Path, args) -> dict:
    print(f"== {tree} (load {load():.1f})", flush=True)
    res: dict = {"tree": str(tree)}
    res["idle"] = idle(browser, tree, args.workers, args.windows, args.idle_s)
    res["idle"]["load"] = load()
    i = res["idle"]
    print(
        f"  idle page: Chromium {i['chromium_cores']:.3f} core (windows {i['windows']}), "
        f"server {i['server_cores']:.3f} core, load {i['load']:.1f}",
        flush=True,
    )
    if args.skip_search:
        return res
    cli, app = [], []
    for r in range(args.repeats):
        t = cli_search(tree, args.workers)
        cli.append(t)
        print(f"  run {r + 1}: CLI {t:.1f} s (load {load():.1f})", flush=True)
        shot = args.screenshot if (r == 0 and tree == args.tree.resolve()) else None
        a = app_search(browser, tree, args.workers, shot)
        app.append(a)
        print(
            f"  run {r + 1}: app {a['wall_s']:.1f} s, Chromium {a['chromium_cores']:.2f} core, "
            f"server {a['server_cores']:.2f} core (load {load():.1f})",
            flush=True,
        )
    res["cli_s"] = cli
    res["app"] = app
    res["cli_median_s"] = statistics.median(cli)
    res["app_median_s"] = statistics.median(a["wall_s"] for a in app)
    res["ratio"] = res["app_median_s"] / res["cli_median_s"]
    res["app_chromium_cores"] = statistics.median(a["chromium_cores"] for a in app)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--baseline", type=Path, help="another checkout, measured the same way")
    ap.add_argument("--tree", type=Path, default=ROOT, help="the checkout (default: this one)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--idle-s", type=float, default=20.0)
    ap.add_argument("--skip-search", action="store_true", help="only the idle page")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--screenshot", type=Path, help="the page after the first app search")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    trees = [args.tree.resolve()] + ([args.baseline.resolve()] if args.baseline else [])
    results = []
    with sync_playwright() as p:
        browser = launch(p)
        try:
            for tree in trees:
                results.append(measure(browser, tree, args))
        finally:
            browser.close()
    print("\n| checkout | idle Chromium [core] | idle server [core] | CLI [s] | app [s] | "
          "app / CLI | Chromium in search [core] |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for r in results:
        i = r["idle"]
        if "ratio" in r:
            tail = (
                f"{r['cli_median_s']:.1f} | {r['app_median_s']:.1f} | {r['ratio']:.2f} | "
                f"{r['app_chromium_cores']:.2f}"
            )
        else:
            tail = "– | – | – | –"
        print(f"| {r['tree']} | {i['chromium_cores']:.3f} | {i['server_cores']:.3f} | {tail} |")
    print(f"load at the end {load():.1f}, {psutil.cpu_count()} cores")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
