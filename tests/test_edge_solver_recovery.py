"""The edge graphs survive a batch GTSAM refuses (slam.robust_isam).

The refused batches are real GTSAM failures: a pose held only by a GPSFactor (translation
only) leaves its rotation undetermined — "Indeterminate linear system". Before the recovery, the
half-applied batch stayed inside iSAM2 and every later update failed ("key already exists").
"""

from __future__ import annotations

import gtsam
import numpy as np

from slam.global_pose_graph import GlobalPoseGraph, isam2_params
from slam.robust_isam import RecoveringISAM2

NOISE6 = gtsam.noiseModel.Isotropic.Sigma(6, 0.1)
GPS = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)


def _step(x: float) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Yaw(0.1), np.array([x, 0.0, 0.0]))


def _batch(k: int, bad: bool) -> tuple[list[gtsam.NonlinearFactor], gtsam.Values]:
    """Pose k linked to k-1; bad: an extra pose 1000+k that only a GPSFactor touches."""
    vals = gtsam.Values()
    vals.insert(k, _step(float(k)))
    fs: list[gtsam.NonlinearFactor] = [gtsam.BetweenFactorPose3(k - 1, k, _step(1.0), NOISE6)]
    if bad:
        vals.insert(1000 + k, gtsam.Pose3())
        fs.append(gtsam.GPSFactor(1000 + k, np.zeros(3), GPS))
    return fs, vals


def test_refused_batch_leaves_the_last_good_state_and_later_updates_work() -> None:
    s = RecoveringISAM2(isam2_params)
    v0 = gtsam.Values()
    v0.insert(0, gtsam.Pose3())
    assert s.update([gtsam.PriorFactorPose3(0, gtsam.Pose3(), NOISE6)], v0) == [0]
    assert s.update(*_batch(1, bad=False)) == [1]
    good = {k: s.estimate.atPose3(k) for k in (0, 1)}
    assert s.update(*_batch(2, bad=True)) is None          # refused, even on a fresh solver
    assert (s.n_failures, s.n_rebuilds, s.n_refused) == (2, 2, 1)
    assert "Indeterminate" in s.last_error
    assert not s.estimate.exists(2) and not s.estimate.exists(1002)
    for k, P in good.items():
        assert s.estimate.atPose3(k).equals(P, 1e-9)
    # the same keys again (the old failure mode: "key already exists"), then more
    assert s.update(*_batch(2, bad=False)) == [2]       # a refused batch used no handle
    assert s.update(*_batch(3, bad=False)) == [3]
    assert s.isam.getFactorsUnsafe().nrFactors() == 4
    np.testing.assert_allclose(s.estimate.atPose3(3).matrix(),
                               (_step(1.0) * _step(1.0) * _step(1.0)).matrix(), atol=1e-6)


def test_factor_handles_survive_a_rebuild() -> None:
    s = RecoveringISAM2(isam2_params)
    v0 = gtsam.Values()
    v0.insert(0, gtsam.Pose3())
    s.update([gtsam.PriorFactorPose3(0, gtsam.Pose3(), NOISE6)], v0)
    weak = gtsam.noiseModel.Isotropic.Sigma(6, 10.0)
    fs, vals = _batch(1, bad=False)
    _, h_prior = s.update([*fs, gtsam.PriorFactorPose3(1, gtsam.Pose3(), weak)], vals)
    assert s.update(*_batch(2, bad=True)) is None           # rebuilds renumber iSAM2 factors
    assert s.update([], gtsam.Values(), remove=[h_prior]) == []
    fg = s.isam.getFactorsUnsafe()
    live = [fg.at(i) for i in range(fg.size()) if fg.at(i) is not None]
    assert len(live) == 2 and not any(
        isinstance(f, gtsam.PriorFactorPose3) and list(f.keys()) == [1] for f in live)
    assert s.estimate.atPose3(1).equals(_step(1.0), 1e-6)


def test_pose_graph_falls_back_and_stays_usable() -> None:
    g = GlobalPoseGraph()
    T = np.eye(4)
    truth = {}
    for k in range(12):
        truth[k] = T.copy()
        g.add_keyframe(k, T, {j: 80 for j in range(max(0, k - 3), k)})
        if k == 6:     # a real GTSAM failure inside the batch (a defect we did not foresee)
            g._init.insert(5000, gtsam.Pose3())
            g._new.append(gtsam.GPSFactor(5000, np.zeros(3), GPS))
        g.update()
        T = T @ _step(1.0).matrix()
    st = g.solver_stats()
    assert st["batches_refused"] == 1 and st["fallbacks"] == 1
    assert st["factors_dropped"] == 1                       # only the GPS factor
    P = g.poses()
    assert sorted(P) == list(range(12))
    for k in range(12):
        np.testing.assert_allclose(P[k], truth[k], atol=1e-6)
