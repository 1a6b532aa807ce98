"""A persistent store of simulation results (SQLite), so repeated searches reuse work.

Key: (scene hash without its region, controller-config hash, z [m] to 1e-9, α [deg] to 1e-9).
The region is left out of the key on purpose: the same port of the same case gives
the same run whatever region it was searched in.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path
from typing import Any


def case_key(scene_doc: dict[str, Any], config_doc: dict[str, Any]) -> str:
    """Hash of everything but the region that a simulation depends on."""
    doc = {k: v for k, v in scene_doc.items() if k not in ("region", "name", "description")}
    blob = json.dumps({"scene": doc, "config": config_doc}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


class ResultStore:
    """SQLite table of simulation summaries (JSON), keyed by case and port."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.con = sqlite3.connect(str(self.path))
        self.con.execute(
            "CREATE TABLE IF NOT EXISTS runs (case_key TEXT, z_nm INTEGER, alpha_ndeg INTEGER,"
            " summary TEXT, PRIMARY KEY (case_key, z_nm, alpha_ndeg))"
        )
        self.con.commit()
        self._uncommitted = 0

    @staticmethod
    def _k(z_m: float, alpha_deg: float) -> tuple[int, int]:
        return int(round(z_m * 1e9)), int(round(alpha_deg * 1e9))

    def get(self, case: str, z_m: float, alpha_deg: float) -> dict[str, Any] | None:
        row = self.con.execute(
            "SELECT summary FROM runs WHERE case_key=? AND z_nm=? AND alpha_ndeg=?",
            (case, *self._k(z_m, alpha_deg)),
        ).fetchone()
        return None if row is None else json.loads(row[0])

    def put(self, case: str, z_m: float, alpha_deg: float, summary: dict[str, Any]) -> None:
        self.con.execute(
            "INSERT OR REPLACE INTO runs VALUES (?, ?, ?, ?)",
            (case, *self._k(z_m, alpha_deg), json.dumps(summary)),
        )
        # Commit in small batches: an interrupted search keeps what it finished.
        self._uncommitted += 1
        if self._uncommitted >= 20:
            self.commit()

    def commit(self) -> None:
        self.con.commit()
        self._uncommitted = 0

    def close(self) -> None:
        self.con.commit()
        self.con.close()
