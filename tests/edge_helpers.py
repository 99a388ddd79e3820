"""Shared helpers of the EDGE tests: real keyframes from euroc-micro, free ports, processes.

Keyframes: every `step`-th stereo frame of euroc-micro, rectified, ORB (1000 features) with
stereo depth (slam.features / slam.stereo), pose = ground truth body pose × T_B_C0rect,
covisibility to the previous keyframes = number of mutual descriptor matches.
"""

from __future__ import annotations

import functools
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from wire.schemas import KeyframeUpload

ROOT = Path(__file__).resolve().parents[1]


def quat_wxyz_to_R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@functools.lru_cache(maxsize=4)
def micro_keyframes(step: int = 5, n_features: int = 1000) -> tuple[SimpleNamespace, ...]:
    """Device-side keyframe objects (slam.map.KeyFrame-like) from real euroc-micro frames."""
    import cv2

    from sequences import load_sequence
    from slam.camera import StereoCamera
    from slam.features import OrbExtractor
    from slam.stereo import match_stereo

    seq = load_sequence("euroc-micro")
    rect = seq.calib.rectify()
    cam = StereoCamera(rect.fx, rect.fy, rect.cx, rect.cy, rect.baseline_m,
                       seq.calib.width, seq.calib.height)
    orb = OrbExtractor(n_features=n_features)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    out: list[SimpleNamespace] = []
    for kid, i in enumerate(range(0, len(seq.cam_t_ns), step)):
        left, right = rect.remap(*seq.load_stereo(i))
        fl, fr = orb.extract_pair(left, right)
        st = match_stereo(fl, fr, cam, orb.scales, left, right)
        t = int(seq.cam_t_ns[i])
        p, q = seq.groundtruth.interpolate(np.array([t]))
        T_w_b = np.eye(4)
        T_w_b[:3, :3], T_w_b[:3, 3] = quat_wxyz_to_R(q[0]), p[0]
        covis = {}
        for prev in out[-3:]:
            ms = matcher.match(fl.descriptors, prev.descriptors)
            covis[prev.id] = int(sum(m.distance < 40 for m in ms))
        out.append(SimpleNamespace(
            id=kid, t_ns=t, T_w_c=T_w_b @ rect.T_B_C0rect, keypoints=fl.keypoints,
            descriptors=fl.descriptors, depth=st.depth, preint=None, prev_kf_id=None,
            extra={"covis": covis}, frame=i))
    return tuple(out)


def drift(T: np.ndarray, i: int) -> np.ndarray:
    """T with a growing odometry drift after i keyframes: 2 cm along x and 0.3° of yaw each."""
    a = np.deg2rad(0.3 * i)
    D = np.eye(4)
    D[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    D[:3, 3] = [0.02 * i, 0, 0]
    return D @ T


def micro_camera():
    """CameraInfo of euroc-micro's rectified left camera."""
    from device.upload_message import CameraInfo
    from sequences import load_sequence

    seq = load_sequence("euroc-micro")
    r = seq.calib.rectify()
    return CameraInfo(r.fx, r.fy, r.cx, r.cy, r.baseline_m, seq.calib.width, seq.calib.height)


def upload_messages(device_id: str = "dev0", step: int = 5) -> list[KeyframeUpload]:
    """KeyframeUpload messages for the micro keyframes."""
    from device.upload_message import keyframe_message

    cam = micro_camera()
    return [keyframe_message(k, k.extra["covis"], cam, device_id) for k in micro_keyframes(step)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_edge(port: int, store: Path, *extra: str) -> subprocess.Popen:
    """`adaptslam edge` as a real subprocess listening on loopback; waits until ready."""
    env = dict(os.environ)
    env.setdefault("ADAPTSLAM_SHARED", str(ROOT.parent / "shared"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "adaptslam.cli", "edge", "--listen", f"tcp/127.0.0.1:{port}",
         "--store", str(store), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
    assert proc.stdout is not None
    deadline = time.time() + 30
    while time.time() < deadline:
        line = proc.stdout.readline()
        if "edge ready" in line:
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"edge exited early: {line}{proc.stdout.read()}")
    proc.kill()
    raise RuntimeError("edge did not become ready in 30 s")


def edge_stats(session, timeout_s: float = 3.0) -> dict:
    """Counters of a running edge (control/edge/stats)."""
    from wire import keys
    from wire.session import query_msgpack

    deadline = time.time() + timeout_s
    while time.time() < deadline:
        rep = query_msgpack(session, keys.EDGE_STATS, 1.0)
        if rep is not None:
            return rep
        time.sleep(0.1)
    raise TimeoutError("no reply from control/edge/stats")
