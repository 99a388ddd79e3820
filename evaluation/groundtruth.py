"""Ground truth for a run: by catalogue sequence name (shared ground-truth csv) or by path.

Returned as `evaluation.ate.PoseArrays` (t_s seconds, body/IMU frame in world)."""

from __future__ import annotations

from pathlib import Path

from adaptslam.paths import DataNotFoundError
from evaluation.ate import PoseArrays, as_pose_arrays, read_tum


def load_groundtruth(name_or_path: str | Path) -> PoseArrays:
    """A catalogue name (V101, room1, euroc-micro, ...; render names "V102-0..." use their base
    sequence's ground truth), an EuRoC/TUM-VI ground-truth csv, a TUM .txt, or an ASL folder.
    Raises DataNotFoundError / ValueError naming what was looked for."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        if p.suffix == ".csv":
            from sequences.trajectory import read_groundtruth_csv

            return as_pose_arrays(read_groundtruth_csv(p))
        return read_tum(p)
    if p.is_dir():
        from sequences import load_sequence

        seq = load_sequence(str(p))
        if seq.groundtruth is None:
            raise DataNotFoundError(f"{p}: sequence has no ground truth")
        return as_pose_arrays(seq.groundtruth)
    from adaptslam.paths import shared_root
    from sequences.catalogue import CATALOGUE, get_entry
    from sequences.trajectory import read_groundtruth_csv

    name = str(name_or_path)
    base = name if name in CATALOGUE else name.split("-")[0]
    try:
        entry = get_entry(base)
    except ValueError as e:
        raise DataNotFoundError(f"ground truth for {name!r}: {e}") from None
    csv = shared_root() / entry.groundtruth
    if not csv.is_file():
        raise DataNotFoundError(f"ground truth for {name!r}: {csv} does not exist")
    return as_pose_arrays(read_groundtruth_csv(csv))
