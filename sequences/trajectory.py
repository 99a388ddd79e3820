"""Ground-truth trajectories: `Trajectory` (body/IMU frame in world), readers, interpolation.

Quaternions are Hamilton, (w, x, y, z), rotation world <- body. Positions in metres,
timestamps in integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adaptslam.paths import atomic_write_text
from sequences.csvio import read_numeric_csv


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4), sign fixed so that w >= 0."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 4) wxyz → (..., 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix → wxyz unit quaternion (w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.asarray(q))


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation between (N,4) quaternions with fractions a (N,) in [0,1]."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64).copy()
    dot = np.sum(q0 * q1, axis=-1)
    q1[dot < 0] *= -1.0
    dot = np.abs(dot).clip(-1.0, 1.0)
    theta = np.arccos(dot)
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(small, a, np.sin(a * theta) / safe)
    return quat_normalize(w0[:, None] * q0 + w1[:, None] * q1)


@dataclass
class Trajectory:
    """Poses of the body (IMU) frame in the world: t_ns (K,), p (K,3) m, q_wxyz (K,4) w<-b."""

    t_ns: np.ndarray
    p: np.ndarray
    q_wxyz: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.p = np.asarray(self.p, dtype=np.float64).reshape(-1, 3)
        self.q_wxyz = quat_normalize(np.asarray(self.q_wxyz, dtype=np.float64).reshape(-1, 4))
        if not (len(self.t_ns) == len(self.p) == len(self.q_wxyz)):
            raise ValueError("Trajectory: t_ns, p and q_wxyz must have the same length")

    def __len__(self) -> int:
        return len(self.t_ns)

    def covers(self, t_ns: np.ndarray) -> np.ndarray:
        """Boolean mask: which timestamps lie inside [t_ns[0], t_ns[-1]]."""
        t = np.asarray(t_ns, dtype=np.int64)
        return (t >= self.t_ns[0]) & (t <= self.t_ns[-1])

    def interpolate(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear position / slerp rotation at `t_ns` → (p (N,3), q_wxyz (N,4)).

        Timestamps outside the trajectory's span give NaN rows (use `covers` to filter).
        """
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        inside = self.covers(t)
        p_out = np.full((len(t), 3), np.nan)
        q_out = np.full((len(t), 4), np.nan)
        if len(self.t_ns) == 1:
            p_out[inside] = self.p[0]
            q_out[inside] = self.q_wxyz[0]
            return p_out, q_out
        ti = t[inside]
        j = np.clip(np.searchsorted(self.t_ns, ti, side="right") - 1, 0, len(self.t_ns) - 2)
        t0, t1 = self.t_ns[j], self.t_ns[j + 1]
        a = ((ti - t0).astype(np.float64) / (t1 - t0).astype(np.float64)).clip(0.0, 1.0)
        p_out[inside] = self.p[j] + a[:, None] * (self.p[j + 1] - self.p[j])
        q_out[inside] = slerp(self.q_wxyz[j], self.q_wxyz[j + 1], a)
        return p_out, q_out

    def poses(self, t_ns: np.ndarray) -> np.ndarray:
        """Interpolated 4x4 T_W_B (N,4,4); NaN outside the span."""
        p, q = self.interpolate(t_ns)
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, :3, :3] = quat_to_rotmat(np.nan_to_num(q, nan=1.0))
        T[:, :3, 3] = p
        T[np.isnan(p[:, 0])] = np.nan
        return T

    def slice(self, t0_ns: int, t1_ns: int) -> Trajectory:
        """Rows with t0 <= t <= t1."""
        m = (self.t_ns >= t0_ns) & (self.t_ns <= t1_ns)
        return Trajectory(self.t_ns[m], self.p[m], self.q_wxyz[m])

    def to_tum(self, path: Path) -> None:
        """Write TUM format `t_s tx ty tz qx qy qz qw` (atomically)."""
        lines = [
            f"{t / 1e9:.9f} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
            f"{q[1]:.9f} {q[2]:.9f} {q[3]:.9f} {q[0]:.9f}"
            for t, p, q in zip(self.t_ns, self.p, self.q_wxyz, strict=True)
        ]
        atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_groundtruth_csv(path: Path) -> Trajectory:
    """EuRoC `state_groundtruth_estimate0` csv (17 columns) or TUM-VI mocap csv (8 columns).

    Columns: t_ns, px, py, pz, qw, qx, qy, qz[, v(3), b_w(3), b_a(3)]. Errors name file:line.
    """
    t, v = read_numeric_csv(Path(path), min_cols=8, max_cols=17)
    return Trajectory(t, v[:, 0:3], v[:, 3:7])


def read_tum(path: Path) -> Trajectory:
    """TUM trajectory file `t_s tx ty tz qx qy qz qw` (seconds, float) → Trajectory."""
    path = Path(path)
    rows: list[list[float]] = []
    with path.open("r", encoding="utf-8") as f:
        for lineno, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.replace(",", " ").split()
            if len(parts) != 8:
                raise ValueError(f"{path}:{lineno}: expected 8 fields, got {len(parts)}")
            try:
                rows.append([float(x) for x in parts])
            except ValueError:
                raise ValueError(f"{path}:{lineno}: non-numeric field") from None
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.asarray(rows)
    t_ns = np.round(a[:, 0] * 1e9).astype(np.int64)
    return Trajectory(t_ns, a[:, 1:4], a[:, [7, 4, 5, 6]])
