"""Measured figures of the offload path (issue 5 targets). `python -m experiments.edge_bench`.

- keyframe message size distribution: real ORB (n features) + stereo depth on euroc-micro
  frames, with and without the IMU block;
- encode / decode time per keyframe message;
- link use with `--budget oracle` and a binding budget: the in-process loop on a foot1 link
  (share chosen so that D < the keyframe bytes produced), Σ sent / Σ D over binding windows;
  the same with `--budget estimated`;
- uploader CPU cost per keyframe (on_keyframe + its share of windows: selection + encoding).
"""

from __future__ import annotations

import argparse
import json
import time
from types import SimpleNamespace
from typing import Any

import numpy as np


def micro_keyframes(step: int = 5, n_features: int = 1000) -> tuple[list[Any], Any]:
    """Real keyframe objects from euroc-micro (ORB + stereo depth, ground-truth poses)."""
    import cv2

    from device.upload_message import CameraInfo
    from sequences import load_sequence
    from slam.camera import StereoCamera
    from slam.features import OrbExtractor
    from slam.stereo import match_stereo

    seq = load_sequence("euroc-micro")
    rect = seq.calib.rectify()
    cam = StereoCamera(rect.fx, rect.fy, rect.cx, rect.cy, rect.baseline_m,
                       seq.calib.width, seq.calib.height)
    orb = OrbExtractor(n_features=n_features)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    out: list[Any] = []
    for kid, i in enumerate(range(0, len(seq.cam_t_ns), step)):
        left, right = rect.remap(*seq.load_stereo(i))
        fl, fr = orb.extract_pair(left, right)
        depth = match_stereo(fl, fr, cam, orb.scales, left, right).depth
        t = int(seq.cam_t_ns[i])
        p, q = seq.groundtruth.interpolate(np.array([t]))
        w, x, y, z = q[0] / np.linalg.norm(q[0])
        T_w_b = np.eye(4)
        T_w_b[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
        T_w_b[:3, 3] = p[0]
        covis = {prev.id: int(sum(m.distance < 40 for m in bf.match(fl.descriptors,
                                                                     prev.descriptors)))
                 for prev in out[-3:]}
        out.append(SimpleNamespace(id=kid, t_ns=t, T_w_c=T_w_b @ rect.T_B_C0rect,
                                   keypoints=fl.keypoints, descriptors=fl.descriptors,
                                   depth=depth, preint=None, prev_kf_id=None,
                                   extra={"covis": covis}))
    info = CameraInfo(rect.fx, rect.fy, rect.cx, rect.cy, rect.baseline_m, seq.calib.width,
                      seq.calib.height)
    return out, info


def laps(kfs: list[Any], n: int) -> list[Any]:
    """The keyframes replayed n times with fresh ids (a longer run from real features)."""
    m = len(kfs)
    out = []
    for lap in range(n):
        for k in kfs:
            covis = {a + lap * m: w for a, w in k.extra["covis"].items()}
            if lap and k.id == 0:      # the next lap continues from the previous one
                covis[lap * m - 1] = 300
            out.append(SimpleNamespace(**{**vars(k), "id": k.id + lap * m,
                                          "extra": {"covis": covis}}))
    return out


def _dist(v: list[int]) -> dict[str, float]:
    a = np.asarray(v, float)
    return {"n": int(a.size), "min": float(a.min()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything (see module doc); returns a JSON-able dict."""
    from device.upload_message import keyframe_message
    from experiments.inproc_edge import InProcEdgeLink
    from traces import load_trace
    from wire.schemas import ImuDelta, decode, encode

    kfs, cam = micro_keyframes(n_features=args.features)
    msgs = [keyframe_message(k, k.extra["covis"], cam, "dev0") for k in kfs]
    sizes = [len(encode(m)) for m in msgs]
    imu = ImuDelta(0, 0.25, np.eye(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                   np.eye(9))
    sizes_imu = []
    for m in msgs:
        m.imu = imu
        sizes_imu.append(len(encode(m)))
        m.imu = None
    t0 = time.perf_counter()
    blobs = [encode(m) for m in msgs for _ in range(10)]
    t_enc = (time.perf_counter() - t0) / len(blobs) * 1e3
    t0 = time.perf_counter()
    for b in blobs:
        decode(b)
    t_dec = (time.perf_counter() - t0) / len(blobs) * 1e3
    out: dict[str, Any] = {
        "features": args.features,
        "kf_bytes": _dist(sizes), "kf_bytes_with_imu": _dist(sizes_imu),
        "kf_target_bytes": 40 * 1024, "kf_size_ok": max(sizes_imu) <= 40 * 1024,
        "features_with_depth": _dist([int(np.isfinite(k.depth).sum()) for k in kfs]),
        "encode_ms": t_enc, "decode_ms": t_dec,
    }
    long = laps(kfs, args.laps)
    trace = load_trace("foot1")
    for budget in ("oracle", "estimated"):
        link = InProcEdgeLink(cam, up=trace, down=trace, share=args.share, budget=budget,
                              window_s=1.0)
        t, cpu = 0.0, 0.0
        for k in long:
            c0 = time.process_time()
            link.uploader.on_keyframe(k)
            cpu += time.process_time() - c0
            for _ in range(2):
                t += args.kf_period / 2
                link.link.advance(t)
                link.edge.tick(t)
                c1 = time.process_time()
                link.uploader.tick(t)
                cpu += time.process_time() - c1
        link.drain(t + 60.0)
        s = link.uploader.summary()
        out[f"link_{budget}"] = {
            "trace": "foot1", "share": args.share, "keyframes": len(long),
            "kf_period_s": args.kf_period, "link_use_binding": s["link_use"],
            "uploaded": s["uploaded"], "resent": s["resent"],
            "binding_windows": sum(1 for _, d, _, c in link.uploader.stats.windows if c > d),
            "uploader_cpu_ms_per_kf": cpu / len(long) * 1e3,
            "edge_loops": link.edge.snapshot()["loops"],
            "rate_estimate_Bps": s["rate_estimate_Bps"],
            "mean_D_bytes": float(np.mean([d for _, d, _, _ in link.uploader.stats.windows])),
        }
    out["link_use_ok"] = (out["link_oracle"]["link_use_binding"] or 0) >= 0.9
    return out


def run_bench(args: argparse.Namespace) -> dict[str, Any]:
    """`adaptslam bench edge [--quick] [--json]`: run() with the defaults (2 laps if quick)."""
    ns = argparse.Namespace(features=1000, laps=2 if getattr(args, "quick", False) else 4,
                            share=0.02, kf_period=0.1)
    res = run(ns)
    if not getattr(args, "json", False):
        kb, lo = res["kf_bytes_with_imu"], res["link_oracle"]
        print(f"keyframe message (1000 features, with IMU): median {kb['median']:.0f} B, "
              f"max {kb['max']:.0f} B (target ≤ 40960: "
              f"{'met' if res['kf_size_ok'] else 'NOT met'})")
        print(f"encode {res['encode_ms']:.2f} ms, decode {res['decode_ms']:.2f} ms per message")
        print(f"link use, oracle budget binding: {lo['link_use_binding']:.3f} (target ≥ 0.9); "
              f"estimated: {res['link_estimated']['link_use_binding']:.3f}")
    return res


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="python -m experiments.edge_bench", description=__doc__)
    p.add_argument("--features", type=int, default=1000)
    p.add_argument("--laps", type=int, default=4, help="replays of the micro keyframes")
    p.add_argument("--share", type=float, default=0.02, help="SLAM share of foot1")
    p.add_argument("--kf-period", type=float, default=0.1, help="seconds between keyframes")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    res = run(args)
    print(json.dumps(res, indent=None if args.json else 2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
