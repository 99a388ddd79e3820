"""Catalogue of named traces (foot1..foot8 = the Ghent 4G pedestrian logs) and `load_trace`."""

from __future__ import annotations

from pathlib import Path

from adaptslam.paths import DataNotFoundError, shared_root
from traces.readers import DEFAULT_MAHIMAHI_GRANULARITY_MS, read_ghent, read_trace_file
from traces.trace import Trace

GHENT_DIR = Path("traces") / "ghent-4g"
# catalogue name -> path relative to the shared data root
CATALOGUE: dict[str, Path] = {
    f"foot{i}": GHENT_DIR / f"report_foot_{i:04d}.log" for i in range(1, 9)
}


def catalogue_path(name: str) -> Path:
    """Absolute path of a catalogue trace (raises DataNotFoundError if the file is missing)."""
    if name not in CATALOGUE:
        raise KeyError(name)
    p = shared_root() / CATALOGUE[name]
    if not p.is_file():
        raise DataNotFoundError(f"trace {name}: {p} does not exist (see the shared data root)")
    return p


def load_trace(name_or_path: str, granularity_ms: int = DEFAULT_MAHIMAHI_GRANULARITY_MS) -> Trace:
    """A catalogue name (foot1..foot8) or a path to a Ghent .log, Mahimahi or CSV file.

    The returned trace does not loop (use `.scaled(loop=True)`); Mahimahi files loop, as in
    Mahimahi. Errors name the file and line.
    """
    if name_or_path in CATALOGUE:
        return read_ghent(catalogue_path(name_or_path), name=name_or_path)
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return read_trace_file(p, granularity_ms=granularity_ms)
    raise DataNotFoundError(
        f"unknown trace {name_or_path!r}: not a catalogue name ({', '.join(CATALOGUE)})"
        " and no such file"
    )
