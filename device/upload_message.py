"""A keyframe as the device uploads it: camera description, IMU calibration and
preintegration read off the device's objects, and the `KeyframeUpload` message (wire.schemas).
Frames: T_w_c world ← rectified left camera, metres; T_B_C body (IMU) ← rectified left camera.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from wire.imu import GTSAM_TO_PHI_V_P
from wire.schemas import ImuCalib, ImuDelta, KeyframeUpload

log = logging.getLogger(__name__)


@dataclass
class CameraInfo:
    """Rectified left camera intrinsics (px), stereo baseline (m), image size (px); `imu`:
    the camera–IMU calibration sent with every keyframe of a stereo-inertial device."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    width: int
    height: int
    imu: ImuCalib | None = None

    @classmethod
    def from_camera(cls, cam: Any, imu: ImuCalib | None = None) -> CameraInfo:
        """From slam.camera.StereoCamera (fx, fy, cx, cy, baseline, width, height)."""
        return cls(float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy),
                   float(cam.baseline), int(cam.width), int(cam.height), imu)


def imu_calib(T_B_C: np.ndarray, noise: Any, gravity: float = 9.81) -> ImuCalib:
    """ImuCalib of a stereo-inertial device: T_B_C = body ← rectified left camera
    (StereoRectification.T_B_C0rect), noise with gyro_walk / acc_walk (the calibration's
    ImuNoise), the device's world z-up with gravity (0, 0, −g) (slam.imu)."""
    return ImuCalib(np.asarray(T_B_C, np.float64), np.array([0.0, 0.0, -float(gravity)]),
                    float(noise.gyro_walk), float(noise.acc_walk))


def imu_delta_of(kf: Any) -> ImuDelta | None:
    """ImuDelta from a KeyFrame's gtsam preintegration (prev_kf_id → kf), None without one."""
    pim, prev = getattr(kf, "preint", None), getattr(kf, "prev_kf_id", None)
    if pim is None or prev is None:
        return None
    try:
        cov = np.asarray(pim.preintMeasCov(), np.float64)[:9, :9]
        cov = cov[np.ix_(GTSAM_TO_PHI_V_P, GTSAM_TO_PHI_V_P)]   # GTSAM: [rot, pos, vel]
        b = pim.biasHat()
        return ImuDelta(int(prev), float(pim.deltaTij()), np.asarray(pim.deltaRij().matrix()),
                        np.asarray(pim.deltaVij(), float), np.asarray(pim.deltaPij(), float),
                        np.asarray(b.gyroscope(), float), np.asarray(b.accelerometer(), float),
                        0.5 * (cov + cov.T))
    except (AttributeError, TypeError, ValueError) as e:
        log.warning("keyframe %s: cannot read its IMU preintegration: %s", kf.id, e)
        return None


def keyframe_message(kf: Any, covis: Mapping[int, int], cam: CameraInfo, device_id: str,
                     imu: ImuDelta | bool | None = True,
                     refs: Mapping[int, np.ndarray] | None = None) -> KeyframeUpload:
    """KeyframeUpload for a slam.map.KeyFrame (current pose, covisibility); imu: an ImuDelta,
    None for none, True = the keyframe's own preintegration (to the previous device keyframe);
    refs: {keyframe id: the device's T_w_c of it, read together with kf.T_w_c} (schema v3
    reference poses; None: not sent)."""
    cov = np.array(sorted((int(a), int(w)) for a, w in covis.items() if w > 0),
                   np.int64).reshape(-1, 2)
    ref_ids = ref_T = None
    if refs is not None:
        ids = sorted(int(k) for k in refs if int(k) != int(kf.id))
        ref_ids = np.array(ids, np.int64)
        ref_T = np.array([np.asarray(refs[k], np.float64) for k in ids]).reshape(-1, 4, 4)
    return KeyframeUpload(
        device_id=device_id, kf_id=int(kf.id), t_ns=int(kf.t_ns),
        T_w_c=np.array(kf.T_w_c, np.float64), keypoints=np.asarray(kf.keypoints, np.float32),
        descriptors=np.asarray(kf.descriptors, np.uint8), depth=np.asarray(kf.depth, np.float32),
        covis=cov, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, baseline_m=cam.baseline_m,
        width=cam.width, height=cam.height, imu=imu_delta_of(kf) if imu is True else imu or None,
        imu_cal=cam.imu, ref_ids=ref_ids, ref_T=ref_T)
