"""How far a real IMU stream disagrees with the ground-truth trajectory the images follow.

A render follows the ground truth (GT) exactly, so to a VI estimator the IMU's error is
whatever separates it from the GT — sensor noise plus the GT's own error — not the datasheet
(Kalibr) noise densities the calibration lists. This module measures that error in the form
the estimator's IMU factor models it, without differentiating the GT twice:

  accelerometer  over windows of T seconds, the bias-corrected specific force is rotated into
                 the world by the GT attitude, gravity (0, 0, −g) added, and integrated twice;
                 its displacement is compared with the GT's. The start velocity is unknown to
                 an IMU alone, so it is fitted (least squares over the window). The same
                 pipeline on white noise at the calibration's density gives what that density
                 predicts; the ratio of the two RMS errors is the inflation the density needs.
  gyroscope      the bias-corrected rate integrated over T vs the GT's relative rotation,
                 against density·√(3T) (the RMS angle of a 3-D white-noise random walk).

Biases are constant per sequence: the mean of measured − GT-predicted specific force (GT
second derivative by Savitzky–Golay, window `sg_window_s`) and body rate. Windows that span a
GT gap (> 1.5 × its median interval; TUM-VI's motion capture drops out) are skipped.
Frames: GT = body (IMU) in world, world z up; IMU in body; SI units, angles in degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from sequences.trajectory import Trajectory, quat_to_rotmat

GRAVITY = 9.81                      # m/s², along −z of the world
WINDOWS_S: tuple[float, ...] = (0.3, 0.5, 1.0)   # typical keyframe intervals
GAP_FACTOR = 1.5


@dataclass(frozen=True)
class WindowStats:
    """Errors over windows of `T_s` seconds: measured vs what the calibration predicts."""

    T_s: float
    windows: int
    dp_rms_m: float                 # |GT displacement − IMU double integral| RMS, m
    dp_white_m: float               # the same on white noise at the calibration's density, m
    rot_rms_deg: float              # |GT relative rotation − integrated gyro| RMS, deg
    rot_white_deg: float            # gyro density·√(3T), deg

    @property
    def acc_ratio(self) -> float:
        return self.dp_rms_m / self.dp_white_m

    @property
    def gyro_ratio(self) -> float:
        return self.rot_rms_deg / self.rot_white_deg


@dataclass(frozen=True)
class ImuCheck:
    """One sequence's IMU-vs-GT consistency."""

    name: str
    acc_bias: np.ndarray            # (3,) m/s², measured − GT-predicted, mean
    gyro_bias: np.ndarray           # (3,) rad/s
    gt_gaps: int                    # GT intervals > GAP_FACTOR × median
    valid_fraction: float           # IMU samples inside the GT, not in a gap
    windows: tuple[WindowStats, ...]


def gap_intervals(t_ns: np.ndarray) -> np.ndarray:
    """(K-1,) mask of the GT intervals longer than GAP_FACTOR × the median (drop-outs)."""
    dt = np.diff(np.asarray(t_ns, np.int64))
    return dt > GAP_FACTOR * np.median(dt)


def gt_at(gt: Trajectory, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GT position (N,3) and attitude (N,3,3) at `t_ns` (`Trajectory.interpolate`), and a mask
    of the samples inside the GT's span and not inside a gap. Masked-out rows hold the origin
    and the identity, so downstream products stay finite."""
    t = np.asarray(t_ns, np.int64)
    p_i, q_i = gt.interpolate(t)
    gap = gap_intervals(gt.t_ns)
    j = np.clip(np.searchsorted(gt.t_ns, t, side="right") - 1, 0, len(gap) - 1)
    valid = gt.covers(t) & ~gap[j]
    q_i[~valid] = (1.0, 0.0, 0.0, 0.0)
    p_i[~valid] = 0.0
    return p_i, quat_to_rotmat(q_i), valid


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def gt_biases(gt: Trajectory, t_ns: np.ndarray, R_i: np.ndarray, valid: np.ndarray,
              gyro: np.ndarray, acc: np.ndarray, sg_window_s: float = 0.1
              ) -> tuple[np.ndarray, np.ndarray]:
    """(acc bias, gyro bias): mean measured − GT-predicted specific force / body rate over the
    valid samples (GT differentiated by Savitzky–Golay inside each gap-free GT segment);
    R_i, valid: the GT attitude at t_ns and its mask, from `gt_at`."""
    t_gt_s = (gt.t_ns - gt.t_ns[0]) * 1e-9
    t_s = (np.asarray(t_ns, np.int64) - gt.t_ns[0]) * 1e-9
    p = gt.p
    dt = float(np.median(np.diff(t_gt_s)))
    win = max(round(sg_window_s / dt) | 1, 5)
    seg_ok = np.r_[~gap_intervals(gt.t_ns), False]
    a_w = np.full_like(p, np.nan)
    for s, e in _runs(seg_ok):
        e += 1                                        # the segment's last sample
        if e - s > 2 * win:
            h = win // 2
            acc_seg = savgol_filter(p[s:e], win, 3, deriv=2, delta=dt, axis=0)
            a_w[s + h:e - h] = acc_seg[h:-h]
    a_i = np.stack([np.interp(t_s, t_gt_s, a_w[:, k]) for k in range(3)], axis=1)
    f_b = np.einsum("nji,nj->ni", R_i, a_i - np.array([0.0, 0.0, -GRAVITY]))
    ok = valid & np.isfinite(f_b).all(axis=1)
    b_acc = (acc[ok] - f_b[ok]).mean(axis=0)
    # body rate between consecutive IMU samples from the GT attitude
    rel = np.einsum("nji,njk->nik", R_i[:-1], R_i[1:])
    w_gt = Rotation.from_matrix(rel).as_rotvec() / np.diff(t_s)[:, None]
    okw = valid[:-1] & valid[1:]
    b_gyro = (0.5 * (gyro[:-1] + gyro[1:])[okw] - w_gt[okw]).mean(axis=0)
    return b_acc, b_gyro


def _window_starts(valid: np.ndarray, n: int) -> list[int]:
    return [s for a, b in _runs(valid) for s in range(a, b - n, max(1, n // 4))]


def dp_errors(t_s: np.ndarray, p_i: np.ndarray, a_w: np.ndarray, starts: list[int], n: int
              ) -> np.ndarray:
    """|GT displacement − double integral of world acceleration a_w| at the end of each window
    of n samples (trapezoid rule: Euler's O(dt) error is the size of Kalibr noise at 200 Hz),
    the start velocity fitted by least squares. (M,) m."""
    out = np.empty(len(starts))
    for i, s in enumerate(starts):
        dt = np.diff(t_s[s:s + n + 1])[:, None]
        tt = np.cumsum(dt[:, 0])
        v = np.cumsum(0.5 * (a_w[s:s + n] + a_w[s + 1:s + n + 1]) * dt, axis=0)
        P = np.cumsum(0.5 * (np.vstack([np.zeros(3), v[:-1]]) + v) * dt, axis=0)
        E = (p_i[s + 1:s + n + 1] - p_i[s]) - P
        v0 = (tt @ E) / (tt @ tt)
        out[i] = np.linalg.norm(E[-1] - v0 * tt[-1])
    return out


def rot_errors(t_s: np.ndarray, R_i: np.ndarray, w: np.ndarray, starts: list[int], n: int
               ) -> np.ndarray:
    """Angle (deg) between the GT's relative rotation over each window and the bias-corrected
    rate w (N,3) rad/s integrated by the midpoint rule. (M,)."""
    dR = Rotation.from_rotvec(0.5 * (w[:-1] + w[1:]) * np.diff(t_s)[:, None]).as_matrix()
    R_imu = np.empty((len(t_s), 3, 3))
    R_imu[0] = np.eye(3)
    for k in range(len(dR)):
        R_imu[k + 1] = R_imu[k] @ dR[k]
    s = np.asarray(starts, np.int64)
    rel_imu = np.einsum("nji,njk->nik", R_imu[s], R_imu[s + n])
    rel_gt = np.einsum("nji,njk->nik", R_i[s], R_i[s + n])
    err = np.einsum("nji,njk->nik", rel_imu, rel_gt)
    return np.degrees(np.linalg.norm(Rotation.from_matrix(err).as_rotvec(), axis=1))


def check_imu(name: str, gt: Trajectory, t_imu_ns: np.ndarray, gyro: np.ndarray,
              acc: np.ndarray, gyro_density: float, acc_density: float,
              windows_s: tuple[float, ...] = WINDOWS_S, seed: int = 0) -> ImuCheck:
    """The consistency of one IMU stream (t ns, rad/s, m/s²) with its GT (body in world),
    against the calibration's white-noise densities (rad/s/√Hz, m/s²/√Hz)."""
    if len(gt) < 10 or len(t_imu_ns) < 10:
        raise ValueError(f"{name}: too few ground-truth ({len(gt)}) or IMU "
                         f"({len(t_imu_ns)}) samples")
    t_imu_ns = np.asarray(t_imu_ns, np.int64)
    t_s = (t_imu_ns - gt.t_ns[0]) * 1e-9
    gyro, acc = np.asarray(gyro, np.float64), np.asarray(acc, np.float64)
    p_i, R_i, valid = gt_at(gt, t_imu_ns)
    b_acc, b_gyro = gt_biases(gt, t_imu_ns, R_i, valid, gyro, acc)
    a_w = np.einsum("nij,nj->ni", R_i, acc - b_acc) + np.array([0.0, 0.0, -GRAVITY])
    fs = 1.0 / float(np.median(np.diff(t_s)))
    rng = np.random.default_rng(seed)
    white = rng.standard_normal(a_w.shape) * acc_density * np.sqrt(fs)
    zeros = np.zeros_like(p_i)
    stats = []
    for T in windows_s:
        n = round(T * fs)
        starts = _window_starts(valid, n)
        if not starts:
            raise ValueError(f"{name}: no gap-free window of {T:g} s inside the ground truth")
        dp = dp_errors(t_s, p_i, a_w, starts, n)
        dp_w = dp_errors(t_s, zeros, -white, starts, n)
        rot = rot_errors(t_s, R_i, gyro - b_gyro, starts, n)
        stats.append(WindowStats(T, len(starts), float(np.sqrt(np.mean(dp**2))),
                                 float(np.sqrt(np.mean(dp_w**2))),
                                 float(np.sqrt(np.mean(rot**2))),
                                 float(np.degrees(gyro_density * np.sqrt(3 * T)))))
    gaps = int(gap_intervals(gt.t_ns).sum())
    return ImuCheck(name, b_acc, b_gyro, gaps, float(valid.mean()), tuple(stats))


def format_check(c: ImuCheck) -> list[str]:
    """Markdown lines: biases and the per-window table of one check."""
    f3 = ", ".join
    L = [f"### {c.name}", "",
         f"acc bias ({f3(f'{x:+.3f}' for x in c.acc_bias)}) m/s², gyro bias "
         f"({f3(f'{x:+.4f}' for x in c.gyro_bias)}) rad/s; {c.gt_gaps} GT gaps, "
         f"{100 * c.valid_fraction:.1f} % of IMU samples checked", "",
         "| window | windows | Δp RMS | Δp at density | acc × | rotation RMS | at density "
         "| gyro × |", "|---|---|---|---|---|---|---|---|"]
    for w in c.windows:
        L.append(f"| {w.T_s:g} s | {w.windows} | {100 * w.dp_rms_m:.3f} cm | "
                 f"{100 * w.dp_white_m:.3f} cm | {w.acc_ratio:.1f} | {w.rot_rms_deg:.3f}° | "
                 f"{w.rot_white_deg:.4f}° | {w.gyro_ratio:.1f} |")
    return L
