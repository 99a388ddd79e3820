"""IMU preintegration against integrated ground truth on the real V1_01 IMU stream."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from adaptslam.paths import shared_root
from slam.camera import quat_wxyz_to_rotation
from slam.imu import (
    ImuGapError,
    ImuNoiseParams,
    initialise_imu,
    make_params,
    preintegrate,
)

NOISE = ImuNoiseParams(1.7e-4, 2.0e-3, 1.9393e-5, 3.0e-3)   # the orbslam3 EuRoC yaml


@pytest.fixture(scope="module")
def v101() -> dict[str, np.ndarray]:
    root = shared_root()
    imu = np.loadtxt(root / "datasets/imu/euroc/V101_imu.txt", delimiter=",", comments="#")
    gt = np.loadtxt(root / "datasets/groundtruth/euroc/V1_01_easy.csv", delimiter=",",
                    comments="#")
    return {"imu_t": imu[:, 0].astype(np.int64), "gyro": imu[:, 1:4], "acc": imu[:, 4:7],
            "gt": gt}


def _state(gt: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    row = gt[i]
    return row[1:4], quat_wxyz_to_rotation(row[4:8]), row[8:11], row[11:17]


@pytest.mark.parametrize("start", [400, 900, 1500, 2200])
def test_preintegration_matches_ground_truth_over_one_second(v101, start: int) -> None:
    gt = v101["gt"]
    i0, i1 = start, start + 20          # gt is sampled at 20 Hz camera times: 1 s
    p0, R0, v0, b = _state(gt, i0)
    p1, R1, v1, _ = _state(gt, i1)
    bias = np.r_[b[3:6], b[0:3]]         # csv: bw then ba → ours: acc then gyro
    pim = preintegrate(make_params(NOISE), v101["imu_t"], v101["gyro"], v101["acc"],
                       int(gt[i0, 0]), int(gt[i1, 0]), bias)
    assert abs(pim.deltaTij() - (gt[i1, 0] - gt[i0, 0]) * 1e-9) < 1e-9
    pred = pim.predict(gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R0), p0), v0),
                       gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    dp = np.linalg.norm(pred.pose().translation() - p1)
    dv = np.linalg.norm(pred.velocity() - v1)
    dr = np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(R1.T @ pred.pose().rotation()
                                                                .matrix()))))
    moved = np.linalg.norm(p1 - p0)
    assert dp < 0.05, f"position error {dp:.3f} m over {moved:.2f} m"
    assert dv < 0.1, f"velocity error {dv:.3f} m/s"
    assert dr < 0.5, f"rotation error {dr:.3f} deg"
    # without the accelerometer the prediction is far worse (the test can fail)
    zero = preintegrate(make_params(NOISE), v101["imu_t"], v101["gyro"],
                        np.zeros_like(v101["acc"]), int(gt[i0, 0]), int(gt[i1, 0]), bias)
    bad = zero.predict(gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R0), p0), v0),
                       gtsam.imuBias.ConstantBias(bias[:3], bias[3:]))
    assert np.linalg.norm(bad.pose().translation() - p1) > 10 * dp


def test_gravity_from_accelerometer_at_rest(v101) -> None:
    gt = v101["gt"]
    init = initialise_imu(v101["imu_t"], v101["gyro"], v101["acc"], int(gt[0, 0]), 1.0)
    assert init.stationary
    _, R0, _, b = _state(gt, 0)
    up_body = R0.T @ np.array([0.0, 0.0, 1.0])
    ang = np.degrees(np.arccos(np.clip(init.acc_mean @ up_body / np.linalg.norm(init.acc_mean),
                                       -1, 1)))
    assert ang < 2.0
    np.testing.assert_allclose(init.gyro_bias, b[0:3], atol=5e-3)
    np.testing.assert_allclose(init.R_w_b @ init.acc_mean / np.linalg.norm(init.acc_mean),
                               [0, 0, 1], atol=1e-9)


def test_imu_gap_is_a_clear_error(v101) -> None:
    t, g, a = v101["imu_t"], v101["gyro"], v101["acc"]
    keep = (t < t[1000]) | (t > t[1000] + 200_000_000)      # remove 0.2 s
    with pytest.raises(ImuGapError, match=r"IMU gap of 0\.2[01]"):
        preintegrate(make_params(NOISE), t[keep], g[keep], a[keep], int(t[990]), int(t[1100]))
    with pytest.raises(ImuGapError, match="does not cover"):
        preintegrate(make_params(NOISE), t, g, a, int(t[0]) - 10**9, int(t[10]))


def test_noise_parameters_are_validated() -> None:
    with pytest.raises(ValueError, match="acc_noise"):
        ImuNoiseParams(1.7e-4, 0.0, 1e-5, 3e-3)
    with pytest.raises(ValueError, match="gyro_walk"):
        ImuNoiseParams(1.7e-4, 2e-3, float("nan"), 3e-3)
