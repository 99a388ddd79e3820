"""Where data lives. The one setting for the shared data root, and the project's output folders.

The shared data root (read-only: traces, datasets, calibrations) defaults to `../shared`
relative to the project root and can be overridden with the environment variable
`ADAPTSLAM_SHARED` or the config field `data.shared_root`. Nothing here hard-codes a machine path.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SHARED_ENV = "ADAPTSLAM_SHARED"
CACHE_ENV = "ADAPTSLAM_CACHE"
RESULTS_ENV = "ADAPTSLAM_RESULTS"


class DataNotFoundError(FileNotFoundError):
    """A data file or folder the user asked for does not exist (message names the path)."""


def shared_root(override: str | os.PathLike[str] | None = None) -> Path:
    """The shared data root: `override`, else $ADAPTSLAM_SHARED, else `<project>/../shared`."""
    if override is not None:
        root = Path(override)
    elif os.environ.get(SHARED_ENV):
        root = Path(os.environ[SHARED_ENV])
    else:
        root = PROJECT_ROOT.parent / "shared"
    root = root.expanduser().resolve()
    if not root.is_dir():
        raise DataNotFoundError(
            f"shared data root {root} does not exist; set ${SHARED_ENV} or data.shared_root"
        )
    return root


def cache_root() -> Path:
    """Generated data (renders, downloads): $ADAPTSLAM_CACHE, else `<project>/data`."""
    root = Path(os.environ.get(CACHE_ENV, PROJECT_ROOT / "data")).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    return root


def results_root() -> Path:
    """Run outputs: $ADAPTSLAM_RESULTS, else `<project>/results`."""
    root = Path(os.environ.get(RESULTS_ENV, PROJECT_ROOT / "results")).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    return root


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` via a temp file + rename, so no half-written file is left."""
    path.parent.mkdir(parents=True, exist_ok=True)
    # a unique name: two threads of one process (sweep jobs) may write the same file at once
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    tmp = Path(name)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: Path, text: str) -> None:
    """Text version of `atomic_write_bytes` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"))
