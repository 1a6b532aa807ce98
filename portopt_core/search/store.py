"""The case and run store: every finished simulation, kept in SQLite so work survives.

Two tables: ``cases`` (one row per case: scene without its region + controller config,
:func:`case_key`, with its latest scene document, config, hash, version and times) and
``runs`` (one row per simulated location: :func:`.summarise`'s JSON and the version that
made it). The region is not in the case key: a port's run is the same whatever region it
was searched in. WAL journal, one transaction per :meth:`ResultStore.put` (a returned put
survives SIGKILL; ``synchronous=NORMAL``: a power cut may lose the last commits, never
consistency); ``busy_timeout`` lets processes share the file; ``application_id`` and
``user_version`` identify it. Details: docs/method.md, ``search/store.py``.
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import __version__
from ..errors import PortOptError

if TYPE_CHECKING:
    from ..case.scene import Scene

#: SQLite ``application_id`` of a portopt store (ASCII "PTOP").
APPLICATION_ID = 0x50544F50
#: Schema version written to ``user_version``; older stores are migrated on open.
SCHEMA_VERSION = 2
#: How long a writer waits for another process's transaction [ms].
BUSY_TIMEOUT_MS = 10_000
#: Environment variable that overrides :func:`default_store_path` (tests use it).
STORE_ENV = "PORTOPT_STORE"

Key = tuple[float, float]


class StoreError(PortOptError):
    """The store file cannot be used (not a portopt store, newer schema, unreadable)."""


def case_key(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> str:
    """Hash of everything but the region (and name) that a simulation depends on.

    A mesh counts by its content (``sha256``), not its path (see ``identity_doc``).
    """
    from ..case.scene import identity_doc

    doc = {
        k: v
        for k, v in identity_doc(scene_doc).items()
        if k not in ("region", "name", "description")
    }
    blob = json.dumps({"scene": doc, "config": config_doc}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def scene_hash(scene_doc: dict[str, Any]) -> str:
    """The same hash as :meth:`portopt_core.case.scene.Scene.hash` of the scene ``scene_doc``."""
    from ..case.scene import identity_doc

    blob = json.dumps(
        identity_doc(scene_doc), sort_keys=True, separators=(",", ":"), allow_nan=False
    )
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]


def default_store_path() -> Path:
    """Where the app keeps its store: ``$PORTOPT_STORE`` if set, else
    ``<user data dir>/portopt/runs.db`` (platformdirs; e.g. ``~/.local/share/portopt``)."""
    env = os.environ.get(STORE_ENV)
    if env:
        return Path(env).expanduser()
    from platformdirs import user_data_dir

    return Path(user_data_dir("portopt", appauthor=False)) / "runs.db"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _k(z_m: float, alpha_deg: float) -> tuple[int, int]:
    """Integer key columns: z in nanometres, α in nano-degrees (exact float grids coincide)."""
    return int(round(z_m * 1e9)), int(round(alpha_deg * 1e9))


@dataclass(frozen=True)
class CaseInfo:
    """One stored case.

    Attributes:
        case_key: see :func:`case_key`. name: the scene's name (may be empty).
        scene_doc: the full scene of the case's latest search (region included).
        config_doc: the controller config. n_runs: simulations stored for it.
        created, updated: ISO 8601 UTC times. software_version: of the latest search.
        resilience: whether the latest search had resilience on (None if unknown).
    """

    case_key: str
    name: str
    scene_doc: dict[str, Any]
    config_doc: dict[str, Any]
    n_runs: int
    created: str
    updated: str
    software_version: str
    scene_hash: str = ""
    resilience: bool | None = None


_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS cases (
        case_key TEXT PRIMARY KEY,
        name TEXT NOT NULL DEFAULT '',
        scene_json TEXT NOT NULL,
        config_json TEXT NOT NULL,
        scene_hash TEXT NOT NULL,
        software_version TEXT NOT NULL,
        resilience INTEGER,
        created TEXT NOT NULL,
        updated TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS runs (
        case_key TEXT NOT NULL,
        z_nm INTEGER NOT NULL,
        alpha_ndeg INTEGER NOT NULL,
        summary TEXT NOT NULL,
        software_version TEXT NOT NULL DEFAULT '',
        created TEXT NOT NULL DEFAULT '',
        PRIMARY KEY (case_key, z_nm, alpha_ndeg))""",
)


class ResultStore:
    """A portopt store file (created if missing). Safe to share between threads.

    Raises:
        StoreError: the file exists but is not a portopt store, or was written by a
            newer portopt, or cannot be opened.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        if self.path.is_dir():
            raise StoreError(f"{self.path} is a directory, expected a store file (.db)")
        try:
            self.con = sqlite3.connect(
                str(self.path), timeout=BUSY_TIMEOUT_MS / 1000, check_same_thread=False
            )
        except sqlite3.Error as err:
            raise StoreError(f"cannot open {self.path}: {err}") from None
        try:
            self._open()
        except sqlite3.OperationalError as err:  # read-only, locked, disk full, ...
            self.con.close()
            raise StoreError(f"cannot use {self.path}: {err}") from None
        except sqlite3.DatabaseError as err:
            self.con.close()
            raise StoreError(
                f"{self.path} is not a portopt store (SQLite says: {err}); "
                "give a new file name or an existing portopt .db"
            ) from None
        except StoreError:
            self.con.close()
            raise

    # ----------------------------------------------------------------- schema
    def _identity(self) -> tuple[int, int, set[str]]:
        """The file's (application_id, user_version, tables), checked: a StoreError if it
        is another application's file or a newer portopt's. Call it inside a transaction:
        its three reads must see the same commit (read one by one, a file another process
        was creating read as id 0 with portopt's tables, "not a portopt store")."""
        con = self.con
        app_id = con.execute("PRAGMA application_id").fetchone()[0]
        version = con.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if app_id == APPLICATION_ID:
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path} was written by a newer portopt (store schema {version}, "
                    f"this is {__version__} with schema {SCHEMA_VERSION}); upgrade portopt"
                )
        elif app_id != 0:
            raise StoreError(
                f"{self.path} is an SQLite file of another application "
                f"(application_id {app_id:#x}), not a portopt store"
            )
        elif tables and tables != {"runs"}:
            raise StoreError(
                f"{self.path} is an SQLite file but not a portopt store "
                f"(it holds tables {sorted(tables)})"
            )
        return app_id, version, tables

    def _use_wal(self) -> None:
        """Put the file in WAL mode: readers never block the writer, and a commit is one
        append to the log. The mode is kept in the file, so only its first opener changes
        it; SQLite answers "database is locked" at once, without waiting the busy timeout,
        when another connection changes it at the same moment (threads opening a new store
        together), so that case is retried until the busy timeout. Outside a transaction:
        the journal mode cannot change inside one."""
        con = self.con
        end = time.monotonic() + BUSY_TIMEOUT_MS / 1000
        while True:
            try:
                mode = con.execute("PRAGMA journal_mode").fetchone()[0]
                if str(mode).lower() != "wal":
                    mode = con.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                break
            except sqlite3.OperationalError as err:
                if "locked" not in str(err) or time.monotonic() > end:
                    raise
                time.sleep(0.01)
        if str(mode).lower() != "wal":  # e.g. a file system without shared memory
            con.execute("PRAGMA journal_mode = DELETE")

    def _open(self) -> None:
        con = self.con
        con.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        con.execute("BEGIN")  # one snapshot for the three reads
        try:
            app_id, version, _ = self._identity()
        finally:
            con.rollback()
        self._use_wal()
        con.execute("PRAGMA synchronous = NORMAL")
        if app_id == APPLICATION_ID and version == SCHEMA_VERSION:
            return
        # Create or migrate in one write transaction; IMMEDIATE takes the write lock first,
        # so two processes opening a new file at once do not both create it, and the file
        # is judged again under that lock (another process may have created it since).
        con.execute("BEGIN IMMEDIATE")
        try:
            app_id, version, tables = self._identity()
            if app_id == APPLICATION_ID and version == SCHEMA_VERSION:
                con.rollback()
                return
            legacy = "runs" in tables and "cases" not in tables
            if legacy:
                # Schema 1 (portopt 0.1 before the case table): four columns, no metadata.
                cols = {r[1] for r in con.execute("PRAGMA table_info(runs)")}
                if not {"case_key", "z_nm", "alpha_ndeg", "summary"} <= cols:
                    raise StoreError(
                        f"{self.path} holds a 'runs' table that is not portopt's "
                        f"(columns {sorted(cols)})"
                    )
                for col in ("software_version", "created"):
                    if col not in cols:
                        con.execute(f"ALTER TABLE runs ADD COLUMN {col} TEXT NOT NULL DEFAULT ''")
            for stmt in _SCHEMA:
                con.execute(stmt)
            con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            con.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            con.rollback()
            raise
        con.commit()

    # ------------------------------------------------------------------ cases
    def put_case(
        self,
        case_key: str,
        scene_doc: dict[str, Any],
        config_doc: dict[str, Any],
        *,
        resilience: bool | None = None,
    ) -> None:
        """Record (or update) a case with the scene of its latest search; committed at once."""
        now = _now()
        with self._lock, self.con:
            self.con.execute(
                "INSERT INTO cases (case_key, name, scene_json, config_json, scene_hash,"
                " software_version, resilience, created, updated)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)"
                " ON CONFLICT(case_key) DO UPDATE SET name=excluded.name,"
                " scene_json=excluded.scene_json, config_json=excluded.config_json,"
                " scene_hash=excluded.scene_hash, software_version=excluded.software_version,"
                " resilience=excluded.resilience, updated=excluded.updated",
                (
                    case_key,
                    str(scene_doc.get("name") or ""),
                    json.dumps(scene_doc, sort_keys=True),
                    json.dumps(config_doc, sort_keys=True),
                    scene_hash(scene_doc),
                    __version__,
                    None if resilience is None else int(resilience),
                    now,
                    now,
                ),
            )

    def cases(self) -> list[CaseInfo]:
        """Every stored case, most recently updated first."""
        with self._lock:
            rows = self.con.execute(
                "SELECT c.case_key, c.name, c.scene_json, c.config_json, c.created, c.updated,"
                " c.software_version, c.scene_hash, c.resilience,"
                " (SELECT COUNT(*) FROM runs r WHERE r.case_key = c.case_key)"
                " FROM cases c ORDER BY c.updated DESC, c.created DESC"
            ).fetchall()
        return [
            CaseInfo(
                case_key=r[0],
                name=r[1],
                scene_doc=json.loads(r[2]),
                config_doc=json.loads(r[3]),
                n_runs=int(r[9]),
                created=r[4],
                updated=r[5],
                software_version=r[6],
                scene_hash=r[7],
                resilience=None if r[8] is None else bool(r[8]),
            )
            for r in rows
        ]

    def case(self, case_key: str) -> CaseInfo | None:
        """One case by key (None if not stored)."""
        for c in self.cases():
            if c.case_key == case_key:
                return c
        return None

    # ------------------------------------------------------------------- runs
    def runs(self, case_key: str, software_version: str | None = None) -> dict[Key, dict[str, Any]]:
        """Every stored summary of a case, keyed by (z [m], α [deg]) rounded to 1e-9.

        Args:
            software_version: only runs made by this version (None: all).
        """
        sql = "SELECT z_nm, alpha_ndeg, summary FROM runs WHERE case_key=?"
        args: tuple[Any, ...] = (case_key,)
        if software_version is not None:
            sql += " AND software_version=?"
            args = (case_key, software_version)
        with self._lock:
            rows = self.con.execute(sql, args).fetchall()
        return {(round(z / 1e9, 9), round(a / 1e9, 9)): json.loads(s) for z, a, s in rows}

    def get(self, case: str, z_m: float, alpha_deg: float) -> dict[str, Any] | None:
        """The stored summary of one location of a case, or None."""
        with self._lock:
            row = self.con.execute(
                "SELECT summary FROM runs WHERE case_key=? AND z_nm=? AND alpha_ndeg=?",
                (case, *_k(z_m, alpha_deg)),
            ).fetchone()
        return None if row is None else json.loads(row[0])

    def put(self, case: str, z_m: float, alpha_deg: float, summary: dict[str, Any]) -> None:
        """Store one simulation's summary; committed (durable) when this returns."""
        with self._lock, self.con:
            self.con.execute(
                "INSERT OR REPLACE INTO runs (case_key, z_nm, alpha_ndeg, summary,"
                " software_version, created) VALUES (?, ?, ?, ?, ?, ?)",
                (case, *_k(z_m, alpha_deg), json.dumps(summary), __version__, _now()),
            )

    def count(self, case: str | None = None) -> int:
        """Stored runs (of one case, or in all)."""
        with self._lock:
            if case is None:
                return int(self.con.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
            return int(
                self.con.execute("SELECT COUNT(*) FROM runs WHERE case_key=?", (case,)).fetchone()[
                    0
                ]
            )

    def commit(self) -> None:
        """Kept for callers of the batched store: every put is already committed."""
        with self._lock:
            self.con.commit()

    def close(self) -> None:
        with self._lock:
            self.con.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_case(store_path: str | Path, case_key: str) -> tuple[Scene, dict[Key, dict[str, Any]]]:
    """Reopen a stored case without recomputing: its latest scene (with region) and every
    stored simulation summary keyed by (z [m], α [deg]).

    Feed the summaries to the app's live state, or call
    ``run_search(scene, store_path=..., compute=False)`` for the assembled
    ``portopt.search/1`` result of the stored runs.

    Raises:
        StoreError: the store is unusable or holds no case ``case_key``.
    """
    from ..case.scene import scene_from_dict

    with ResultStore(store_path) as store:
        info = store.case(case_key)
        if info is None:
            raise StoreError(f"case {case_key!r} is not in the store {store_path}")
        runs = store.runs(case_key)
    return scene_from_dict(info.scene_doc), runs
