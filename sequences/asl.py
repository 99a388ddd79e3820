"""ASL/EuRoC-layout reader (also TUM-VI exports and renders): `Sequence` and `read_asl`.

Layout: <root>/mav0/{cam0,cam1}/{data.csv,data/*.png,sensor.yaml}, mav0/imu0/data.csv
(+ sensor.yaml), ground truth in mav0/state_groundtruth_estimate0/data.csv (EuRoC, renders) or
mav0/mocap0/data.csv (TUM-VI). Stereo pairs are matched by timestamp.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from adaptslam.paths import DataNotFoundError, shared_root
from sequences.calibration import (
    StereoCalibration,
    calibration_dir,
    read_camera_sensor_yaml,
    read_imu_sensor_yaml,
    read_orb_settings,
    stereo_from_sensors,
)
from sequences.csvio import read_image_list, read_numeric_csv
from sequences.trajectory import Trajectory, read_groundtruth_csv

RENDER_MANIFEST = "render.json"
PAIR_TOLERANCE_NS = 1_000_000   # cam0/cam1 stamps closer than 1 ms form a stereo pair


@dataclass
class Sequence:
    """A stereo-inertial sequence (see INTERFACES.md). Timestamps int64 ns; IMU in IMU frame."""

    name: str
    root: Path
    kind: str                      # "euroc" | "tumvi" | "render"
    cam_t_ns: np.ndarray
    left_files: list[Path]
    right_files: list[Path]
    imu_t_ns: np.ndarray
    imu_gyro: np.ndarray           # rad/s (M,3)
    imu_acc: np.ndarray            # m/s^2 (M,3)
    groundtruth: Trajectory | None
    calib: StereoCalibration
    family: str = "euroc"          # calibration family: "euroc" | "tum-vi"
    meta: dict[str, Any] = field(default_factory=dict)   # render manifest, if any

    def __len__(self) -> int:
        return len(self.cam_t_ns)

    def left_path(self, i: int) -> Path:
        """Raw left image file of frame i."""
        return self.left_files[i]

    def right_path(self, i: int) -> Path:
        """Raw right image file of frame i."""
        return self.right_files[i]

    def load_stereo(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Raw (unrectified) grayscale uint8 pair of frame i; ValueError naming a bad file."""
        return (load_gray(self.left_files[i], self.calib.width, self.calib.height),
                load_gray(self.right_files[i], self.calib.width, self.calib.height))

    def imu_between(self, t0_ns: int, t1_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IMU samples with t0 < t <= t1 → (t_ns, gyro, acc)."""
        a = int(np.searchsorted(self.imu_t_ns, t0_ns, side="right"))
        b = int(np.searchsorted(self.imu_t_ns, t1_ns, side="right"))
        return self.imu_t_ns[a:b], self.imu_gyro[a:b], self.imu_acc[a:b]

    def summary(self) -> dict[str, Any]:
        """JSON-friendly description (for `adaptslam sequences info`)."""
        c = self.calib
        out: dict[str, Any] = {
            "name": self.name, "root": str(self.root), "kind": self.kind, "family": self.family,
            "frames": len(self), "duration_s": float((self.cam_t_ns[-1] - self.cam_t_ns[0]) / 1e9),
            "cam_t0_ns": int(self.cam_t_ns[0]), "cam_t1_ns": int(self.cam_t_ns[-1]),
            "imu_samples": len(self.imu_t_ns), "width": c.width, "height": c.height,
            "distortion_model": c.distortion_model, "baseline_m": c.baseline_m,
            "K0": c.K0.tolist(), "D0": c.D0.tolist(), "K1": c.K1.tolist(), "D1": c.D1.tolist(),
            "camera_rate_hz": c.camera_rate_hz, "imu_rate_hz": c.imu.rate_hz,
            "groundtruth_poses": 0 if self.groundtruth is None else len(self.groundtruth),
        }
        if self.groundtruth is not None:
            out["frames_with_groundtruth"] = int(self.groundtruth.covers(self.cam_t_ns).sum())
        if self.meta:
            keep = ("sequence", "seed", "start", "frames", "renderer_version", "inputs_hash",
                    "room", "room_lo_m", "room_hi_m")
            out["render"] = {k: self.meta[k] for k in keep if k in self.meta}
        return out


def load_gray(path: Path, width: int, height: int) -> np.ndarray:
    """Decode an image as uint8 grayscale and check its size; ValueError names the file."""
    import cv2

    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        if not path.is_file():
            raise DataNotFoundError(f"{path}: image file missing")
        raise ValueError(f"{path}: cannot decode image")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: expected 8-bit image, got {img.dtype}")
    if img.shape != (height, width):
        raise ValueError(
            f"{path}: image is {img.shape[1]}x{img.shape[0]}, calibration says {width}x{height}"
        )
    return img


def find_mav0(root: Path) -> Path:
    """`root/mav0` (or root itself if it is a mav0 folder)."""
    root = Path(root)
    if root.name == "mav0" and root.is_dir():
        return root
    mav0 = root / "mav0"
    if not mav0.is_dir():
        raise DataNotFoundError(f"{mav0}: missing (not an ASL/EuRoC-layout folder)")
    return mav0


def _pair_frames(mav0: Path) -> tuple[np.ndarray, list[Path], list[Path]]:
    lists = []
    for cam in ("cam0", "cam1"):
        d = mav0 / cam
        if not d.is_dir():
            raise DataNotFoundError(f"{d}: missing camera folder (ASL layout needs cam0 and cam1)")
        lists.append(read_image_list(d / "data.csv"))
    left, right = lists
    t_right = np.array([t for t, _, _ in right], dtype=np.int64)
    t_out: list[int] = []
    lf: list[Path] = []
    rf: list[Path] = []
    for t, name, lineno in left:
        j = int(np.searchsorted(t_right, t))
        best = min((k for k in (j - 1, j) if 0 <= k < len(t_right)),
                   key=lambda k: abs(int(t_right[k]) - t), default=None)
        if best is None or abs(int(t_right[best]) - t) > PAIR_TOLERANCE_NS:
            continue
        lp = mav0 / "cam0" / "data" / name
        rp = mav0 / "cam1" / "data" / right[best][1]
        if not lp.is_file():
            raise DataNotFoundError(f"{lp}: image listed in {mav0 / 'cam0' / 'data.csv'}:"
                                    f"{lineno} is missing")
        if not rp.is_file():
            raise DataNotFoundError(f"{rp}: image listed in {mav0 / 'cam1' / 'data.csv'}:"
                                    f"{right[best][2]} is missing")
        t_out.append(t)
        lf.append(lp)
        rf.append(rp)
    if not t_out:
        raise ValueError(f"{mav0}: no cam0/cam1 image pairs with matching timestamps")
    return np.asarray(t_out, dtype=np.int64), lf, rf


def _detect(root: Path, mav0: Path) -> tuple[str, str, dict[str, Any]]:
    """(kind, family, render manifest)."""
    man = root / RENDER_MANIFEST
    if man.is_file():
        try:
            meta = json.loads(man.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{man}: invalid render manifest: {e}") from e
        return "render", str(meta.get("family", "euroc")), meta
    if (mav0 / "mocap0").is_dir():
        return "tumvi", "tum-vi", {}
    return "euroc", "euroc", {}


def read_asl(root: Path, name: str | None = None, groundtruth: Path | None = None,
             family: str | None = None, shared: Path | None = None) -> Sequence:
    """Read an ASL-layout folder (containing mav0/). `groundtruth` overrides the gt csv."""
    root = Path(root).resolve()
    mav0 = find_mav0(root)
    root = mav0.parent
    kind, fam, meta = _detect(root, mav0)
    cam_t, lf, rf = _pair_frames(mav0)
    c0 = read_camera_sensor_yaml(mav0 / "cam0" / "sensor.yaml")
    c1 = read_camera_sensor_yaml(mav0 / "cam1" / "sensor.yaml")
    if c0.model == "equidistant" and kind == "euroc":
        kind, fam = "tumvi", "tum-vi"
    fam = family or fam
    shared = Path(shared) if shared is not None else shared_root()
    calib_dir = calibration_dir(shared, fam)
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    try:
        imu_noise = read_imu_sensor_yaml(imu_yaml)
    except FileNotFoundError:
        imu_noise = read_imu_sensor_yaml(calib_dir / "kalibr_imu_chain.yaml")
    except ValueError as e:
        if "missing field" not in str(e):
            raise
        # some exports (e.g. TUM-VI) carry no noise densities: use the family's Kalibr chain
        imu_noise = read_imu_sensor_yaml(calib_dir / "kalibr_imu_chain.yaml")
    orb = read_orb_settings(calib_dir / "orbslam3_stereo.yaml")
    calib = stereo_from_sensors(c0, c1, imu_noise, orb, mav0)

    imu_csv = mav0 / "imu0" / "data.csv"
    if not imu_csv.is_file():
        raise DataNotFoundError(f"{imu_csv}: missing IMU stream")
    imu_t, imu_v = read_numeric_csv(imu_csv, min_cols=7, max_cols=7)
    if imu_t[-1] < cam_t[0] or imu_t[0] > cam_t[-1]:
        raise ValueError(f"{imu_csv}: IMU spans [{imu_t[0]}, {imu_t[-1]}] ns, images span "
                         f"[{cam_t[0]}, {cam_t[-1]}] ns: no overlap")

    gt_path = groundtruth
    if gt_path is None:
        for cand in (mav0 / "state_groundtruth_estimate0" / "data.csv",
                     mav0 / "mocap0" / "data.csv"):
            if cand.is_file():
                gt_path = cand
                break
    gt = None
    if gt_path is not None:
        gt = read_groundtruth_csv(Path(gt_path))
        if not gt.covers(cam_t).any():
            raise ValueError(
                f"{gt_path}: ground truth spans [{gt.t_ns[0]}, {gt.t_ns[-1]}] ns but the images "
                f"span [{cam_t[0]}, {cam_t[-1]}] ns: no overlap"
            )
    seq_name = name or str(meta.get("sequence", root.name))
    return Sequence(
        name=seq_name, root=root, kind=kind, cam_t_ns=cam_t, left_files=lf, right_files=rf,
        imu_t_ns=imu_t, imu_gyro=imu_v[:, 0:3].copy(), imu_acc=imu_v[:, 3:6].copy(),
        groundtruth=gt, calib=calib, family=fam, meta=meta,
    )


def check_images(seq: Sequence) -> int:
    """Decode every image of `seq` (raises ValueError naming the first bad one); returns count."""
    for i in range(len(seq)):
        seq.load_stereo(i)
    return 2 * len(seq)
