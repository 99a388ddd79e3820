"""Pose-only optimisation of one frame (numpy Gauss–Newton, Huber), ORB-SLAM style.

Optimises T_c_w (camera ← world) with the map points fixed. Residuals are stereo
[u, v, u_r] (pixels) where a right column exists, else mono [u, v]; information
1/σ² with σ = scale_factor**level. Four rounds of GN; after each, observations whose
χ² exceeds 7.815 (stereo, 3 dof) / 5.991 (mono, 2 dof) at 95% are set aside (and may come
back), as ORB-SLAM's Optimizer::PoseOptimization. The last round has no robust kernel.
Chosen over per-frame GTSAM because it is ~10× cheaper in Python (see device bench).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam import track_kernels
from slam.camera import StereoCamera, se3_exp, se3_normalize

CHI2_STEREO = 7.815
CHI2_MONO = 5.991


@dataclass
class PoseResult:
    """Optimised T_c_w, inlier mask over the inputs, final χ² per observation."""

    T_c_w: np.ndarray
    inliers: np.ndarray
    chi2: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def residuals(T_c_w: np.ndarray, P_w: np.ndarray, meas: np.ndarray, stereo: np.ndarray,
              cam: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
    """(m,3) residual z − π(P) (u_r row zeroed where mono) and (m,3) camera points."""
    P_c = P_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    z = np.where(P_c[:, 2] > 1e-6, P_c[:, 2], 1e-6)
    u = cam.fx * P_c[:, 0] / z + cam.cx
    v = cam.fy * P_c[:, 1] / z + cam.cy
    ur = u - cam.bf / z
    r = meas - np.stack([u, v, ur], axis=1)
    r[~stereo, 2] = 0.0
    return r, P_c


def optimize_pose(T_c_w: np.ndarray, P_w: np.ndarray, uv: np.ndarray, u_r: np.ndarray,
                  inv_sigma2: np.ndarray, cam: StereoCamera, rounds: int = 4,
                  iterations: int = 10, compiled: bool = True) -> PoseResult:
    """GN on the left perturbation T ← exp(δ)·T, δ = (ρ, φ). See module doc.
    `compiled`: the numba loop (slam.track_kernels) when available, else numpy."""
    m = len(P_w)
    T = se3_normalize(np.asarray(T_c_w, dtype=np.float64))
    stereo = np.isfinite(u_r)
    meas = np.zeros((m, 3))
    meas[:, :2] = uv
    meas[stereo, 2] = u_r[stereo]
    th = np.where(stereo, CHI2_STEREO, CHI2_MONO)
    inl = np.ones(m, bool)
    chi2 = np.zeros(m)
    if m < 3:
        return PoseResult(T, np.zeros(m, bool), np.full(m, np.inf))
    if compiled and track_kernels.AVAILABLE:
        info = np.asarray(inv_sigma2, np.float64)
        T, inl, chi2 = track_kernels.pose_gn(T, P_w, meas, stereo, info, th,
                                             (cam.fx, cam.fy, cam.cx, cam.cy, cam.bf),
                                             rounds, iterations)
        return PoseResult(se3_normalize(T), inl, chi2)
    for rnd in range(rounds):
        robust = rnd < rounds - 1
        for _ in range(iterations):
            r, P_c = residuals(T, P_w[inl], meas[inl], stereo[inl], cam)
            info = inv_sigma2[inl]
            c2 = (r**2).sum(axis=1) * info
            w = info.copy()
            if robust:
                delta = np.sqrt(th[inl])
                e = np.sqrt(c2)
                w = np.where(e <= delta, w, w * delta / np.maximum(e, 1e-12))
            x, y, z = P_c[:, 0], P_c[:, 1], np.maximum(P_c[:, 2], 1e-6)
            iz = 1.0 / z
            n = len(x)
            # J = dπ/dP_c · dP_c/dδ with dP_c/dδ = [I, −[P_c]×], written out (rows u, v, u_r)
            J = np.empty((n, 3, 6))
            fx_z, fy_z = cam.fx * iz, cam.fy * iz
            a = -cam.fx * x * iz * iz            # du/dz
            b = -cam.fy * y * iz * iz            # dv/dz
            c = -(cam.fx * x - cam.bf) * iz * iz  # du_r/dz
            J[:, 0, 0], J[:, 0, 1], J[:, 0, 2] = fx_z, 0.0, a
            J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = a * y, fx_z * z - a * x, -fx_z * y
            J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = 0.0, fy_z, b
            J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = -fy_z * z + b * y, -b * x, fy_z * x
            J[:, 2, 0], J[:, 2, 1], J[:, 2, 2] = fx_z, 0.0, c
            J[:, 2, 3], J[:, 2, 4], J[:, 2, 5] = c * y, fx_z * z - c * x, -fx_z * y
            J[~stereo[inl], 2, :] = 0.0
            Jf = J.reshape(-1, 6)
            wf = np.repeat(w, 3)
            H = (Jf * wf[:, None]).T @ Jf
            g = Jf.T @ (wf * r.reshape(-1))
            H[np.diag_indices(6)] += 1e-9
            try:
                dx = np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                break
            T = se3_exp(dx) @ T
            if np.linalg.norm(dx) < 1e-6:
                break
        r, P_c = residuals(T, P_w, meas, stereo, cam)
        chi2 = (r**2).sum(axis=1) * inv_sigma2
        inl = (chi2 <= th) & (P_c[:, 2] > 0.05)
        if inl.sum() < 6:
            break
    return PoseResult(se3_normalize(T), inl, chi2)
