"""Shared fixtures for the evaluation tests: real EuRoC ground truth and perturbed estimates."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from adaptslam.paths import shared_root
from evaluation.ate import PoseArrays, quat_to_rot, rot_to_quat


def euroc_groundtruth(name: str = "V1_01_easy") -> PoseArrays:
    """The shared EuRoC ground-truth CSV (t ns, p, q_wxyz, ...) as PoseArrays (body in world)."""
    path = shared_root() / "datasets" / "groundtruth" / "euroc" / f"{name}.csv"
    a = np.loadtxt(path, delimiter=",", comments="#")
    return PoseArrays(a[:, 0].astype(np.int64) * 1e-9, a[:, 1:4].copy(), a[:, 4:8].copy())


def rot_z(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def transformed(traj: PoseArrays, R: np.ndarray, t: np.ndarray, scale: float = 1.0
                ) -> PoseArrays:
    """The same trajectory seen from another world frame: p' = s R p + t, R' = R R_wb."""
    p = (scale * (R @ traj.p.T)).T + t
    q = rot_to_quat(R[None] @ quat_to_rot(traj.q_wxyz))
    return PoseArrays(traj.t_s.copy(), p, q)


def perturbed_estimate(gt: PoseArrays, sigma_m: float, seed: int, dt_jitter_s: float = 0.004,
                       keep_every: int = 1) -> PoseArrays:
    """A fake 'estimate': subsampled gt, timestamps jittered, Gaussian position noise of
    `sigma_m` per axis, expressed in a rotated + shifted world frame."""
    rng = np.random.default_rng(seed)
    idx = np.arange(0, len(gt), keep_every)
    sub = gt.subset(idx)
    t = sub.t_s + rng.uniform(-dt_jitter_s, dt_jitter_s, len(sub))
    p = sub.p + rng.normal(0.0, sigma_m, sub.p.shape)
    noisy = PoseArrays(t, p, sub.q_wxyz.copy())
    return transformed(noisy, rot_z(37.0), np.array([1.5, -2.0, 0.3]))


def write_euroc_like_run(run_dir: Path, gt: PoseArrays, sigma_m: float, seed: int) -> None:
    """A device-like output folder: trajectory.txt (TUM) + summary.json."""
    import json

    from evaluation.ate import write_tum

    run_dir.mkdir(parents=True, exist_ok=True)
    est = perturbed_estimate(gt, sigma_m, seed)
    write_tum(run_dir / "trajectory.txt", est)
    (run_dir / "summary.json").write_text(json.dumps({
        "sequence": "V101", "policy": "adaptslam", "mode": "stereo", "trace": "foot1",
        "scale": 1.0, "seed": seed, "frames": len(est), "status": "complete",
        # the device's own percentiles (device/run.py summary layout)
        "latency_ms": {"tracking": {"n": len(est), "mean": 30.0, "std": 5.0, "p50": 29.0,
                                    "p90": 36.0, "p99": 45.0, "max": 60.0}},
        "local_mapping": {"selection_ms": {"n": 40, "mean": 3.0, "std": 1.0},
                          "ba_ms": {"n": 40, "mean": 150.0, "std": 40.0}},
    }))


def free_tcp_port() -> int:
    """A currently free TCP port on 127.0.0.1."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
