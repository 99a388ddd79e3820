"""Natural-image-like texture for the atlas: multi-scale (1/f-like) noise, sharp-edged shapes
and text (posters, tiles, labels) and patches cut from real euroc-micro images.

Every face gets content proportional to its area, so the corner density per square metre is
the same on walls, floor, ceiling and boxes. Deterministic given the generator.
"""

from __future__ import annotations

import string
from typing import Protocol

import numpy as np

NOISE_OCTAVES_TEXELS = (3, 6, 12, 24, 48, 96, 192, 384)
SHAPES_PER_M2 = 10.0
PATCHES_PER_M2 = 1.2
TEXTS_PER_M2 = 1.5


class _FaceLike(Protocol):
    width: float
    height: float
    ox: int
    oy: int


def multiscale_noise(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Sum of bicubically upsampled white-noise grids, one per octave (≈ 1/f amplitude)."""
    import cv2

    acc = np.zeros((h, w), np.float32)
    for s in NOISE_OCTAVES_TEXELS:
        gh, gw = h // s + 3, w // s + 3
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(g, (gw * s, gh * s), interpolation=cv2.INTER_CUBIC)
        oy, ox = int(rng.integers(0, s)), int(rng.integers(0, s))
        acc += up[oy : oy + h, ox : ox + w]
    acc /= max(float(acc.std()), 1e-6)
    return acc


def _draw_shapes(roi: np.ndarray, n: int, density: float, rng: np.random.Generator) -> None:
    import cv2

    h, w = roi.shape
    for _ in range(n):
        size = float(np.exp(rng.uniform(np.log(0.03), np.log(0.45)))) * density
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        colour = int(rng.integers(0, 256))
        kind = rng.random()
        if kind < 0.45:
            ar = rng.uniform(0.3, 1.0)
            box = ((cx, cy), (size, size * ar), float(rng.uniform(0, 180)))
            pts = cv2.boxPoints(box).astype(np.int32)
            if rng.random() < 0.7:
                cv2.fillConvexPoly(roi, pts, colour, lineType=cv2.LINE_AA)
            else:
                cv2.polylines(roi, [pts], True, colour, int(max(2, size / 12)), cv2.LINE_AA)
        elif kind < 0.7:
            cv2.circle(roi, (int(cx), int(cy)), int(max(2, size / 2)), colour, -1, cv2.LINE_AA)
        elif kind < 0.85:
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(0.3, 0.6, k) * size
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(roi, [pts], colour, lineType=cv2.LINE_AA)
        else:   # checker tile
            cells = int(rng.integers(2, 5))
            step = max(2, int(size / cells))
            x0, y0 = int(cx), int(cy)
            c2 = 255 - colour
            for i in range(cells):
                for j in range(cells):
                    c = colour if (i + j) % 2 else c2
                    cv2.rectangle(roi, (x0 + i * step, y0 + j * step),
                                  (x0 + (i + 1) * step - 1, y0 + (j + 1) * step - 1), c, -1)


def _draw_texts(roi: np.ndarray, n: int, density: float, rng: np.random.Generator) -> None:
    import cv2

    h, w = roi.shape
    letters = string.ascii_uppercase + string.digits
    for _ in range(n):
        height_px = float(np.exp(rng.uniform(np.log(0.03), np.log(0.12)))) * density
        scale = height_px / 22.0
        text = "".join(rng.choice(list(letters), int(rng.integers(3, 10))))
        org = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        colour = int(rng.choice([int(rng.integers(0, 70)), int(rng.integers(185, 256))]))
        cv2.putText(roi, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                    int(max(1, scale * 2.2)), cv2.LINE_AA)


def _paste_patches(roi: np.ndarray, n: int, density: float, rng: np.random.Generator,
                   images: list[np.ndarray]) -> None:
    import cv2

    if not images:
        return
    h, w = roi.shape
    for _ in range(n):
        img = images[int(rng.integers(0, len(images)))]
        ph = int(rng.integers(64, 200))
        pw = int(ph * rng.uniform(0.7, 1.4))
        y0 = int(rng.integers(0, img.shape[0] - ph))
        x0 = int(rng.integers(0, img.shape[1] - pw))
        patch = img[y0 : y0 + ph, x0 : x0 + pw].astype(np.float32)
        lo, hi = np.percentile(patch, [2, 98])
        patch = np.clip((patch - lo) * (230.0 / max(hi - lo, 8.0)) + 12, 0, 255)
        size_m = rng.uniform(0.25, 0.9)
        th = max(8, int(size_m * density))
        tw = max(8, int(th * pw / ph))
        patch = cv2.resize(patch, (tw, th), interpolation=cv2.INTER_AREA).astype(np.uint8)
        if rng.random() < 0.5:
            patch = patch[:, ::-1]
        patch = np.ascontiguousarray(np.rot90(patch, int(rng.integers(0, 4))))
        py = int(rng.integers(-patch.shape[0] // 2, h))
        px = int(rng.integers(-patch.shape[1] // 2, w))
        ys, xs = max(py, 0), max(px, 0)
        ye, xe = min(py + patch.shape[0], h), min(px + patch.shape[1], w)
        if ye > ys and xe > xs:
            roi[ys:ye, xs:xe] = patch[ys - py : ye - py, xs - px : xe - px]


def fill_atlas(h: int, w: int, faces: list[_FaceLike], density: float, pad: int,
               rng: np.random.Generator, images: list[np.ndarray]) -> np.ndarray:
    """The uint8 (h, w) atlas: noise everywhere, then per face shapes, patches and text."""
    atlas = np.clip(128.0 + 42.0 * multiscale_noise(h, w, rng), 0, 255).astype(np.uint8)
    for f in faces:
        fw, fh = int(np.ceil(f.width * density)), int(np.ceil(f.height * density))
        roi = atlas[f.oy - pad : f.oy + fh + pad, f.ox - pad : f.ox + fw + pad]
        area = f.width * f.height
        _paste_patches(roi, int(np.ceil(PATCHES_PER_M2 * area)), density, rng, images)
        _draw_shapes(roi, int(np.ceil(SHAPES_PER_M2 * area)), density, rng)
        _draw_texts(roi, int(np.ceil(TEXTS_PER_M2 * area)), density, rng)
    return atlas
