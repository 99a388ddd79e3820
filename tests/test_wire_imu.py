"""IMU delta composition against GTSAM's own preintegration over the whole interval."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from device.upload_message import imu_delta_of
from wire.imu import chain, compose, split


def _params() -> gtsam.PreintegrationCombinedParams:
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    p.setGyroscopeCovariance(np.eye(3) * 1e-4)
    p.setAccelerometerCovariance(np.eye(3) * 1e-3)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    p.setBiasAccCovariance(np.eye(3) * 1e-14)
    p.setBiasOmegaCovariance(np.eye(3) * 1e-14)
    return p


def test_composed_deltas_equal_one_preintegration() -> None:
    rng = np.random.default_rng(0)
    acc = rng.normal(size=(300, 3)) + np.array([0.0, 0.0, 9.81])
    gyr = rng.normal(size=(300, 3)) * 0.5
    p = _params()

    def pim(a: int, b: int):
        m = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
        for i in range(a, b):
            m.integrateMeasurement(acc[i], gyr[i], 0.005)
        return m

    cuts = [0, 70, 160, 300]
    parts = [imu_delta_of(SimpleNamespace(id=j + 1, preint=pim(a, b), prev_kf_id=j))
             for j, (a, b) in enumerate(itertools.pairwise(cuts))]
    whole = imu_delta_of(SimpleNamespace(id=3, preint=pim(0, 300), prev_kf_id=0))
    assert whole is not None and all(d is not None for d in parts)
    got = chain(parts)
    assert got.prev_kf_id == 0 and abs(got.dt_s - whole.dt_s) < 1e-12
    np.testing.assert_allclose(got.dR, whole.dR, atol=1e-4)
    np.testing.assert_allclose(got.dv, whole.dv, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(got.dp, whole.dp, rtol=1e-3, atol=1e-4)
    rel = np.abs(got.cov - whole.cov).max() / np.abs(whole.cov).max()
    assert rel < 0.02, rel


def test_split_recovers_the_tail_of_a_composed_delta() -> None:
    """split(i→k, i→j, j) is j→k: exactly (means and Σ) for chains of the same per-keyframe
    deltas, as the device composes them; and compose(i→j, j→k) gives i→k back."""
    rng = np.random.default_rng(3)
    acc = rng.normal(size=(300, 3)) + np.array([0.0, 0.0, 9.81])
    gyr = rng.normal(size=(300, 3)) * 0.5
    p = _params()
    parts = []
    for j, (a, b) in enumerate(itertools.pairwise([0, 50, 120, 200, 300])):
        m = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
        for i in range(a, b):
            m.integrateMeasurement(acc[i], gyr[i], 0.005)
        parts.append(imu_delta_of(SimpleNamespace(id=j + 1, preint=m, prev_kf_id=j)))
    ik, ij, jk = chain(parts), chain(parts[:2]), chain(parts[2:])
    got = split(ik, ij, 2)
    assert got.prev_kf_id == 2 and abs(got.dt_s - jk.dt_s) < 1e-12
    for a in ("dR", "dv", "dp"):
        np.testing.assert_allclose(getattr(got, a), getattr(jk, a), atol=1e-12)
    np.testing.assert_allclose(got.cov, jk.cov, atol=1e-12 * np.abs(jk.cov).max())
    back = compose(ij, got)
    np.testing.assert_allclose(back.dp, ik.dp, atol=1e-12)
    np.testing.assert_allclose(back.cov, ik.cov, atol=1e-12 * np.abs(ik.cov).max())
    with pytest.raises(ValueError, match="shorter"):
        split(ij, ik, 2)
