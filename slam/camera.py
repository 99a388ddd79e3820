"""Rectified stereo pinhole camera and SE(3) helpers (numpy, vectorised).

Frames: "c" = rectified left camera (x right, y down, z forward), "w" = world, "b" = body/IMU.
Poses are 4x4 float64 matrices named T_<to>_<from> (T_w_c maps camera coordinates to world).
Pixels are in the rectified left image; u_r is the column of the same point in the rectified
right image (u_r = u - fx·baseline/z). Distances in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StereoCamera:
    """Rectified stereo pair: shared pinhole intrinsics (pixels) and baseline (metres)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.baseline > 0):
            raise ValueError(
                f"StereoCamera: fx, fy, baseline must be > 0 (got {self.fx}, {self.fy}, "
                f"{self.baseline})"
            )
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"StereoCamera: bad image size {self.width}x{self.height}")

    @property
    def bf(self) -> float:
        """Baseline × fx (pixel·metres): disparity = bf / depth."""
        return self.baseline * self.fx

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def project(self, P_c: np.ndarray) -> np.ndarray:
        """(n,3) camera points → (n,3) [u, v, u_r] pixels (z must be > 0 for meaning)."""
        z = P_c[:, 2]
        inv_z = 1.0 / z
        u = self.fx * P_c[:, 0] * inv_z + self.cx
        v = self.fy * P_c[:, 1] * inv_z + self.cy
        ur = u - self.bf * inv_z
        return np.stack([u, v, ur], axis=1)

    def backproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(n,2) pixels + (n,) depth metres → (n,3) camera points."""
        z = depth.astype(np.float64)
        x = (uv[:, 0] - self.cx) * z / self.fx
        y = (uv[:, 1] - self.cy) * z / self.fy
        return np.stack([x, y, z], axis=1)

    def in_image(self, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask of pixels inside the image with `margin` pixels of border."""
        return (
            (uv[:, 0] >= margin) & (uv[:, 0] < self.width - margin)
            & (uv[:, 1] >= margin) & (uv[:, 1] < self.height - margin)
        )


def se3_inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def se3_normalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation block back onto SO(3) (SVD) so products stay rigid."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def transform(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Apply 4x4 transform T to (n,3) points."""
    return P @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """3x3 cross-product matrix."""
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (rad) → 3x3 rotation."""
    theta = float(np.linalg.norm(phi))
    if theta < 1e-10:
        return np.eye(3) + skew(phi)
    k = phi / theta
    Kx = skew(k)
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def so3_log(R: np.ndarray) -> np.ndarray:
    """3x3 rotation → rotation vector (rad)."""
    cos = np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)
    theta = float(np.arccos(cos))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-8:
        return 0.5 * w
    if np.pi - theta < 1e-6:
        # near π: axis from the largest diagonal entry
        i = int(np.argmax(np.diag(R)))
        axis = R[:, i] + np.eye(3)[i]
        axis /= np.linalg.norm(axis)
        return axis * theta
    return theta / (2 * np.sin(theta)) * w


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Tangent (ρ translation, φ rotation) 6-vector → 4x4 (first-order translation coupling).

    Uses the exact SE(3) left Jacobian so exp(xi) is a true group exponential.
    """
    rho, phi = xi[:3], xi[3:]
    R = so3_exp(phi)
    theta = float(np.linalg.norm(phi))
    Kx = skew(phi)
    if theta < 1e-10:
        V = np.eye(3) + 0.5 * Kx
    else:
        V = (np.eye(3) + (1 - np.cos(theta)) / theta**2 * Kx
             + (theta - np.sin(theta)) / theta**3 * (Kx @ Kx))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ rho
    return T


def pose_delta(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation metres, rotation radians) of T_a⁻¹·T_b."""
    D = se3_inv(T_a) @ T_b
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(so3_log(D[:3, :3])))


def se3_interpolate(T_a: np.ndarray, T_b: np.ndarray, f: float) -> np.ndarray:
    """The pose a fraction f ∈ [0, 1] of the way from T_a to T_b: T_a · (rotation f·log R_ab,
    translation f·t_ab) with T_ab = T_a⁻¹·T_b; exactly T_a at 0 and T_b at 1."""
    D = se3_inv(T_a) @ T_b
    S = np.eye(4)
    S[:3, :3] = so3_exp(f * so3_log(D[:3, :3]))
    S[:3, 3] = f * D[:3, 3]
    return T_a @ S


def rotation_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """3x3 rotation → unit quaternion (w, x, y, z), w ≥ 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.array(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    return qa if qa[0] >= 0 else -qa


def quat_wxyz_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) → 3x3 rotation."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
