"""Stereo + IMU calibration: `StereoCalibration`, readers for ASL `sensor.yaml`, Kalibr and
ORB-SLAM3 settings files, and stereo rectification maps.

Frames: B = body/IMU, C0/C1 = left/right camera (x right, y down, z forward). `T_B_C` maps
camera coordinates to body coordinates. Intrinsics in pixels, distortion per model:
radtan = OpenCV (k1, k2, p1, p2); equidistant = Kannala-Brandt (k1, k2, k3, k4).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sequences.yamlio import as_float, as_matrix, load_yaml
from sequences.yamlio import field as yfield

DISTORTION_ALIASES = {
    "radtan": "radtan",
    "radial-tangential": "radtan",
    "plumb_bob": "radtan",
    "equidistant": "equidistant",
    "kannalabrandt8": "equidistant",
    "fisheye": "equidistant",
}


@dataclass
class ImuNoise:
    """Continuous-time IMU noise densities (Kalibr convention) and sample rate."""

    gyro_noise: float    # rad/s/sqrt(Hz)
    acc_noise: float     # m/s^2/sqrt(Hz)
    gyro_walk: float     # rad/s^2/sqrt(Hz)
    acc_walk: float      # m/s^3/sqrt(Hz)
    rate_hz: float


@dataclass
class OrbSettings:
    """ORB extractor settings of ORB-SLAM3 (`ORBextractor.*`)."""

    n_features: int = 1200
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7


@dataclass
class StereoRectification:
    """Rectification result: cv2.remap maps (float32, HxW) for both cameras and the common
    rectified pinhole (fx, fy, cx, cy in px), baseline (m), and T_B_C0rect (body <- rectified
    left camera)."""

    map0x: np.ndarray
    map0y: np.ndarray
    map1x: np.ndarray
    map1y: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    T_B_C0rect: np.ndarray
    R0: np.ndarray   # rectified-left <- raw-left rotation (3x3)
    R1: np.ndarray   # rectified-right <- raw-right rotation (3x3)

    @property
    def K(self) -> np.ndarray:
        """Rectified 3x3 intrinsics shared by both cameras."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def remap(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify a raw stereo pair (bilinear)."""
        import cv2

        return (
            cv2.remap(left, self.map0x, self.map0y, cv2.INTER_LINEAR),
            cv2.remap(right, self.map1x, self.map1y, cv2.INTER_LINEAR),
        )


@dataclass
class StereoCalibration:
    """Real calibration of a stereo-inertial rig (see module docstring for frames/units)."""

    width: int
    height: int
    K0: np.ndarray
    K1: np.ndarray
    D0: np.ndarray
    D1: np.ndarray
    distortion_model: str          # "radtan" | "equidistant"
    T_B_C0: np.ndarray
    T_B_C1: np.ndarray
    imu: ImuNoise
    orb: OrbSettings
    camera_rate_hz: float
    _rect_cache: dict[tuple[float, float], StereoRectification] = field(
        default_factory=dict, repr=False, compare=False
    )

    @property
    def T_C1_C0(self) -> np.ndarray:
        """Right camera <- left camera."""
        return np.linalg.inv(self.T_B_C1) @ self.T_B_C0

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres (m)."""
        return float(np.linalg.norm(self.T_C1_C0[:3, 3]))

    def rectify(self, alpha: float = 0.0, balance: float = 0.0) -> StereoRectification:
        """Stereo rectification maps (cv2.stereoRectify / cv2.fisheye.stereoRectify).

        Output images have the raw size; `alpha` (radtan) / `balance` (equidistant) = 0 keeps
        only valid pixels. Cached per (alpha, balance).
        """
        key = (float(alpha), float(balance))
        if key not in self._rect_cache:
            self._rect_cache[key] = _rectify(self, alpha, balance)
        return self._rect_cache[key]


def _rectify(c: StereoCalibration, alpha: float, balance: float) -> StereoRectification:
    import cv2

    size = (c.width, c.height)
    T = c.T_C1_C0
    R, t = T[:3, :3].copy(), T[:3, 3].copy()
    if c.distortion_model == "equidistant":
        def fisheye_rectify(fov_scale: float) -> tuple[np.ndarray, ...]:
            return cv2.fisheye.stereoRectify(
                c.K0, c.D0.reshape(4, 1), c.K1, c.D1.reshape(4, 1), size, R, t.reshape(3, 1),
                flags=cv2.CALIB_ZERO_DISPARITY, newImageSize=size, balance=balance,
                fov_scale=fov_scale,
            )

        # fov_scale=1 keeps the whole ~190 deg field, squeezing it to a tiny focal length;
        # rescale so the rectified pinhole has the raw focal length (central ~±53 deg kept).
        P0_full = fisheye_rectify(1.0)[2]
        R0, R1, P0, P1, _Q = fisheye_rectify(float(P0_full[0, 0] / c.K0[0, 0]))
        m0x, m0y = cv2.fisheye.initUndistortRectifyMap(
            c.K0, c.D0.reshape(4, 1), R0, P0, size, cv2.CV_32FC1)
        m1x, m1y = cv2.fisheye.initUndistortRectifyMap(
            c.K1, c.D1.reshape(4, 1), R1, P1, size, cv2.CV_32FC1)
    else:
        R0, R1, P0, P1, _Q, _r0, _r1 = cv2.stereoRectify(
            c.K0, c.D0, c.K1, c.D1, size, R, t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
            alpha=alpha,
        )
        m0x, m0y = cv2.initUndistortRectifyMap(c.K0, c.D0, R0, P0, size, cv2.CV_32FC1)
        m1x, m1y = cv2.initUndistortRectifyMap(c.K1, c.D1, R1, P1, size, cv2.CV_32FC1)
    fx = float(P0[0, 0])
    baseline = float(-P1[0, 3] / P1[0, 0])
    T_C0_C0rect = np.eye(4)
    T_C0_C0rect[:3, :3] = np.asarray(R0).T
    return StereoRectification(
        map0x=m0x, map0y=m0y, map1x=m1x, map1y=m1y,
        fx=fx, fy=float(P0[1, 1]), cx=float(P0[0, 2]), cy=float(P0[1, 2]),
        baseline_m=baseline, T_B_C0rect=c.T_B_C0 @ T_C0_C0rect,
        R0=np.asarray(R0), R1=np.asarray(R1),
    )


def _K(fu: float, fv: float, cu: float, cv: float) -> np.ndarray:
    return np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])


def _distortion_model(name: Any, key: str, path: Path) -> str:
    model = DISTORTION_ALIASES.get(str(name).strip().lower())
    if model is None:
        raise ValueError(f"{path}: field '{key}': unknown distortion model {name!r}")
    return model


@dataclass
class CameraSensor:
    """One camera from an ASL `sensor.yaml`."""

    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    model: str
    T_B_C: np.ndarray
    rate_hz: float


def _check_rigid(T: np.ndarray, key: str, path: Path) -> np.ndarray:
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValueError(f"{path}: field '{key}' is not a rigid transform")
    return T


def read_camera_sensor_yaml(path: Path) -> CameraSensor:
    """ASL camera `sensor.yaml`: T_BS, resolution, intrinsics, distortion model/coefficients."""
    path = Path(path)
    d = load_yaml(path)
    T = _check_rigid(as_matrix(yfield(d, "T_BS", path), "T_BS", path, (4, 4)), "T_BS", path)
    res = as_matrix(yfield(d, "resolution", path), "resolution", path, (2,))
    intr = as_matrix(yfield(d, "intrinsics", path), "intrinsics", path, (4,))
    model = _distortion_model(yfield(d, "distortion_model", path), "distortion_model", path)
    dkey = "distortion_coefficients" if "distortion_coefficients" in d else "distortion_coeffs"
    D = as_matrix(yfield(d, dkey, path), dkey, path, (4,))
    rate = as_float(d.get("rate_hz", 20), "rate_hz", path)
    return CameraSensor(int(res[0]), int(res[1]), _K(*intr), D, model, T, rate)


def read_imu_sensor_yaml(path: Path) -> ImuNoise:
    """ASL/Kalibr IMU yaml (top-level or under `imu0:`) → ImuNoise."""
    path = Path(path)
    d = load_yaml(path)
    if "imu0" in d and isinstance(d["imu0"], dict):
        d = d["imu0"]
    rate_key = "rate_hz" if "rate_hz" in d else "update_rate"

    def num(k: str) -> float:
        return as_float(yfield(d, k, path), k, path)

    return ImuNoise(
        gyro_noise=num("gyroscope_noise_density"), acc_noise=num("accelerometer_noise_density"),
        gyro_walk=num("gyroscope_random_walk"), acc_walk=num("accelerometer_random_walk"),
        rate_hz=num(rate_key),
    )


def read_orb_settings(path: Path) -> OrbSettings:
    """`ORBextractor.*` fields of an ORB-SLAM3 settings yaml."""
    path = Path(path)
    d = load_yaml(path)

    def num(k: str) -> float:
        return as_float(yfield(d, k, path), k, path)

    return OrbSettings(
        n_features=int(num("ORBextractor.nFeatures")),
        scale_factor=num("ORBextractor.scaleFactor"),
        n_levels=int(num("ORBextractor.nLevels")),
        ini_th_fast=int(num("ORBextractor.iniThFAST")),
        min_th_fast=int(num("ORBextractor.minThFAST")),
    )


def read_orbslam3_imu(path: Path) -> ImuNoise:
    """`IMU.*` noise fields of an ORB-SLAM3 stereo-inertial settings yaml."""
    path = Path(path)
    d = load_yaml(path)

    def num(k: str) -> float:
        return as_float(yfield(d, k, path), k, path)

    return ImuNoise(num("IMU.NoiseGyro"), num("IMU.NoiseAcc"), num("IMU.GyroWalk"),
                    num("IMU.AccWalk"), num("IMU.Frequency"))


def read_kalibr_cameras(path: Path) -> tuple[CameraSensor, CameraSensor]:
    """Kalibr `imucam_chain` yaml (cam0, cam1 with T_imu_cam or T_cam_imu)."""
    path = Path(path)
    d = load_yaml(path)
    cams = []
    for name in ("cam0", "cam1"):
        c = yfield(d, name, path)
        if not isinstance(c, dict):
            raise ValueError(f"{path}: field '{name}' must be a mapping")
        if "T_imu_cam" in c:
            T = as_matrix(c["T_imu_cam"], f"{name}.T_imu_cam", path, (4, 4))
        elif "T_cam_imu" in c:
            T = np.linalg.inv(as_matrix(c["T_cam_imu"], f"{name}.T_cam_imu", path, (4, 4)))
        else:
            raise ValueError(f"{path}: missing field '{name}.T_imu_cam' (or T_cam_imu)")
        _check_rigid(T, f"{name}.T_imu_cam", path)
        res = as_matrix(yfield(c, "resolution", path), f"{name}.resolution", path, (2,))
        intr = as_matrix(yfield(c, "intrinsics", path), f"{name}.intrinsics", path, (4,))
        model = _distortion_model(yfield(c, "distortion_model", path),
                                  f"{name}.distortion_model", path)
        D = as_matrix(yfield(c, "distortion_coeffs", path), f"{name}.distortion_coeffs", path,
                      (4,))
        cams.append(CameraSensor(int(res[0]), int(res[1]), _K(*intr), D, model, T, 20.0))
    return cams[0], cams[1]


def stereo_from_sensors(c0: CameraSensor, c1: CameraSensor, imu: ImuNoise, orb: OrbSettings,
                        where: Path) -> StereoCalibration:
    """Combine two cameras into a StereoCalibration (checks they are compatible)."""
    if (c0.width, c0.height) != (c1.width, c1.height):
        raise ValueError(f"{where}: cam0 and cam1 resolutions differ")
    if c0.model != c1.model:
        raise ValueError(f"{where}: cam0 and cam1 distortion models differ")
    return StereoCalibration(
        width=c0.width, height=c0.height, K0=c0.K, K1=c1.K, D0=c0.D, D1=c1.D,
        distortion_model=c0.model, T_B_C0=c0.T_B_C, T_B_C1=c1.T_B_C, imu=imu, orb=orb,
        camera_rate_hz=c0.rate_hz,
    )


def calibration_dir(shared: Path, family: str) -> Path:
    """shared/datasets/calibration/<family> (family: "euroc" | "tum-vi")."""
    return Path(shared) / "datasets" / "calibration" / family


def read_kalibr_calibration(shared: Path, family: str) -> StereoCalibration:
    """The family's Kalibr camera+IMU chain with ORB settings from orbslam3_stereo.yaml."""
    d = calibration_dir(shared, family)
    c0, c1 = read_kalibr_cameras(d / "kalibr_imucam_chain.yaml")
    rate = 20.0
    c0.rate_hz = c1.rate_hz = rate
    return stereo_from_sensors(c0, c1, read_imu_sensor_yaml(d / "kalibr_imu_chain.yaml"),
                               read_orb_settings(d / "orbslam3_stereo.yaml"), d)


def camera_sensor_yaml(cam: str, K: np.ndarray, D: np.ndarray, model: str, T_B_C: np.ndarray,
                       width: int, height: int, rate_hz: float) -> str:
    """An ASL camera `sensor.yaml` text (EuRoC style) for writing renders."""
    rows = ",\n         ".join(", ".join(f"{v:.15g}" for v in r) for r in T_B_C)
    dist_name = "radial-tangential" if model == "radtan" else "equidistant"
    return (
        "%YAML:1.0\n"
        "sensor_type: camera\n"
        f"comment: {cam} (rendered with the real calibration)\n"
        "T_BS:\n  cols: 4\n  rows: 4\n"
        f"  data: [{rows}]\n"
        f"rate_hz: {rate_hz:g}\n"
        f"resolution: [{width}, {height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{K[0, 0]:.15g}, {K[1, 1]:.15g}, {K[0, 2]:.15g}, {K[1, 2]:.15g}]\n"
        f"distortion_model: {dist_name}\n"
        f"distortion_coefficients: [{', '.join(f'{v:.15g}' for v in D)}]\n"
    )


def imu_sensor_yaml(imu: ImuNoise) -> str:
    """An ASL imu0 `sensor.yaml` text."""
    return (
        "%YAML:1.0\n"
        "sensor_type: imu\n"
        "T_BS:\n  cols: 4\n  rows: 4\n"
        "  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n"
        f"rate_hz: {imu.rate_hz:g}\n"
        f"gyroscope_noise_density: {imu.gyro_noise:.6g}\n"
        f"gyroscope_random_walk: {imu.gyro_walk:.6g}\n"
        f"accelerometer_noise_density: {imu.acc_noise:.6g}\n"
        f"accelerometer_random_walk: {imu.acc_walk:.6g}\n"
    )
