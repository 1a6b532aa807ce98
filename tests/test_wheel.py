"""A built wheel, installed into a fresh venv and run outside the source tree, works.

The editable install (``pip install -e .``, used by CI and scripts/run.sh) finds
everything through the checkout, so it hides files missing from the wheel. Here the
wheel is built from a copy of the tree, installed into a new venv that cannot see the
checkout, and the console script is run from an empty folder: the default scene, one
simulation (robot URDF), a tiny search (worker processes) and the page (robot meshes)
must all work from the installed package data alone.

No network: the wheel is built without build isolation (the test extra pins a setuptools
that can build it) and the new venv borrows the dependencies already installed in this
one through a ``.pth`` file listing plain directories. Plain directories only: the
``.pth`` files inside them (among them the editable install's import hook, which would
map ``portopt_core`` back to the checkout) are not run for such entries.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
import urllib.request
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
#: Not part of the source a wheel is built from (and big, or written by other runs).
_NOT_SOURCE = shutil.ignore_patterns(
    ".git", ".venv", "build", "dist", "*.egg-info", "__pycache__", ".*_cache", "runs"
)


#: Bound on one command of the installed wheel [s]: its first simulation compiles the numba
#: step (~95 s of CPU); beside two busy loops and the rest of the suite it got a quarter
#: of a core and ran past 300 s.
COMMAND_TIMEOUT_S = 1200.0


def _run(args: list[str], cwd: Path, env: dict[str, str], timeout: float = COMMAND_TIMEOUT_S):
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _dependency_dirs() -> list[str]:
    """This venv's import directories (site-packages and what its .pth files added).

    Only directories under this venv's prefix: a checkout path on sys.path (an editable
    install in "compat" mode, or the test's own rootdir) must not leak into the new venv.
    """
    prefix = Path(sys.prefix).resolve()
    dirs = []
    for p in sys.path:
        if p and Path(p).is_dir() and Path(p).resolve().is_relative_to(prefix):
            dirs.append(str(Path(p).resolve()))
    return list(dict.fromkeys(dirs))


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> dict:
    """A fresh venv with the wheel installed; returns its paths and a clean environment."""
    import setuptools

    major = int(setuptools.__version__.split(".")[0])
    assert major >= 77, (
        f"setuptools {setuptools.__version__} cannot build portopt (license = SPDX string); "
        "install the test extra: pip install -e '.[test]'"
    )
    root = tmp_path_factory.mktemp("wheel")
    # A copy, so the in-tree build (build/, *.egg-info) never touches the shared checkout.
    src = root / "src"
    shutil.copytree(REPO, src, ignore=_NOT_SOURCE)
    wheels = root / "wheels"
    r = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-q",
            "-w",
            str(wheels),
            str(src),
        ],
        cwd=root,
        env=dict(os.environ),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    (wheel,) = wheels.glob("portopt-*.whl")

    venv = root / "venv"
    r = _run(
        [sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=root, env=dict(os.environ)
    )
    assert r.returncode == 0, r.stderr
    py = venv / "bin" / "python"
    # Installed before the dependencies are made visible, so pip sees an empty venv
    # (it must not find, let alone uninstall, this venv's editable portopt).
    r = _run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            "--ignore-installed",
            str(wheel),
        ],
        cwd=root,
        env=dict(os.environ),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    site = Path(
        _run(
            [str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
            cwd=root,
            env=dict(os.environ),
        ).stdout.strip()
    )
    assert site.is_dir() and site.is_relative_to(venv)
    assert sysconfig.get_path("purelib") != str(site)
    (site / "zz_portopt_test_deps.pth").write_text(
        "".join(d + "\n" for d in _dependency_dirs()), encoding="utf-8"
    )

    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env.update(
        PATH=f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
        VIRTUAL_ENV=str(venv),
        PORTOPT_STORE=str(root / "store.db"),
        OMP_NUM_THREADS="1",
    )
    cwd = root / "elsewhere"
    cwd.mkdir()
    return {"venv": venv, "site": site, "bin": venv / "bin", "env": env, "cwd": cwd}


def test_the_wheel_is_what_runs(installed):
    """Guard for the tests below: they exercise the wheel, not the checkout."""
    code = (
        "import json, importlib.resources as r, portopt_core, portopt_app\n"
        "import portopt_core.case.io as s\n"
        "print(json.dumps([portopt_core.__file__, portopt_app.__file__,"
        " str(s.default_scene_path()),"
        " str(r.files('portopt_core'))]))"
    )
    r = _run([str(installed["bin"] / "python"), "-c", code], installed["cwd"], installed["env"])
    assert r.returncode == 0, r.stderr
    site = installed["site"]
    for f in json.loads(r.stdout):
        assert Path(f).is_relative_to(site), f"{f} is not in the new venv's {site}"
        assert not Path(f).is_relative_to(REPO), f
    # The assets ship inside portopt's package: a top-level `assets` package in
    # site-packages would clash with any other distribution's.
    assert not (site / "assets").exists()
    # Likewise the app installs as portopt_app: nothing named `app` at the top.
    assert not (site / "app").exists() and (site / "portopt_app" / "server.py").is_file()

    # Every data file of the checkout's assets/ is in the wheel (a new kind of file that
    # the package-data globs miss would otherwise only show up as a user's crash).
    def data_files(root: Path) -> set[str]:
        return {
            p.relative_to(root).as_posix()
            for p in root.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc"
        }

    shipped = data_files(site / "portopt_core" / "assets")
    assert "scenes/default.json" in shipped and "robot/kuka_iiwa14_iges.urdf" in shipped
    assert shipped == data_files(REPO / "assets")


def test_the_installed_console_script_runs_the_default_case(installed):
    exe, cwd, env = str(installed["bin"] / "portopt"), installed["cwd"], installed["env"]

    r = _run([exe, "scene", "--default"], cwd, env)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["schema"] == "portopt.scene/1"

    # The first simulation of a fresh install compiles the numba step (cache=True writes
    # next to the installed module, or to the user cache when site-packages is read-only).
    r = _run([exe, "simulate", "--z", "0.1", "--alpha", "100", "--out", "t.json"], cwd, env)
    assert r.returncode == 0, r.stderr
    traj = json.loads((cwd / "t.json").read_text(encoding="utf-8"))
    assert traj["schema"] == "portopt.trajectory/1"
    assert traj["feasible"] is True, traj["reason"]

    r = _run(
        [
            exe,
            "search",
            "--z-min",
            "0.1",
            "--z-max",
            "0.1",
            "--alpha-min",
            "100",
            "--alpha-max",
            "100",
            "--no-resilience",
            "--workers",
            "1",
            "--quiet",
            "--out",
            "s.json",
        ],
        cwd,
        env,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads((cwd / "s.json").read_text(encoding="utf-8"))
    assert res["stats"]["grid_ports"] == 1 and res["stats"]["feasible_ports"] == 1, res["stats"]


def test_the_installed_app_serves_its_page(installed):
    """`portopt serve` builds the robot view from the shipped meshes, then serves the page."""
    exe, cwd, env = str(installed["bin"] / "portopt"), installed["cwd"], installed["env"]
    err = open(cwd / "serve.err", "w")  # noqa: SIM115 - read after the process ends
    proc = subprocess.Popen(
        [exe, "serve", "--port", "0", "--workers", "1"],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
    )
    try:
        port, lines = None, []
        end = time.monotonic() + COMMAND_TIMEOUT_S
        while time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
            m = re.match(r"portopt app: open http://\S+:(\d+)$", lines[-1])
            if m:
                port = int(m.group(1))
                break
        assert port is not None, f"{lines} / {(cwd / 'serve.err').read_text()}"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as resp:
            assert resp.status == 200
            assert b"<html" in resp.read().lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(300) == 0, (cwd / "serve.err").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()


def test_the_compiled_step_runs_from_a_read_only_install(installed, tmp_path):
    """numba's cache=True in a read-only site-packages with a read-only home still runs.

    numba caches next to the module, else in the user's cache directory; with neither
    writable (a container's read-only image and home) every ``@njit(cache=True)`` raised
    at import, so nothing could simulate. Last in this file: it makes the installed
    package read-only for a while.
    """
    pkg = installed["site"] / "portopt_core"
    home = tmp_path / "home"
    home.mkdir()
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    # root ignores file modes; drop the capabilities that let it (only for the child).
    prefix = []
    if os.geteuid() == 0:
        if shutil.which("setpriv") is None:
            pytest.skip("running as root without setpriv: cannot make a directory read-only")
        prefix = ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]
    env = {k: v for k, v in installed["env"].items() if not k.startswith(("XDG_", "NUMBA_"))}
    env.update(HOME=str(home), TMPDIR=str(tmp))
    code = (
        "import numpy as np\n"
        "from numba.core import config\n"
        "from portopt_core.sim import step_kernel as k\n"
        "assert k._dot3(np.ones(3), np.ones(3)) == 3.0\n"
        "print(config.CACHE_DIR)\n"
    )
    modes = {p: p.stat().st_mode for p in [pkg, *pkg.rglob("*")] if p.is_dir()}
    try:
        for p in modes:
            p.chmod(0o555)
        home.chmod(0o555)
        probe = _run([*prefix, "sh", "-c", f"touch {pkg}/probe"], tmp_path, env)
        if probe.returncode == 0:
            pytest.skip("cannot make the installed package read-only here")
        r = _run([*prefix, str(installed["bin"] / "python"), "-c", code], tmp_path, env)
    finally:
        home.chmod(0o755)
        for p, mode in modes.items():
            p.chmod(mode)
    assert r.returncode == 0, r.stderr
    cache = Path(r.stdout.strip())
    assert cache.is_relative_to(tmp), cache
    assert any(cache.rglob("step_kernel._dot3-*.nbi")), sorted(cache.rglob("*"))
