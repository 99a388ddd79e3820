"""Figures of the edge's IMU factors (edge.vi_graph). `python -m experiments.edge_vi_bench`.

All on the real V1_01 IMU stream and ground truth (shared datasets), keyframes every
`--step` camera frames (20 Hz), no image features (the edge is fed poses, covisibility and IMU
deltas through the real wire encoding and the EdgeService's DeviceMap):
- gap: relative-pose error across a covisibility gap — no covisibility across the gap keyframe,
  the device's poses after it shifted by 5° yaw and 0.39 m (a re-initialised tracker) — with
  and without IMU factors, at several places of the sequence;
- timing: insert + one iSAM2 update per keyframe over a long run (device poses = ground truth
  with a random-walk drift), VI graph vs the stereo GlobalPoseGraph: wall and CPU ms per
  update (median, p95, max) and the keyframe-position error after a final 5 iterations;
- bias: error of preintegration_of's first-order bias correction (synthetic bias Jacobians)
  against re-preintegrating the real samples at the new bias;
- bytes: what the ImuCalib block adds to a keyframe message.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np

ERR_YAW_RAD, ERR_T = 0.0873, np.array([0.3, -0.2, 0.1])


def load_v101() -> SimpleNamespace:
    """Real V1_01 IMU (200 Hz) and ground truth (20 Hz, body pose, velocity, biases)."""
    from adaptslam.paths import shared_root

    root = shared_root()
    imu = np.loadtxt(root / "datasets/imu/euroc/V101_imu.txt", delimiter=",", comments="#")
    gt = np.loadtxt(root / "datasets/groundtruth/euroc/V1_01_easy.csv", delimiter=",",
                    comments="#")
    return SimpleNamespace(t=imu[:, 0].astype(np.int64), gyro=imu[:, 1:4], acc=imu[:, 4:7],
                           gt=gt)


def calibration() -> tuple[Any, Any, Any]:
    """(CameraInfo with ImuCalib, CameraInfo without, ImuNoiseParams) of euroc-micro."""
    from device.upload_message import CameraInfo, imu_calib
    from sequences import load_sequence
    from slam.imu import ImuNoiseParams

    seq = load_sequence("euroc-micro")
    r, n = seq.calib.rectify(), seq.calib.imu
    noise = ImuNoiseParams(n.gyro_noise, n.acc_noise, n.gyro_walk, n.acc_walk)
    cam = CameraInfo(r.fx, r.fy, r.cx, r.cy, r.baseline_m, seq.calib.width, seq.calib.height)
    return replace(cam, imu=imu_calib(r.T_B_C0rect, noise)), cam, noise


def keyframes(d: SimpleNamespace, T_B_C: np.ndarray, noise: Any, start: int, n: int,
              step: int, gap: int | None = None, drift: tuple[float, float] = (0.0, 0.0),
              seed: int = 0) -> list[SimpleNamespace]:
    """Device keyframes: ground-truth camera poses (× a random-walk drift of σ drift[0] m,
    drift[1] rad per keyframe; × the rigid error from `gap` on), covisibility to the 3
    previous keyframes (none across `gap`), the device's own preintegration to the previous
    keyframe (bias = ground truth at `start`)."""
    from slam.camera import quat_wxyz_to_rotation, so3_exp
    from slam.imu import make_params, preintegrate

    rng = np.random.default_rng(seed)
    gt, rows = d.gt, [start + step * j for j in range(n)]
    b = gt[rows[0], 11:17]
    bias = np.r_[b[3:6], b[0:3]]
    err = np.eye(4)
    c, s = np.cos(ERR_YAW_RAD), np.sin(ERR_YAW_RAD)
    err[:2, :2], err[:3, 3] = [[c, -s], [s, c]], ERR_T
    D = np.eye(4)
    out = []
    for j, i in enumerate(rows):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = quat_wxyz_to_rotation(gt[i, 4:8]), gt[i, 1:4]
        T_c = T @ T_B_C
        if j and (drift[0] > 0 or drift[1] > 0):
            step_T = np.eye(4)
            step_T[:3, :3] = so3_exp(rng.normal(0, drift[1], 3))
            step_T[:3, 3] = rng.normal(0, drift[0], 3)
            D = D @ step_T
        dev = D @ T_c
        if gap is not None and j >= gap:
            dev = err @ dev
        pim = preintegrate(make_params(noise), d.t, d.gyro, d.acc, int(gt[rows[j - 1], 0]),
                           int(gt[i, 0]), bias) if j else None
        covis = {k: 100 - 20 * (j - k - 1) for k in range(max(0, j - 3), j)
                 if gap is None or not k < gap <= j}
        out.append(SimpleNamespace(
            id=j, t_ns=int(gt[i, 0]), T_w_c=dev, T_gt=T_c,
            keypoints=np.zeros((0, 2), np.float32), descriptors=np.zeros((0, 32), np.uint8),
            depth=np.zeros(0, np.float32), preint=pim, prev_kf_id=j - 1 if j else None,
            extra={"covis": covis}))
    return out


def feed(kfs: list[SimpleNamespace], cam: Any) -> tuple[Any, list[float], list[float]]:
    """DeviceMap fed the encoded uploads; (map, wall ms, cpu ms per insert + update)."""
    from device.upload_message import keyframe_message
    from edge.global_map import DeviceMap, MapParams
    from wire.schemas import decode, encode

    m = DeviceMap("dev0", MapParams(detect_loops=False))
    wall, cpu = [], []
    for k in kfs:
        msg = decode(encode(keyframe_message(k, k.extra["covis"], cam, "dev0")))
        t0, c0 = time.perf_counter(), time.process_time()
        m.insert(msg)
        m.optimise(1)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    m.optimise(5)
    return m, wall, cpu


def rel_err(kfs: list[SimpleNamespace], P: dict[int, np.ndarray], a: int, b: int
            ) -> tuple[float, float]:
    """(cm, deg) error of the estimated relative pose a→b against ground truth."""
    from slam.camera import so3_log

    D = np.linalg.inv(np.linalg.inv(kfs[a].T_gt) @ kfs[b].T_gt) @ np.linalg.inv(P[a]) @ P[b]
    return (float(np.linalg.norm(D[:3, 3]) * 100),
            float(np.degrees(np.linalg.norm(so3_log(D[:3, :3])))))


def _loadavg() -> list[str]:
    with open("/proc/loadavg") as f:
        return f.read().split()[:3]


def _stats(v: list[float]) -> dict[str, float]:
    a = np.asarray(v)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)),
            "max": float(a.max()), "sum": float(a.sum())}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Measure everything (see module doc); returns a JSON-able dict."""
    import gtsam

    from device.upload_message import keyframe_message
    from edge.vi_graph import preintegration_of
    from slam.imu import make_params, preintegrate
    from wire.schemas import decode, encode

    d = load_v101()
    cam_vi, cam_st, noise = calibration()
    T_B_C = cam_vi.imu.T_b_c
    out: dict[str, Any] = {"loadavg_start": _loadavg()}
    gap, n = 10, 21
    rows = []
    for start in args.starts:
        kfs = keyframes(d, T_B_C, noise, start, n, args.step, gap=gap)
        r: dict[str, Any] = {"start_row": start, "moved_cm": float(np.linalg.norm(
            kfs[gap].T_gt[:3, 3] - kfs[gap - 1].T_gt[:3, 3]) * 100)}
        for name, cam in (("imu", cam_vi), ("no_imu", cam_st)):
            m, _, _ = feed(kfs, cam)
            P = m.graph.poses()
            r[f"{name}_gap_cm_deg"] = rel_err(kfs, P, gap - 1, gap)
            r[f"{name}_other_pairs_max_cm"] = max(rel_err(kfs, P, j - 1, j)[0]
                                                  for j in range(1, n) if j != gap)
        rows.append(r)
    out["gap"] = {"keyframe_period_s": args.step / 20, "rows": rows}

    kfs = keyframes(d, T_B_C, noise, args.long_start, args.long_n, args.step,
                    drift=(args.drift_m, args.drift_rad))
    timing: dict[str, Any] = {"keyframes": args.long_n, "drift_per_kf": [args.drift_m,
                                                                          args.drift_rad]}
    for name, cam in (("imu", cam_vi), ("no_imu", cam_st)):
        m, wall, cpu = feed(kfs, cam)
        P = m.graph.poses()
        pos = [float(np.linalg.norm(P[k.id][:3, 3] - k.T_gt[:3, 3])) for k in kfs]
        rel = [rel_err(kfs, P, j - 1, j)[0] for j in range(1, len(kfs))]
        timing[name] = {"wall_ms": _stats(wall), "cpu_ms": _stats(cpu),
                        "wall_ms_last50_median": float(np.median(wall[-50:])),
                        "pos_err_rms_cm": float(np.sqrt(np.mean(np.square(pos))) * 100),
                        "rel_err_consecutive_median_cm": float(np.median(rel)),
                        "imu_factors": m.imu_counts()[0]}
    dev_pos = [float(np.linalg.norm(k.T_w_c[:3, 3] - k.T_gt[:3, 3])) for k in kfs]
    timing["device_pos_err_rms_cm"] = float(np.sqrt(np.mean(np.square(dev_pos))) * 100)
    out["timing"] = timing

    bias_rows = []
    gt = d.gt
    for span in (args.step, 4 * args.step):
        for db in ((0.05, 0.0), (0.0, 0.005), (0.1, 0.01)):
            i0 = 900
            b = gt[i0, 11:17]
            b0 = np.r_[b[3:6], b[0:3]]
            t0, t1 = int(gt[i0, 0]), int(gt[i0 + span, 0])
            pim = preintegrate(make_params(noise), d.t, d.gyro, d.acc, t0, t1, b0)
            k = SimpleNamespace(id=1, t_ns=t1, T_w_c=np.eye(4), keypoints=np.zeros((0, 2)),
                                descriptors=np.zeros((0, 32), np.uint8), depth=np.zeros(0),
                                preint=pim, prev_kf_id=0)
            delta = decode(encode(keyframe_message(k, {}, cam_vi, "dev0"))).imu
            syn = preintegration_of(delta, cam_vi.imu.gravity_w)
            nb = b0 + np.r_[[db[0]] * 3, [db[1]] * 3]
            real = preintegrate(make_params(noise), d.t, d.gyro, d.acc, t0, t1, nb)
            s0 = gtsam.NavState(gtsam.Pose3(), gt[i0, 8:11])
            bb = gtsam.imuBias.ConstantBias(nb[:3], nb[3:])
            ps, pr, pl = syn.predict(s0, bb), real.predict(s0, bb), pim.predict(s0, bb)
            bias_rows.append({
                "dt_s": span / 20, "d_bias_acc": db[0], "d_bias_gyro": db[1],
                "synthetic_vs_real_pos_mm": float(np.linalg.norm(
                    ps.position() - pr.position()) * 1e3),
                "device_first_order_vs_real_pos_mm": float(np.linalg.norm(
                    pl.position() - pr.position()) * 1e3),
                "synthetic_vs_real_vel_mm_s": float(np.linalg.norm(
                    ps.velocity() - pr.velocity()) * 1e3),
                "synthetic_vs_real_rot_deg": float(np.degrees(np.linalg.norm(
                    gtsam.Rot3.Logmap(ps.attitude().between(pr.attitude())))))})
    out["bias_correction"] = bias_rows
    k = kfs[1]
    out["bytes"] = {
        "kf_with_imu_no_calib": len(encode(keyframe_message(k, {}, cam_st, "dev0"))),
        "kf_with_imu_and_calib": len(encode(keyframe_message(k, {}, cam_vi, "dev0")))}
    out["loadavg_end"] = _loadavg()
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step", type=int, default=5, help="camera frames per keyframe")
    ap.add_argument("--starts", type=int, nargs="+", default=[400, 900, 1500, 2200])
    ap.add_argument("--long-start", type=int, default=300)
    ap.add_argument("--long-n", type=int, default=400)
    ap.add_argument("--drift-m", type=float, default=0.002)
    ap.add_argument("--drift-rad", type=float, default=0.001)
    args = ap.parse_args(argv)
    print(json.dumps(run(args), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
