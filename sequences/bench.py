"""`adaptslam bench sequences`: renderer CPU cost per stereo frame and ORB density/spread on
rendered vs real (euroc-micro) frames. CPU time (process_time, cv2 single-threaded) is
reported besides wall time because the wall rate depends on how busy the machine is."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def _orb(img: np.ndarray, n_features: int) -> tuple[int, int, int]:
    """(ORB keypoints with ORB-SLAM3 settings, all FAST-20 corners, 8x6 cells with >= 5)."""
    import cv2

    n = len(cv2.ORB_create(n_features, 1.2, 8, fastThreshold=20).detect(img, None))
    every = cv2.ORB_create(50000, 1.2, 8, fastThreshold=20).detect(img, None)
    pts = np.array([k.pt for k in every]).reshape(-1, 2)
    h, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=[8, 6],
                             range=[[0, img.shape[1]], [0, img.shape[0]]])
    return n, len(every), int((h >= 5).sum())


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure; returns a JSON-friendly dict (also printed as a table without --json)."""
    import cv2

    from adaptslam.paths import shared_root
    from sequences.loader import load_sequence
    from sequences.render.renderer import Renderer
    from sequences.render.run import _png_params

    quick = bool(getattr(args, "quick", False))
    n = 4 if quick else 16
    prev = cv2.getNumThreads()
    cv2.setNumThreads(1)
    out: dict[str, Any] = {}
    try:
        for name in ("V102", "room1"):
            t0 = time.perf_counter()
            r = Renderer.for_sequence(name, 0, shared_root(), start=300, frames=n * 20)
            setup = time.perf_counter() - t0
            cpu0, w0 = time.process_time(), time.perf_counter()
            imgs = []
            for i in range(0, n * 20, 20):
                left, right, _, _ = r.render(i)
                for img in (left, right):
                    cv2.imencode(".png", img, _png_params())
                imgs.append(left)
            cpu = (time.process_time() - cpu0) / n
            wall = (time.perf_counter() - w0) / n
            orb = np.array([_orb(im, r.calib.orb.n_features) for im in imgs])
            out[name] = {
                "setup_s": setup, "cpu_ms_per_stereo_frame": 1e3 * cpu,
                "wall_ms_per_stereo_frame": 1e3 * wall,
                "frames_per_s_2_idle_cores_from_cpu": 2.0 / cpu,
                "orb_min": int(orb[:, 0].min()),
                "fast20_corners_median": float(np.median(orb[:, 1])),
                "cells_8x6_with_5_corners_min": int(orb[:, 2].min()),
            }
        micro = load_sequence("euroc-micro")
        orb = np.array([_orb(micro.load_stereo(i)[0], micro.calib.orb.n_features)
                        for i in range(0, len(micro), max(1, len(micro) // n))])
        out["euroc-micro (real)"] = {
            "orb_min": int(orb[:, 0].min()), "fast20_corners_median": float(np.median(orb[:, 1])),
            "cells_8x6_with_5_corners_min": int(orb[:, 2].min()),
        }
    finally:
        cv2.setNumThreads(prev)
    if not getattr(args, "json", False):
        for k, v in out.items():
            print(f"{k:>20}: " + ", ".join(f"{a}={b:.4g}" if isinstance(b, float) else f"{a}={b}"
                                           for a, b in v.items()))
    return out
