"""IMU delta composition against GTSAM's own preintegration over the whole interval."""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import gtsam
import numpy as np

from device.uploader import imu_delta_of
from wire.imu import chain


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
