"""Renderer: determinism (same seed → same bytes), cache, atomicity, ORB feature density and
spread, and geometric consistency (stereo disparities vs the rendered depth). Tiny renders."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from adaptslam.paths import shared_root
from sequences import load_sequence
from sequences.render import run as render_run
from sequences.render.renderer import Renderer
from sequences.render.run import render_sequence
from sequences.render.scene import place_boxes

START = 300   # mid-sequence frames (the MAV is moving)


@pytest.fixture(scope="module")
def v102() -> Renderer:
    return Renderer.for_sequence("V102", seed=0, shared=shared_root(), start=START, frames=3)


@pytest.fixture(scope="module")
def room1() -> Renderer:
    return Renderer.for_sequence("room1", seed=0, shared=shared_root(), start=START, frames=1)


def _png(img: np.ndarray) -> bytes:
    return cv2.imencode(".png", img, render_run._png_params())[1].tobytes()


def test_render_is_deterministic_cached_and_readable(v102: Renderer, tmp_path: Path) -> None:
    out = tmp_path / "V102"
    # frames START+1, START+2, rendered in worker processes from a separately built scene,
    # equal frames 1, 2 of the fixture's window [START, START+3): same seed → same bytes
    s = render_sequence("V102", frames=2, start=START + 1, seed=0, out=out, workers=2,
                        progress=False)
    assert not s["cached"] and s["frames"] == 2
    seq = load_sequence(str(out))
    assert seq.kind == "render" and len(seq) == 2 and seq.name == "V102"
    for i in range(2):
        left, right, _, _ = v102.render(i + 1)
        assert seq.left_path(i).read_bytes() == _png(left)
        assert seq.right_path(i).read_bytes() == _png(right)
        np.testing.assert_array_equal(seq.load_stereo(i)[0], left)
    np.testing.assert_array_equal(seq.cam_t_ns, v102.t_ns[1:3])
    assert seq.groundtruth is not None and seq.groundtruth.covers(seq.cam_t_ns).all()
    assert seq.imu_t_ns[0] <= seq.cam_t_ns[0] and seq.imu_t_ns[-1] >= seq.cam_t_ns[-1]
    real_imu = (shared_root() / "datasets/imu/euroc/V102_imu.txt").read_text()
    rendered_imu = (out / "mav0/imu0/data.csv").read_text().splitlines()
    assert all(line in real_imu for line in rendered_imu[1:6])   # real rows, verbatim
    np.testing.assert_allclose(seq.calib.K0, v102.calib.K0)
    again = render_sequence("V102", frames=2, start=START + 1, seed=0, out=out, progress=False)
    assert again["cached"]
    # another seed gives another scene (box layout and, from the same generator, textures)
    s = v102.scene
    lo1, _ = place_boxes("vicon_room1", s.room_lo, s.room_hi, (s.room_lo + 1.0)[None],
                         np.random.default_rng([1, 0x5EED]))
    assert not np.allclose(lo1[: len(s.box_lo)], s.box_lo[: len(lo1)])


def test_failed_render_leaves_nothing(v102: Renderer, tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real = Renderer.render
    # reuse the already built V102 scene (saves a scene build); fail on the second frame
    monkeypatch.setattr(Renderer, "from_plan", classmethod(lambda cls, plan: v102))

    def fail_second(self: Renderer, i: int, with_geometry: bool = False):
        calls["n"] += 1
        if calls["n"] > 1:
            raise RuntimeError("disk full (injected)")
        return real(self, i, with_geometry)

    monkeypatch.setattr(Renderer, "render", fail_second)
    out = tmp_path / "renders" / "V102-x"
    with pytest.raises(RuntimeError, match="injected"):
        render_sequence("V102", frames=3, start=START, seed=0, out=out, workers=1,
                        progress=False)
    assert not out.exists() and list((tmp_path / "renders").iterdir()) == []


def _orb_stats(img: np.ndarray, n_features: int) -> tuple[int, int]:
    """(ORB keypoints with the ORB-SLAM3 settings, 8x6 grid cells holding >= 5 FAST-20 corners)."""
    kp = cv2.ORB_create(n_features, 1.2, 8, fastThreshold=20).detect(img, None)
    every = cv2.ORB_create(50000, 1.2, 8, fastThreshold=20).detect(img, None)
    pts = np.array([k.pt for k in every]).reshape(-1, 2)
    h, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=[8, 6],
                             range=[[0, img.shape[1]], [0, img.shape[0]]])
    return len(kp), int((h >= 5).sum())


def test_orb_finds_500_well_spread_features(v102: Renderer, room1: Renderer) -> None:
    # "Well spread": an ORB-SLAM3-style grid extractor can take corners from >= 40 of the
    # 48 cells of an 8x6 grid (real euroc-micro frames: ~30 of 48, measured in the report).
    for r, frames in ((v102, range(3)), (room1, range(1))):
        for i in frames:
            for img in r.render(i)[:2]:
                n, cells = _orb_stats(img, r.calib.orb.n_features)
                assert n >= 500 and cells >= 40, (r.entry.name, i, n, cells)


@pytest.mark.parametrize("which", ["v102", "room1"])
def test_stereo_disparity_matches_rendered_depth(which: str, request) -> None:
    r: Renderer = request.getfixturevalue(which)
    left, right, g0, _ = r.render(0, with_geometry=True)
    assert g0 is not None
    rect = r.calib.rectify()
    rl, rr = rect.remap(left, right)
    orb = cv2.ORB_create(2000)
    kl, dl = orb.detectAndCompute(rl, None)
    kr, dr = orb.detectAndCompute(rr, None)
    matches = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
               if m.distance < 30]
    pl = np.array([kl[m.queryIdx].pt for m in matches])
    pr = np.array([kr[m.trainIdx].pt for m in matches])
    epi = np.abs(pl[:, 1] - pr[:, 1]) < 1.0          # rectified: same row
    assert epi.mean() > 0.8 and epi.sum() >= 100
    pl, pr = pl[epi], pr[epi]
    disparity = pl[:, 0] - pr[:, 0]
    # depth of the rendered surface at each rectified-left keypoint (nearest raw pixel)
    ix = np.round(pl[:, 0]).astype(int)
    iy = np.round(pl[:, 1]).astype(int)
    u, v = rect.map0x[iy, ix], rect.map0y[iy, ix]
    pw = g0.points_w[np.round(v).astype(int).clip(0, r.calib.height - 1),
                     np.round(u).astype(int).clip(0, r.calib.width - 1)]
    T_W_rect = r.T_W_C0[0] @ np.linalg.inv(r.calib.T_B_C0) @ rect.T_B_C0rect
    p_rect = (np.linalg.inv(T_W_rect) @ np.c_[pw, np.ones(len(pw))].T).T
    predicted = rect.fx * rect.baseline_m / p_rect[:, 2]
    err = np.abs(disparity - predicted)
    assert np.median(err) < 0.5 and np.mean(err < 1.5) > 0.85, (np.median(err), np.mean(err < 1.5))
    assert np.ptp(predicted) > 3.0    # the scene has depth variation, so the test can fail


def test_rendered_texture_is_anchored_in_the_world(v102: Renderer) -> None:
    """A surface point seen in frame 0 reprojects (ground-truth poses, real K + distortion)
    onto its ORB match in frame 2: the images follow the trajectory, not just each other."""
    l0, _, g0, _ = v102.render(0, with_geometry=True)
    l2, _, _, _ = v102.render(2)
    assert g0 is not None
    orb = cv2.ORB_create(2000)
    k0, d0 = orb.detectAndCompute(l0, None)
    k2, d2 = orb.detectAndCompute(l2, None)
    ms = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d0, d2)
          if m.distance < 30 and k0[m.queryIdx].octave == 0 and k2[m.trainIdx].octave == 0]
    p0 = np.float32([k0[m.queryIdx].pt for m in ms])
    p2 = np.float64([k2[m.trainIdx].pt for m in ms])
    pw = cv2.remap(g0.points_w, p0[:, :1], p0[:, 1:], cv2.INTER_LINEAR).reshape(-1, 3)
    T_C_W = np.linalg.inv(v102.T_W_C0[2])
    proj, _ = cv2.projectPoints(pw.astype(np.float64).reshape(-1, 1, 3),
                                cv2.Rodrigues(T_C_W[:3, :3])[0], T_C_W[:3, 3],
                                v102.calib.K0, v102.calib.D0)
    err = np.linalg.norm(proj.reshape(-1, 2) - p2, axis=1)
    moved = np.linalg.norm(v102.T_W_C0[2][:3, 3] - v102.T_W_C0[0][:3, 3])
    assert len(err) >= 50 and moved > 0.02
    # integer FAST positions in both frames alone give a median of ~0.5 px
    assert np.median(err) < 0.8 and np.mean(err < 2.0) > 0.9, (np.median(err), len(err))
