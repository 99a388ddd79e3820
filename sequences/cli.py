"""`adaptslam sequences list|info|download|render|imu-check` (heavy imports stay inside
handlers)."""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `sequences` command group."""
    p = subparsers.add_parser(
        "sequences", help="datasets: list, inspect, download (official) and render sequences",
        description=(
            "Stereo-inertial sequences in ASL/EuRoC layout. Catalogue: euroc-micro (shared, real), "
            "V101/V102/V103 (EuRoC Vicon room 1), room1/room6 (TUM-VI 512). A name resolves to "
            "a download under <cache>/datasets/<name>, the shared copy, or a render under "
            "<cache>/renders/<name>-<seed>; a path must be an ASL folder (containing mav0/)."
        ),
    )
    sub = p.add_subparsers(dest="seq_command", metavar="<action>")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])

    pl = sub.add_parser("list", help="catalogue names and which are available locally",
                        description="List the catalogue and whether each sequence is available "
                        "(downloaded, shared copy, rendered).")
    pl.add_argument("--json", action="store_true", help="print JSON instead of a table")
    pl.set_defaults(func=_list)

    pi = sub.add_parser("info", help="frames, duration, calibration of a sequence",
                        description="Load a sequence (catalogue name, render name or ASL path) "
                        "and print its summary: frames, duration, IMU samples, calibration, "
                        "ground-truth coverage.")
    pi.add_argument("name", help="catalogue name (e.g. euroc-micro, V102), render name or path")
    pi.add_argument("--json", action="store_true", help="print JSON")
    pi.add_argument("--check", action="store_true",
                    help="also decode every image (size/decode errors name the file)")
    pi.set_defaults(func=_info)

    pd = sub.add_parser("download", help="fetch + verify + extract an official archive",
                        description="Download the official archive (URL from the catalogue / "
                        "PROVENANCE.md) with resumable HTTP range requests, verify its size and "
                        "integrity (zip/tar listing; sha256 recorded in a sidecar on first "
                        "download, checked afterwards) and extract it to "
                        "<cache>/datasets/<name>. Fails with one line when offline.")
    pd.add_argument("name", help="V101, V102, V103, room1 or room6")
    pd.add_argument("--timeout", type=float, default=20.0, help="socket timeout, s (default 20)")
    pd.add_argument("--keep-archive", action="store_true", help="keep the archive after extraction")
    pd.add_argument("--url", default=None, help="mirror URL serving the same archive")
    pd.set_defaults(func=_download)

    pc = sub.add_parser("imu-check", help="how far the real IMU disagrees with the ground truth",
                        description="For each sequence: the accelerometer integrated twice over "
                        "windows of T s (GT attitude, constant bias, start velocity fitted) vs the "
                        "GT displacement, and the gyro integrated over T vs the GT rotation, each "
                        "against what the calibration's white-noise densities predict. The ratio "
                        "is how much a VI estimator on renders (which follow the GT exactly) "
                        "should inflate the densities (run.imu_noise_scale). Reads the IMU and GT "
                        "of the sequence load_sequence finds (a download or a render).")
    pc.add_argument("names", nargs="+", metavar="NAME", help="e.g. V101 V102 V103 room1 room6")
    pc.add_argument("--windows", type=float, nargs="+", default=None, metavar="T",
                    help="window lengths, s (default 0.3 0.5 1.0: keyframe intervals)")
    pc.set_defaults(func=_imu_check)

    pr = sub.add_parser("render", help="render a stereo sequence along the real trajectory",
                        description="Render stereo images at the real camera timestamps along the "
                        "real ground-truth trajectory, with the real calibration (intrinsics, "
                        "distortion — rendered through the distortion model — and T_BS), of a "
                        "textured room (8 x 8.5 x 3.5 m for EuRoC Vicon room 1, 7 x 5.8 x 3 m for "
                        "TUM-VI: estimates enclosing all ground truth with margin) with boxes; "
                        "writes ASL layout with the real IMU stream and ground truth. "
                        "Output: <cache>/renders/<name>-<seed>[-<profile>]"
                        "[-s<start>][-n<frames>], loadable by `sequences info`/load_sequence. "
                        "Deterministic per seed, parallel, cached (skipped if an identical "
                        "render exists), atomic (temp dir + rename).")
    pr.add_argument("name", help="V101, V102, V103, room1 or room6")
    pr.add_argument("--frames", type=int, default=None, help="render only the first N frames")
    pr.add_argument("--start", type=int, default=0,
                    help="first frame (index among frames covered by ground truth)")
    pr.add_argument("--out", default=None,
                    help="output folder (default <cache>/renders/<name>-<seed>[-s<start>]"
                    "[-n<frames>])")
    pr.add_argument("--seed", type=int, default=0, help="scene/texture seed (default 0)")
    pr.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
    pr.add_argument("--profile", default="clean", metavar="NAME",
                    help="image degradation profile (sequences.render.profile): clean (default; "
                    "1 grey level of noise) or degraded (half contrast, 3 grey levels of noise, "
                    "10 ms motion blur; 3× the render time). A non-clean render's folder is "
                    "<name>-<seed>-<profile>, used by naming it as the sequence "
                    "(e.g. V102-0-degraded); the catalogue name always means the clean render")
    pr.add_argument("--force", action="store_true", help="re-render even if cached")
    pr.add_argument("--no-progress", action="store_true", help="no progress bar")
    pr.set_defaults(func=_render)


def _list(args: argparse.Namespace) -> int:
    from sequences.catalogue import CATALOGUE
    from sequences.loader import available

    rows = [{**e.to_dict(), "available": available(e.name)} for e in CATALOGUE.values()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    print(f"{'name':<12} {'kind':<6} {'title':<24} available")
    for r in rows:
        avail = ", ".join(r["available"]) or "-"
        print(f"{r['name']:<12} {r['kind']:<6} {r['title'][:24]:<24} {avail}")
    return 0


def _info(args: argparse.Namespace) -> int:
    from sequences.asl import check_images
    from sequences.loader import load_sequence

    seq = load_sequence(args.name)
    s = seq.summary()
    if args.check:
        s["images_checked"] = check_images(seq)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    for k, v in s.items():
        print(f"{k:>24}: {v}")
    return 0


def _download(args: argparse.Namespace) -> int:
    from sequences.download import download_sequence

    path = download_sequence(args.name, timeout_s=args.timeout, keep_archive=args.keep_archive,
                             url=args.url)
    print(f"{args.name}: ready at {path}")
    return 0


def _render(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sequences.render.run import render_sequence

    summary = render_sequence(
        args.name, frames=args.frames, start=args.start, seed=args.seed,
        out=Path(args.out) if args.out else None, workers=args.workers, force=args.force,
        progress=not args.no_progress, profile=args.profile,
    )
    print(summary["line"])
    return 0


def _imu_check(args: argparse.Namespace) -> int:
    import numpy as np

    from sequences.imu_check import WINDOWS_S, check_imu, format_check
    from sequences.loader import load_sequence

    windows = tuple(args.windows) if args.windows else WINDOWS_S
    if any(not (w > 0) for w in windows):
        raise ValueError(f"--windows must be > 0 s, got {list(windows)}")
    acc_x, gyro_x = [], []
    for name in args.names:
        seq = load_sequence(name)
        gt = seq.groundtruth
        if gt is None:
            raise ValueError(f"sequence {name}: no ground truth to check the IMU against")
        n = seq.calib.imu
        c = check_imu(name, gt, seq.imu_t_ns, seq.imu_gyro, seq.imu_acc, n.gyro_noise,
                      n.acc_noise, windows)
        print("\n".join(format_check(c)) + "\n", flush=True)
        acc_x += [w.acc_ratio for w in c.windows]
        gyro_x += [w.gyro_ratio for w in c.windows]
    print(f"over {len(args.names)} sequence(s) and windows {list(windows)} s: the IMU disagrees "
          f"with the ground truth {np.min(acc_x):.1f}–{np.max(acc_x):.1f}× (median "
          f"{np.median(acc_x):.1f}×) more than the accelerometer density predicts, "
          f"{np.min(gyro_x):.1f}–{np.max(gyro_x):.1f}× (median {np.median(gyro_x):.1f}×) for "
          "the gyro")
    return 0
