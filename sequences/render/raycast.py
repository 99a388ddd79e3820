"""Vectorised ray casting of the room scene and mip-mapped texture lookup (numpy + cv2.remap).

`render_view(scene, cam, T_W_C)` → uint8 image (H, W) of the raw (distorted) camera, and
optionally the ray length (m along the unit ray) and the world hit points per pixel.
Work is done in tile-major order on separate x/y/z component arrays; boxes are tested only on
tiles whose ray cone can meet the box's bounding sphere. Arithmetic is elementwise numpy
(no BLAS, no threads), so results are bit-identical across runs and processes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sequences.render.camera import CameraRays
from sequences.render.profile import MID_GREY
from sequences.render.scene import MIP_LEVELS, TEXELS_PER_M, Scene

F32 = np.float32


@dataclass
class ViewGeometry:
    """Per-pixel geometry of one view (row-major H x W): ray length t (m), world points."""

    t: np.ndarray          # (H, W) float32, distance along the unit ray
    points_w: np.ndarray   # (H, W, 3) float32 world coordinates of the hit
    face: np.ndarray       # (H, W) int32 face index


def cast(scene: Scene, cam: CameraRays, T_W_C: np.ndarray
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit per ray (tile-major) → (t (T,P) float32, face (T,P) int32, d (3,T,P))."""
    R = T_W_C[:3, :3].astype(F32)
    o = T_W_C[:3, 3].astype(F32)
    rx, ry, rz = cam.rays
    d = np.empty_like(cam.rays)
    for i in range(3):
        np.multiply(rx, R[i, 0], out=d[i])
        d[i] += R[i, 1] * ry
        d[i] += R[i, 2] * rz
    with np.errstate(divide="ignore"):
        inv = np.reciprocal(d)          # ±inf for axis-parallel rays: slab logic handles it
    pos = d > 0
    lo = scene.room_lo.astype(F32)
    hi = scene.room_hi.astype(F32)
    ta = [np.where(pos[i], hi[i] - o[i], lo[i] - o[i]) * inv[i] for i in range(3)]
    t = np.minimum(np.minimum(ta[0], ta[1]), ta[2])
    face = np.where(ta[0] == t, 0 + pos[0], np.where(ta[1] == t, 2 + pos[1], 4 + pos[2]))
    face = face.astype(np.int32)

    tile_dir_w = cam.tile_dir @ T_W_C[:3, :3].T
    tile_ang = np.arccos(cam.tile_cos)
    for b in range(scene.n_boxes):
        blo = scene.box_lo[b].astype(F32)
        bhi = scene.box_hi[b].astype(F32)
        centre = (scene.box_lo[b] + scene.box_hi[b]) / 2 - T_W_C[:3, 3]
        radius = float(np.linalg.norm(scene.box_hi[b] - scene.box_lo[b]) / 2)
        dist = float(np.linalg.norm(centre))
        if dist > radius:
            lim = np.minimum(tile_ang + np.arcsin(radius / dist), np.pi)
            tiles = np.nonzero(tile_dir_w @ (centre / dist) >= np.cos(lim))[0]
        else:
            tiles = np.arange(len(tile_ang))
        if len(tiles) == 0:
            continue
        tn = tf = None
        near_axis = None
        for i in range(3):
            ii = inv[i][tiles]
            t1 = (blo[i] - o[i]) * ii
            t2 = (bhi[i] - o[i]) * ii
            mn = np.minimum(t1, t2)
            mx = np.maximum(t1, t2)
            if tn is None:
                tn, tf, near_axis = mn, mx, np.zeros(mn.shape, np.int32)
            else:
                better = mn > tn
                near_axis = np.where(better, np.int32(i), near_axis)
                tn = np.maximum(tn, mn)
                tf = np.minimum(tf, mx)
        cur = t[tiles]
        hit = (tn <= tf) & (tn > 0) & (tn < cur)
        if not hit.any():
            continue
        # entered through the face whose normal opposes the ray: the low side if d > 0
        p_sel = np.where(near_axis == 0, pos[0][tiles],
                         np.where(near_axis == 1, pos[1][tiles], pos[2][tiles]))
        fid = (6 + 6 * b + 2 * near_axis + (~p_sel)).astype(np.int32)
        t[tiles] = np.where(hit, tn, cur)
        face[tiles] = np.where(hit, fid, face[tiles])
    return t, face, d


def unpermute(a: np.ndarray, cam: CameraRays) -> np.ndarray:
    """Tile-major (T, P, ...) → row-major (H, W, ...)."""
    flat = a.reshape(cam.width * cam.height, *a.shape[2:])
    out = np.empty_like(flat)
    out[cam.perm] = flat
    return out.reshape(cam.height, cam.width, *a.shape[2:])


def face_coefficients(scene: Scene, o: np.ndarray) -> np.ndarray:
    """(F, 12) float32 per-face coefficients: atlas x = cx + t*(ax·d), y = cy + t*(ay·d):
    columns [cx, ax(3), cy, ay(3), normal axis, gain, u axis, v axis]."""
    ft = scene.face_table
    n = len(ft)
    out = np.zeros((n, 12), np.float64)
    for f in range(n):
        a, ua, va = int(ft[f, 0]), int(ft[f, 1]), int(ft[f, 2])
        out[f, 0] = ft[f, 5] + (o[ua] - ft[f, 3]) * TEXELS_PER_M
        out[f, 1 + ua] = TEXELS_PER_M
        out[f, 4] = ft[f, 6] + (o[va] - ft[f, 4]) * TEXELS_PER_M
        out[f, 5 + va] = TEXELS_PER_M
        out[f, 8] = a
        out[f, 9] = ft[f, 7]
        out[f, 10] = ua
        out[f, 11] = va
    return out.astype(F32)


_NOISE_BANK: dict[tuple[int, ...], np.ndarray] = {}
NOISE_BANK_SIZE = 8


def sensor_noise(shape: tuple[int, ...], seed: int) -> np.ndarray:
    """Unit Gaussian 'sensor noise' image for `seed`: one of a bank of NOISE_BANK_SIZE fields
    (generated once per process from fixed seeds), cheaper than fresh noise every frame."""
    bank = _NOISE_BANK.get(shape)
    if bank is None:
        rng = np.random.default_rng(0xA5A5)
        bank = rng.standard_normal((NOISE_BANK_SIZE, *shape), dtype=F32)
        _NOISE_BANK[shape] = bank
    return bank[seed % NOISE_BANK_SIZE]


def render_view(scene: Scene, cam: CameraRays, T_W_C: np.ndarray, noise_seed: int | None = None,
                noise_sigma: float = 1.0, with_geometry: bool = False, contrast: float = 1.0,
                blur_T_W_C: Sequence[np.ndarray] = ()) -> tuple[np.ndarray, ViewGeometry | None]:
    """Render one raw camera image (uint8 H x W) at pose T_W_C (world <- camera, 4x4).
    Motion blur: the radiance at the poses `blur_T_W_C` is averaged with T_W_C's (geometry is
    T_W_C's). `contrast` scales the image about mid-grey before the noise is added."""
    t, face, d, img = _radiance(scene, cam, T_W_C)
    if len(blur_T_W_C):
        for T in blur_T_W_C:
            img += _radiance(scene, cam, T)[3]
        img *= F32(1.0 / (1 + len(blur_T_W_C)))
    if contrast != 1.0:
        img -= F32(MID_GREY)
        img *= F32(contrast)
        img += F32(MID_GREY)
    if noise_seed is not None and noise_sigma > 0:
        img += sensor_noise(img.shape, noise_seed) * F32(noise_sigma)
    img += F32(0.5)
    np.clip(img, 0, 255, out=img)
    out = unpermute(img.astype(np.uint8), cam)
    geom = None
    if with_geometry:
        p = T_W_C[:3, 3].astype(F32)[:, None, None] + d * t[None]
        geom = ViewGeometry(unpermute(t, cam), unpermute(np.moveaxis(p, 0, -1), cam),
                            unpermute(face, cam))
    return out, geom


def _radiance(scene: Scene, cam: CameraRays, T_W_C: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ray length t, face, ray directions d, float32 radiance image), in the rays' order."""
    import cv2

    t, face, d = cast(scene, cam, T_W_C)
    coef = face_coefficients(scene, T_W_C[:3, 3]).T.copy()     # (10, F)
    n = t.size
    d_flat = d.reshape(-1)
    base = np.arange(n, dtype=np.int64).reshape(t.shape)

    def col(k: int) -> np.ndarray:
        return np.take(coef[k], face)

    def d_along(axis_of_face: np.ndarray) -> np.ndarray:
        """Per pixel, the ray component along the given axis (0/1/2)."""
        return np.take(d_flat, axis_of_face.astype(np.int64) * n + base)

    mx = col(0) + t * d_along(col(10)) * F32(TEXELS_PER_M)
    my = col(4) + t * d_along(col(11)) * F32(TEXELS_PER_M)
    cos_inc = np.abs(d_along(col(8)))
    footprint = t * cam.pixel_angle * F32(TEXELS_PER_M) / np.maximum(cos_inc, F32(0.05))
    lev = np.log2(np.maximum(footprint, F32(1.0)))
    np.clip(lev, 0, MIP_LEVELS - 1, out=lev)
    # trilinear mip-mapping: blend the two nearest levels of the side-by-side mip atlas
    l0 = np.minimum(lev.astype(np.int32), MIP_LEVELS - 2)
    frac = lev - l0
    img = np.zeros(t.shape, F32)
    for k, w in ((0, F32(1.0) - frac), (1, frac)):
        lvl = l0 + k
        s = np.exp2(-lvl.astype(F32))
        sx = np.take(scene.mip_x0, lvl) + (mx + F32(0.5)) * s - F32(0.5)
        sy = (my + F32(0.5)) * s - F32(0.5)
        img += w * cv2.remap(scene.mip_atlas, sx, sy, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REFLECT)
    img *= col(9)
    return t, face, d, img
