"""Results archive: the complete runs of a results store as JSON lines, one run per line,
committed under docs/results/ so that trials accumulate across sessions and machines (the
store, <results>/results.sqlite, lives and dies with one machine). One file per sweep and code
revision, <sweep>@<rev12>.jsonl (export_sweep), keeps every file far below the 2 MB a
committed file may hold; a legacy <sweep>.jsonl holding several revisions is split on the next
export and removed once its lines are all in the per-revision files.

Line format (ARCHIVE_VERSION 1), keys sorted:
    {"archive_version": 1,
     "run": {run_id, created_utc, sequence, policy, mode, trace, scale, seed, git_rev,
             versions, config, status, run_dir, extra},      # a ResultsStore row, decoded
     "metrics": {name: [value or null, unit]}}
A sweep run's run_id is `<key>-<rev12>` when it ran from a snapshot (experiments.runner), so
lines of several revisions sit side by side; the paper report keeps revisions apart.
Reading is all-or-nothing per file: a malformed line is an ArchiveError naming file:line and
nothing of that file is imported.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from evaluation.store import STATUSES, ResultsStore

ARCHIVE_VERSION = 1
RUN_FIELDS: tuple[str, ...] = ("run_id", "created_utc", "sequence", "policy", "mode", "trace",
                               "scale", "seed", "git_rev", "versions", "config", "status",
                               "run_dir", "extra")


class ArchiveError(ValueError):
    """A malformed archive file: the message names the file and line."""


@dataclass
class MergeCount:
    """What one export or import did, in runs."""

    added: int = 0
    unchanged: int = 0
    replaced: int = 0          # export: the store's newer row replaced the file's line
    conflicts: int = 0         # import: the store already holds a different row (kept)


def record(store: ResultsStore, run_id: str) -> dict[str, Any]:
    """One archive line (as a dict) of a stored run."""
    row = store.get_run(run_id)
    return {"archive_version": ARCHIVE_VERSION,
            "run": {k: row.get(k) for k in RUN_FIELDS},
            "metrics": {k: [v, u] for k, (v, u) in store.metrics(run_id).items()}}


def read_archive(path: Path) -> list[dict[str, Any]]:
    """The validated records of an archive file (ArchiveError naming file:line)."""
    out: list[dict[str, Any]] = []
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ArchiveError(f"{path}: cannot read the results archive: {e}") from None
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise ArchiveError(f"{where}: not JSON ({e.msg})") from None
        _validate(rec, where)
        out.append(rec)
    return out


def _validate(rec: Any, where: str) -> None:
    if not isinstance(rec, dict):
        raise ArchiveError(f"{where}: a line must be a JSON object")
    if rec.get("archive_version") != ARCHIVE_VERSION:
        raise ArchiveError(f"{where}: archive_version {rec.get('archive_version')!r}, this code "
                           f"reads {ARCHIVE_VERSION}")
    run, mets = rec.get("run"), rec.get("metrics")
    if not isinstance(run, dict) or not isinstance(mets, dict):
        raise ArchiveError(f"{where}: needs objects 'run' and 'metrics'")
    missing = [k for k in RUN_FIELDS if k not in run]
    if missing:
        raise ArchiveError(f"{where}: run lacks {', '.join(missing)}")
    if not isinstance(run["run_id"], str) or not run["run_id"]:
        raise ArchiveError(f"{where}: run.run_id must be a non-empty string")
    if run["status"] not in STATUSES:
        raise ArchiveError(f"{where}: run.status {run['status']!r} not in {STATUSES}")
    for k in ("versions", "config", "extra"):
        if not isinstance(run[k], dict):
            raise ArchiveError(f"{where}: run.{k} must be an object")
    for name, vu in mets.items():
        ok = (isinstance(vu, list) and len(vu) == 2 and isinstance(vu[1], str)
              and (vu[0] is None or (isinstance(vu[0], int | float)
                                     and not isinstance(vu[0], bool))))
        if not ok:
            raise ArchiveError(f"{where}: metric {name!r} must be [number or null, unit]")


def _canon(rec: dict[str, Any]) -> str:
    return json.dumps(rec, sort_keys=True, separators=(",", ":"), default=str)


def export_runs(store: ResultsStore, path: Path, run_ids: Iterable[str]) -> MergeCount:
    """Merge the stored runs `run_ids` into archive `path` (created if absent). The file's
    other lines are kept; a line whose run_id the store holds is replaced by the store's row
    when they differ. Written atomically, lines sorted by (created_utc, run_id)."""
    have = {r["run"]["run_id"]: r for r in read_archive(path)} if path.exists() else {}
    count = _merge(store, have, run_ids)
    _write_lines(path, list(have.values()))
    return count


def _merge(store: ResultsStore, have: dict[str, dict[str, Any]],
           run_ids: Iterable[str]) -> MergeCount:
    """Put the store's rows of `run_ids` into `have` (run_id → archive record), counting
    what was added, replaced or already equal."""
    count = MergeCount()
    for rid in run_ids:
        rec = record(store, rid)
        old = have.get(rid)
        if old is None:
            count.added += 1
        elif _canon(old) == _canon(rec):
            count.unchanged += 1
        else:
            count.replaced += 1
        have[rid] = rec
    return count


def archive_name(sweep: str, git_rev: str | None) -> str:
    """File name of a sweep's runs at one code revision (first 12 hex digits; "norev" when
    the run recorded none)."""
    return f"{sweep}@{(git_rev or 'norev')[:12]}.jsonl"


def sweep_files(folder: Path, sweep: str) -> list[Path]:
    """The archive files of `sweep` in `folder`: the legacy <sweep>.jsonl and every
    <sweep>@<rev>.jsonl."""
    legacy = folder / f"{sweep}.jsonl"
    return ([legacy] if legacy.exists() else []) + sorted(folder.glob(f"{sweep}@*.jsonl"))


def find_archive(name: str, folder: Path) -> Path:
    """`name` as a file if it is one, else the archive `<sweep>@<rev>` names in `folder` (a
    revision prefix of ≥ 7 hex digits matches); ValueError saying what was looked for."""
    p = Path(name)
    if p.is_file():
        return p
    sweep, _, rev = name.removesuffix(".jsonl").partition("@")
    if not rev:
        raise ValueError(f"{name}: no such archive file (give a path or <sweep>@<rev>)")
    hits = sorted(folder.glob(f"{sweep}@{rev}*.jsonl")) if len(rev) >= 7 else []
    if len(hits) != 1:
        what = "no" if not hits else f"{len(hits)}"
        raise ValueError(f"{name}: {what} archive files {folder}/{sweep}@{rev}*.jsonl "
                         "(a revision prefix needs ≥ 7 hex digits)")
    return hits[0]


def export_sweep(store: ResultsStore, folder: Path, sweep: str,
                 run_ids: Iterable[str]) -> tuple[MergeCount, list[Path]]:
    """Merge the stored runs `run_ids` of `sweep` into its per-revision archive files in
    `folder`, keeping every line already archived (from a legacy <sweep>.jsonl too). Returns
    the count and the files written; a legacy file is removed only after every per-revision
    file is written, so an interrupted export loses no line."""
    olds = sweep_files(folder, sweep)
    have: dict[str, dict[str, Any]] = {}
    for f in olds:
        for rec in read_archive(f):
            have[rec["run"]["run_id"]] = rec
    count = _merge(store, have, run_ids)
    by_file: dict[str, list[dict[str, Any]]] = {}
    for rec in have.values():
        by_file.setdefault(archive_name(sweep, rec["run"]["git_rev"]), []).append(rec)
    written = [_write_lines(folder / name, recs) for name, recs in sorted(by_file.items())]
    for f in olds:
        if f not in written:      # the legacy file, or a revision file now empty (cannot be)
            f.unlink()
    return count, written


def _write_lines(path: Path, recs: list[dict[str, Any]]) -> Path:
    """Write `recs` to `path` atomically, sorted by (created_utc, run_id)."""
    lines = sorted(recs, key=lambda r: (str(r["run"]["created_utc"]), r["run"]["run_id"]))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.writelines(_canon(r) + "\n" for r in lines)
    os.chmod(tmp, 0o644)                 # a file to commit, not mkstemp's private 0600
    os.replace(tmp, path)
    return path


def import_runs(store: ResultsStore, path: Path) -> MergeCount:
    """Add the archive's runs to the store. A run_id the store already holds is left as the
    store has it (unchanged, or a conflict when the rows differ): importing never overwrites
    a run made on this machine."""
    recs = read_archive(path)            # all lines validated before anything is written
    count = MergeCount()
    for rec in recs:
        run = rec["run"]
        try:
            cur = record(store, run["run_id"])
        except KeyError:
            cur = None
        if cur is not None:
            if _canon(cur) == _canon(rec):
                count.unchanged += 1
            else:
                count.conflicts += 1
            continue
        meta = {**run["extra"], **{k: run[k] for k in RUN_FIELDS if k != "extra"}}
        store.add_run(meta)
        store.add_metrics(run["run_id"], {k: (v, u) for k, (v, u) in rec["metrics"].items()})
        count.added += 1
    return count
