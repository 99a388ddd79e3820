"""Trace file readers and the Mahimahi writer.

Formats:
- Ghent 4G logs (`.log`, shared/traces/ghent-4g/PROVENANCE.md): 6 space-separated fields per
  line — wall ms, experiment ms, lat, lon, bytes since the previous line, ms since the
  previous line. Interval i lasts col6 ms and carries col5 bytes; the first line is a partial
  interval (from experiment start), zero-byte lines are outages.
- Mahimahi: one integer per line, the ms timestamp of one 1500-byte delivery opportunity
  (repeated timestamps = several packets in that ms); the period is the last timestamp.
  Opportunity at t ms delivers its bytes in the ms ending at t, i.e. it belongs to the bin
  containing (t-1, t] (t = 0 is counted in the first bin). Opportunities are aggregated into
  bins of `granularity_ms` (default 100 ms; the last bin may be shorter).
- CSV: `t_s,mbps` rows (optional header line), t_s strictly increasing; each rate holds until
  the next row's time; the last row lasts as long as the step before it (1 s for a single
  row). Times are shifted so the trace starts at the first row.

Every error is a ValueError naming `file:line`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from traces.trace import Trace

MAHIMAHI_PACKET_BYTES = 1500
DEFAULT_MAHIMAHI_GRANULARITY_MS = 100


def _lines(path: Path) -> list[str]:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"trace file {path} does not exist") from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise ValueError(f"{path}:{line}: not ASCII text (byte {e.start})") from None
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    if not lines:
        raise ValueError(f"{path}: empty trace file")
    return lines


def read_ghent(path: str | Path, name: str = "") -> Trace:
    """Read a Ghent 4G log (6 fields per line) into a Trace of one interval per line."""
    path = Path(path)
    ms = []
    nbytes = []
    for lineno, line in enumerate(_lines(path), start=1):
        fields = line.strip().split()
        if len(fields) != 6:
            raise ValueError(
                f"{path}:{lineno}: expected 6 space-separated fields "
                f"(wall_ms exp_ms lat lon bytes interval_ms), got {len(fields)}"
                + (" (truncated line?)" if 0 < len(fields) < 6 else "")
            )
        for col, f in enumerate(fields, start=1):
            try:
                float(f)
            except ValueError:
                raise ValueError(f"{path}:{lineno}: field {col} is not numeric: {f!r}") from None
        try:
            b = int(fields[4])
            d = int(fields[5])
        except ValueError:
            raise ValueError(
                f"{path}:{lineno}: bytes (field 5) and interval ms (field 6) must be integers,"
                f" got {fields[4]!r} {fields[5]!r}"
            ) from None
        if b < 0:
            raise ValueError(f"{path}:{lineno}: negative byte count {b}")
        if d <= 0:
            raise ValueError(f"{path}:{lineno}: interval ms (field 6) must be > 0, got {d}")
        nbytes.append(b)
        ms.append(d)
    d_s = np.asarray(ms, dtype=np.float64) / 1000.0
    bps = np.asarray(nbytes, dtype=np.float64) * 8.0 / d_s
    return Trace(durations_s=d_s, bps=bps, name=name or path.stem)


def read_mahimahi(
    path: str | Path, name: str = "", granularity_ms: int = DEFAULT_MAHIMAHI_GRANULARITY_MS
) -> Trace:
    """Read a Mahimahi trace, aggregating opportunities into `granularity_ms` bins."""
    path = Path(path)
    if granularity_ms < 1:
        raise ValueError(f"mahimahi granularity must be ≥ 1 ms, got {granularity_ms}")
    lines = _lines(path)
    ts = np.empty(len(lines), dtype=np.int64)
    prev = 0
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        try:
            t = int(s)
        except ValueError:
            raise ValueError(
                f"{path}:{lineno}: expected one integer ms timestamp, got {s!r}"
            ) from None
        if t < prev:
            raise ValueError(f"{path}:{lineno}: timestamp {t} ms goes back (previous {prev} ms)")
        ts[lineno - 1] = prev = t
    period_ms = max(int(ts[-1]), 1)
    n_bins = math.ceil(period_ms / granularity_ms)
    bins = np.maximum(np.ceil(ts / granularity_ms).astype(np.int64) - 1, 0)
    counts = np.bincount(bins, minlength=n_bins).astype(np.float64)
    dur_ms = np.full(n_bins, float(granularity_ms))
    dur_ms[-1] = period_ms - (n_bins - 1) * granularity_ms
    d_s = dur_ms / 1000.0
    bps = counts * MAHIMAHI_PACKET_BYTES * 8.0 / d_s
    return Trace(durations_s=d_s, bps=bps, name=name or path.stem, loop=True)


def read_csv(path: str | Path, name: str = "") -> Trace:
    """Read a `t_s,mbps` CSV (see the module docstring for the interval convention)."""
    path = Path(path)
    t: list[float] = []
    r: list[float] = []
    for lineno, line in enumerate(_lines(path), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f.strip() for f in s.split(",")]
        if lineno == 1 and not _is_number(fields[0]):
            continue  # header
        if len(fields) != 2:
            raise ValueError(f"{path}:{lineno}: expected 2 comma-separated fields t_s,mbps,"
                             f" got {len(fields)}")
        try:
            ti, ri = float(fields[0]), float(fields[1])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric field in {s!r}") from None
        if not (math.isfinite(ti) and math.isfinite(ri)) or ri < 0:
            raise ValueError(f"{path}:{lineno}: need finite t_s and mbps ≥ 0, got {s!r}")
        if t and ti <= t[-1]:
            raise ValueError(f"{path}:{lineno}: t_s {ti} is not after the previous {t[-1]}")
        t.append(ti)
        r.append(ri)
    if not t:
        raise ValueError(f"{path}: no data rows")
    ta = np.asarray(t)
    d = np.diff(ta)
    last = d[-1] if d.size else 1.0
    d_s = np.concatenate((d, [last]))
    return Trace(durations_s=d_s, bps=np.asarray(r) * 1e6, name=name or path.stem)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def sniff_format(path: Path) -> str:
    """'ghent', 'mahimahi' or 'csv' from the extension, else from the first line."""
    ext = path.suffix.lower()
    if ext == ".log":
        return "ghent"
    if ext == ".csv":
        return "csv"
    first = _lines(path)[0].strip()
    if "," in first:
        return "csv"
    if len(first.split()) == 6:
        return "ghent"
    return "mahimahi"


def read_trace_file(path: str | Path, name: str = "", fmt: str | None = None,
                    granularity_ms: int = DEFAULT_MAHIMAHI_GRANULARITY_MS) -> Trace:
    """Read a trace file of any supported format (`fmt` None = detect)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"trace file {path} does not exist")
    fmt = fmt or sniff_format(path)
    if fmt == "ghent":
        return read_ghent(path, name)
    if fmt == "mahimahi":
        return read_mahimahi(path, name, granularity_ms)
    if fmt == "csv":
        return read_csv(path, name)
    raise ValueError(f"unknown trace format {fmt!r} (ghent, mahimahi, csv)")


def mahimahi_timestamps(trace: Trace, packet_bytes: int = MAHIMAHI_PACKET_BYTES) -> np.ndarray:
    """Delivery-opportunity timestamps (ms, int64) for one pass of `trace`.

    Packet j (1-based) gets the first ms k with cumulative bytes(k ms) ≥ j·packet_bytes, so
    the opportunities in (a, b] ms number floor(B(b)/P) − floor(B(a)/P): within one packet
    of the trace's bytes over any ms-aligned interval.
    """
    dur_ms = round(trace.duration_s * 1000.0)
    if dur_ms < 1:
        raise ValueError(f"trace {trace.name!r} is shorter than 1 ms")
    ms = np.arange(dur_ms + 1, dtype=np.float64)
    cum = trace.scaled(loop=False).cumulative_bytes(ms / 1000.0)
    n_packets = math.floor(cum[-1] / packet_bytes + 1e-9)
    targets = np.arange(1, n_packets + 1, dtype=np.float64) * packet_bytes
    k = np.searchsorted(cum, targets - 1e-6 * packet_bytes, side="left")
    k = np.clip(k, 1, dur_ms)
    if k.size == 0 or k[-1] != dur_ms:
        # Mahimahi's period is the last timestamp: mark the end with one opportunity there
        # only if the trace would otherwise look shorter (documented ≤ 1 extra packet).
        k = np.concatenate((k, [dur_ms]))
    return k.astype(np.int64)


def mahimahi_text(trace: Trace, packet_bytes: int = MAHIMAHI_PACKET_BYTES) -> str:
    """The Mahimahi file content for one pass of `trace` (LF line ends)."""
    ts = mahimahi_timestamps(trace, packet_bytes)
    return "\n".join(map(str, ts.tolist())) + "\n"
