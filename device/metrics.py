"""Small run metrics for the device summary: latency percentiles, TUM output, SE(3) ATE.

The canonical ATE is `evaluation.ate` (cross-checked against evo); this Umeyama SE(3) ATE only
fills the device's own summary.json (device must not import evaluation).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from slam.camera import rotation_to_quat_wxyz


def percentiles(values: Iterable[float]) -> dict[str, float]:
    """{"n", "mean", "p50", "p90", "p99", "max"} of a sample (ms); empty → n = 0."""
    v = np.asarray(list(values), np.float64)
    if len(v) == 0:
        return {"n": 0}
    p50, p90, p99 = np.percentile(v, [50, 90, 99])
    return {"n": len(v), "mean": float(v.mean()), "std": float(v.std()),
            "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(v.max())}


def tum_text(t_ns: np.ndarray, T_w_b: np.ndarray) -> str:
    """TUM lines "t_s tx ty tz qx qy qz qw" (body in world)."""
    lines = []
    for t, T in zip(t_ns.tolist(), T_w_b, strict=True):
        q = rotation_to_quat_wxyz(T[:3, :3])
        p = T[:3, 3]
        lines.append(f"{t * 1e-9:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} "
                     f"{q[1]:.7f} {q[2]:.7f} {q[3]:.7f} {q[0]:.7f}")
    return "\n".join(lines) + ("\n" if lines else "")


def umeyama_se3(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising Σ|R·src + t − dst|² (no scale)."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    H = (src - mu_s).T @ (dst - mu_d)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    return R, mu_d - R @ mu_s


def ate_se3(gt_t_ns: np.ndarray, gt_p: np.ndarray, est_t_ns: np.ndarray, est_p: np.ndarray,
            max_dt_s: float = 0.02) -> dict[str, float]:
    """ATE (m) after SE(3) alignment; estimates matched to the nearest ground-truth sample
    within max_dt_s, positions linearly interpolated."""
    if len(est_t_ns) < 3 or len(gt_t_ns) < 2:
        return {"n_matched": 0}
    inside = (est_t_ns >= gt_t_ns[0]) & (est_t_ns <= gt_t_ns[-1])
    j = np.searchsorted(gt_t_ns, est_t_ns[inside])
    j = np.clip(j, 1, len(gt_t_ns) - 1)
    ta, tb = gt_t_ns[j - 1], gt_t_ns[j]
    near = np.minimum(np.abs(est_t_ns[inside] - ta), np.abs(tb - est_t_ns[inside])) \
        <= max_dt_s * 1e9
    w = ((est_t_ns[inside] - ta) / np.maximum(tb - ta, 1))[:, None]
    g = gt_p[j - 1] * (1 - w) + gt_p[j] * w
    e_p = est_p[inside][near]
    g = g[near]
    if len(e_p) < 3:
        return {"n_matched": len(e_p)}
    R, t = umeyama_se3(e_p, g)
    err = np.linalg.norm(e_p @ R.T + t - g, axis=1)
    return {"rmse_m": float(np.sqrt((err**2).mean())), "mean_m": float(err.mean()),
            "median_m": float(np.median(err)), "max_m": float(err.max()),
            "n_matched": len(err)}
