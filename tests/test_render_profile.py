"""Render profiles (sequences.render.profile): the clean profile is the renderer's output; the
degraded one lowers contrast as specified, blurs along the real trajectory and costs the front
end features; folders and names keep catalogue lookups on the clean render."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from adaptslam.paths import shared_root
from sequences.render.profile import PROFILES, RenderProfile, get_profile
from sequences.render.renderer import Renderer

START = 300   # V102 mid-sequence: the MAV moves


@pytest.fixture(scope="module")
def v102() -> Renderer:
    return Renderer.for_sequence("V102", seed=0, shared=shared_root(), start=START, frames=2)


def _with(r: Renderer, **kw: float) -> Renderer:
    return replace(r, profile=RenderProfile("test", **kw))


def test_contrast_scales_about_mid_grey(v102: Renderer) -> None:
    ideal = _with(v102, noise_sigma=0.0).render(0)[0].astype(np.float64)
    half = _with(v102, noise_sigma=0.0, contrast=0.5).render(0)[0].astype(np.float64)
    # both round the same float image: at most one grey level of rounding apart (where the
    # ideal image is not clipped at 0 or 255)
    ok = (ideal > 0) & (ideal < 255)
    assert ok.mean() > 0.9
    assert np.abs(half - (128.0 + 0.5 * (ideal - 128.0)))[ok].max() <= 1.0
    assert half.std() < 0.55 * ideal.std()


def test_blur_over_a_vanishing_exposure_is_the_sharp_image(v102: Renderer) -> None:
    sharp = _with(v102, noise_sigma=0.0).render(1)[0].astype(np.int16)
    tiny = _with(v102, noise_sigma=0.0, blur_subframes=3, exposure_s=1e-7).render(1)[0]
    assert np.abs(tiny.astype(np.int16) - sharp).max() <= 1


def test_motion_blur_follows_the_trajectory_and_softens_edges(v102: Renderer) -> None:
    sharp = _with(v102, noise_sigma=0.0).render(1)[0]
    blur = _with(v102, noise_sigma=0.0, blur_subframes=5, exposure_s=0.04).render(1)[0]
    lap = [cv2.Laplacian(x, cv2.CV_64F).var() for x in (sharp, blur)]
    assert lap[1] < 0.8 * lap[0], lap
    # the geometry (depth) is the sharp pose's: blur does not move the frame
    g_sharp = _with(v102, noise_sigma=0.0).render(1, with_geometry=True)[2]
    g_blur = _with(v102, noise_sigma=0.0, blur_subframes=3,
                   exposure_s=0.01).render(1, with_geometry=True)[2]
    assert np.array_equal(g_sharp.t, g_blur.t)


def test_degraded_profile_is_deterministic_and_costs_features(v102: Renderer) -> None:
    deg = replace(v102, profile=get_profile("degraded"))
    a, b = deg.render(0)[0], deg.render(0)[0]
    assert np.array_equal(a, b)
    fast = cv2.FastFeatureDetector_create(threshold=20)     # ORB-SLAM3's iniThFAST
    n_clean = len(fast.detect(v102.render(0)[0], None))
    n_deg = len(fast.detect(a, None))
    assert n_deg < 0.8 * n_clean, (n_clean, n_deg)


@pytest.mark.parametrize("kw, field", [
    ({"contrast": 0.0}, "contrast"), ({"contrast": 1.5}, "contrast"),
    ({"noise_sigma": -1.0}, "noise_sigma"), ({"blur_subframes": 2, "exposure_s": 0.01},
                                             "blur_subframes"),
    ({"blur_subframes": 3}, "exposure_s"), ({"exposure_s": 0.01}, "exposure_s")])
def test_bad_profile_values_are_named(kw: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        RenderProfile("bad", **kw)


def test_unknown_profile_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match="degraded"):
        get_profile("blurry")


def test_folders_keep_the_catalogue_name_on_the_clean_render(tmp_path: Path,
                                                             monkeypatch) -> None:
    from sequences.loader import render_dir

    monkeypatch.setenv("ADAPTSLAM_CACHE", str(tmp_path))
    assert render_dir("V102", 0).name == "V102-0"
    assert render_dir("V102", 0, profile="degraded").name == "V102-0-degraded"
    assert render_dir("V102", 0, frames=5, profile="degraded").name == "V102-0-degraded-n5"
    assert PROFILES["clean"].folder_suffix() == "" and PROFILES["clean"].subframe_offsets_s() == []
    assert PROFILES["degraded"].subframe_offsets_s() == [-0.005, 0.005]
