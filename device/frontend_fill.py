"""Fill a sequence's front-end cache (device.frontend_cache) before paced sweep runs.

A paced run (camera rate) that finds no cached front end computes ORB + stereo matching itself
(≈ 60 ms per stereo frame per core on these machines), falls behind the camera, drops frames
and can lose tracking — the first runs of a sweep on a fresh machine were not comparable with
the later ones (fig5 V102: 1033–1064 of 1671 frames tracked and a tracking reset, against
1625–1638 for the runs that read the cache). `fill_frontend_cache` computes the missing frames
first, with `jobs` worker processes, exactly as the tracker would (same extractor, matcher and
key: device.run.frontend_cache_for).
"""

from __future__ import annotations

import multiprocessing
import time
from typing import Any

_STATE: dict[str, Any] = {}


def _setup(sequence: str, n_features: int) -> tuple[Any, Any, Any, Any, Any]:
    """(sequence, rectified camera, player, tracker, cache) built like device.run."""
    from device.player import Player
    from device.run import camera_of, frontend_cache_for
    from sequences import load_sequence
    from slam.features import OrbExtractor
    from slam.map import Map
    from slam.tracking import Tracker, TrackerConfig

    seq = load_sequence(sequence)
    cam, rect = camera_of(seq)
    orb = seq.calib.orb
    ex = OrbExtractor(n_features, orb.scale_factor, orb.n_levels, orb.ini_th_fast,
                      orb.min_th_fast)
    tracker = Tracker(cam, ex, Map(orb.scale_factor, orb.n_levels),
                      TrackerConfig(camera_rate_hz=seq.calib.camera_rate_hz))
    player = Player(seq, rect, None, False, 1.0)
    return seq, cam, player, tracker, frontend_cache_for(seq, cam, ex, tracker)


def _fill_one(i: int) -> bool:
    """Compute and store frame i's front end (in a worker); False for an unreadable frame."""
    from slam.stereo import match_stereo

    cam, player, tracker, cache = (_STATE[k] for k in ("cam", "player", "tracker", "cache"))
    left, right = player.load_now(i)
    if left is None:
        return False
    fl, fr = tracker.ex.extract_pair(left, right)
    sm = match_stereo(fl, fr, cam, tracker.ex.scales, left, right,
                      subpixel=tracker.cfg.subpixel_stereo)
    cache.put(i, fl, sm)
    return True


def fill_frontend_cache(sequence: str, n_features: int = 1000, jobs: int = 2,
                        progress: bool = True, max_frames: int | None = None
                        ) -> dict[str, Any]:
    """Compute the cached front end of every frame of `sequence` (the first `max_frames`)
    not cached yet. Returns {sequence, frames, missing, filled, bad, seconds}."""
    seq, cam, player, tracker, cache = _setup(sequence, n_features)
    n = len(seq) if max_frames is None else min(len(seq), int(max_frames))
    missing = [i for i in range(n) if not cache.has(i)]
    out = {"sequence": sequence, "frames": len(seq), "missing": len(missing), "filled": 0,
           "bad": 0, "seconds": 0.0}
    if not missing:
        return out
    _STATE.update(cam=cam, player=player, tracker=tracker, cache=cache)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(missing), unit="frame", desc=f"front end {sequence}")
    try:
        if jobs <= 1:
            results = map(_fill_one, missing)
            for ok in results:
                out["filled" if ok else "bad"] += 1
                if bar:
                    bar.update()
        else:
            with multiprocessing.get_context("fork").Pool(jobs) as pool:
                for ok in pool.imap_unordered(_fill_one, missing, chunksize=8):
                    out["filled" if ok else "bad"] += 1
                    if bar:
                        bar.update()
    finally:
        if bar:
            bar.close()
        _STATE.clear()
    out["seconds"] = time.perf_counter() - t0
    return out
