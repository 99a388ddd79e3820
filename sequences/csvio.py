"""Strict numeric CSV reading for ASL files: one clear error naming file and line.

ASL csv: `#` header/comment lines, comma separated, first column an integer timestamp in ns.
Timestamps are parsed as exact integers (a float64 would lose the last digits of ns stamps).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def read_numeric_csv(
    path: Path, min_cols: int, max_cols: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read `path` → (t_ns int64 (N,), values float64 (N, ncols-1)).

    Every data line must have the same number of fields, between `min_cols` and `max_cols`
    (inclusive), all numeric; timestamps strictly increasing. Raises FileNotFoundError if the
    file is missing and ValueError("file:line: ...") otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    t_list: list[int] = []
    rows: list[list[float]] = []
    ncols: int | None = None
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = [p.strip() for p in line.replace(" ", "").split(",")] if "," in line \
                else line.split()
            if parts and parts[-1] == "":
                parts = parts[:-1]
            n = len(parts)
            if ncols is None:
                if n < min_cols or (max_cols is not None and n > max_cols):
                    want = f"{min_cols}" if max_cols == min_cols else \
                        f"{min_cols}..{max_cols if max_cols is not None else 'n'}"
                    raise ValueError(f"{path}:{lineno}: expected {want} fields, got {n}")
                ncols = n
            elif n != ncols:
                raise ValueError(
                    f"{path}:{lineno}: expected {ncols} fields like the lines above, got {n} "
                    "(truncated line?)"
                )
            try:
                t = int(parts[0])
            except ValueError:
                raise ValueError(
                    f"{path}:{lineno}: timestamp {parts[0]!r} is not an integer (ns)"
                ) from None
            if t_list and t <= t_list[-1]:
                raise ValueError(f"{path}:{lineno}: timestamp {t} not after previous {t_list[-1]}")
            try:
                vals = [float(p) for p in parts[1:]]
            except ValueError:
                bad = next(p for p in parts[1:] if not _is_float(p))
                raise ValueError(f"{path}:{lineno}: non-numeric field {bad!r}") from None
            t_list.append(t)
            rows.append(vals)
    if not t_list:
        raise ValueError(f"{path}: no data lines")
    values = np.asarray(rows, dtype=np.float64).reshape(len(rows), (ncols or 1) - 1)
    if not np.all(np.isfinite(values)):
        bad_row = int(np.nonzero(~np.all(np.isfinite(values), axis=1))[0][0])
        raise ValueError(f"{path}: non-finite value in data row {bad_row + 1}")
    return np.asarray(t_list, dtype=np.int64), values


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def read_image_list(path: Path) -> list[tuple[int, str, int]]:
    """ASL camera `data.csv` → [(t_ns, filename, line number)], strictly increasing t."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    out: list[tuple[int, str, int]] = []
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = [p.strip() for p in line.split(",")]
            if len(parts) != 2 or not parts[1]:
                raise ValueError(
                    f"{path}:{lineno}: expected 2 fields 'timestamp,filename', got {line!r}"[:200]
                )
            try:
                t = int(parts[0])
            except ValueError:
                raise ValueError(
                    f"{path}:{lineno}: timestamp {parts[0]!r} is not an integer (ns)"
                ) from None
            if out and t <= out[-1][0]:
                raise ValueError(f"{path}:{lineno}: timestamp {t} not after previous {out[-1][0]}")
            out.append((t, parts[1], lineno))
    if not out:
        raise ValueError(f"{path}: no image lines")
    return out


def read_timestamps(path: Path) -> np.ndarray:
    """One integer ns timestamp per line (e.g. `*_cam_timestamps.txt`) → int64 (N,)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    out: list[int] = []
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            try:
                t = int(line.split(",")[0])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: {line!r} is not an integer timestamp") from None
            if out and t <= out[-1]:
                raise ValueError(f"{path}:{lineno}: timestamp {t} not after previous {out[-1]}")
            out.append(t)
    if not out:
        raise ValueError(f"{path}: no timestamps")
    return np.asarray(out, dtype=np.int64)
