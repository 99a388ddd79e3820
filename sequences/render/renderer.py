"""`Renderer`: the scene, both cameras' rays and the camera poses of one catalogue sequence.

Camera poses: T_W_C(t) = T_W_B(t) · T_B_C, with T_W_B interpolated from the real ground truth
(linear position, slerp rotation) at the real camera timestamps, and T_B_C from the real
Kalibr calibration. Only timestamps covered by the ground truth are rendered.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sequences.calibration import StereoCalibration, read_kalibr_calibration
from sequences.catalogue import CATALOGUE, ROOM_SEQUENCES, CatalogueEntry, get_entry
from sequences.csvio import read_timestamps
from sequences.render.camera import CameraRays, camera_rays
from sequences.render.profile import PROFILES, RenderProfile
from sequences.render.raycast import ViewGeometry, render_view
from sequences.render.scene import Scene, build_scene, load_patch_images
from sequences.trajectory import Trajectory, read_groundtruth_csv

RENDERER_VERSION = "1"
PATCH_SOURCE = "datasets/euroc-micro"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class RenderPlan:
    """What a render needs, read cheaply (no scene yet): used for the cache check."""

    entry: CatalogueEntry
    seed: int
    shared: Path
    calib: StereoCalibration
    groundtruth: Trajectory
    t_ns: np.ndarray
    room_trajectories: list[np.ndarray]
    inputs: dict[str, str]      # shared-relative path -> sha256
    profile: RenderProfile = PROFILES["clean"]


def plan_render(name: str, seed: int, shared: Path, start: int = 0,
                frames: int | None = None, profile: RenderProfile | None = None
                ) -> RenderPlan:
    """Read ground truth, timestamps, calibration; select frames; hash every input file."""
    entry = get_entry(name)
    if entry.url is None:
        raise ValueError(f"{name}: only the paper sequences can be rendered "
                         f"({', '.join(k for k, e in CATALOGUE.items() if e.url)})")
    gt = read_groundtruth_csv(shared / entry.groundtruth)
    ts = read_timestamps(shared / entry.cam_timestamps)
    covered = ts[gt.covers(ts)]
    if start < 0 or start >= len(covered):
        raise ValueError(f"--start {start}: {name} has {len(covered)} frames with ground truth")
    if frames is not None and frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    sel = covered[start : None if frames is None else start + frames]
    room_seqs = [CATALOGUE[s] for s in ROOM_SEQUENCES[entry.room]]
    trajs = [read_groundtruth_csv(shared / e.groundtruth).p for e in room_seqs]
    calib = read_kalibr_calibration(shared, entry.family)
    inputs = {}
    for rel in sorted({entry.groundtruth, entry.imu, entry.cam_timestamps,
                       *(e.groundtruth for e in room_seqs),
                       f"datasets/calibration/{entry.family}/kalibr_imucam_chain.yaml",
                       f"datasets/calibration/{entry.family}/kalibr_imu_chain.yaml",
                       f"datasets/calibration/{entry.family}/orbslam3_stereo.yaml"}):
        inputs[rel] = sha256_file(shared / rel)
    patch_csv = f"{PATCH_SOURCE}/mav0/cam0/data.csv"
    inputs[patch_csv] = sha256_file(shared / patch_csv)
    return RenderPlan(entry, seed, shared, calib, gt, sel, trajs, inputs,
                      profile or PROFILES["clean"])


@dataclass
class Renderer:
    """Everything needed to render frame i of a sequence (picklable-free; shared via fork)."""

    entry: CatalogueEntry
    seed: int
    calib: StereoCalibration
    scene: Scene
    cam0: CameraRays
    cam1: CameraRays
    t_ns: np.ndarray            # (N,) rendered camera timestamps
    T_W_C0: np.ndarray          # (N, 4, 4)
    T_W_C1: np.ndarray
    groundtruth: Trajectory
    inputs: dict[str, str]      # shared-relative path -> sha256
    profile: RenderProfile = PROFILES["clean"]

    @classmethod
    def for_sequence(cls, name: str, seed: int, shared: Path, start: int = 0,
                     frames: int | None = None, profile: RenderProfile | None = None
                     ) -> Renderer:
        """Build the renderer for catalogue sequence `name` (frames [start, start+frames))."""
        return cls.from_plan(plan_render(name, seed, shared, start, frames, profile))

    @classmethod
    def from_plan(cls, plan: RenderPlan) -> Renderer:
        """Build the scene (room, boxes, atlas) and camera rays of a plan (a few seconds)."""
        patches = load_patch_images(plan.shared / PATCH_SOURCE)
        scene = build_scene(plan.entry.room, plan.room_trajectories, plan.seed, patches)
        c = plan.calib
        cam0 = camera_rays(c.K0, c.D0, c.distortion_model, c.width, c.height)
        cam1 = camera_rays(c.K1, c.D1, c.distortion_model, c.width, c.height)
        T_W_B = plan.groundtruth.poses(plan.t_ns)
        return cls(plan.entry, plan.seed, c, scene, cam0, cam1, plan.t_ns, T_W_B @ c.T_B_C0,
                   T_W_B @ c.T_B_C1, plan.groundtruth, plan.inputs, plan.profile)

    def __len__(self) -> int:
        return len(self.t_ns)

    def render(self, i: int, with_geometry: bool = False
               ) -> tuple[np.ndarray, np.ndarray, ViewGeometry | None, ViewGeometry | None]:
        """Raw (distorted) left and right uint8 images of frame i (+ per-pixel geometry)."""
        # sensor-noise field chosen from (seed, timestamp): a frame's bytes do not depend on
        # which --start/--frames window it was rendered in
        key = hashlib.sha256(f"{self.seed}:{int(self.t_ns[i])}".encode()).digest()
        noise = 2 * int.from_bytes(key[:4], "little")
        pr = self.profile
        blur0, blur1 = self._blur_poses(i)
        left, g0 = render_view(self.scene, self.cam0, self.T_W_C0[i], noise, pr.noise_sigma,
                               with_geometry, pr.contrast, blur0)
        right, g1 = render_view(self.scene, self.cam1, self.T_W_C1[i], noise + 1,
                                pr.noise_sigma, with_geometry, pr.contrast, blur1)
        return left, right, g0, g1

    def _blur_poses(self, i: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Left and right camera poses T_W_C of frame i's blur subframes (the profile's
        offsets, clamped to the ground truth's span)."""
        off = self.profile.subframe_offsets_s()
        if not off:
            return [], []
        gt_t = self.groundtruth.t_ns
        t = np.clip(int(self.t_ns[i]) + np.round(np.asarray(off) * 1e9).astype(np.int64),
                    gt_t[0], gt_t[-1])
        T_W_B = self.groundtruth.poses(t)
        c = self.calib
        return list(T_W_B @ c.T_B_C0), list(T_W_B @ c.T_B_C1)
