"""SQLite results store (stdlib `sqlite3`): one row per run, one row per (run, metric).

Schema (version `SCHEMA_VERSION`, recorded in table `schema_version`):
    runs(run_id PK, created_utc, sequence, policy, mode, trace, scale, seed, git_rev,
         versions_json, config_json, status complete|incomplete, run_dir, extra_json)
    metrics(run_id -> runs, name, value REAL, unit, PK(run_id, name))
Re-adding a run with the same run_id replaces its row (re-running a report is idempotent).
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import uuid
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1
RUN_COLUMNS: tuple[str, ...] = (
    "run_id", "created_utc", "sequence", "policy", "mode", "trace", "scale", "seed",
    "git_rev", "versions_json", "config_json", "status", "run_dir", "extra_json",
)
STATUSES: tuple[str, ...] = ("complete", "incomplete")
TRACKED_PACKAGES: tuple[str, ...] = (
    "numpy", "scipy", "opencv-python-headless", "gtsam", "eclipse-zenoh", "msgpack",
    "rerun-sdk", "evo", "matplotlib", "adaptslam-testbed",
)

_DDL = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY,
    created_utc TEXT NOT NULL,
    sequence TEXT, policy TEXT, mode TEXT, trace TEXT,
    scale REAL, seed INTEGER,
    git_rev TEXT, versions_json TEXT NOT NULL DEFAULT '{}', config_json TEXT NOT NULL DEFAULT '{}',
    status TEXT NOT NULL CHECK (status IN ('complete', 'incomplete')),
    run_dir TEXT, extra_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS metrics (
    run_id TEXT NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
    name TEXT NOT NULL, value REAL, unit TEXT NOT NULL DEFAULT '',
    PRIMARY KEY (run_id, name)
);
CREATE INDEX IF NOT EXISTS runs_by_policy ON runs(sequence, policy, mode);
"""


def git_revision(repo: Path | None = None) -> str | None:
    """`git rev-parse HEAD` of the project (with '+dirty' when the tree has changes), or None."""
    from adaptslam.paths import PROJECT_ROOT

    cwd = repo or PROJECT_ROOT
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd, capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty.strip() else "")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages results depend on (missing ones are left out)."""
    out: dict[str, str] = {}
    for name in TRACKED_PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def new_run_id(sequence: str | None = None, policy: str | None = None) -> str:
    """A unique, sortable run id: `<UTC yyyymmddTHHMMSS>-<sequence>-<policy>-<6 hex>`."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
    parts = [stamp] + [p for p in (sequence, policy) if p] + [uuid.uuid4().hex[:6]]
    return "-".join(str(p).replace("/", "_") for p in parts)


class ResultsStore:
    """The results database at `path` (created with its schema if missing)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._conn = sqlite3.connect(str(self.path), timeout=30.0)
        self._conn.row_factory = sqlite3.Row
        self._conn.execute("PRAGMA foreign_keys = ON")
        with self._conn:
            self._conn.executescript(_DDL)
            row = self._conn.execute("SELECT version FROM schema_version").fetchone()
            if row is None:
                self._conn.execute("INSERT INTO schema_version(version) VALUES (?)",
                                   (SCHEMA_VERSION,))
            elif int(row["version"]) != SCHEMA_VERSION:
                raise ValueError(f"{self.path}: results store schema version {row['version']},"
                                 f" this code reads version {SCHEMA_VERSION}")

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        return int(self._conn.execute("SELECT version FROM schema_version").fetchone()[0])

    def add_run(self, meta: dict[str, Any]) -> str:
        """Insert (or replace) a run. `meta` keys: run_id (generated if absent), sequence,
        policy, mode, trace, scale, seed, config (dict), versions (dict, default: installed),
        git_rev (default: current), status (default 'complete'), run_dir, created_utc;
        any other keys go to extra_json. Returns run_id."""
        meta = dict(meta)
        run_id = str(meta.pop("run_id", None) or new_run_id(meta.get("sequence"),
                                                              meta.get("policy")))
        status = meta.pop("status", "complete")
        if status not in STATUSES:
            raise ValueError(f"run {run_id}: status must be one of {STATUSES}, got {status!r}")
        row = {
            "run_id": run_id,
            "created_utc": meta.pop("created_utc", None) or datetime.now(UTC).isoformat(),
            "sequence": meta.pop("sequence", None), "policy": meta.pop("policy", None),
            "mode": meta.pop("mode", None), "trace": meta.pop("trace", None),
            "scale": _opt_float(meta.pop("scale", None), "scale"),
            "seed": _opt_int(meta.pop("seed", None), "seed"),
            "git_rev": meta.pop("git_rev", None) if "git_rev" in meta else git_revision(),
            "versions_json": json.dumps(meta.pop("versions", None) or package_versions(),
                                        sort_keys=True),
            "config_json": json.dumps(meta.pop("config", None) or {}, sort_keys=True,
                                      default=str),
            "status": status,
            "run_dir": str(meta.pop("run_dir")) if meta.get("run_dir") else None,
        }
        meta.pop("run_dir", None)
        row["extra_json"] = json.dumps(meta, sort_keys=True, default=str)
        cols = ", ".join(RUN_COLUMNS)
        marks = ", ".join("?" for _ in RUN_COLUMNS)
        with self._conn:
            self._conn.execute("DELETE FROM metrics WHERE run_id = ?", (run_id,))
            self._conn.execute(f"INSERT OR REPLACE INTO runs({cols}) VALUES ({marks})",
                               [row[c] for c in RUN_COLUMNS])
        return run_id

    def set_status(self, run_id: str, status: str) -> None:
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        with self._conn:
            n = self._conn.execute("UPDATE runs SET status = ? WHERE run_id = ?",
                                   (status, run_id)).rowcount
        if n == 0:
            raise KeyError(f"no run {run_id!r} in {self.path}")

    def add_metric(self, run_id: str, name: str, value: float | None, unit: str = "") -> None:
        """Insert or replace one metric value (None/NaN stored as NULL)."""
        self.add_metrics(run_id, {name: (value, unit)})

    def add_metrics(self, run_id: str, values: dict[str, tuple[float | None, str]]) -> None:
        """Insert or replace several metrics: {name: (value, unit)} in one transaction."""
        rows = []
        for name, (value, unit) in values.items():
            v = None if value is None else float(value)
            if v is not None and v != v:      # NaN -> NULL
                v = None
            rows.append((run_id, name, v, unit))
        try:
            with self._conn:
                self._conn.executemany(
                    "INSERT OR REPLACE INTO metrics(run_id, name, value, unit) "
                    "VALUES (?, ?, ?, ?)", rows)
        except sqlite3.IntegrityError as e:
            raise KeyError(f"no run {run_id!r} in {self.path}: {e}") from None

    def update_extra(self, run_id: str, values: dict[str, Any]) -> None:
        """Merge `values` into a run's extra_json, keeping its row and metrics (add_run would
        replace both). KeyError if the run is absent."""
        with self._conn:
            row = self._conn.execute("SELECT extra_json FROM runs WHERE run_id = ?",
                                     (run_id,)).fetchone()
            if row is None:
                raise KeyError(f"no run {run_id!r} in {self.path}")
            extra = {**json.loads(row["extra_json"] or "{}"), **values}
            self._conn.execute("UPDATE runs SET extra_json = ? WHERE run_id = ?",
                               (json.dumps(extra, sort_keys=True, default=str), run_id))

    def get_run(self, run_id: str) -> dict[str, Any]:
        """The run row with config/versions/extra decoded; KeyError if absent."""
        row = self._conn.execute("SELECT * FROM runs WHERE run_id = ?", (run_id,)).fetchone()
        if row is None:
            raise KeyError(f"no run {run_id!r} in {self.path}")
        return _decode_run(row)

    def runs(self, run_ids: list[str] | None = None, **where: Any) -> list[dict[str, Any]]:
        """Runs (oldest first), optionally restricted to `run_ids` and column equalities
        (e.g. policy='adaptslam', status='complete')."""
        clauses, params = [], []
        for col, val in where.items():
            if col not in RUN_COLUMNS:
                raise ValueError(f"unknown run column {col!r} (known: {', '.join(RUN_COLUMNS)})")
            clauses.append(f"{col} = ?")
            params.append(val)
        if run_ids:
            clauses.append(f"run_id IN ({', '.join('?' for _ in run_ids)})")
            params.extend(run_ids)
        sql = "SELECT * FROM runs"
        if clauses:
            sql += " WHERE " + " AND ".join(clauses)
        sql += " ORDER BY created_utc, run_id"
        return [_decode_run(r) for r in self._conn.execute(sql, params)]

    def metrics(self, run_id: str) -> dict[str, tuple[float | None, str]]:
        """{name: (value, unit)} of one run."""
        rows = self._conn.execute("SELECT name, value, unit FROM metrics WHERE run_id = ? "
                                  "ORDER BY name", (run_id,))
        return {r["name"]: (r["value"], r["unit"]) for r in rows}

    def metric_values(self, name: str, **where: Any) -> list[tuple[str, float]]:
        """[(run_id, value)] of metric `name` over the runs matching `where`."""
        ids = [r["run_id"] for r in self.runs(**where)]
        if not ids:
            return []
        marks = ", ".join("?" for _ in ids)
        rows = self._conn.execute(
            f"SELECT run_id, value FROM metrics WHERE name = ? AND run_id IN ({marks}) "
            "AND value IS NOT NULL", [name, *ids])
        return [(r["run_id"], float(r["value"])) for r in rows]

    def delete_run(self, run_id: str) -> None:
        with self._conn:
            self._conn.execute("DELETE FROM metrics WHERE run_id = ?", (run_id,))
            self._conn.execute("DELETE FROM runs WHERE run_id = ?", (run_id,))


def _decode_run(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    d["versions"] = json.loads(d.pop("versions_json") or "{}")
    d["config"] = json.loads(d.pop("config_json") or "{}")
    d["extra"] = json.loads(d.pop("extra_json") or "{}")
    return d


def _opt_float(v: Any, name: str) -> float | None:
    if v is None:
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"run field {name}: expected a number, got {v!r}") from None


def _opt_int(v: Any, name: str) -> int | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"run field {name}: expected an integer, got {v!r}")
    return v
