"""Safe serving: ``portopt serve`` listens on loopback only unless told otherwise.

The servers here are real ``portopt serve`` processes; where they listen is read from
the operating system's table of listening sockets (psutil), and checked by connecting
through loopback and through this machine's network address.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

psutil = pytest.importorskip("psutil")

from portopt_app.server import exposure_warning, is_loopback_host, listen_addresses  # noqa: E402

from portopt_core.errors import InputError  # noqa: E402


def _portopt() -> list[str]:
    """The installed ``portopt`` console script (as a user runs it)."""
    script = Path(sys.executable).with_name("portopt")
    return [str(script)] if script.exists() else [sys.executable, "-m", "portopt_core.cli"]


def _network_ipv4() -> str | None:
    """An IPv4 address of this machine that is not loopback, or None."""
    for addrs in psutil.net_if_addrs().values():
        for a in addrs:
            if a.family == socket.AF_INET and not a.address.startswith("127."):
                return a.address
    return None


def _start(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, int, list[str]]:
    """Start ``portopt serve --port 0 ARGS``; returns (process, bound port, stdout lines)."""
    env = dict(os.environ, PORTOPT_STORE=str(tmp_path / "store.db"), OMP_NUM_THREADS="1")
    err = open(tmp_path / "stderr.txt", "w")  # noqa: SIM115 - read after the process ends
    proc = subprocess.Popen(
        [*_portopt(), "serve", "--port", "0", *args],
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        env=env,
    )
    lines: list[str] = []
    end = time.monotonic() + 90
    port = None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        m = re.match(r"portopt app: open http://\S+:(\d+)$", lines[-1])
        if m:
            port = int(m.group(1))
        if lines[-1].startswith("portopt app: result store "):  # the last start-up line
            break
    if port is None:
        proc.kill()
        proc.wait()
        pytest.fail(f"serve printed no URL: {lines} / {(tmp_path / 'stderr.txt').read_text()}")
    return proc, port, lines


def _stop(proc: subprocess.Popen) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _listening(pid: int, port: int) -> set[str]:
    """The local IP addresses on which process ``pid`` listens on TCP ``port``."""
    conns = psutil.Process(pid).net_connections(kind="inet")
    return {c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN and c.laddr.port == port}


def _connects(ip: str, port: int) -> bool:
    try:
        with socket.create_connection((ip, port), timeout=3):
            return True
    except ConnectionRefusedError:
        return False


def test_loopback_is_told_apart_from_every_other_bind_address():
    for host in ("127.0.0.1", "127.0.0.5", "::1", "localhost"):
        assert is_loopback_host(host), host
    for host in ("0.0.0.0", "::", "", _network_ipv4() or "0.0.0.0"):
        assert not is_loopback_host(host), host
    assert [str(a) for a in listen_addresses("127.0.0.1")] == ["127.0.0.1"]
    assert exposure_warning("0.0.0.0", 8080).count("\n") == 0
    assert "no login" in exposure_warning("0.0.0.0", 8080)
    assert "[::]:8080" in exposure_warning("::", 8080)


def test_a_host_this_machine_cannot_listen_on_is_refused_naming_the_flag(tmp_path):
    with pytest.raises(InputError, match=r"--host: cannot resolve 'no-such-host\.invalid'"):
        listen_addresses("no-such-host.invalid")
    # TEST-NET-3: never an address of this machine. Refused at once (viser would retry
    # 1000 ports and then wait forever).
    t0 = time.monotonic()
    r = subprocess.run(
        [*_portopt(), "serve", "--host", "203.0.113.7"],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PORTOPT_STORE=str(tmp_path / "store.db")),
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --host: cannot listen on 203.0.113.7")
    assert "Traceback" not in r.stderr and time.monotonic() - t0 < 60


def test_default_serve_listens_on_loopback_only(tmp_path):
    proc, port, lines = _start(tmp_path)
    try:
        where = _listening(proc.pid, port)
        print(f"listening address of a default portopt serve: {sorted(where)} port {port}")
        assert where == {"127.0.0.1"}, where
        assert f"portopt app: listening on 127.0.0.1:{port}" in lines
        assert f"portopt app: result store {tmp_path / 'store.db'}" in lines  # $PORTOPT_STORE
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        ip = _network_ipv4()
        if ip is not None:  # from the network the page is not there at all
            assert not _connects(ip, port), f"reachable at {ip}:{port}"
    finally:
        rc = _stop(proc)
    assert rc == 0
    err = (tmp_path / "stderr.txt").read_text()
    assert "warning" not in err and "no login" not in err, err


def test_serving_on_every_interface_warns_once_that_the_page_has_no_login(tmp_path):
    proc, port, lines = _start(tmp_path, "--host", "0.0.0.0")
    try:
        assert _listening(proc.pid, port) == {"0.0.0.0"}
        assert f"portopt app: listening on 0.0.0.0:{port}" in lines
        assert f"portopt app: open http://127.0.0.1:{port}" in lines
        ip = _network_ipv4()
        if ip is not None:
            assert _connects(ip, port)
    finally:
        rc = _stop(proc)
    assert rc == 0
    err = (tmp_path / "stderr.txt").read_text().splitlines()
    warnings = [e for e in err if "warning" in e]
    assert warnings == [exposure_warning("0.0.0.0", port)], err
    assert f"0.0.0.0:{port}" in warnings[0] and "reverse proxy" in warnings[0]


def _probe(port: int, payload: bytes | None = None) -> None:
    """A TCP connection that sends ``payload`` (None: nothing) and closes, as a health
    check, a port scanner or a load balancer would. With a payload it waits until the
    server has dropped the connection (the server logs before it drops it)."""
    with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
        if payload is None:
            return
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        try:
            while s.recv(4096):
                pass
        except (ConnectionResetError, TimeoutError):
            pass


#: What probes send: TLS to a plain port, a line that is not HTTP, half a request.
GARBAGE = (
    b"\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03garbage",
    b"HELLO\r\n\r\n",
    b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n",
)


def test_a_port_probe_or_garbage_leaves_at_most_one_quiet_line_in_the_log(tmp_path):
    """Connections that open and close without HTTP, before and after a page load,
    print no traceback and at most one line in all; the page is still served."""
    proc, port, _ = _start(tmp_path)
    try:
        for _ in range(3):  # before any HTTP request (viser's own filter is not on yet)
            _probe(port)
        for payload in GARBAGE:
            _probe(port, payload)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
        for payload in (None, None, *GARBAGE):  # and after a page load
            _probe(port, payload)
        time.sleep(1.0)  # the bare connects are logged (or not) by now
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
    finally:
        rc = _stop(proc)
    assert rc == 0
    err = (tmp_path / "stderr.txt").read_text()
    print(f"stderr after 11 probes:\n{err}")
    assert "Traceback" not in err and "handshake failed" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) <= 1, lines
    if lines:
        assert lines[0].startswith("portopt app: ignored a connection from 127.0.0.1:"), lines


def test_a_request_the_server_fails_on_is_still_logged_with_its_traceback(tmp_path):
    """A real error stays visible. viser's file server raises on a path longer than
    the file system allows (OSError ENAMETOOLONG, answered with HTTP 500); viser itself
    hides every failed handshake once a page has loaded, so this checks it is shown."""
    proc, port, _ = _start(tmp_path)
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200
        _probe(port)  # a probe in between stays quiet
        with pytest.raises(urllib.error.HTTPError) as failed:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/{'a' * 300}.js", timeout=10)
        assert failed.value.code == 500
        failed.value.close()  # websockets logs the failure once the connection is closed
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as r:
            assert r.status == 200  # and the server goes on serving
    finally:
        rc = _stop(proc)
    assert rc == 0
    err = (tmp_path / "stderr.txt").read_text()
    print(f"stderr:\n{err}")
    assert err.count("portopt app: the server failed on a request from 127.0.0.1:") == 1, err
    assert err.count("Traceback (most recent call last)") == 1, err
    assert "OSError: [Errno 36] File name too long" in err, err
    assert "ignored a connection" in err  # the probe's one line
