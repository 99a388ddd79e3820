"""The oracle budget under a time-scale: windows are sequence time, the link's capacity is per
wall second, so a window of Δt sequence seconds carries capacity × Δt / s × share bytes."""

from __future__ import annotations

import numpy as np
import pytest
from edge_helpers import micro_camera

from device.uploader import Uploader
from traces import Trace
from wire.inproc import InProcLink
from wire.telemetry import ListSink


@pytest.mark.parametrize("time_scale", [1.0, 0.25, 0.1])
def test_oracle_budget_covers_the_wall_time_of_a_window(time_scale: float) -> None:
    mbps = 8.0                                   # 1 MB/s per wall second
    trace = Trace(np.array([1000.0]), np.array([mbps * 1e6]), loop=True)
    link = InProcLink(trace, None, 1.0, 0.0, 10_000_000)
    sink = ListSink()
    up = Uploader(link.device, micro_camera(), window_s=1.0, share=0.5, budget="oracle",
                  telemetry=sink, clock=lambda: 0.0, time_scale=time_scale)
    up.tick(0.0)
    up.tick(1.0)
    budgets = [r for r in sink.records if r.kind == "budget"]
    assert budgets, "no budget telemetry"
    d_bytes = budgets[-1].payload["D_bytes"]
    assert d_bytes == pytest.approx(1e6 * 0.5 / time_scale)


def test_bad_time_scale_is_rejected() -> None:
    trace = Trace(np.array([10.0]), np.array([1e6]), loop=True)
    link = InProcLink(trace, None, 1.0, 0.0, 1_000_000)
    with pytest.raises(ValueError, match="time_scale"):
        Uploader(link.device, micro_camera(), time_scale=0.0)


@pytest.mark.parametrize("fraction", [0.5, 0.25])
def test_kf_fraction_uploads_that_share_of_all_keyframe_bytes(fraction: float) -> None:
    """Fig. 4's constraint: over the run, the keyframes sent (first sends) carry at most
    `fraction` of all keyframe bytes created, and no more than one keyframe less; candidates
    passed over stay candidates (the cumulative allowance lets the policy pick later)."""
    from edge_helpers import micro_keyframes

    kfs = micro_keyframes(step=5)
    trace = Trace(np.array([1000.0]), np.array([1e9]), loop=True)    # the link is no limit
    link = InProcLink(trace, None, 1.0, 0.0, 10_000_000)
    up = Uploader(link.device, micro_camera(), window_s=1.0, budget="oracle",
                  clock=lambda: link.now, kf_fraction=fraction, retx_s=1e9)
    for i, kf in enumerate(kfs):
        up.on_keyframe(kf)
        link.advance(float(i))
        up.tick(float(i))
    sizes = dict(up._sizes)
    sent = set(up._ever_sent)          # (no edge: nothing is acked; no resend timeouts)
    created, sent_b = sum(sizes.values()), sum(sizes[k] for k in sent)
    assert sent_b <= fraction * created + 1e-9
    assert sent_b >= fraction * created - max(sizes.values())
    assert 0 < len(sent) < len(kfs)


def test_kf_fraction_out_of_range_is_rejected() -> None:
    trace = Trace(np.array([10.0]), np.array([1e6]), loop=True)
    link = InProcLink(trace, None, 1.0, 0.0, 1_000_000)
    with pytest.raises(ValueError, match="kf_fraction"):
        Uploader(link.device, micro_camera(), kf_fraction=1.5)


def test_budget_ignoring_policy_uploads_every_keyframe_under_kf_fraction() -> None:
    """ORB-SLAM3 as the upload baseline: "the global map includes all keyframes" (paper
    §VIII), so Fig. 4's kf_fraction allowance must not gate it (before: the window skipped
    selection once the cumulative allowance was spent, and the baseline sent 56-75 %)."""
    from edge_helpers import micro_keyframes

    from slam.selection.base import get_policy

    kfs = micro_keyframes(step=5)
    trace = Trace(np.array([1000.0]), np.array([1e9]), loop=True)
    link = InProcLink(trace, None, 1.0, 0.0, 10_000_000)
    up = Uploader(link.device, micro_camera(), window_s=1.0, budget="oracle",
                  policy=get_policy("orbslam3", None), clock=lambda: link.now,
                  kf_fraction=0.5, retx_s=1e9)
    for i, kf in enumerate(kfs):
        up.on_keyframe(kf)
        link.advance(float(i))
        up.tick(float(i))
    assert set(up._ever_sent) == set(up._sizes)


@pytest.mark.parametrize("horizon", [None, 3.0])
def test_candidate_horizon_drops_keyframes_registered_too_long_ago(horizon) -> None:
    """upload.candidate_horizon_s (an ablation): on a link that carries nothing, keyframes
    registered more than the horizon ago stop being candidates; unset, all stay (Problem 2
    as written: K minus K_g,edge)."""
    from edge_helpers import micro_keyframes

    kfs = micro_keyframes(step=5)[:10]
    trace = Trace(np.array([1000.0]), np.array([8.0]), loop=True)     # 1 B/s: nothing fits
    link = InProcLink(trace, None, 1.0, 0.0, 10_000_000)
    up = Uploader(link.device, micro_camera(), window_s=1.0, budget="oracle",
                  clock=lambda: link.now, candidate_horizon_s=horizon)
    for i, kf in enumerate(kfs):
        up.tick(float(i))
        up.on_keyframe(kf)
    up.tick(float(len(kfs) - 1))
    ids = [int(k.id) for k in kfs]
    assert up.candidates() == (ids if horizon is None else ids[-4:])    # registered at 6..9 s


def test_bad_candidate_horizon_is_rejected() -> None:
    trace = Trace(np.array([10.0]), np.array([1e6]), loop=True)
    link = InProcLink(trace, None, 1.0, 0.0, 1_000_000)
    with pytest.raises(ValueError, match="candidate_horizon_s"):
        Uploader(link.device, micro_camera(), candidate_horizon_s=0.0)
