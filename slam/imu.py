"""IMU: GTSAM combined preintegration, initialisation from the first seconds, gyro priors.

Frames: b = body/IMU, w = gravity-aligned world (z up, gravity (0, 0, −g)). Times are int64
nanoseconds; gyro rad/s, accelerometer m/s² (specific force, IMU frame); noise densities are
continuous-time (σ·√Hz) as in the calibration yaml (`IMU.NoiseGyro` etc.) and GTSAM's params.
Samples are integrated zero-order-hold: each sample's reading holds until the next sample,
clipped to [t0, t1]. A gap between consecutive samples longer than `max_gap_s` raises
`ImuGapError` (the caller counts it and drops the IMU link for that interval).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import gtsam
import numpy as np

from slam.camera import so3_exp, so3_log

GRAVITY = 9.81


class ImuGapError(ValueError):
    """The IMU stream has a gap longer than allowed inside an integration interval."""


@dataclass(frozen=True)
class ImuNoiseParams:
    """Continuous-time noise densities (rad/s/√Hz, m/s²/√Hz) and random walks."""

    gyro_noise: float
    acc_noise: float
    gyro_walk: float
    acc_walk: float

    def __post_init__(self) -> None:
        for name in ("gyro_noise", "acc_noise", "gyro_walk", "acc_walk"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"IMU noise field {name}={v!r} must be a positive number")


def make_params(noise: ImuNoiseParams, gravity: float = GRAVITY,
                integration_sigma: float = 1e-4) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined-preintegration params (gravity along −z of the world)."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity)
    I3 = np.eye(3)
    p.setGyroscopeCovariance(noise.gyro_noise**2 * I3)
    p.setAccelerometerCovariance(noise.acc_noise**2 * I3)
    p.setIntegrationCovariance(integration_sigma**2 * I3)
    p.setBiasOmegaCovariance(noise.gyro_walk**2 * I3)
    p.setBiasAccCovariance(noise.acc_walk**2 * I3)
    return p


def bias_of(bias: np.ndarray | None) -> gtsam.imuBias.ConstantBias:
    """(6,) [acc, gyro] → gtsam bias (zeros if None)."""
    b = np.zeros(6) if bias is None else np.asarray(bias, np.float64)
    return gtsam.imuBias.ConstantBias(b[:3], b[3:])


def _segments(t_ns: np.ndarray, t0_ns: int, t1_ns: int, max_gap_s: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(sample index per segment, segment durations s) covering [t0, t1] zero-order-hold."""
    if t1_ns <= t0_ns:
        return np.zeros(0, np.int64), np.zeros(0)
    i0 = int(np.searchsorted(t_ns, t0_ns, "right")) - 1
    i1 = int(np.searchsorted(t_ns, t1_ns, "left"))
    if i0 < 0 or i1 >= len(t_ns):
        raise ImuGapError(
            f"IMU stream does not cover [{t0_ns}, {t1_ns}] ns (samples {t_ns[0]}..{t_ns[-1]})")
    idx = np.arange(i0, i1)
    starts = np.maximum(t_ns[idx], t0_ns)
    ends = np.minimum(t_ns[idx + 1], t1_ns)
    gaps = (t_ns[i0 + 1:i1 + 1] - t_ns[i0:i1]) * 1e-9
    if len(gaps) and gaps.max() > max_gap_s:
        j = int(np.argmax(gaps))
        raise ImuGapError(f"IMU gap of {gaps[j]:.3f} s after t={t_ns[i0 + j]} ns "
                          f"(> {max_gap_s:.3f} s allowed)")
    return idx, (ends - starts) * 1e-9


def preintegrate(params: gtsam.PreintegrationCombinedParams, t_ns: np.ndarray, gyro: np.ndarray,
                 acc: np.ndarray, t0_ns: int, t1_ns: int, bias: np.ndarray | None = None,
                 max_gap_s: float = 0.05) -> gtsam.PreintegratedCombinedMeasurements:
    """Preintegrate the IMU samples over [t0, t1] with bias linearisation point `bias`."""
    idx, dts = _segments(t_ns, t0_ns, t1_ns, max_gap_s)
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias_of(bias))
    for i, dt in zip(idx.tolist(), dts.tolist(), strict=True):
        if dt > 0:
            pim.integrateMeasurement(acc[i], gyro[i], dt)
    return pim


def gyro_rotation(t_ns: np.ndarray, gyro: np.ndarray, t0_ns: int, t1_ns: int,
                  gyro_bias: np.ndarray | None = None, max_gap_s: float = 0.05) -> np.ndarray:
    """R_b0_b1 (body at t0 ← body at t1) by integrating the gyroscope (numpy)."""
    idx, dts = _segments(t_ns, t0_ns, t1_ns, max_gap_s)
    bg = np.zeros(3) if gyro_bias is None else np.asarray(gyro_bias)
    R = np.eye(3)
    for i, dt in zip(idx.tolist(), dts.tolist(), strict=True):
        R = R @ so3_exp((gyro[i] - bg) * dt)
    return R


@dataclass
class ImuInit:
    """Initial IMU state: R_w_b (gravity-aligned, yaw 0), biases, whether at rest."""

    R_w_b: np.ndarray
    gyro_bias: np.ndarray
    acc_bias: np.ndarray
    stationary: bool
    acc_mean: np.ndarray
    acc_std: float
    n_samples: int

    @property
    def bias(self) -> np.ndarray:
        return np.r_[self.acc_bias, self.gyro_bias]


def rotation_aligning(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation R with R·â = b̂."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(v / s * np.arctan2(s, c))


def initialise_imu(t_ns: np.ndarray, gyro: np.ndarray, acc: np.ndarray, t0_ns: int,
                   window_s: float = 1.0, static_acc_std: float = 1.5) -> ImuInit:
    """Gravity direction from the accelerometer mean over [t0, t0+window]; if the platform is
    at rest (acc std below `static_acc_std` m/s²; the EuRoC MAV vibrates at ~1.1 m/s²
    with its rotors on while standing) the gyro mean is the gyro bias."""
    sel = (t_ns >= t0_ns) & (t_ns <= t0_ns + int(window_s * 1e9))
    n = int(sel.sum())
    if n < 10:
        raise ImuGapError(f"IMU initialisation: only {n} samples in the first {window_s} s "
                          f"after t={t0_ns} ns")
    a = acc[sel]
    a_mean = a.mean(axis=0)
    a_std = float(np.linalg.norm(a.std(axis=0)))
    stationary = a_std < static_acc_std
    R_w_b = rotation_aligning(a_mean, np.array([0.0, 0.0, 1.0]))
    bg = gyro[sel].mean(axis=0) if stationary else np.zeros(3)
    return ImuInit(R_w_b, bg, np.zeros(3), stationary, a_mean, a_std, n)


class ImuFrontend:
    """IMU glue for a stereo-inertial run (arrays in, no I/O): initialisation, gyro rotation
    priors for tracking, preintegration + velocity/bias seeds for each new keyframe.
    Gaps (> max_gap_s) are counted (`gaps`) and that interval gets no IMU link."""

    def __init__(self, t_ns: np.ndarray, gyro: np.ndarray, acc: np.ndarray,
                 noise: ImuNoiseParams, T_B_C: np.ndarray, max_gap_s: float = 0.05) -> None:
        if len(t_ns) < 2 or np.any(np.diff(t_ns) <= 0):
            raise ValueError("IMU timestamps must be strictly increasing with ≥ 2 samples")
        self.t_ns, self.gyro, self.acc = t_ns, gyro, acc
        self.params = make_params(noise)
        self.T_B_C = np.asarray(T_B_C, np.float64)
        self.R_B_C = self.T_B_C[:3, :3]
        self.max_gap_s = max_gap_s
        self.bias = np.zeros(6)
        self.init: ImuInit | None = None
        self.gaps = 0
        self.gravity_estimate: np.ndarray | None = None
        self.prior_gaps = 0
        self.gap_messages: list[str] = []

    def initialise(self, t0_ns: int, window_s: float = 1.0) -> ImuInit:
        """Gravity/bias from the first `window_s` seconds; returns the init (R_w_b)."""
        self.init = initialise_imu(self.t_ns, self.gyro, self.acc, t0_ns, window_s)
        self.bias = self.init.bias
        return self.init

    def rotation_prior(self, t_last_ns: int, t_cur_ns: int) -> np.ndarray | None:
        """R c_cur ← c_last from the gyroscope (None across a gap)."""
        try:
            R_b0_b1 = gyro_rotation(self.t_ns, self.gyro, t_last_ns, t_cur_ns, self.bias[3:],
                                    self.max_gap_s)
        except ImuGapError:
            self.prior_gaps += 1
            return None
        return self.R_B_C.T @ R_b0_b1.T @ self.R_B_C

    def estimate_gyro_bias(self, kfs: list, iterations: int = 3) -> np.ndarray:
        """Gyro bias (rad/s) making the integrated gyro rotations between consecutive
        keyframes match the visual ones (Gauss–Newton, numeric Jacobian)."""
        T_C_B = np.linalg.inv(self.T_B_C)
        pairs = [(a, b) for a, b in itertools.pairwise(kfs)
                 if b.prev_kf_id == a.id and b.preint is not None]
        bg = self.bias[3:].copy()
        if not pairs:
            return bg
        R_vis = [((a.T_w_c @ T_C_B)[:3, :3]).T @ (b.T_w_c @ T_C_B)[:3, :3] for a, b in pairs]

        def resid(bias: np.ndarray) -> np.ndarray:
            out = []
            for (a, b), Rv in zip(pairs, R_vis, strict=True):
                Rg = gyro_rotation(self.t_ns, self.gyro, a.t_ns, b.t_ns, bias,
                                   self.max_gap_s)
                out.append(so3_log(Rg.T @ Rv))
            return np.concatenate(out)

        h = 1e-4
        for _ in range(iterations):
            r0 = resid(bg)
            J = np.stack([(resid(bg + h * e) - r0) / h for e in np.eye(3)], axis=1)
            step, *_ = np.linalg.lstsq(J, -r0, rcond=None)
            bg = bg + step
            if np.linalg.norm(step) < 1e-6:
                break
        return bg

    def initialise_velocities(self, kfs: list) -> np.ndarray:
        """Visual-inertial initialisation on the keyframes so far (time order, with
        preintegrations): gyro bias from visual vs gyro rotations (then every keyframe's
        preintegration is redone with it), gravity direction in the visual world by linear
        least squares on consecutive keyframe triples (velocities eliminated: p_k − p_j −
        R_j·Δp_jk − dt2·[(p_j − p_i − R_i·Δp_ij)/dt1 + R_i·Δv_ij] = g·(dt2² + dt1·dt2)/2),
        velocities by finite differences, accelerometer bias 0 (the BA refines it).
        Returns T_corr (4x4, rotation about the origin) that re-aligns the world with gravity;
        the caller applies it to the map (poses, points) and the tracker. Keyframes' velocity
        and bias are set (in the corrected world)."""
        T_C_B = np.linalg.inv(self.T_B_C)
        T_corr = np.eye(4)
        if len(kfs) < 2:
            return T_corr
        self.bias = np.r_[self.bias[:3], self.estimate_gyro_bias(kfs)]
        by_id = {k.id: k for k in kfs}
        for k in kfs:
            if k.preint is not None and k.prev_kf_id in by_id:
                k.preint = preintegrate(self.params, self.t_ns, self.gyro, self.acc,
                                        by_id[k.prev_kf_id].t_ns, k.t_ns, self.bias,
                                        self.max_gap_s)
        Tb = [k.T_w_c @ T_C_B for k in kfs]
        A, y = [], []
        for a in range(len(kfs) - 2):
            i, j, k = kfs[a], kfs[a + 1], kfs[a + 2]
            if j.preint is None or k.preint is None or j.prev_kf_id != i.id \
                    or k.prev_kf_id != j.id:
                continue
            dt1, dt2 = j.preint.deltaTij(), k.preint.deltaTij()
            Ri, Rj = Tb[a][:3, :3], Tb[a + 1][:3, :3]
            pi, pj, pk = Tb[a][:3, 3], Tb[a + 1][:3, 3], Tb[a + 2][:3, 3]
            lhs = (pk - pj - Rj @ np.asarray(k.preint.deltaPij())
                   - dt2 * ((pj - pi - Ri @ np.asarray(j.preint.deltaPij())) / dt1
                            + Ri @ np.asarray(j.preint.deltaVij())))
            A.append(np.eye(3) * 0.5 * (dt2**2 + dt1 * dt2))
            y.append(lhs)
        if len(A) >= 2:
            g_hat, *_ = np.linalg.lstsq(np.vstack(A), np.concatenate(y), rcond=None)
            if np.linalg.norm(g_hat) > 1e-3:
                T_corr[:3, :3] = rotation_aligning(g_hat, np.array([0.0, 0.0, -1.0]))
                self.gravity_estimate = g_hat
        t = np.array([k.t_ns for k in kfs], np.float64) * 1e-9
        p = np.array([(T_corr @ T)[:3, 3] for T in Tb])
        v = np.gradient(p, t, axis=0)
        for kf, vk in zip(kfs, v, strict=True):
            kf.velocity_w = vk
            kf.bias = self.bias.copy()
        return T_corr

    def attach_keyframe(self, kf, prev) -> None:
        """Set kf.preint/prev_kf_id/bias/velocity_w from the previous keyframe `prev`."""
        if prev is not None and prev.bias is not None:
            self.bias = np.asarray(prev.bias, np.float64)
        kf.bias = self.bias.copy()
        if prev is None:
            stationary = self.init is not None and self.init.stationary
            kf.velocity_w = np.zeros(3) if stationary or kf.velocity_w is None \
                else kf.velocity_w
            return
        try:
            pim = preintegrate(self.params, self.t_ns, self.gyro, self.acc, prev.t_ns, kf.t_ns,
                               self.bias, self.max_gap_s)
        except ImuGapError as e:
            self.gaps += 1
            self.gap_messages.append(f"keyframe {prev.id}→{kf.id}: {e}")
            kf.preint, kf.prev_kf_id = None, None
            return
        kf.preint, kf.prev_kf_id = pim, prev.id
        if prev.velocity_w is not None:
            T_w_b = prev.T_w_c @ np.linalg.inv(self.T_B_C)
            state = gtsam.NavState(gtsam.Pose3(T_w_b), np.asarray(prev.velocity_w, np.float64))
            kf.velocity_w = np.asarray(pim.predict(state, bias_of(self.bias)).velocity())
        elif kf.velocity_w is None:
            kf.velocity_w = np.zeros(3)
