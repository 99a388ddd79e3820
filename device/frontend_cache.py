"""Memoised stereo front end for sweeps: ORB features + stereo matches per frame, on disk.

The front end of a frame (slam.features.OrbExtractor on both rectified images, then
slam.stereo.match_stereo) is a pure function of the two images, the ORB settings, the
rectified camera and the code of those two modules; it does not depend on the map, the policy
or the seed. A sweep runs every sequence ~100 times (policies × modes × trials), so computing it
once per sequence and reading it back is the same computation, memoised. Results are stored per
frame as `<cache>/frontend/<key>/<index>.npz` (written atomically, so concurrent sweep jobs
can share a key); `key` hashes every input above, including the image folder and the source
of slam/features.py and slam/stereo.py, so a change to any of them starts a fresh cache.

Stored per frame: left keypoints (n,2) float32 px, pyramid levels, descriptors (n,32) uint8,
angles (deg), right column u_r (n,) px (nan = no match), depth (n,) m (nan = none).
Runs that use the cache report it in summary.json (`frontend_cache`), and their ORB/stereo
timings are the cache's, so tracking-speed figures must come from uncached runs.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slam.features import Features
from slam.stereo import StereoMatches

_ARRAYS = ("keypoints", "levels", "descriptors", "angles", "right_x", "depth")


@dataclass
class CachedFront:
    """One frame's front end: left features and their stereo matches."""

    features: Features
    stereo: StereoMatches


def frontend_key(images_dir: str | Path, n_frames: int, orb: dict[str, Any],
                 camera: dict[str, float], subpixel: bool) -> str:
    """Hash of every input of the front end (see module doc); 20 hex digits."""
    import slam.features
    import slam.stereo

    h = hashlib.sha256()
    h.update(json.dumps({"images": str(Path(images_dir).resolve()), "n": int(n_frames),
                         "orb": orb, "camera": camera, "subpixel": bool(subpixel)},
                        sort_keys=True).encode())
    for mod in (slam.features, slam.stereo):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:20]


class FrontEndCache:
    """Per-frame .npz files under `root`/frontend/`key`; get() → CachedFront | None."""

    def __init__(self, root: str | Path, key: str) -> None:
        self.dir = Path(root) / "frontend" / key
        self.dir.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = self.writes = self.corrupt = 0

    def _path(self, index: int) -> Path:
        return self.dir / f"{int(index):06d}.npz"

    def has(self, index: int) -> bool:
        return self._path(index).is_file()

    def get(self, index: int) -> CachedFront | None:
        """The cached front end of frame `index`, or None (missing, or unreadable: counted
        in `corrupt` and recomputed — a bad cache file never stops a run)."""
        p = self._path(index)
        try:
            with np.load(p, allow_pickle=False) as z:
                a = {k: z[k] for k in _ARRAYS}
        except FileNotFoundError:
            self.misses += 1
            return None
        except (OSError, ValueError, KeyError, EOFError):
            self.corrupt += 1
            self.misses += 1
            return None
        n = len(a["keypoints"])
        if any(len(a[k]) != n for k in _ARRAYS):
            self.corrupt += 1
            self.misses += 1
            return None
        self.hits += 1
        return CachedFront(Features(a["keypoints"], a["levels"], a["descriptors"], a["angles"]),
                           StereoMatches(a["right_x"], a["depth"]))

    def put(self, index: int, features: Features, stereo: StereoMatches) -> None:
        """Store frame `index` (atomic: temporary file + rename)."""
        buf = io.BytesIO()
        np.savez(buf, keypoints=features.keypoints, levels=features.levels,
                 descriptors=features.descriptors, angles=features.angles,
                 right_x=stereo.right_x, depth=stereo.depth)
        p = self._path(index)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, p)
        self.writes += 1

    def stats(self) -> dict[str, Any]:
        return {"dir": str(self.dir), "hits": self.hits, "misses": self.misses,
                "writes": self.writes, "corrupt": self.corrupt}
