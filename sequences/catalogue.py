"""Catalogue of the paper's sequences (EuRoC Vicon room 1, TUM-VI room1/room6) + euroc-micro.

Paths are relative to the shared data root (`adaptslam.paths.shared_root()`). URLs are the
official archives listed in shared/datasets/PROVENANCE.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

EUROC_BASE = "http://robotics.ethz.ch/~asl-datasets/ijrr_euroc_mav_dataset/vicon_room1"
TUMVI_BASE = "https://vision.in.tum.de/tumvi/exported/euroc/512_16"


@dataclass(frozen=True)
class CatalogueEntry:
    """One sequence: where its real data (shared) and official archive (URL) are."""

    name: str                 # catalogue name, e.g. "V102"
    title: str                # official name, e.g. "V1_02_medium"
    family: str               # calibration family folder: "euroc" | "tum-vi"
    kind: str                 # Sequence.kind of the real data: "euroc" | "tumvi"
    room: str                 # scene the renderer builds: "vicon_room1" | "tumvi_room"
    groundtruth: str          # shared-relative ground-truth csv
    imu: str                  # shared-relative real IMU stream (ASL imu0 csv)
    cam_timestamps: str       # shared-relative camera timestamps (one ns per line)
    url: str | None = None    # official archive
    archive: str | None = None
    shared_copy: str | None = None   # shared-relative ASL folder shipped with the data
    expected_bytes: int | None = None   # official archive size, when known (see download.py)
    expected_sha256: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return asdict(self)

    def shared_path(self, shared: Path, rel: str) -> Path:
        """`shared / rel`."""
        return Path(shared) / rel


def _euroc(name: str, title: str, short: str) -> CatalogueEntry:
    return CatalogueEntry(
        name=name, title=title, family="euroc", kind="euroc", room="vicon_room1",
        groundtruth=f"datasets/groundtruth/euroc/{title}.csv",
        imu=f"datasets/imu/euroc/{short}_imu.txt",
        cam_timestamps=f"datasets/imu/euroc/{short}_cam_timestamps.txt",
        url=f"{EUROC_BASE}/{title}/{title}.zip", archive=f"{title}.zip",
    )


def _tumvi(name: str) -> CatalogueEntry:
    title = f"dataset-{name}_512_16"
    return CatalogueEntry(
        name=name, title=title, family="tum-vi", kind="tumvi", room="tumvi_room",
        groundtruth=f"datasets/groundtruth/tum-vi/{title}.csv",
        imu=f"datasets/imu/tum-vi/{name}_imu.txt",
        cam_timestamps=f"datasets/imu/tum-vi/{name}_cam_timestamps.txt",
        url=f"{TUMVI_BASE}/{title}.tar", archive=f"{title}.tar",
    )


CATALOGUE: dict[str, CatalogueEntry] = {
    e.name: e
    for e in (
        CatalogueEntry(
            name="euroc-micro", title="V1_01_easy (first 4.7 s, Kimera-VIO test data)",
            family="euroc", kind="euroc", room="vicon_room1",
            groundtruth="datasets/groundtruth/euroc/V1_01_easy.csv",
            imu="datasets/imu/euroc/V101_imu.txt",
            cam_timestamps="datasets/imu/euroc/V101_cam_timestamps.txt",
            shared_copy="datasets/euroc-micro",
        ),
        _euroc("V101", "V1_01_easy", "V101"),
        _euroc("V102", "V1_02_medium", "V102"),
        _euroc("V103", "V1_03_difficult", "V103"),
        _tumvi("room1"),
        _tumvi("room6"),
    )
}

# Sequences that share one room (the renderer keeps objects clear of all their trajectories).
ROOM_SEQUENCES: dict[str, tuple[str, ...]] = {
    "vicon_room1": ("V101", "V102", "V103"),
    "tumvi_room": ("room1", "room6"),
}


def get_entry(name: str) -> CatalogueEntry:
    """Catalogue entry by name (case-insensitive); ValueError listing the names otherwise."""
    for key, entry in CATALOGUE.items():
        if key.lower() == name.lower():
            return entry
    raise ValueError(f"unknown sequence {name!r}; catalogue: {', '.join(CATALOGUE)}")
