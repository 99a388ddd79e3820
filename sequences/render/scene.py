"""The rendered room: an axis-aligned room (walls, floor, ceiling) with boxes, and a texture
atlas giving every face its own natural-image-like texture. Deterministic from a seed.

World frame = the dataset's ground-truth (Vicon/mocap) frame, z up, floor at z = 0.
Texture density `TEXELS_PER_M` (level 0 of the mip pyramid: 5 mm per texel).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

TEXELS_PER_M = 200.0
PAD = 8                       # texels of padding around each face in the atlas
ATLAS_WIDTH = 4096
MIP_LEVELS = 4
CLEARANCE_M = 0.6             # boxes keep this distance from every trajectory point

# Room sizes (x, y, z) in metres, centred on the trajectories' xy extent, floor z = 0.
# Neither room's real size is in the shared data; these are estimates that enclose all
# ground truth of the room's sequences with margin. Vicon room 1: 8 x 8.5 x 3.5 m (V101-V103
# ground truth spans 4.5 x 5.9 m, z 0.8..2.5 m: >= 1.3 m margin in x/y, 0.96 m to the
# ceiling). TUM-VI room: room1+room6 span 3.7 x 2.6 m, z 0.9..1.9 m; + ~1.6 m each side.
ROOM_SIZE_M: dict[str, tuple[float, float, float]] = {
    "vicon_room1": (8.0, 8.5, 3.5),
    "tumvi_room": (7.0, 5.8, 3.0),
}
N_BOXES: dict[str, int] = {"vicon_room1": 14, "tumvi_room": 10}


@dataclass
class Face:
    """One textured rectangle: normal along `axis` at coordinate `plane`, spanning
    [u0, u0+width] on `u_axis` and [v0, v0+height] on `v_axis` (metres); atlas origin (ox, oy)."""

    axis: int
    u_axis: int
    v_axis: int
    plane: float
    u0: float
    v0: float
    width: float
    height: float
    ox: int = 0
    oy: int = 0
    gain: float = 1.0


@dataclass
class Scene:
    """Room bounds, boxes (lo, hi corners) and faces (index 0..5 room, then 6 per box)."""

    room_lo: np.ndarray
    room_hi: np.ndarray
    box_lo: np.ndarray        # (B, 3)
    box_hi: np.ndarray        # (B, 3)
    faces: list[Face]
    mips: list[np.ndarray]    # uint8 atlas pyramid, level 0 first
    mip_atlas: np.ndarray     # all levels side by side (uint8), one cv2.remap source
    mip_x0: np.ndarray        # (MIP_LEVELS,) float32 x offset of each level in mip_atlas
    face_table: np.ndarray    # (F, 8) float64: axis, u_axis, v_axis, u0, v0, ox, oy, gain

    @property
    def n_boxes(self) -> int:
        return len(self.box_lo)


def _box_faces(lo: np.ndarray, hi: np.ndarray) -> list[Face]:
    """Six faces of a box; face order: axis 0 low, axis 0 high, axis 1 low, ... (2*axis+side)."""
    out = []
    for a in range(3):
        ua, va = [k for k in range(3) if k != a]
        for side in (0, 1):
            out.append(Face(a, ua, va, float(hi[a] if side else lo[a]), float(lo[ua]),
                            float(lo[va]), float(hi[ua] - lo[ua]), float(hi[va] - lo[va])))
    return out


def room_bounds(room: str, trajectories: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Room (lo, hi) corners: the room's size centred on the trajectories' xy extent."""
    pts = np.concatenate(trajectories)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    size = np.asarray(ROOM_SIZE_M[room])
    centre = (lo + hi) / 2
    r_lo = np.array([centre[0] - size[0] / 2, centre[1] - size[1] / 2, 0.0])
    r_hi = r_lo + size
    if np.any(lo - r_lo < 0.8) or np.any(r_hi - hi < 0.8):
        raise ValueError(f"room {room}: trajectories do not fit with 0.8 m margin")
    return r_lo, r_hi


def _box_clear(lo: np.ndarray, hi: np.ndarray, pts: np.ndarray) -> bool:
    """True if every trajectory point is at least CLEARANCE_M from the box."""
    d = np.maximum(np.maximum(lo - pts, pts - hi), 0.0)
    return bool(np.min(np.linalg.norm(d, axis=1)) >= CLEARANCE_M)


def place_boxes(room: str, r_lo: np.ndarray, r_hi: np.ndarray, pts: np.ndarray,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random boxes standing on the floor (some stacked/shelf-like), clear of all trajectories."""
    los, his = [], []
    pts = pts[:: max(1, len(pts) // 4000)]
    for _ in range(5000):
        if len(los) >= N_BOXES[room]:
            break
        size = rng.uniform([0.3, 0.3, 0.3], [1.4, 1.4, 1.8])
        if rng.random() < 0.3:   # wall-hugging shelf: thin and tall
            size[rng.integers(0, 2)] = rng.uniform(0.25, 0.45)
            size[2] = rng.uniform(1.2, 2.2)
        xy = rng.uniform(r_lo[:2] + 0.05, r_hi[:2] - size[:2] - 0.05)
        z0 = 0.0 if rng.random() < 0.8 else rng.uniform(0.5, 1.5)   # some floating (hung) boxes
        lo = np.array([xy[0], xy[1], z0])
        hi = lo + size
        hi[2] = min(hi[2], r_hi[2] - 0.1)
        if not _box_clear(lo, hi, pts):
            continue
        if any(np.all(lo < h + 0.05) and np.all(hi > l - 0.05)
               for l, h in zip(los, his, strict=True)):
            continue
        los.append(lo)
        his.append(hi)
    return np.asarray(los).reshape(-1, 3), np.asarray(his).reshape(-1, 3)


def _pack(faces: list[Face]) -> tuple[int, int]:
    """Shelf-pack faces into the atlas (sets ox, oy); returns atlas (height, width)."""
    order = sorted(range(len(faces)), key=lambda i: -faces[i].height)
    x = y = shelf_h = 0
    for i in order:
        f = faces[i]
        w = int(np.ceil(f.width * TEXELS_PER_M)) + 2 * PAD
        h = int(np.ceil(f.height * TEXELS_PER_M)) + 2 * PAD
        if w > ATLAS_WIDTH:
            raise ValueError("face too wide for the atlas")
        if x + w > ATLAS_WIDTH:
            x, y, shelf_h = 0, y + shelf_h, 0
        f.ox, f.oy = x + PAD, y + PAD
        x += w
        shelf_h = max(shelf_h, h)
    height = y + shelf_h
    return height + (-height) % (1 << MIP_LEVELS), ATLAS_WIDTH


def build_scene(room: str, trajectories: list[np.ndarray], seed: int,
                patch_images: list[np.ndarray]) -> Scene:
    """Room + boxes + texture atlas, deterministic from `seed` (and the trajectories)."""
    import cv2

    from sequences.render.texture import fill_atlas

    rng = np.random.default_rng([seed, 0x5EED])
    r_lo, r_hi = room_bounds(room, trajectories)
    b_lo, b_hi = place_boxes(room, r_lo, r_hi, np.concatenate(trajectories), rng)
    faces = _box_faces(r_lo, r_hi)
    for lo, hi in zip(b_lo, b_hi, strict=True):
        faces += _box_faces(lo, hi)
    for f in faces:
        f.gain = float(rng.uniform(0.75, 1.15))
    h, w = _pack(faces)
    atlas = fill_atlas(h, w, faces, TEXELS_PER_M, PAD, rng, patch_images)
    mips = [atlas]
    for _ in range(MIP_LEVELS - 1):
        mips.append(cv2.pyrDown(mips[-1]))
    table = np.array([[f.axis, f.u_axis, f.v_axis, f.u0, f.v0, f.ox, f.oy, f.gain]
                      for f in faces], dtype=np.float64)
    x0s, x = [], 0
    for m in mips:
        x0s.append(x)
        x += m.shape[1] + 16
    combined = np.zeros((mips[0].shape[0], x), np.uint8)
    for m, x0 in zip(mips, x0s, strict=True):
        combined[: m.shape[0], x0 : x0 + m.shape[1]] = m
    return Scene(r_lo, r_hi, b_lo, b_hi, faces, mips, combined,
                 np.asarray(x0s, np.float32), table)


def load_patch_images(micro_root: Path, n: int = 24) -> list[np.ndarray]:
    """A few real euroc-micro left images (grayscale) to cut natural texture patches from."""
    import cv2

    files = sorted((micro_root / "mav0" / "cam0" / "data").glob("*.png"))
    step = max(1, len(files) // n)
    out = []
    for f in files[::step][:n]:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ValueError(f"{f}: cannot decode image")
        out.append(img)
    return out
