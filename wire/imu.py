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
