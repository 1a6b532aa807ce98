"""Stop signals leave nothing running: ``portopt serve``, the app and ``portopt search``.

Every process here is real: a ``portopt`` command (or a small script driving the app)
started in its own session, sent a real SIGTERM, SIGINT, SIGHUP (or SIGKILL) at a
chosen moment: during start-up, during the warm-up, once warm, during a search and a
replay. Every process it started (worker pool, helper process, multiprocessing's
resource tracker) inherits an environment marker, ``PORTOPT_TEST_TAG=<uuid>``; the
leftovers are found by scanning ``/proc/*/environ`` for it, not by name, and every one
must have exited within :data:`EXIT_WITHIN_S` of the signal. The result store must then
open and pass SQLite's integrity check, with the runs the search had stored.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from portopt_core.search.store import ResultStore

pytestmark = pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")

#: Every process portopt started must be gone this long after the signal [s] (issue 9).
EXIT_WITHIN_S = 10.0
TAG = "PORTOPT_TEST_TAG"
#: A small region (9 ports, 97 simulations with resilience): a search that lasts
#: several seconds on one worker, so that a signal lands in the middle of it.
REGION = ["--z-min", "0.0", "--z-max", "0.1", "--alpha-min", "95", "--alpha-max", "105"]


def _portopt() -> list[str]:
    """The installed ``portopt`` console script (as a user runs it)."""
    script = Path(sys.executable).with_name("portopt")
    return [str(script)] if script.exists() else [sys.executable, "-m", "portopt_core.cli"]


def _tagged(tag: str) -> dict[int, str]:
    """{pid: command line} of every live process whose environment holds ``TAG=tag``."""
    want = f"{TAG}={tag}".encode()
    out: dict[int, str] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/environ", "rb") as f:
                env = f.read().split(b"\0")
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                state = f.read().rsplit(b")", 1)[1].split()[0]
            with open(f"/proc/{entry.name}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # gone meanwhile, or not ours to read
            continue
        if want in env and state != b"Z":  # a zombie has exited; only its parent is late
            out[int(entry.name)] = cmd[:110]
    return out


class Run:
    """One tagged process tree: started in its own session, its output in files."""

    def __init__(self, tmp_path: Path, argv: list[str]) -> None:
        self.tag = uuid.uuid4().hex
        self.store = tmp_path / "runs.db"
        self.out_path = tmp_path / "stdout.txt"
        self.err_path = tmp_path / "stderr.txt"
        # PYTHONFAULTHANDLER: a process that does not exit can be made to print where
        # each of its threads is (SIGABRT), for the failure message.
        env = dict(
            os.environ, PORTOPT_STORE=str(self.store), OMP_NUM_THREADS="1", PYTHONFAULTHANDLER="1"
        )
        env[TAG] = self.tag
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            # Own session: a signal meant for pytest never reaches it, and killpg can
            # play a terminal's Ctrl-C (which reaches the whole foreground group).
            self.proc = subprocess.Popen(
                argv, stdout=out, stderr=err, env=env, cwd=tmp_path, start_new_session=True
            )
        self.t0 = time.monotonic()

    def stdout(self) -> str:
        return self.out_path.read_text()

    def stderr(self) -> str:
        return self.err_path.read_text()

    def wait_for(self, predicate, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if predicate():
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.kill_all()
        pytest.fail(f"{what}: not seen (rc {self.proc.poll()})\n{self.stdout()}\n{self.stderr()}")

    def wait_line(self, text: str, timeout: float = 120.0) -> None:
        self.wait_for(lambda: text in self.stdout(), timeout, repr(text))

    def signal(self, sig: int, group: bool = False) -> float:
        """Send ``sig`` (to the whole process group with ``group``); returns when [s]."""
        if group:
            os.killpg(self.proc.pid, sig)
        else:
            self.proc.send_signal(sig)
        return time.monotonic()

    def gone_after(self, sent: float) -> tuple[float, dict[int, str]]:
        """Wait until no tagged process is left or EXIT_WITHIN_S [s] from ``sent`` pass;
        returns (seconds from the signal, {pid: command} still alive then)."""
        end = sent + EXIT_WITHIN_S
        while True:
            self.proc.poll()  # reap the direct child: a zombie is not a leftover
            left = _tagged(self.tag)
            if not left or time.monotonic() >= end:
                return time.monotonic() - sent, left
            time.sleep(0.1)

    def kill_all(self) -> None:
        """SIGKILL every tagged process (a failing test must not leave any behind)."""
        for pid in _tagged(self.tag):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)

    def assert_all_gone(self, sent: float, what: str) -> float:
        took, left = self.gone_after(sent)
        if left:
            if self.proc.poll() is None:  # the command itself is stuck: where?
                self.proc.send_signal(signal.SIGABRT)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(3)
            self.kill_all()
        assert not left, (
            f"{what}: {len(left)} process(es) still running {took:.1f} s after the signal:\n"
            + "\n".join(f"  {pid}: {cmd}" for pid, cmd in sorted(left.items()))
            + f"\n--- stdout\n{self.stdout()}\n--- stderr\n{self.stderr()[-3000:]}"
        )
        print(f"{what}: everything exited {took:.2f} s after the signal")
        return took

    def assert_store_ok(self) -> int:
        """The store (if the run created one) opens as a portopt store and SQLite finds
        nothing wrong in it; returns how many runs it holds."""
        if not self.store.exists():
            return 0
        with ResultStore(self.store) as st:
            assert st.con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            return st.count()


def _stored_runs(path: Path) -> int:
    """Runs committed so far to a store another process is writing (read-only look)."""
    if not path.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0)
        try:
            return con.execute("SELECT count(*) FROM runs").fetchone()[0]
        finally:
            con.close()
    except sqlite3.Error:  # not created yet / being created
        return 0


# ----------------------------------------------------------- portopt serve start-up
@pytest.mark.parametrize(
    "sig, when, group",
    [
        # Seconds after the command starts: in Python's start-up, importing the app.
        (signal.SIGTERM, 0.3, False),
        (signal.SIGINT, 1.0, False),
        # The moment its first child process appears (the app is being built: the
        # helper and the pool's workers spawning, no address printed yet): the issue's
        # stray-worker window.
        (signal.SIGTERM, "child", False),
        (signal.SIGHUP, "child", False),
        # A terminal's Ctrl-C reaches every process of the foreground group at once;
        # so does a service manager's SIGTERM (systemd's default KillMode).
        (signal.SIGINT, "child", True),
        (signal.SIGTERM, "child", True),
        # Once it has printed its address: the workers are warming up.
        (signal.SIGTERM, "started", False),
    ],
    ids=[
        "SIGTERM-0.3s",
        "SIGINT-1s",
        "SIGTERM-first-child",
        "SIGHUP-first-child",
        "group-SIGINT-first-child",
        "group-SIGTERM-first-child",
        "SIGTERM-warming",
    ],
)
def test_serve_stopped_during_start_up_leaves_no_process(tmp_path, sig, when, group):
    run = Run(tmp_path, [*_portopt(), "serve", "--port", "0", "--workers", "1"])
    if when == "started":
        run.wait_line("portopt app: result store ")
    elif when == "child":
        run.wait_for(lambda: len(_tagged(run.tag)) >= 2, 60, "a first child process")
    else:
        time.sleep(max(0.0, when - (time.monotonic() - run.t0)))
    had = len(_tagged(run.tag))
    sent = run.signal(sig, group)
    run.assert_all_gone(sent, f"serve, {signal.Signals(sig).name} at {when} ({had} processes)")
    rc = run.proc.wait(5)
    if group and sig == signal.SIGTERM:
        # Its children die of the signal too: stopped as asked, either cleanly or, when
        # a worker died before the app was built, as "interrupted"; never an error.
        assert rc in (0, 130) and "internal error" not in run.stderr(), (rc, run.stderr())
    elif "portopt app: result store" in run.stdout() or when != 0.3:
        # Its handlers were in place (the command installs them before its imports): a
        # clean stop, not a death by the signal. At 0.3 s Python itself may not have
        # started the command yet (nothing to stop: it dies of the signal).
        assert rc == 0 and "portopt app: stopped" in run.stdout(), (rc, run.stdout())
    run.assert_store_ok()


def test_serve_killed_outright_leaves_no_process(tmp_path):
    """SIGKILL (the OOM killer, a service manager's last resort): no handler runs, so
    the children must notice on their own that their parent is gone."""
    run = Run(tmp_path, [*_portopt(), "serve", "--port", "0", "--workers", "1"])
    run.wait_line("portopt app: result store ")
    time.sleep(1.0)  # the helper and the worker exist and are warming up
    assert len(_tagged(run.tag)) >= 3, _tagged(run.tag)  # server, helper, worker (+tracker)
    sent = run.signal(signal.SIGKILL)
    run.assert_all_gone(sent, "serve, SIGKILL")
    assert run.proc.wait(5) == -signal.SIGKILL
    run.assert_store_ok()


# ------------------------------------------------------- the app: warm, searching
#: Drives the app as `portopt serve` runs it (the same StopRequest installed first, the
#: same run_until_stopped at the end), with a search and a replay started in between.
APP_SCRIPT = textwrap.dedent(
    """
    import sys
    from portopt_core.signals import StopRequest
    with StopRequest() as stop:  # what `portopt serve` installs before anything starts
        from portopt_app.server import run_until_stopped, serve
        from portopt_core.case.io import default_scene
        from portopt_core.search import key
        # The default case: the workers are warm for it, and its full resilient search
        # (8706 simulations) is certainly still running when the signal comes.
        app = serve(default_scene(), port=0, workers=1, block=False, test_mode=True)
        assert app.runner.wait_warm(120), "the workers did not warm up"
        print("SCRIPT: warm", flush=True)
        if sys.argv[1] == "search":
            app.run_search(resilience=True)
            assert app.wait_until(lambda: app.state.snapshot()["done"] >= 1, 120)
            k = next(iter(app.state.summaries))
            app.select(key(*k))  # its replay runs in the helper process
            print("SCRIPT: searching", app.state.snapshot()["done"], flush=True)
        run_until_stopped(app, stop)
    """
)


@pytest.mark.parametrize(
    "moment, sig",
    [("warm", signal.SIGTERM), ("search", signal.SIGHUP)],
    ids=["warm-SIGTERM", "search+replay-SIGHUP"],
)
def test_app_stopped_once_warm_or_during_a_search_and_a_replay_leaves_no_process(
    tmp_path, moment, sig
):
    run = Run(tmp_path, [sys.executable, "-c", APP_SCRIPT, moment])
    run.wait_line(f"SCRIPT: {'searching' if moment == 'search' else 'warm'}")
    sent = run.signal(sig)
    run.assert_all_gone(sent, f"app, {signal.Signals(sig).name} {moment}")
    assert run.proc.wait(5) == 0, run.stderr()[-3000:]
    assert "portopt app: stopped" in run.stdout()
    stored = run.assert_store_ok()
    if moment == "search":  # what arrived before the stop is kept, and it did stop
        assert 1 <= stored < 8706


# ------------------------------------------------------------------ portopt search
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=lambda s: s.name)
def test_search_stopped_mid_search_writes_what_finished_and_leaves_no_process(tmp_path, sig):
    out = tmp_path / "search.json"
    store = tmp_path / "runs.db"
    argv = [*_portopt(), "search", *REGION, "--workers", "1", "--quiet"]
    run = Run(tmp_path, [*argv, "--store", str(store), "--out", str(out)])
    run.wait_for(lambda: _stored_runs(store) >= 1, 120, "a first stored simulation")
    sent = run.signal(sig)
    run.assert_all_gone(sent, f"search, {signal.Signals(sig).name}")
    rc = run.proc.wait(5)
    # Like Ctrl-C: the search is cancelled, what finished is written, exit 130.
    assert rc == 130, (rc, run.stderr())
    doc = json.loads(out.read_text())
    assert doc["cancelled"] is True
    assert 1 <= doc["stats"]["simulations"] < doc["stats"]["unique_locations"]
    assert run.assert_store_ok() >= 1
