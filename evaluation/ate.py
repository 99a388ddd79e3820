"""Absolute and relative trajectory error: association, Umeyama alignment, statistics.

Own implementation, cross-checked against evo (`evo_ape tum gt.txt est.txt -a`) in
tests/test_eval_ate.py. Conventions follow evo so numbers agree:
- association: for every pose of the SHORTER trajectory, the nearest-in-time pose of the other
  one, accepted when |dt| <= max_dt_s (default 0.01 s, evo's `t_max_diff`);
- alignment: Umeyama (1991) least squares of estimated positions onto ground-truth positions,
  SE(3) for stereo / stereo-inertial, Sim(3) (with scale) for monocular;
- ATE = translation error |p_gt - (s R p_est + t)| in metres per matched pose; RMSE, mean,
  median, std, min, max over matched poses.
- RPE (translation part) between pose pairs (i, j) picked on the ESTIMATED trajectory, j - i =
  delta frames, or consecutive pairs whose travelled path reaches delta metres.
Poses are world <- body (EuRoC ground truth is the body/IMU frame), positions in metres,
timestamps in seconds (float64) unless a name says `_ns`.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sequences.trajectory import quat_to_rotmat

Align = Literal["se3", "sim3", "none"]


@dataclass
class PoseArrays:
    """A trajectory as plain arrays: t_s (N,) seconds, p (N,3) metres, q_wxyz (N,4) world<-body."""

    t_s: np.ndarray
    p: np.ndarray
    q_wxyz: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def subset(self, idx: np.ndarray) -> PoseArrays:
        return PoseArrays(self.t_s[idx], self.p[idx], self.q_wxyz[idx])


def read_tum(path: str | os.PathLike[str]) -> PoseArrays:
    """Read a TUM file `t_s tx ty tz qx qy qz qw` ('#' comments, blank lines skipped).

    Raises ValueError naming file and line on a malformed row."""
    path = Path(path)
    rows: list[list[float]] = []
    with path.open("r", encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.replace(",", " ").split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 columns "
                                 f"(t tx ty tz qx qy qz qw), got {len(parts)}")
            try:
                rows.append([float(x) for x in parts])
            except ValueError as e:
                raise ValueError(f"{path}:{lineno}: not a number: {e}") from None
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.asarray(rows, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a))[0, 0])
        raise ValueError(f"{path}: non-finite value in pose row {bad + 1}")
    q_wxyz = a[:, [7, 4, 5, 6]]
    return PoseArrays(a[:, 0], a[:, 1:4], q_wxyz)


def write_tum(path: str | os.PathLike[str], traj: PoseArrays) -> None:
    """Write TUM format (atomically), full float precision."""
    from adaptslam.paths import atomic_write_text

    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, p, q in zip(traj.t_s, traj.p, traj.q_wxyz, strict=True):
        lines.append(f"{t:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}")
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def as_pose_arrays(obj: Any) -> PoseArrays:
    """Accept PoseArrays, a `sequences.Trajectory`-like object (t_ns, p, q_wxyz), a TUM path,
    or a tuple (t_s, p, q_wxyz)."""
    if isinstance(obj, PoseArrays):
        return obj
    if isinstance(obj, str | os.PathLike):
        return read_tum(obj)
    if hasattr(obj, "t_ns") and hasattr(obj, "p") and hasattr(obj, "q_wxyz"):
        t_ns = np.asarray(obj.t_ns, dtype=np.int64)
        return PoseArrays(t_ns.astype(np.float64) * 1e-9, np.asarray(obj.p, np.float64),
                          np.asarray(obj.q_wxyz, np.float64))
    if isinstance(obj, tuple) and len(obj) == 3:
        t, p, q = (np.asarray(x, dtype=np.float64) for x in obj)
        return PoseArrays(t, p, q)
    raise TypeError(f"cannot read a trajectory from {type(obj).__name__}")


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt_s: float = 0.01
              ) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) matching timestamps of `t_a` and `t_b` within `max_dt_s` seconds.

    Every stamp of the shorter array is matched to its nearest stamp in the longer one (ties go
    to the earlier stamp), as evo's nearest-time sync does. Both inputs in seconds."""
    t_a = np.asarray(t_a, dtype=np.float64)
    t_b = np.asarray(t_b, dtype=np.float64)
    if t_a.size == 0 or t_b.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    swap = t_b.size <= t_a.size          # "short" = a unless b is not longer
    short, long_ = (t_b, t_a) if swap else (t_a, t_b)
    order = np.argsort(long_, kind="stable")
    ls = long_[order]
    hi = np.clip(np.searchsorted(ls, short, side="right"), 0, ls.size - 1)
    lo = np.clip(hi - 1, 0, ls.size - 1)
    d_hi = ls[hi] - short
    d_lo = np.where(hi > 0, short - ls[lo], np.inf)
    d_hi = np.abs(d_hi)
    pick_hi = d_hi < d_lo
    best = np.where(pick_hi, hi, lo)
    dist = np.where(pick_hi, d_hi, d_lo)
    ok = dist <= max_dt_s
    i_short = np.nonzero(ok)[0].astype(np.int64)
    i_long = order[best[ok]].astype(np.int64)
    return (i_long, i_short) if swap else (i_short, i_long)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) minimising sum |dst_i - (s R src_i + t)|^2; src, dst (N,3) in metres."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"alignment needs at least 3 matched poses, got {n}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    sigma2_s = float((xs * xs).sum() / n)
    cov = xd.T @ xs / n
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / sigma2_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return R, t, s


def _stats(err: np.ndarray, unit: str = "m") -> dict[str, float]:
    return {
        f"rmse_{unit}": float(np.sqrt(np.mean(err * err))),
        f"mean_{unit}": float(np.mean(err)),
        f"median_{unit}": float(np.median(err)),
        f"std_{unit}": float(np.std(err)),
        f"min_{unit}": float(np.min(err)),
        f"max_{unit}": float(np.max(err)),
        "sse": float(np.sum(err * err)),
    }


quat_to_rot = quat_to_rotmat  # (..., 4) wxyz -> (..., 3, 3); one implementation, in sequences


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """(N,3,3) rotations -> (N,4) unit quaternions w,x,y,z with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    case = np.where(tr > diag.max(axis=1), 3, diag.argmax(axis=1))
    q = np.empty((R.shape[0], 4))
    m = case == 3
    s = np.sqrt(np.maximum(1.0 + tr[m], 1e-300)) * 2.0
    q[m] = np.stack([0.25 * s, (R[m, 2, 1] - R[m, 1, 2]) / s, (R[m, 0, 2] - R[m, 2, 0]) / s,
                     (R[m, 1, 0] - R[m, 0, 1]) / s], axis=1)
    for k, (i, j, l) in enumerate(((0, 1, 2), (1, 2, 0), (2, 0, 1))):
        m = case == k
        if not m.any():
            continue
        s = np.sqrt(np.maximum(1.0 + R[m, i, i] - R[m, j, j] - R[m, l, l], 1e-300)) * 2.0
        qq = np.empty((int(m.sum()), 4))
        qq[:, 0] = (R[m, l, j] - R[m, j, l]) / s
        qq[:, 1 + i] = 0.25 * s
        qq[:, 1 + j] = (R[m, j, i] + R[m, i, j]) / s
        qq[:, 1 + l] = (R[m, l, i] + R[m, i, l]) / s
        q[m] = qq
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def matched_pair(gt: Any, est: Any, max_dt_s: float = 0.01) -> tuple[PoseArrays, PoseArrays]:
    """Associate `gt` and `est` (see `as_pose_arrays`); ValueError if nothing matches."""
    g, e = as_pose_arrays(gt), as_pose_arrays(est)
    ig, ie = associate(g.t_s, e.t_s, max_dt_s)
    if ig.size == 0:
        raise ValueError(f"no matching timestamps between ground truth ({len(g)} poses, "
                         f"{g.t_s[0]:.3f}..{g.t_s[-1]:.3f} s) and estimate ({len(e)} poses, "
                         f"{e.t_s[0]:.3f}..{e.t_s[-1]:.3f} s) within {max_dt_s} s")
    return g.subset(ig), e.subset(ie)


def alignment(g: PoseArrays, e: PoseArrays, align: Align) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t, s) mapping matched estimated positions onto ground truth (identity for 'none')."""
    if align == "none":
        return np.eye(3), np.zeros(3), 1.0
    if align not in ("se3", "sim3"):
        raise ValueError(f"align must be se3|sim3|none, got {align!r}")
    return umeyama(e.p, g.p, with_scale=(align == "sim3"))


def ate_errors(gt: Any, est: Any, align: Align = "se3", max_dt_s: float = 0.01
               ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """(t_s of matched estimate poses, per-pose error in metres, alignment info)."""
    g, e = matched_pair(gt, est, max_dt_s)
    R, t, s = alignment(g, e, align)
    p_aligned = (s * (R @ e.p.T)).T + t
    err = np.linalg.norm(g.p - p_aligned, axis=1)
    info = {"R": R, "t": t, "scale": s, "p_est_aligned": p_aligned, "p_gt": g.p}
    return e.t_s, err, info


def ate_rmse(gt: Any, est: Any, align: Align = "se3", max_dt_s: float = 0.01
             ) -> dict[str, Any]:
    """RMS ATE and statistics: {rmse_m, mean_m, median_m, std_m, min_m, max_m, sse,
    n_matched, scale, R (3x3 list), t (3 list)}. `gt`/`est`: see `as_pose_arrays`."""
    _, err, info = ate_errors(gt, est, align, max_dt_s)
    out: dict[str, Any] = _stats(err)
    out.update(n_matched=int(err.size), scale=info["scale"], align=align,
               R=info["R"].tolist(), t=info["t"].tolist())
    return out


def _se3(p: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (p.shape[0], 1, 1))
    T[:, :3, :3] = quat_to_rot(q_wxyz)
    T[:, :3, 3] = p
    return T


def _pairs(p_est: np.ndarray, delta: float, unit: str, all_pairs: bool) -> np.ndarray:
    """Pose index pairs: frames -> (0,k),(k,2k),... (every (i,i+k) with all_pairs);
    metres -> consecutive poses where the travelled path first reaches delta (evo's rule)."""
    n = p_est.shape[0]
    if unit == "frames":
        k = int(delta)
        if k < 1 or k != delta:
            raise ValueError(f"RPE delta in frames must be a positive integer, got {delta}")
        i = np.arange(0, max(n - k, 0)) if all_pairs else np.arange(0, n - k, k)
        return np.stack([i, i + k], axis=1)
    if unit == "m":
        if delta <= 0:
            raise ValueError(f"RPE delta in metres must be > 0, got {delta}")
        ids = [0]
        path = 0.0
        steps = np.linalg.norm(np.diff(p_est, axis=0), axis=1)
        for i, step in enumerate(steps, start=1):
            path += float(step)
            if path >= delta:
                ids.append(i)
                path = 0.0
        return np.array(list(itertools.pairwise(ids)), dtype=np.int64).reshape(-1, 2)
    raise ValueError(f"RPE unit must be 'frames' or 'm', got {unit!r}")


def rpe(gt: Any, est: Any, delta: float = 1, unit: Literal["frames", "m"] = "frames",
        align: Align = "none", max_dt_s: float = 0.01, all_pairs: bool = False
        ) -> dict[str, Any]:
    """Relative pose error, translation part, metres: for pose pairs (i, j) of the matched
    estimate, |trans((G_i^-1 G_j)^-1 (E_i^-1 E_j))|. SE(3) alignment does not change RPE;
    Sim(3) alignment rescales the estimate first. Returns _stats keys + n_pairs."""
    g, e = matched_pair(gt, est, max_dt_s)
    R, t, s = alignment(g, e, align)
    Tg = _se3(g.p, g.q_wxyz)
    Re = quat_to_rot(e.q_wxyz)
    Te = np.tile(np.eye(4), (len(e), 1, 1))
    Te[:, :3, :3] = R @ Re
    Te[:, :3, 3] = (s * (R @ e.p.T)).T + t
    pairs = _pairs(Te[:, :3, 3], delta, unit, all_pairs)
    if pairs.shape[0] == 0:
        raise ValueError(f"RPE: no pose pairs with delta {delta} {unit} "
                         f"in {len(e)} matched poses")
    i, j = pairs[:, 0], pairs[:, 1]
    rel_g = np.linalg.inv(Tg[i]) @ Tg[j]
    rel_e = np.linalg.inv(Te[i]) @ Te[j]
    E = np.linalg.inv(rel_g) @ rel_e
    err = np.linalg.norm(E[:, :3, 3], axis=1)
    out: dict[str, Any] = _stats(err)
    out.update(n_pairs=int(err.size), delta=delta, unit=unit)
    return out
