"""Sequences: ASL/EuRoC and TUM-VI readers, calibration + rectification, catalogue,
downloader and the room renderer. Public API: `load_sequence`, `Sequence`, `Trajectory`,
`StereoCalibration`, `StereoRectification` (see INTERFACES.md)."""

from sequences.asl import Sequence, read_asl
from sequences.calibration import ImuNoise, OrbSettings, StereoCalibration, StereoRectification
from sequences.catalogue import CATALOGUE, CatalogueEntry, get_entry
from sequences.loader import load_sequence, render_dir
from sequences.trajectory import Trajectory, read_groundtruth_csv, read_tum

__all__ = [
    "CATALOGUE",
    "CatalogueEntry",
    "ImuNoise",
    "OrbSettings",
    "Sequence",
    "StereoCalibration",
    "StereoRectification",
    "Trajectory",
    "get_entry",
    "load_sequence",
    "read_asl",
    "read_groundtruth_csv",
    "read_tum",
    "render_dir",
]
