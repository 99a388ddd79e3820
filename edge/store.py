"""Append-only SQLite store of the edge's global map (WAL, synchronous=FULL).

Tables: `keyframes` (device_id, kf_id, seq, wall_s, msg = the KeyframeUpload bytes exactly as
received), `loops` (device_id, a, b, T_a_b float64 bytes, inliers), `versions` (device_id,
version, wall_s, ids int64 bytes, poses float64 bytes: the keyframes changed in that version
and their poses). Rows are only inserted, never updated, so a SIGKILL leaves a consistent
prefix. A keyframe is written (and committed) before it is acknowledged.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS keyframes (
  device_id TEXT NOT NULL, kf_id INTEGER NOT NULL, seq INTEGER NOT NULL, wall_s REAL NOT NULL,
  msg BLOB NOT NULL, PRIMARY KEY (device_id, kf_id));
CREATE TABLE IF NOT EXISTS loops (
  device_id TEXT NOT NULL, a INTEGER NOT NULL, b INTEGER NOT NULL, T BLOB NOT NULL,
  inliers INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS versions (
  device_id TEXT NOT NULL, version INTEGER NOT NULL, wall_s REAL NOT NULL, ids BLOB NOT NULL,
  poses BLOB NOT NULL, PRIMARY KEY (device_id, version));
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""
STORE_SCHEMA_VERSION = "1"


class EdgeStore:
    """SQLite store; `path` ':memory:' for an ephemeral one. Thread-safe (one lock)."""

    def __init__(self, path: str | Path, read_only: bool = False):
        """Open (creating it unless `read_only`) the store at `path`. ValueError naming the
        file for another schema version, or with `read_only` for a file that is no store."""
        self.path = str(path)
        self._lock = threading.Lock()
        if read_only:
            uri = Path(self.path).resolve().as_uri() + "?mode=ro"
            self._db = sqlite3.connect(uri, uri=True, check_same_thread=False)
            try:
                row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            except sqlite3.DatabaseError as e:
                self._db.close()
                raise ValueError(f"{self.path}: not an edge store ({e})") from e
        else:
            if self.path != ":memory:":
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            with self._lock:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.executescript(SCHEMA)
                row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
                if row is None:
                    self._db.execute("INSERT INTO meta VALUES ('schema', ?)",
                                     (STORE_SCHEMA_VERSION,))
                    row = (STORE_SCHEMA_VERSION,)
        if row is None or row[0] != STORE_SCHEMA_VERSION:
            self._db.close()
            raise ValueError(f"{self.path}: edge store schema {row[0] if row else None}, "
                             f"expected {STORE_SCHEMA_VERSION}")

    def add_keyframe(self, device_id: str, kf_id: int, msg: bytes) -> bool:
        """Insert; False if (device_id, kf_id) is already stored (nothing written)."""
        with self._lock:
            seq = self._db.execute("SELECT COUNT(*) FROM keyframes WHERE device_id=?",
                                   (device_id,)).fetchone()[0]
            cur = self._db.execute(
                "INSERT OR IGNORE INTO keyframes VALUES (?, ?, ?, ?, ?)",
                (device_id, int(kf_id), int(seq), time.time(), bytes(msg)))
            return cur.rowcount == 1

    def add_loop(self, device_id: str, a: int, b: int, T_a_b: np.ndarray, inliers: int) -> None:
        """Record a verified loop."""
        with self._lock:
            self._db.execute("INSERT INTO loops VALUES (?, ?, ?, ?, ?)",
                             (device_id, int(a), int(b),
                              np.asarray(T_a_b, "<f8").tobytes(), int(inliers)))

    def add_version(self, device_id: str, version: int, ids: np.ndarray,
                    poses: np.ndarray) -> None:
        """Record map version `version` = the keyframes `ids` changed to `poses` (m,4,4)."""
        with self._lock:
            self._db.execute("INSERT INTO versions VALUES (?, ?, ?, ?, ?)",
                             (device_id, int(version), time.time(),
                              np.asarray(ids, "<i8").tobytes(),
                              np.asarray(poses, "<f8").tobytes()))

    def devices(self) -> list[str]:
        """Device ids with stored keyframes."""
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT DISTINCT device_id FROM keyframes ORDER BY device_id")]

    def device(self, device_id: str | None = None) -> str:
        """`device_id` if it has stored keyframes, or with None the store's only device;
        ValueError naming the file otherwise (no keyframes, several devices, or absent)."""
        devs = self.devices()
        if not devs:
            raise ValueError(f"{self.path}: the store holds no keyframes")
        dev = device_id or (devs[0] if len(devs) == 1 else None)
        if dev is None:
            raise ValueError(f"{self.path}: several devices {devs}; name one of them")
        if dev not in devs:
            raise ValueError(f"{self.path}: device {device_id!r} not among {devs}")
        return dev

    def keyframes(self, device_id: str) -> list[bytes]:
        """Stored keyframe messages in arrival order."""
        with self._lock:
            return [r[0] for r in self._db.execute(
                "SELECT msg FROM keyframes WHERE device_id=? ORDER BY seq", (device_id,))]

    def keyframe_ids(self, device_id: str) -> set[int]:
        """Stored keyframe ids."""
        with self._lock:
            return {r[0] for r in self._db.execute(
                "SELECT kf_id FROM keyframes WHERE device_id=?", (device_id,))}

    def loops(self, device_id: str) -> list[tuple[int, int, np.ndarray, int]]:
        """Stored loops (a, b, T_a_b, inliers) in insertion order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT a, b, T, inliers FROM loops WHERE device_id=? ORDER BY rowid",
                (device_id,)).fetchall()
        return [(a, b, np.frombuffer(T, "<f8").reshape(4, 4).copy(), n) for a, b, T, n in rows]

    def versions(self, device_id: str) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """Stored versions (version, ids, poses) in increasing version order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT version, ids, poses FROM versions WHERE device_id=? ORDER BY version",
                (device_id,)).fetchall()
        out = []
        for v, ids, poses in rows:
            i = np.frombuffer(ids, "<i8").copy()
            out.append((v, i, np.frombuffer(poses, "<f8").reshape(i.size, 4, 4).copy()))
        return out

    def close(self) -> None:
        """Close the database."""
        with self._lock:
            self._db.close()
