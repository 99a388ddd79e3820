"""Per-pixel viewing rays of a real camera, through its real distortion model.

Each raw (distorted) pixel centre (u, v) is mapped to the unit ray in the camera frame whose
projection through K and the distortion lands exactly on (u, v) (Newton inversion of the
distortion). Rendering along these rays is rendering *through* the distortion model, so the
readers' rectification (cv2 initUndistortRectifyMap) undoes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TILE = 16   # pixels per tile side (ray-casting culling unit)


def radtan_distort(x: np.ndarray, y: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV radial-tangential (k1, k2, p1, p2) on normalised coordinates."""
    k1, k2, p1, p2 = D[:4]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def radtan_undistort(xd: np.ndarray, yd: np.ndarray, D: np.ndarray,
                     iters: int = 12) -> tuple[np.ndarray, np.ndarray, float]:
    """Invert radtan by Newton's method → (x, y, max residual in normalised units)."""
    k1, k2, p1, p2 = D[:4]
    x, y = xd.copy(), yd.copy()
    for _ in range(iters):
        fx, fy = radtan_distort(x, y, D)
        ex, ey = fx - xd, fy - yd
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 * r2
        c = 2 * (k1 + 2 * k2 * r2)
        jxx = radial + c * x * x + 2 * p1 * y + 6 * p2 * x
        jyy = radial + c * y * y + 6 * p1 * y + 2 * p2 * x
        jxy = c * x * y + 2 * p1 * x + 2 * p2 * y
        det = jxx * jyy - jxy * jxy
        x = x - (jyy * ex - jxy * ey) / det
        y = y - (jxx * ey - jxy * ex) / det
    fx, fy = radtan_distort(x, y, D)
    return x, y, float(np.max(np.hypot(fx - xd, fy - yd)))


def equidistant_theta(theta_d: np.ndarray, D: np.ndarray, iters: int = 12
                      ) -> tuple[np.ndarray, float]:
    """Invert Kannala-Brandt θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸) → (θ, max residual)."""
    k1, k2, k3, k4 = D[:4]
    th = theta_d.copy()
    for _ in range(iters):
        t2 = th * th
        f = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
        df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        th = th - f / df
    t2 = th * th
    res = th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d
    return th, float(np.max(np.abs(res)))


@dataclass
class CameraRays:
    """Rays of one camera in tile-major order.

    rays: (3, T, TILE*TILE) float32 unit-vector components (camera frame); pixel_angle: (T, P)
    float32 angular pixel size (rad); perm: (H*W,) index into the row-major image of each
    tile-major ray; tile_dir (T,3) / tile_cos (T,): cone (axis, cos half-angle) of each tile.
    """

    width: int
    height: int
    rays: np.ndarray
    pixel_angle: np.ndarray
    perm: np.ndarray
    tile_dir: np.ndarray
    tile_cos: np.ndarray
    max_reprojection_px: float


def camera_rays(K: np.ndarray, D: np.ndarray, model: str, width: int, height: int) -> CameraRays:
    """Unit rays of every raw pixel of a (K, D, model) camera, grouped in TILE×TILE tiles."""
    if width % TILE or height % TILE:
        raise ValueError(f"image size {width}x{height} must be a multiple of {TILE}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    xd, yd = (u - cx) / fx, (v - cy) / fy
    if model == "radtan":
        x, y, res = radtan_undistort(xd, yd, np.asarray(D, np.float64))
        ray = np.stack([x, y, np.ones_like(x)], axis=-1)
    elif model == "equidistant":
        rd = np.hypot(xd, yd)
        th, res = equidistant_theta(rd, np.asarray(D, np.float64))
        s = np.where(rd > 1e-12, np.sin(th) / np.maximum(rd, 1e-12), 1.0)
        ray = np.stack([xd * s, yd * s, np.cos(th)], axis=-1)
    else:
        raise ValueError(f"unknown distortion model {model!r}")
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    gx = np.linalg.norm(np.gradient(ray, axis=1), axis=-1)
    gy = np.linalg.norm(np.gradient(ray, axis=0), axis=-1)
    pix_angle = np.maximum(gx, gy)
    ty, tx = height // TILE, width // TILE
    idx = np.arange(height * width).reshape(ty, TILE, tx, TILE).transpose(0, 2, 1, 3)
    perm = idx.reshape(-1)
    rays_t = ray.reshape(-1, 3)[perm].reshape(ty * tx, TILE * TILE, 3)
    ang_t = pix_angle.reshape(-1)[perm].reshape(ty * tx, TILE * TILE)
    tile_dir = rays_t.mean(axis=1)
    tile_dir /= np.linalg.norm(tile_dir, axis=-1, keepdims=True)
    tile_cos = np.min(np.einsum("tpk,tk->tp", rays_t, tile_dir), axis=1)
    scale = max(fx, fy)
    return CameraRays(
        width=width, height=height,
        rays=np.ascontiguousarray(rays_t.transpose(2, 0, 1), dtype=np.float32),
        pixel_angle=ang_t.astype(np.float32), perm=perm, tile_dir=tile_dir,
        tile_cos=np.clip(tile_cos - 1e-6, -1.0, 1.0), max_reprojection_px=res * scale,
    )
