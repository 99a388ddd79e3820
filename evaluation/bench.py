"""Evaluation benchmark: report time for one run, .rrd size of a 2-minute run, ATE vs evo.

`python -m evaluation.bench [--json] [--quick]` (or `run(args)` from `adaptslam bench`).
Inputs are the shared EuRoC V1_01_easy ground truth plus a synthetic 20 Hz telemetry stream
(evaluation.synthetic) with a camera image every second (random noise, i.e. incompressible:
the worst case for size) and 20 000 map points every 5 s decimated to 5 000.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.ate import PoseArrays, ate_rmse, quat_to_rot, rot_to_quat, write_tum


def _gt() -> PoseArrays:
    from evaluation.groundtruth import load_groundtruth

    return load_groundtruth("V101")


def _perturbed(gt: PoseArrays, sigma: float, seed: int, keep: int) -> PoseArrays:
    rng = np.random.default_rng(seed)
    idx = np.arange(0, len(gt), keep)
    c, s = np.cos(0.6), np.sin(0.6)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    p = (R @ (gt.p[idx] + rng.normal(0, sigma, (idx.size, 3))).T).T + np.array([1.0, -2.0, 0.5])
    q = rot_to_quat(R[None] @ quat_to_rot(gt.q_wxyz[idx]))
    t = gt.t_s[idx] + rng.uniform(-0.004, 0.004, idx.size)
    return PoseArrays(t, p, q)


def ate_vs_evo(gt: PoseArrays, tmp: Path, cases: int = 4) -> dict[str, float]:
    """Max |own - evo| of RMS ATE over perturbed trajectories: evo Python API (SE3 and Sim3)
    and the `evo_ape tum gt.txt est.txt -a` CLI."""
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    def evo_traj(t: PoseArrays) -> PoseTrajectory3D:
        return PoseTrajectory3D(positions_xyz=t.p, orientations_quat_wxyz=t.q_wxyz,
                                timestamps=t.t_s)

    api_diff, cli_diff = 0.0, 0.0
    write_tum(tmp / "gt.txt", gt)
    for i in range(cases):
        est = _perturbed(gt, 0.01 * (i + 1), seed=i, keep=1 + i % 3)
        for sim3 in (False, True):
            g, e = sync.associate_trajectories(evo_traj(gt), evo_traj(est), max_diff=0.01)
            e.align(g, correct_scale=sim3)
            ape = metrics.APE(metrics.PoseRelation.translation_part)
            ape.process_data((g, e))
            ref = ape.get_statistic(metrics.StatisticsType.rmse)
            mine = ate_rmse(gt, est, align="sim3" if sim3 else "se3")["rmse_m"]
            api_diff = max(api_diff, abs(mine - ref))
        write_tum(tmp / "est.txt", est)
        evo_ape = Path(sys.executable).with_name("evo_ape")
        subprocess.run([str(evo_ape), "tum", "gt.txt", "est.txt", "-a", "--no_warnings",
                        "--save_results", "res.zip"], cwd=tmp, check=True,
                       capture_output=True, timeout=120)
        with zipfile.ZipFile(tmp / "res.zip") as z:
            ref = json.loads(z.read("stats.json"))["rmse"]
        (tmp / "res.zip").unlink()
        mine = ate_rmse(tmp / "gt.txt", tmp / "est.txt")["rmse_m"]
        cli_diff = max(cli_diff, abs(mine - ref))
    return {"ate_vs_evo_api_max_abs_diff_m": api_diff, "ate_vs_evo_cli_max_abs_diff_m": cli_diff,
            "ate_vs_evo_cases": cases}


def rrd_size(gt: PoseArrays, path: Path, duration_s: float = 120.0) -> dict[str, float]:
    """Size of run.rrd for a `duration_s` run at 20 Hz with throttled images + map points."""
    from evaluation.rerun_log import RunRecorder
    from evaluation.synthetic import synthetic_telemetry

    recs = synthetic_telemetry(gt, duration_s=duration_s)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (480, 752), dtype=np.uint8)
    t0 = time.perf_counter()
    with RunRecorder(path, gt=gt) as rec:
        def extras(r: Any) -> None:
            f = int(r.payload["frame"])
            rec.log_image(f, r.wall_time_s, r.seq_time_s, img)
            if f % 100 == 0:
                rec.log_map_points(f, r.wall_time_s, rng.normal(0, 3, (20000, 3)))
        rec.log_records(recs, on_pose=extras)
    return {"rrd_duration_s": duration_s, "rrd_records": len(recs),
            "rrd_bytes": path.stat().st_size, "rrd_mb": path.stat().st_size / 1e6,
            "rrd_write_s": time.perf_counter() - t0}


def report_time(gt: PoseArrays, tmp: Path, duration_s: float = 120.0) -> dict[str, float]:
    """Seconds for write_run_report (ATE, metrics, store, 4 PNGs, report.md, run.rrd) of a
    device out dir with trajectory.txt + summary.json + telemetry.jsonl of `duration_s`."""
    from evaluation.metrics import write_jsonl
    from evaluation.report import write_run_report
    from evaluation.synthetic import synthetic_telemetry

    run = tmp / "run"
    run.mkdir(exist_ok=True)
    write_tum(run / "trajectory.txt", _perturbed(gt, 0.03, 9, 1))
    (run / "summary.json").write_text(json.dumps({"sequence": "V101", "policy": "adaptslam",
                                                  "mode": "stereo", "seed": 0}))
    write_jsonl(run / "telemetry.jsonl", synthetic_telemetry(gt, duration_s=duration_s))
    t0 = time.perf_counter()
    res = write_run_report(run, db=tmp / "r.sqlite", gt=gt)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run([str(Path(sys.executable).with_name("adaptslam")), "report", "--run-dir",
                    str(run), "--db", str(tmp / "r.sqlite"), "--out", str(tmp / "cold")],
                   check=True, capture_output=True, timeout=300)
    cold = time.perf_counter() - t0
    return {"report_s_in_process": warm, "report_s_cli_cold": cold,
            "report_ate_rmse_m": res["metrics"]["ate_rmse"][0]}


def run(args: argparse.Namespace | None = None) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    gt = _gt()
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out.update(ate_vs_evo(gt, tmp, cases=2 if quick else 4))
        out.update(rrd_size(gt, tmp / "bench.rrd", 30.0 if quick else 120.0))
        out.update(report_time(gt, tmp, 30.0 if quick else 120.0))
    out["targets"] = {"report_s < 10": out["report_s_cli_cold"] < 10,
                      "rrd_mb(2 min) < 200": out["rrd_mb"] < 200,
                      "ate_vs_evo < 1e-6": out["ate_vs_evo_cli_max_abs_diff_m"] < 1e-6}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.bench", description=__doc__)
    ap.add_argument("--json", action="store_true", help="print JSON")
    ap.add_argument("--quick", action="store_true", help="30 s stream, 2 ATE cases")
    args = ap.parse_args(argv)
    res = run(args)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            print(f"{k:34s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
