"""IMU-vs-GT check on a synthetic trajectory with an IMU generated exactly from it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sequences.imu_check import GRAVITY, check_imu
from sequences.trajectory import Trajectory, rotmat_to_quat

FS = 200.0
ACC_D, GYRO_D = 2.0e-3, 1.7e-4          # EuRoC's Kalibr densities
B_ACC = np.array([0.02, -0.1, 0.05])
B_GYRO = np.array([0.003, -0.02, 0.01])


def _truth(duration_s: float = 60.0, offset_s: float = 0.0) -> tuple[np.ndarray, ...]:
    """t (s), p (N,3), R (N,3,3) w<-b, specific force (N,3), body rate (N,3): analytic."""
    t = np.arange(0.0, duration_s, 1.0 / FS) + offset_s
    w1, w2 = 0.7, 1.3
    p = np.c_[1.5 * np.sin(w1 * t), 1.0 * np.cos(w2 * t), 0.3 * np.sin(2 * w1 * t)]
    a = np.c_[-1.5 * w1**2 * np.sin(w1 * t), -1.0 * w2**2 * np.cos(w2 * t),
              -0.3 * 4 * w1**2 * np.sin(2 * w1 * t)]
    yaw, yaw_rate = 0.8 * np.sin(0.5 * t), 0.4 * np.cos(0.5 * t)
    tilt = Rotation.from_rotvec([0.1, -0.05, 0.0]).as_matrix()       # constant
    R = Rotation.from_euler("z", yaw[:, None]).as_matrix() @ tilt
    f_b = np.einsum("nji,nj->ni", R, a - np.array([0.0, 0.0, -GRAVITY]))
    w_b = (tilt.T @ np.array([0.0, 0.0, 1.0]))[None, :] * yaw_rate[:, None]
    return t, p, R, f_b, w_b


def _check(noise_x: float, gap: bool = False, seed: int = 1):
    t, _, _, f_b, w_b = _truth()
    t_gt, p, R, _, _ = _truth(offset_s=0.0025)   # GT on its own clock ticks, between IMU's
    rng = np.random.default_rng(seed)
    acc = f_b + B_ACC + rng.standard_normal(f_b.shape) * noise_x * ACC_D * np.sqrt(FS)
    gyro = w_b + B_GYRO + rng.standard_normal(w_b.shape) * noise_x * GYRO_D * np.sqrt(FS)
    t_ns = (t * 1e9).round().astype(np.int64) + 10**18
    keep = np.ones(len(t_gt), bool)
    if gap:                                  # a 2 s motion-capture drop-out
        keep[(t_gt > 20.0) & (t_gt < 22.0)] = False
    gt_ns = (t_gt * 1e9).round().astype(np.int64) + 10**18
    gt = Trajectory(gt_ns[keep], p[keep], np.array([rotmat_to_quat(r) for r in R[keep]]))
    return check_imu("synthetic", gt, t_ns, gyro, acc, GYRO_D, ACC_D)


@pytest.mark.parametrize("noise_x", [1.0, 10.0])
def test_ratio_recovers_the_noise_inflation(noise_x: float) -> None:
    """An IMU whose white noise is k × the densities reads ≈ k× (the GT here is exact)."""
    c = _check(noise_x)
    np.testing.assert_allclose(c.acc_bias, B_ACC, atol=0.01 + 0.002 * noise_x)
    np.testing.assert_allclose(c.gyro_bias, B_GYRO, atol=2e-4 * noise_x)
    for w in c.windows:
        assert w.acc_ratio == pytest.approx(noise_x, rel=0.25), w
        assert w.gyro_ratio == pytest.approx(noise_x, rel=0.25), w


def test_gt_gap_windows_are_skipped() -> None:
    """Windows spanning a GT drop-out are not judged (else the interpolated GT across 2 s
    would read as IMU error); the gap is counted."""
    plain, gapped = _check(10.0), _check(10.0, gap=True)
    assert gapped.gt_gaps == 1 and plain.gt_gaps == 0
    assert gapped.valid_fraction < plain.valid_fraction
    for a, b in zip(plain.windows, gapped.windows, strict=True):
        assert b.windows < a.windows and b.acc_ratio == pytest.approx(a.acc_ratio, rel=0.2)


def test_too_short_input_is_one_clear_error() -> None:
    t, p, R, f_b, w_b = _truth(0.02)
    t_ns = (t * 1e9).astype(np.int64)
    gt = Trajectory(t_ns, p, np.array([rotmat_to_quat(r) for r in R]))
    with pytest.raises(ValueError, match="synthetic: too few"):
        check_imu("synthetic", gt, t_ns, w_b, f_b, GYRO_D, ACC_D)
