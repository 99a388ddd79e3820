"""Composition of preintegrated IMU deltas (wire.schemas.ImuDelta), so a keyframe upload can
carry the preintegration to the previous *uploaded* keyframe even when the keyframes between
were not uploaded.

Gravity-free deltas (Forster et al. 2017): for i→j then j→k,
    ΔR_ik = ΔR_ij ΔR_jk,   Δv_ik = Δv_ij + ΔR_ij Δv_jk,   Δp_ik = Δp_ij + Δv_ij Δt_jk + ΔR_ij Δp_jk.
Errors [δφ, δv, δp] (ΔR = ΔR̃ Exp(δφ)) propagate with
    A = ∂ik/∂ij = [[ΔR_jkᵀ, 0, 0], [−ΔR_ij [Δv_jk]×, I, 0], [−ΔR_ij [Δp_jk]×, Δt_jk I, I]],
    B = ∂ik/∂jk = diag(I, ΔR_ij, ΔR_ij),   Σ_ik = A Σ_ij Aᵀ + B Σ_jk Bᵀ.
Biases: the composition keeps the first delta's linearisation biases (the device re-estimates
biases per keyframe; the difference is second order over a few keyframes).
"""

from __future__ import annotations

import numpy as np

from wire.schemas import ImuDelta

# GTSAM's preintMeasCov is ordered [rotation, position, velocity]; ImuDelta uses [φ, v, p].
GTSAM_TO_PHI_V_P = np.array([0, 1, 2, 6, 7, 8, 3, 4, 5])


def skew(v: np.ndarray) -> np.ndarray:
    """3×3 cross-product matrix [v]×."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def compose(ij: ImuDelta, jk: ImuDelta) -> ImuDelta:
    """i→j followed by j→k = i→k (prev_kf_id = i)."""
    R1, R2 = ij.dR, jk.dR
    A = np.zeros((9, 9))
    A[0:3, 0:3] = R2.T
    A[3:6, 0:3] = -R1 @ skew(jk.dv)
    A[3:6, 3:6] = np.eye(3)
    A[6:9, 0:3] = -R1 @ skew(jk.dp)
    A[6:9, 3:6] = jk.dt_s * np.eye(3)
    A[6:9, 6:9] = np.eye(3)
    B = np.zeros((9, 9))
    B[0:3, 0:3] = np.eye(3)
    B[3:6, 3:6] = R1
    B[6:9, 6:9] = R1
    cov = A @ ij.cov @ A.T + B @ jk.cov @ B.T
    return ImuDelta(
        prev_kf_id=ij.prev_kf_id, dt_s=ij.dt_s + jk.dt_s, dR=R1 @ R2, dv=ij.dv + R1 @ jk.dv,
        dp=ij.dp + ij.dv * jk.dt_s + R1 @ jk.dp, bias_g=ij.bias_g.copy(),
        bias_a=ij.bias_a.copy(), cov=0.5 * (cov + cov.T))


def chain(deltas: list[ImuDelta]) -> ImuDelta:
    """Compose consecutive deltas (oldest first)."""
    if not deltas:
        raise ValueError("chain: no deltas")
    out = deltas[0]
    for d in deltas[1:]:
        out = compose(out, d)
    return out


def split(ik: ImuDelta, ij: ImuDelta, j_id: int) -> ImuDelta:
    """The j→k part of i→k given its i→j part (both start at keyframe i; j = `j_id`, the
    result's prev_kf_id): compose(ij, split(ik, ij, j)) = ik. The means invert the composition
    above; Σ_jk = B⁻¹ (Σ_ik − A Σ_ij Aᵀ) B⁻ᵀ, exact when both deltas are chains of the same
    per-keyframe deltas (as the device composes them), eigenvalues floored at 1e-9 of the
    largest against rounding. Biases: i→k's. ValueError unless i→j is the shorter one."""
    dt = ik.dt_s - ij.dt_s
    if not dt > 0:
        raise ValueError(f"split: i→j ({ij.dt_s} s) must be shorter than i→k ({ik.dt_s} s)")
    R1 = ij.dR
    dR = R1.T @ ik.dR
    dv = R1.T @ (ik.dv - ij.dv)
    dp = R1.T @ (ik.dp - ij.dp - ij.dv * dt)
    A = np.zeros((9, 9))
    A[0:3, 0:3] = dR.T
    A[3:6, 0:3] = -R1 @ skew(dv)
    A[3:6, 3:6] = np.eye(3)
    A[6:9, 0:3] = -R1 @ skew(dp)
    A[6:9, 3:6] = dt * np.eye(3)
    A[6:9, 6:9] = np.eye(3)
    Binv = np.zeros((9, 9))
    Binv[0:3, 0:3] = np.eye(3)
    Binv[3:6, 3:6] = R1.T
    Binv[6:9, 6:9] = R1.T
    C = Binv @ (ik.cov - A @ ij.cov @ A.T) @ Binv.T
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    w = np.maximum(w, 1e-9 * max(float(w.max()), 0.0) + 1e-300)
    return ImuDelta(prev_kf_id=int(j_id), dt_s=dt,
                    dR=dR, dv=dv, dp=dp, bias_g=ik.bias_g.copy(), bias_a=ik.bias_a.copy(),
                    cov=(V * w) @ V.T)
