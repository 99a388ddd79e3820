"""Robust YAML loading for calibration files (plain YAML, OpenCV FileStorage `%YAML:1.0`).

OpenCV FileStorage files start with `%YAML:1.0` (not valid YAML 1.1) and tag matrices with
`!!opencv-matrix`; both are accepted here. Errors are `ValueError`s naming file and line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml


class _CalibLoader(yaml.SafeLoader):
    """SafeLoader that understands OpenCV's `!!opencv-matrix` tag (→ plain mapping)."""


def _construct_opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
    return loader.construct_mapping(node, deep=True)  # type: ignore[arg-type]


_CalibLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _construct_opencv_matrix)


def load_yaml(path: Path) -> dict[str, Any]:
    """Parse a (possibly OpenCV-style) YAML file into a dict; ValueError names file:line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read: {e}") from e
    lines = text.splitlines()
    # Blank out the OpenCV directive line (keep line numbers stable for error messages).
    if lines and lines[0].lstrip().startswith("%YAML"):
        lines[0] = ""
    try:
        data = yaml.load("\n".join(lines) + "\n", Loader=_CalibLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e)
        raise ValueError(f"{path}{where}: invalid YAML: {problem}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a YAML mapping at top level")
    return data


def field(data: dict[str, Any], key: str, path: Path) -> Any:
    """`data[key]` (dotted keys walk nested mappings), else ValueError naming file and field."""
    if key in data:
        return data[key]
    node: Any = data
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ValueError(f"{path}: missing field '{key}'")
        node = node[part]
    return node


def as_float(value: Any, key: str, path: Path) -> float:
    """A finite float, else ValueError naming file and field."""
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: field '{key}' must be a number, got {value!r}") from None
    if not np.isfinite(out):
        raise ValueError(f"{path}: field '{key}' must be finite, got {value!r}")
    return out


def as_matrix(value: Any, key: str, path: Path, shape: tuple[int, ...]) -> np.ndarray:
    """A float64 matrix from {rows, cols, data}, nested lists or a flat list; checks `shape`."""
    try:
        if isinstance(value, dict):
            arr = np.asarray(value["data"], dtype=np.float64)
            rows, cols = int(value["rows"]), int(value["cols"])
            arr = arr.reshape(rows, cols) if rows > 1 else arr.reshape(cols)
        else:
            arr = np.asarray(value, dtype=np.float64)
        arr = arr.reshape(shape)
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"{path}: field '{key}' must be a matrix of shape {shape}, got {value!r}"[:300]
        ) from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{path}: field '{key}' has non-finite entries")
    return arr
