"""`load_sequence`: resolve a catalogue name (download, shared copy or render) or a path."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from adaptslam.paths import DataNotFoundError, cache_root, shared_root
from sequences.asl import RENDER_MANIFEST, Sequence, read_asl
from sequences.catalogue import CATALOGUE, get_entry
from sequences.trajectory import read_groundtruth_csv

DEFAULT_SEED = 0


def render_dir(name: str, seed: int = DEFAULT_SEED, frames: int | None = None,
               start: int = 0, profile: str = "clean") -> Path:
    """Where a render lives: cache_root()/renders/<name>-<seed>[-<profile>][-s<start>]
    [-n<frames>] (no profile part for the clean profile)."""
    from sequences.render.profile import get_profile

    tag = f"{name}-{seed}" + get_profile(profile).folder_suffix()
    if start:
        tag += f"-s{start}"
    if frames is not None:
        tag += f"-n{frames}"
    return cache_root() / "renders" / tag


def download_dir(name: str) -> Path:
    """Where a downloaded official sequence is extracted: cache_root()/datasets/<name>."""
    return cache_root() / "datasets" / name


def _is_asl(p: Path) -> bool:
    return (p / "mav0").is_dir() or (p.name == "mav0" and p.is_dir())


def load_sequence(name_or_path: str) -> Sequence:
    """Load a sequence by catalogue name or ASL folder path.

    A catalogue name resolves, in order, to: a downloaded copy (cache_root()/datasets/<name>),
    the shared copy (euroc-micro), a full render cache_root()/renders/<name>-0, any other full
    render <name>-<seed>. A render folder name (e.g. "V102-0-n200") is looked up under
    cache_root()/renders/. Raises DataNotFoundError saying how to download or render.
    """
    p = Path(name_or_path).expanduser()
    if _is_asl(p):
        return read_asl(p)
    renders = cache_root() / "renders"
    if _is_catalogue_name(name_or_path):
        entry = get_entry(name_or_path)
        shared = shared_root()
        gt = shared / entry.groundtruth
        dl = download_dir(entry.name)
        if _is_asl(dl):
            return read_asl(dl, name=entry.name, family=entry.family)
        if entry.shared_copy and _is_asl(shared / entry.shared_copy):
            return read_asl(shared / entry.shared_copy, name=entry.name, groundtruth=gt,
                            family=entry.family)
        full = [render_dir(entry.name, DEFAULT_SEED)]
        if renders.is_dir():
            full += sorted(d for d in renders.glob(f"{entry.name}-*")
                           if d.name[len(entry.name) + 1:].isdigit())
        for d in full:
            if (d / RENDER_MANIFEST).is_file():
                return read_asl(d, name=entry.name)
        raise DataNotFoundError(
            f"sequence {entry.name!r} not found (looked in {dl} and {renders}); run "
            f"`adaptslam sequences download {entry.name}` (needs network) or "
            f"`adaptslam sequences render {entry.name}`"
        )
    cand = renders / name_or_path
    if (cand / RENDER_MANIFEST).is_file():
        return read_asl(cand)
    if p.exists():
        raise DataNotFoundError(f"{p}: not an ASL/EuRoC-layout folder (no mav0/)")
    raise DataNotFoundError(
        f"{name_or_path!r} is neither a catalogue name ({', '.join(CATALOGUE)}), a render under "
        f"{renders}, nor an ASL folder"
    )


def available(name: str) -> list[str]:
    """Which local copies of catalogue sequence `name` exist ("download", "shared", renders)."""
    entry = get_entry(name)
    out = []
    if _is_asl(download_dir(entry.name)):
        out.append("download")
    try:
        if entry.shared_copy and _is_asl(shared_root() / entry.shared_copy):
            out.append("shared")
    except DataNotFoundError:
        pass
    renders = cache_root() / "renders"
    if renders.is_dir():
        out += [f"render:{d.name}" for d in sorted(renders.glob(f"{entry.name}-*"))
                if (d / RENDER_MANIFEST).is_file()]
    return out


def _is_catalogue_name(name: str | Path) -> bool:
    """A catalogue name (any case), not a path."""
    n = str(name)
    return n in CATALOGUE or n.lower() in {k.lower() for k in CATALOGUE}


def load_groundtruth(name_or_path: str | Path) -> Any:
    """The ground truth of a sequence without its images: a catalogue name reads the shared
    ground-truth csv (a render's is the same trajectory), anything else load_sequence's.
    DataNotFoundError / ValueError name what is missing."""
    if _is_catalogue_name(name_or_path):
        path = shared_root() / get_entry(str(name_or_path)).groundtruth
        if not path.is_file():
            raise DataNotFoundError(f"ground truth {path} not found (ADAPTSLAM_SHARED?)")
        return read_groundtruth_csv(path)
    gt = load_sequence(name_or_path).groundtruth
    if gt is None:
        raise ValueError(f"sequence {name_or_path}: no ground truth")
    return gt
