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



def export_snapshot(dest_root: Path) -> tuple[Path, str]:
    """Export the committed HEAD (`git archive`, no uncommitted edits) to dest_root/<rev12>/
    (atomic: temp dir + rename; reused if present). Sweeps run from such a snapshot so that
    concurrent edits to the work tree never mix into a cell. Returns (folder, full rev)."""
    import io
    import tarfile
    import tempfile

    rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                         text=True, check=True, timeout=10).stdout.strip()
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
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return dest, rev


def snapshot_env(rev: str) -> dict[str, str]:
    """Environment for a process running from a snapshot: the same data/results folders."""
    from adaptslam.paths import results_root, shared_root

    return dict(os.environ, ADAPTSLAM_SHARED=str(shared_root()),
                ADAPTSLAM_CACHE=str(cache_root()), ADAPTSLAM_RESULTS=str(results_root()),
                **{CODE_REV_ENV: rev})
