"""The case and run store: schema, durability across SIGKILL, sharing between processes,
clear refusal of files that are not stores, and resuming a killed search exactly."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from portopt_core import __version__
from portopt_core.case.io import default_scene
from portopt_core.search.store import (
    APPLICATION_ID,
    SCHEMA_VERSION,
    ResultStore,
    StoreError,
    case_key,
    default_store_path,
    open_case,
)

#: 3 × 3 ports with resilience: 9 + their neighbours (long enough to be killed mid-way).
REGION = (
    "--z-min", "-0.05", "--z-max", "0.05", "--z-step", "0.05",
    "--alpha-min", "95", "--alpha-max", "105", "--alpha-step", "5",
)  # fmt: skip
#: Stats that legitimately differ between a resumed and a clean run.
RUN_DEPENDENT = {
    "wall_s", "reused", "simulations", "steps", "worker_deaths", "pool_restarts", "rounds",
    "first_result_s",
}  # fmt: skip


def _summary(z: float, a: float, F: float = -1.0) -> dict:
    return {"z_m": z, "alpha_deg": a, "feasible": True, "reason": "", "metrics": {"F": F}}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "portopt_core.cli", *args]


def test_a_case_and_its_runs_are_listed_with_scene_version_and_counts(tmp_path: Path) -> None:
    scene = default_scene()
    doc, cfg = scene.to_dict(), {"damping_arm": 0.02}
    k = case_key(doc, cfg)
    with ResultStore(tmp_path / "s.db") as st:
        st.put_case(k, doc, cfg, resilience=False)
        st.put(k, 0.05, 100.0, _summary(0.05, 100.0, -2.5))
        st.put(k, 0.1 + 0.2 - 0.3, 95.0, _summary(0.0, 95.0))  # float noise: same key as 0.0
        st.put(k, 0.0, 95.0, _summary(0.0, 95.0, -7.0))  # replaces, does not add
        cases = st.cases()
    assert len(cases) == 1
    c = cases[0]
    assert c.case_key == k and c.n_runs == 2 and c.software_version == __version__
    assert c.scene_doc == doc and c.config_doc == cfg and c.resilience is False
    assert c.scene_hash == scene.hash() and c.name == doc.get("name", "")
    reopened, runs = open_case(tmp_path / "s.db", k)
    assert reopened.hash() == scene.hash()
    assert set(runs) == {(0.05, 100.0), (0.0, 95.0)}
    assert runs[(0.0, 95.0)]["metrics"]["F"] == -7.0
    with pytest.raises(StoreError, match="not in the store"):
        open_case(tmp_path / "s.db", "nope")


def test_the_file_says_it_is_a_portopt_store_of_this_schema(tmp_path: Path) -> None:
    ResultStore(tmp_path / "s.db").close()
    con = sqlite3.connect(tmp_path / "s.db")
    assert con.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    assert con.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="newer portopt"):
        ResultStore(tmp_path / "s.db")


@pytest.mark.parametrize(
    "content, message",
    [
        (b"this is a JSON file, not a database\n" * 40, "is not a portopt store"),
        (None, "not a portopt store .it holds tables \\['patients'\\]"),
    ],
)
def test_a_file_that_is_not_a_store_is_refused_and_left_untouched(
    tmp_path: Path, content: bytes | None, message: str
) -> None:
    p = tmp_path / "x.db"
    if content is None:
        con = sqlite3.connect(p)
        con.execute("CREATE TABLE patients (name TEXT)")
        con.commit()
        con.close()
    else:
        p.write_bytes(content)
    before = p.read_bytes()
    with pytest.raises(StoreError, match=message):
        ResultStore(p)
    assert p.read_bytes() == before


def test_a_store_of_the_first_schema_is_migrated_keeping_its_runs(tmp_path: Path) -> None:
    p = tmp_path / "old.db"
    con = sqlite3.connect(p)
    con.execute(
        "CREATE TABLE runs (case_key TEXT, z_nm INTEGER, alpha_ndeg INTEGER,"
        " summary TEXT, PRIMARY KEY (case_key, z_nm, alpha_ndeg))"
    )
    con.execute("INSERT INTO runs VALUES ('k', 50000000, 100000000000, ?)", (json.dumps({"a": 1}),))
    con.commit()
    con.close()
    with ResultStore(p) as st:
        assert st.runs("k") == {(0.05, 100.0): {"a": 1}}
        assert st.runs("k", software_version=__version__) == {}  # made by an unknown version
        st.put("k", 0.0, 90.0, {"b": 2})
        assert st.count("k") == 2


def test_default_store_is_in_the_user_data_dir_unless_the_environment_says(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from platformdirs import user_data_dir

    monkeypatch.delenv("PORTOPT_STORE", raising=False)
    assert default_store_path() == Path(user_data_dir("portopt", appauthor=False)) / "runs.db"
    monkeypatch.setenv("PORTOPT_STORE", str(tmp_path / "mine.db"))
    assert default_store_path() == tmp_path / "mine.db"


_WRITER = """
import sys
from portopt_core.search.store import ResultStore
st = ResultStore(sys.argv[1])
tag = int(sys.argv[2])
for i in range(200):
    st.put("shared", tag + i * 1e-3, 90.0, {"writer": tag, "i": i})
st.close()
"""


def test_two_processes_write_one_store_at_once_without_losing_a_run(tmp_path: Path) -> None:
    p = tmp_path / "shared.db"
    ResultStore(p).close()
    procs = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(p), str(tag)], stderr=subprocess.PIPE)
        for tag in (1, 2)
    ]
    for pr in procs:
        _, err = pr.communicate(timeout=120)
        assert pr.returncode == 0, err.decode()
    with ResultStore(p) as st:
        runs = st.runs("shared")
    assert len(runs) == 400
    assert {r["writer"] for r in runs.values()} == {1, 2}


def test_threads_opening_a_new_store_at_once_all_get_it(tmp_path: Path) -> None:
    """The app's search and its stored-cases list open a new file together. Read one by
    one, the file's id and tables of another thread's half-made store said "not a portopt
    store", and two threads setting WAL at once got "database is locked" at once (a
    landing CI's app search ended with no result): 4 threads × 40 new files, no refusal."""
    import threading

    refused: list[str] = []
    for trial in range(40):
        path = tmp_path / f"new-{trial}.db"
        barrier = threading.Barrier(4)

        def open_it(path: Path = path, barrier: threading.Barrier = barrier) -> None:
            barrier.wait()
            try:
                ResultStore(path).close()
            except StoreError as err:
                refused.append(str(err))

        threads = [threading.Thread(target=open_it) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert refused == [], f"{len(refused)} of 160 opens refused, first: {refused[0]}"
    with ResultStore(tmp_path / "new-0.db") as st:
        assert st.con.execute("PRAGMA journal_mode").fetchone()[0].lower() == "wal"


_PUT_THEN_REPORT = """
import sys
from portopt_core.search.store import ResultStore
st = ResultStore(sys.argv[1])
i = 0
while True:
    st.put("k", i * 1e-3, 90.0, {"i": i})
    print(i, flush=True)   # reported only after put() returned
    i += 1
"""


def test_a_run_whose_put_returned_survives_sigkill(tmp_path: Path) -> None:
    p = tmp_path / "k.db"
    pr = subprocess.Popen(
        [sys.executable, "-c", _PUT_THEN_REPORT, str(p)], stdout=subprocess.PIPE, text=True
    )
    last = -1
    for line in pr.stdout:
        last = int(line)
        if last >= 300:
            break
    os.kill(pr.pid, signal.SIGKILL)
    pr.wait(30)
    with ResultStore(p) as st:
        runs = st.runs("k")
    # Every put that had returned before the kill is there (one more may be too).
    assert all((round(i * 1e-3, 9), 90.0) in runs for i in range(last + 1))


# ----------------------------------------------------------- CLI: refusal and resume
def test_search_with_a_random_file_as_store_is_one_error_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "notes.db"
    bad.write_bytes(os.urandom(4096))
    for cmd in (
        ("search", *REGION, "--store", str(bad), "--out", str(tmp_path / "o.json")),
        ("serve", "--port", "0", "--store", str(bad)),
    ):
        r = subprocess.run(_cli(*cmd), capture_output=True, text=True, timeout=120)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, r.stderr
        assert len(lines) == 1 and lines[0].startswith("error: --store: "), r.stderr
        assert "not a portopt store" in lines[0]
    assert not (tmp_path / "o.json").exists()


def _comparable(doc: dict) -> dict:
    out = {k: v for k, v in doc.items() if k != "stats"}
    out["stats"] = {k: v for k, v in doc["stats"].items() if k not in RUN_DEPENDENT}
    return out


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("clean") / "clean.json"
    r = subprocess.run(
        _cli("search", *REGION, "--workers", "2", "--quiet", "--out", str(out)),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def _stored(db: Path) -> int:
    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5)
        try:
            return int(con.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:  # not created yet
        return 0


def _children(pid: int) -> list[int]:
    psutil = pytest.importorskip("psutil")
    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


@pytest.mark.parametrize("kill_after_stored", [0, 4, 30])
def test_a_search_killed_with_sigkill_resumes_and_ends_like_a_clean_run(
    tmp_path: Path, clean_run: dict, kill_after_stored: int
) -> None:
    psutil = pytest.importorskip("psutil")
    db = tmp_path / "runs.db"
    out = tmp_path / "o.json"
    cmd = _cli("search", *REGION, "--workers", "2", "--quiet", "--store", str(db))
    pr = subprocess.Popen(
        [*cmd, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    end = time.monotonic() + 300
    workers: set[int] = set()
    if kill_after_stored == 0:
        # Right after start: the workers exist (spawned), nothing is simulated yet.
        while time.monotonic() < end and len(workers) < 2 and pr.poll() is None:
            workers.update(_children(pr.pid))
            time.sleep(0.02)
    else:
        while time.monotonic() < end and _stored(db) < kill_after_stored and pr.poll() is None:
            workers.update(_children(pr.pid))
            time.sleep(0.02)
    assert pr.poll() is None, "the search ended before it could be killed"
    workers.update(_children(pr.pid))
    os.kill(pr.pid, signal.SIGKILL)
    pr.wait(30)
    before = _stored(db)
    print(f"killed after {before} stored simulations")
    assert before >= kill_after_stored

    # The killed search's workers leave with it instead of lingering as orphans.
    def alive() -> list[int]:
        out = []
        for w in workers:
            try:
                if psutil.Process(w).status() != psutil.STATUS_ZOMBIE:
                    out.append(w)
            except psutil.NoSuchProcess:
                pass
        return out

    gone_by = time.monotonic() + 30
    while time.monotonic() < gone_by and alive():
        time.sleep(0.1)
    assert not alive(), f"worker processes outlived their killed parent: {alive()}"
    assert not out.exists()

    r = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    st = doc["stats"]
    n = clean_run["stats"]["unique_locations"]
    assert st["reused"] == before and st["simulations"] == n - before
    if kill_after_stored:
        assert st["reused"] > 0
    assert _comparable(doc) == _comparable(clean_run)
    # A third run computes nothing.
    r3 = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r3.returncode == 0, r3.stderr
    doc3 = json.loads(out.read_text())
    assert doc3["stats"]["reused"] == n and doc3["stats"]["simulations"] == 0
    assert _comparable(doc3) == _comparable(clean_run)
