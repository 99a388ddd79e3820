"""device.frontend_cache: a cached run is the same computation (bit-identical trajectory), a
corrupt cache file is counted and recomputed, and the key changes with the front end inputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from device.frontend_cache import FrontEndCache, frontend_key
from slam.features import Features
from slam.stereo import StereoMatches

ROOT = Path(__file__).resolve().parent.parent


def run(out: Path, cache: Path, cached: bool) -> dict:
    cmd = [sys.executable, "-m", "adaptslam.cli", "run", "--sequence", "euroc-micro",
           "--max-frames", "40", "--inline-mapping", "--out", str(out), "--json"]
    if cached:
        cmd += ["--set", "run.frontend_cache=true"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env=dict(os.environ, ADAPTSLAM_CACHE=str(cache)))
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout)


def test_cached_runs_are_bit_identical_and_corruption_is_recomputed(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    ref = run(tmp_path / "ref", cache, cached=False)
    first = run(tmp_path / "c1", cache, cached=True)        # fills the cache
    assert first["frontend_cache"]["writes"] == 40 and first["frontend_cache"]["hits"] == 0
    d = Path(first["frontend_cache"]["dir"])
    (d / "000007.npz").write_bytes(b"not an npz")             # corrupt one entry
    second = run(tmp_path / "c2", cache, cached=True)
    fc = second["frontend_cache"]
    assert fc["hits"] == 39 and fc["corrupt"] == 1 and fc["writes"] == 1
    traj = (tmp_path / "ref" / "trajectory.txt").read_bytes()
    assert (tmp_path / "c1" / "trajectory.txt").read_bytes() == traj
    assert (tmp_path / "c2" / "trajectory.txt").read_bytes() == traj
    assert ref["tracked"] == second["tracked"] == 40


def test_roundtrip_and_key(tmp_path: Path) -> None:
    c = FrontEndCache(tmp_path, "k")
    f = Features(np.random.rand(5, 2).astype(np.float32), np.arange(5, dtype=np.int8),
                 np.random.randint(0, 255, (5, 32), dtype=np.uint8), np.zeros(5, np.float32))
    sm = StereoMatches(np.array([1.0, np.nan, 3, 4, 5]), np.array([2.0, np.nan, 1, 1, 1]))
    assert c.get(3) is None and c.misses == 1
    c.put(3, f, sm)
    g = c.get(3)
    assert g is not None and np.array_equal(g.features.descriptors, f.descriptors)
    assert np.array_equal(g.stereo.depth, sm.depth, equal_nan=True)
    base = dict(images_dir=tmp_path, n_frames=10, orb={"n": 1000}, camera={"fx": 1.0},
                subpixel=True)
    k = frontend_key(**base)
    assert k == frontend_key(**base)
    assert k != frontend_key(**{**base, "orb": {"n": 1200}})
    assert k != frontend_key(**{**base, "subpixel": False})


def test_prefilled_cache_is_what_the_run_reads(tmp_path: Path, monkeypatch) -> None:
    """device.frontend_fill (2 worker processes) computes the same front end under the same
    key: the run afterwards reads every frame from it, and its trajectory is the uncached
    one, bit for bit."""
    from device.frontend_fill import fill_frontend_cache

    cache = tmp_path / "cache"
    monkeypatch.setenv("ADAPTSLAM_CACHE", str(cache))
    info = fill_frontend_cache("euroc-micro", jobs=2, progress=False, max_frames=40)
    assert (info["missing"], info["filled"], info["bad"]) == (40, 40, 0)
    assert fill_frontend_cache("euroc-micro", jobs=2, progress=False,
                               max_frames=40)["missing"] == 0
    ref = run(tmp_path / "ref", tmp_path / "other-cache", cached=False)
    got = run(tmp_path / "c", cache, cached=True)
    assert got["frontend_cache"]["hits"] == 40 and got["frontend_cache"]["writes"] == 0
    assert (tmp_path / "c" / "trajectory.txt").read_bytes() == \
        (tmp_path / "ref" / "trajectory.txt").read_bytes()
    assert ref["tracked"] == got["tracked"] == 40
