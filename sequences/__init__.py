"""Sequences: ASL/EuRoC and TUM-VI readers, calibration + rectification, catalogue,
downloader and the room renderer. Public API: `load_sequence`, `Sequence`, `Trajectory`,
`StereoCalibration`, `StereoRectification` (see INTERFACES.md).

Names are imported lazily (PEP 562) so `adaptslam --help` does not pay for numpy/yaml.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "Sequence": "sequences.asl",
    "read_asl": "sequences.asl",
    "ImuNoise": "sequences.calibration",
    "OrbSettings": "sequences.calibration",
    "StereoCalibration": "sequences.calibration",
    "StereoRectification": "sequences.calibration",
    "CATALOGUE": "sequences.catalogue",
    "CatalogueEntry": "sequences.catalogue",
    "get_entry": "sequences.catalogue",
    "load_groundtruth": "sequences.loader",
    "load_sequence": "sequences.loader",
    "render_dir": "sequences.loader",
    "Trajectory": "sequences.trajectory",
    "read_groundtruth_csv": "sequences.trajectory",
    "read_tum": "sequences.trajectory",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sequences' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
