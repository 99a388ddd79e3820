"""Code snapshots for sweeps: a sweep runs from `git archive` of HEAD under
<results>/snapshots/<rev12>/, so edits to the work tree never mix into a cell, and every run
records the revision it executed (`code_revision`).
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
from pathlib import Path

from adaptslam.paths import PROJECT_ROOT, cache_root

CODE_REV_ENV = "ADAPTSLAM_CODE_REV"


@functools.cache
def code_revision() -> str | None:
    """The code the runs execute: $ADAPTSLAM_CODE_REV (set when running from an exported
    snapshot, which has no .git), else `git rev-parse HEAD` (+dirty) of the project."""
    from evaluation.store import git_revision

    return os.environ.get(CODE_REV_ENV) or git_revision(PROJECT_ROOT)



class NoSnapshotError(ValueError):
    """No exported snapshot folder matches the requested revision."""


def resolve_commit(rev: str) -> str | None:
    """The full hash of commit `rev` (a hash prefix, HEAD, a tag) in the project's git, or
    None when git does not know it."""
    p = subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}"],
                       cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=10)
    return p.stdout.strip() if p.returncode == 0 and p.stdout.strip() else None


def export_snapshot(dest_root: Path, commit: str = "HEAD") -> tuple[Path, str]:
    """Export a committed revision (default HEAD; `git archive`, no uncommitted edits) to
    dest_root/<rev12>/ (atomic: temp dir + rename; reused if present). Sweeps run from such a
    snapshot so that concurrent edits to the work tree never mix into a cell, and a later
    session can add trials at the revision of the first ones. Returns (folder, full rev)."""
    import io
    import tarfile
    import tempfile

    rev = resolve_commit(commit)
    if rev is None:
        raise ValueError(f"revision {commit!r} is not a commit of {PROJECT_ROOT}")
    dest = dest_root / rev[:12]
    if (dest / "adaptslam" / "cli.py").is_file():
        return dest, rev
    data = subprocess.run(["git", "archive", "--format=tar", rev], cwd=PROJECT_ROOT,
                          capture_output=True, check=True, timeout=120).stdout
    dest_root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{rev[:12]}.", dir=dest_root))
    try:
        with tarfile.open(fileobj=io.BytesIO(data)) as tf:
            tf.extractall(tmp, filter="data")
        try:
            os.replace(tmp, dest)
        except OSError:
            # two sweeps started at once both exported it: the first rename won
            if not (dest / "adaptslam" / "cli.py").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return dest, rev


def find_snapshot(dest_root: Path, rev_prefix: str) -> tuple[Path, str]:
    """The exported snapshot whose folder name starts with `rev_prefix` (≥ 7 characters):
    (folder, full revision from git, else the folder name). ValueError listing the snapshots when
    none or several match."""
    have = sorted(p.name for p in dest_root.glob("*") if (p / "adaptslam" / "cli.py").is_file()
                  ) if dest_root.is_dir() else []
    if len(rev_prefix) < 7:
        raise ValueError(f"--snapshot-at {rev_prefix!r}: give at least 7 hex digits")
    hits = [h for h in have if h.startswith(rev_prefix[:12])]
    if len(hits) != 1:
        err = NoSnapshotError if not hits else ValueError
        raise err(f"--snapshot-at {rev_prefix!r}: {len(hits)} snapshots match in "
                         f"{dest_root} (have: {', '.join(have) or 'none'})")
    # the runs record the full revision, as an --snapshot sweep does (report sections key on it)
    return dest_root / hits[0], resolve_commit(hits[0]) or hits[0]


def snapshot_at(dest_root: Path, rev_prefix: str) -> tuple[Path, str]:
    """The snapshot of revision `rev_prefix`: an exported one (find_snapshot), else, on a new
    machine, exported now from the project's git when it knows that commit."""
    try:
        return find_snapshot(dest_root, rev_prefix)
    except NoSnapshotError as e:
        full = resolve_commit(rev_prefix)
        if full is None:
            raise ValueError(f"{e}; and git knows no commit {rev_prefix!r}") from None
        return export_snapshot(dest_root, full)


def snapshot_env(rev: str) -> dict[str, str]:
    """Environment for a process running from a snapshot: the same data/results folders."""
    from adaptslam.paths import results_root, shared_root

    return dict(os.environ, ADAPTSLAM_SHARED=str(shared_root()),
                ADAPTSLAM_CACHE=str(cache_root()), ADAPTSLAM_RESULTS=str(results_root()),
                **{CODE_REV_ENV: rev})
