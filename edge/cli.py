"""`adaptslam edge`: the edge service (global map, loop closing, GTSAM optimisation, store)."""

from __future__ import annotations

import argparse
import json
import logging


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `edge` subcommand."""
    p = sub.add_parser(
        "edge", help="run the edge service on Zenoh",
        description=(
            "Edge service: receives keyframes from devices over Zenoh (slam/<dev>/kf/up), keeps "
            "a global map per device, detects loops (ORB retrieval + PnP RANSAC), optimises the "
            "pose graph with GTSAM iSAM2, persists everything in an append-only SQLite store "
            "and sends optimised poses back (slam/<dev>/map/down). Counters: query "
            "control/edge/stats."))
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="data-session listen endpoint (repeatable; default tcp/0.0.0.0:7447)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="data-session connect endpoint (repeatable)")
    p.add_argument("--mgmt-listen", action="append", default=[], metavar="ENDPOINT",
                   help="management-session listen endpoint (telemetry, stats)")
    p.add_argument("--mgmt-connect", action="append", default=[], metavar="ENDPOINT",
                   help="management-session connect endpoint (e.g. the collector)")
    p.add_argument("--store", default=None, metavar="PATH",
                   help="SQLite store; restarting with the same path resumes the map")
    p.add_argument("--device-timeout", type=float, default=30.0, metavar="S",
                   help="free a device's in-memory state after S seconds of silence")
    p.add_argument("--version-period", type=float, default=1.0, metavar="S",
                   help="publish a new map version at most every S seconds")
    p.add_argument("--no-loops", action="store_true", help="disable loop detection")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from edge.global_map import MapParams
    from edge.runner import RunnerConfig, run_edge
    from edge.service import EdgeParams

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.device_timeout <= 0 or args.version_period <= 0:
        raise ValueError("--device-timeout and --version-period must be > 0")
    cfg = RunnerConfig(
        listen=args.listen or ["tcp/0.0.0.0:7447"], connect=args.connect,
        mgmt_listen=args.mgmt_listen, mgmt_connect=args.mgmt_connect, store=args.store,
        params=EdgeParams(version_period_s=args.version_period,
                          device_timeout_s=args.device_timeout,
                          map=MapParams(detect_loops=not args.no_loops)))
    counters = run_edge(cfg)
    print(json.dumps(counters, default=str))
    return 0
