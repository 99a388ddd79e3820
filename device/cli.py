"""`adaptslam run`: one device session (stereo or stereo-inertial SLAM on a sequence)."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

POLICIES = ("adaptslam", "random", "drop_oldest", "orbbuf", "bruteforce", "orbslam3")


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `run` subcommand."""
    p = sub.add_parser(
        "run", help="run the device SLAM on a sequence",
        description=(
            "Device SLAM: plays a sequence (real time or as fast as possible), tracks every "
            "frame (ORB stereo, local-map tracking), inserts keyframes, runs local mapping "
            "with the chosen local-map policy and GTSAM local BA, optionally offloads to an "
            "edge. Writes <out>/trajectory.txt (TUM, body frame, seconds) and "
            "<out>/summary.json (frames, tracked, lost, keyframes, fps, latency percentiles, "
            "ATE when ground truth exists)."))
    p.add_argument("--sequence", default=None, help="catalogue name or ASL folder "
                   "(default: run.sequence of the config, euroc-micro)")
    p.add_argument("--mode", choices=("stereo", "stereo-inertial"), default=None)
    p.add_argument("--policy", choices=POLICIES, default=None, help="local-map policy")
    p.add_argument("--edge", choices=("none", "inproc", "zenoh"), default=None,
                   help="none: alone; inproc: edge + trace link in this process; zenoh: "
                        "real Zenoh session (zenoh.data_connect/listen of the config)")
    p.add_argument("--realtime", action="store_true",
                   help="pace frames at camera rate × time scale; drop frames when late")
    p.add_argument("--time-scale", type=float, default=None, metavar="S",
                   help="playback speed factor for --realtime (= link.time_scale; S<1 slower)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="output folder (default results/runs/<sequence>-<mode>-<policy>-<time>)")
    p.add_argument("--config", type=Path, default=None, metavar="YAML")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set selection.H=3 (repeatable)")
    p.add_argument("--set-file", type=Path, default=None, metavar="FILE",
                   help="more overrides, one KEY=VALUE per line ('#' comments), applied after "
                   "--set (the compose testbed passes a sweep's overrides this way)")
    p.add_argument("--record-graph", type=Path, default=None, metavar="FILE",
                   help="write the pose graph (edge list + keyframe stream) as JSON")
    p.add_argument("--edge-store", type=Path, default=None, metavar="FILE",
                   help="with --edge inproc: keep the edge's SQLite store (every upload, loop "
                   "and map version) in FILE, for `adaptslam loop-replay`")
    p.add_argument("--inline-mapping", action="store_true",
                   help="run local mapping inline after each keyframe (deterministic)")
    p.add_argument("--json", action="store_true", help="print the whole summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.set_defaults(func=_main)


def read_set_file(path: Path) -> list[str]:
    """KEY=VALUE lines of an overrides file (blank lines and '#' comments skipped);
    ValueError naming the file and line for anything else."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ValueError(f"{path}: cannot read the overrides file ({e.strerror})") from None
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "=" not in line or not line.split("=", 1)[0].strip():
            raise ValueError(f"{path}:{n}: expected KEY=VALUE, got {line[:80]!r}")
        out.append(line)
    return out


def _overrides(args: argparse.Namespace) -> list[str]:
    o = list(args.set)
    if getattr(args, "set_file", None) is not None:
        o += read_set_file(args.set_file)
    for field, val in (("sequence", args.sequence), ("mode", args.mode),
                       ("policy", args.policy), ("edge", args.edge),
                       ("max_frames", args.max_frames)):
        if val is not None:
            o.append(f"run.{field}={val}")
    if args.realtime:
        o.append("run.realtime=true")
    if args.inline_mapping:
        o.append("run.local_mapping_thread=false")
    if args.time_scale is not None:
        o.append(f"link.time_scale={args.time_scale}")
    return o


def build_edge_link(cfg: Any, cam: Any, telemetry: Any, imu: Any = None,
                    edge_store: Path | None = None) -> tuple[Any, list[Any]]:
    """(EdgeLink or None, resources to close) for cfg.run.edge; `imu`: the ImuCalib that
    stereo-inertial uploads carry (device.uploader.imu_calib); `edge_store`: the in-process
    edge's store file (None: in memory)."""
    if edge_store is not None and cfg.run.edge != "inproc":
        raise ValueError(f"--edge-store needs run.edge=inproc (run.edge is {cfg.run.edge!r}; "
                         "a zenoh edge keeps its own store)")
    if cfg.run.edge == "none":
        return None, []
    if cfg.run.edge == "zenoh" and cfg.edge_map.overrides():
        raise ValueError(f"edge_map.{next(iter(cfg.edge_map.overrides()))} is set, but a zenoh "
                         "edge is its own service and keeps MapParams' defaults (edge_map.* "
                         "applies to --edge inproc only)")
    from device.upload_message import CameraInfo

    info = CameraInfo.from_camera(cam, imu if cfg.run.mode == "stereo-inertial" else None)
    if cfg.run.edge == "inproc":
        # the in-process edge lives in experiments/ (device and edge never import each other)
        from experiments.inproc_edge import InProcEdgeLink

        return InProcEdgeLink.from_config(cfg, info, telemetry=telemetry,
                                          store_path=edge_store), []
    from device.uploader import Uploader
    from wire.session import NetemCapacityOracle, open_session
    from wire.transport import ZenohEndpoint

    z = cfg.zenoh
    if not (z.data_connect or z.data_listen):
        raise ValueError("--edge zenoh needs zenoh.data_connect or zenoh.data_listen "
                         "(e.g. --set 'zenoh.data_connect=[tcp/10.0.0.2:7447]')")
    data = open_session(z.data_listen, z.data_connect)
    close = [data]
    oracle = None
    if z.mgmt_connect or z.mgmt_listen:
        mgmt = open_session(z.mgmt_listen, z.mgmt_connect)
        close.append(mgmt)
        oracle = NetemCapacityOracle(mgmt, "up").capacity_bps
    ep = ZenohEndpoint(data, oracle=oracle)
    close.insert(0, ep)
    up = Uploader(ep, info, device_id=z.device_id, window_s=cfg.upload.window_s,
                  share=cfg.link.share, budget=cfg.upload.budget,
                  policy_name=cfg.upload.policy, selection_cfg=cfg.selection,
                  inertial=cfg.run.mode == "stereo-inertial", telemetry=telemetry,
                  time_scale=cfg.link.time_scale,
                  kf_fraction=cfg.upload.kf_fraction,
                  candidate_horizon_s=cfg.upload.candidate_horizon_s)
    return up, close


def _global_map(link: Any, out: Path, T_B_C: Any, gt: Any, mode: str,
                summary: dict[str, Any]) -> None:
    """End of an edge run: the link writes the edge's global map (out/global_map.txt, Fig. 4)
    and its entry joins summary.json (`--edge inproc`; a zenoh run's map is taken from the edge
    store at evaluation, experiments.global_map_eval)."""
    from adaptslam.paths import atomic_write_text

    try:
        summary["global_map"] = link.write_global_map(out, T_B_C, gt, mode)
        if hasattr(link, "summary"):    # the uploads of the settling window count too
            summary["edge_link"] = link.summary()
    except Exception as e:  # the device run is complete: never lose it to this
        logging.getLogger(__name__).warning("global map not written: %s", e)
        summary["global_map"] = {"keyframes": 0, "ate_error": f"{type(e).__name__}: {e}"}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, default=float))


def _main(args: argparse.Namespace) -> int:
    from adaptslam.config import load_config
    from adaptslam.paths import results_root
    from device.run import camera_of, run_device
    from sequences import load_sequence

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = load_config(args.config, _overrides(args))
    seq = load_sequence(cfg.run.sequence)
    cam, rect = camera_of(seq)
    out = args.out or results_root() / "runs" / (
        f"{seq.name}-{cfg.run.mode}-{cfg.run.policy}-{time.strftime('%Y%m%d-%H%M%S')}")
    telemetry = None
    closers: list[Any] = []
    z = cfg.zenoh
    if z.mgmt_connect or z.mgmt_listen:
        from wire.session import open_session
        from wire.telemetry import ZenohTelemetrySink

        mg = open_session(z.mgmt_listen, z.mgmt_connect)
        closers.append(mg)
        telemetry = ZenohTelemetrySink(mg, "device", z.device_id)
    imu = None
    if cfg.run.mode == "stereo-inertial" and cfg.run.edge != "none":
        from device.upload_message import imu_calib
        from slam.imu import GRAVITY

        imu = imu_calib(rect.T_B_C0rect, seq.calib.imu, GRAVITY)
    link, more = build_edge_link(cfg, cam, telemetry, imu, args.edge_store)
    closers = more + closers
    try:
        summary = run_device(cfg, out, link, telemetry, sequence=seq,
                             record_graph=args.record_graph)
        if link is not None and hasattr(link, "write_global_map"):
            _global_map(link, out, rect.T_B_C0rect, seq.groundtruth, cfg.run.mode, summary)
    finally:
        if telemetry is not None:
            telemetry.linger()          # the run's end record leaves before the sessions close
        for c in [link, *closers]:
            if c is not None and hasattr(c, "close"):
                try:
                    c.close()
                except Exception as e:  # closing must not hide the run's result
                    logging.getLogger(__name__).warning("close failed: %s", e)
    if telemetry is not None:   # the evaluation logs how many it received
        print(f"telemetry: {telemetry.emitted} records published", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        ate = summary.get("ate", {}).get("rmse_m")
        gm = summary.get("global_map") or {}
        gm_ate = (gm.get("ate") or {}).get("rmse_m")
        gm_txt = "" if not gm else (f", edge global map {gm.get('keyframes', 0)} keyframes ATE "
                                    + ("n/a" if gm_ate is None else f"{gm_ate:.4f} m"))
        print(f"{summary['sequence']} {summary['mode']} policy={summary['policy']}: "
              f"{summary['tracked']}/{summary['frames']} frames tracked, "
              f"{summary['keyframes']} keyframes, {summary['fps']:.1f} fps, "
              f"ATE {'n/a' if ate is None else f'{ate:.4f} m'}{gm_txt} → {out}")
    return 0
