"""A synthetic stereo-inertial sequence for tests and benchmarks (no files).

A textured box room (multi-scale noise texture, deterministic from a seed) is ray-cast for a
rectified stereo pair along a smooth known trajectory; the IMU stream (200 Hz) is the exact
derivative of that trajectory (gyro = body rate, acc = R_bw·(a_w + g·e_z)), optionally with
white noise. It quacks like `sequences.Sequence` for `device.run.run_device(sequence=...)`:
name, kind, cam_t_ns, load_stereo(i), imu_t_ns/gyro/acc, groundtruth (t_ns, p, q_wxyz), calib
with rectify() (identity remap), orb, imu noise, camera_rate_hz. Body frame = rectified left
camera rotated so that the camera looks along the body x axis (T_B_C below).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from sequences.calibration import ImuNoise, OrbSettings
from slam.camera import rotation_to_quat_wxyz, so3_exp, so3_log

T_B_C = np.array([[0.0, 0.0, 1.0, 0.0],     # camera z (forward) = body x
                  [-1.0, 0.0, 0.0, 0.0],    # camera x (right)   = −body y
                  [0.0, -1.0, 0.0, 0.0],    # camera y (down)    = −body z
                  [0.0, 0.0, 0.0, 1.0]])


def noise_texture(size: int = 1024, seed: int = 0) -> np.ndarray:
    """uint8 multi-scale noise (corner-rich, natural-image-like spectrum)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size), np.float32)
    for cells in (8, 16, 32, 64, 128, 256, 512):
        small = rng.standard_normal((cells, cells)).astype(np.float32)
        acc += cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    acc -= acc.min()
    return (255 * acc / acc.max()).astype(np.uint8)


def trajectory(t_s: np.ndarray, speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Body positions (n,3) m and rotations (n,3,3) world ← body at times t_s."""
    w = speed
    p = np.stack([0.8 * np.sin(0.5 * w * t_s), 0.5 * np.sin(0.7 * w * t_s),
                  1.5 + 0.2 * np.sin(0.3 * w * t_s)], axis=1)
    yaw = 0.35 * np.sin(0.4 * w * t_s)
    pitch = 0.08 * np.sin(0.6 * w * t_s)
    R = np.array([so3_exp(np.array([0.0, 0.0, y])) @ so3_exp(np.array([0.0, pt, 0.0]))
                  for y, pt in zip(yaw, pitch, strict=True)])
    return p, R


@dataclass
class _Rect:
    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    T_B_C0rect: np.ndarray

    def remap(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return left, right


@dataclass
class _Calib:
    width: int
    height: int
    rect: _Rect
    imu: ImuNoise = field(default_factory=lambda: ImuNoise(
        gyro_noise=1.7e-4, acc_noise=2.0e-3, gyro_walk=1.9393e-5, acc_walk=3.0e-3,
        rate_hz=200.0))
    orb: OrbSettings = field(default_factory=lambda: OrbSettings(n_features=1000))
    camera_rate_hz: float = 20.0

    def rectify(self) -> _Rect:
        return self.rect


@dataclass
class _Gt:
    t_ns: np.ndarray
    p: np.ndarray
    q_wxyz: np.ndarray


class SyntheticSequence:
    """See module doc. Room [−3, 3]×[−2.5, 2.5]×[0, 3] m; fx = 436·width/752 px, b = 0.11 m."""

    def __init__(self, n_frames: int = 60, seed: int = 0, speed: float = 1.0,
                 width: int = 752, height: int = 480, imu_noise: bool = True,
                 rate_hz: float = 20.0) -> None:
        self.name, self.kind = f"synthetic-{seed}", "synthetic"
        self.width, self.height = width, height
        self.fx = self.fy = 436.0 * width / 752.0
        self.cx, self.cy, self.baseline = (width - 1) / 2, (height - 1) / 2, 0.11
        self.tex = noise_texture(1024, seed)
        self.room = (np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 3.0]))
        t0 = 1_000_000_000
        self.cam_t_ns = t0 + (np.arange(n_frames) * 1e9 / rate_hz).astype(np.int64)
        imu_dt = 5_000_000
        n_imu = int((self.cam_t_ns[-1] - t0) / imu_dt) + 41
        self.imu_t_ns = t0 - 20 * imu_dt + np.arange(n_imu, dtype=np.int64) * imu_dt
        self.speed = speed
        self._make_imu(imu_noise, seed)
        p, R = trajectory((self.cam_t_ns - t0) * 1e-9, speed)
        self.groundtruth = _Gt(self.cam_t_ns.copy(), p,
                               np.array([rotation_to_quat_wxyz(r) for r in R]))
        self._p, self._R = p, R
        rect = _Rect(self.fx, self.fy, self.cx, self.cy, self.baseline, T_B_C.copy())
        self.calib = _Calib(width, height, rect, camera_rate_hz=rate_hz)
        self._t0 = t0
        self._rays: np.ndarray | None = None
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _make_imu(self, noisy: bool, seed: int) -> None:
        t = (self.imu_t_ns - 1_000_000_000) * 1e-9
        h = 1e-4
        p, R = trajectory(t, self.speed)
        pp, Rp = trajectory(t + h, self.speed)
        pm, _ = trajectory(t - h, self.speed)
        a_w = (pp - 2 * p + pm) / h**2
        gyro = np.array([so3_log(r.T @ rp) / h for r, rp in zip(R, Rp, strict=True)])
        acc = np.einsum("nji,nj->ni", R, a_w + np.array([0.0, 0.0, 9.81]))
        if noisy:
            rng = np.random.default_rng(seed + 1)
            gyro = gyro + rng.normal(0, 1.7e-4 * np.sqrt(200), gyro.shape)
            acc = acc + rng.normal(0, 2.0e-3 * np.sqrt(200), acc.shape)
        self.imu_gyro, self.imu_acc = gyro, acc

    def left_path(self, i: int) -> str:
        return f"<synthetic left {i}>"

    def right_path(self, i: int) -> str:
        return f"<synthetic right {i}>"

    def _render(self, T_w_c: np.ndarray) -> np.ndarray:
        if self._rays is None:
            u, v = np.meshgrid(np.arange(self.width, dtype=np.float32),
                               np.arange(self.height, dtype=np.float32))
            self._rays = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy,
                                   np.ones_like(u)], axis=-1)
        d = self._rays @ T_w_c[:3, :3].T.astype(np.float32)
        o = T_w_c[:3, 3].astype(np.float32)
        lo, hi = self.room[0].astype(np.float32), self.room[1].astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(d > 0, hi, lo)
            tt = (bound - o) / d
        tt[~np.isfinite(tt) | (tt <= 0)] = np.inf
        axis = np.argmin(tt, axis=-1)
        t_hit = np.take_along_axis(tt, axis[..., None], -1)[..., 0]
        X = o + d * t_hit[..., None]
        sign = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0
        plane = axis * 2 + sign.astype(np.int64)
        # texture coordinates: the two coordinates orthogonal to the hit axis, 6 mm/texel
        a = np.where(axis == 0, X[..., 1], X[..., 0])
        b = np.where(axis == 2, X[..., 1], X[..., 2])
        s = 1.0 / 0.006
        n = self.tex.shape[0]
        mx = np.mod(a * s + plane * 137.0, n, dtype=np.float32)
        my = np.mod(b * s + plane * 71.0, n, dtype=np.float32)
        img = cv2.remap(self.tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        shade = (0.75 + 0.05 * plane).astype(np.float32)
        return np.clip(img * shade, 0, 255).astype(np.uint8)

    def T_w_c(self, i: int) -> np.ndarray:
        """Ground-truth left camera pose of frame i."""
        T_w_b = np.eye(4)
        T_w_b[:3, :3], T_w_b[:3, 3] = self._R[i], self._p[i]
        return T_w_b @ T_B_C

    def load_stereo(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) rectified uint8 images of frame i (cached)."""
        if i in self._cache:
            return self._cache[i]
        Tl = self.T_w_c(i)
        Tr = Tl.copy()
        Tr[:3, 3] = Tl[:3, 3] + Tl[:3, 0] * self.baseline
        out = (self._render(Tl), self._render(Tr))
        self._cache[i] = out
        return out

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "frames": len(self.cam_t_ns)}
