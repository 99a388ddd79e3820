"""`adaptslam netem run|fidelity`: the trace-driven router and its fidelity benchmark."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RUN_HELP = """Run the router in the current network namespace / container, between two existing
interfaces (it never creates namespaces). Uplink (device → edge) is shaped on --edge-if
egress with the --up trace, downlink on --dev-if egress with --down. Capacity applied =
trace × --link-scale; --time-scale s stretches the trace by 1/s and multiplies capacity by s
(DESIGN §5). Zero-capacity intervals are outages: nothing is delivered; the shaper's queue
is emptied and, on the NFQUEUE path, the delay stage holds arrivals in order up to the queue
limit (drops beyond it) and releases them when capacity returns (kernel-netem path: arrivals
are dropped). Delay/loss: kernel netem if the kernel has it, else a user-space NFQUEUE stage
plus iptables random loss (printed at start-up). Per-interval records: --interval-log and
Zenoh telemetry (--mgmt-listen/--mgmt-connect). Stop with Ctrl-C/SIGTERM."""


def _add_link_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--link-scale", type=float, default=1.0,
                   help="share of the trace capacity applied (default 1)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="time-scale s (s<1: stretch by 1/s, capacity × s)")
    p.add_argument("--offset-s", type=float, default=0.0, help="start offset into the trace, s")
    p.add_argument("--delay-ms", type=float, default=20.0, help="one-way delay each way, ms")
    p.add_argument("--loss", type=float, default=0.0, help="random loss probability [0, 1)")
    p.add_argument("--queue-ms", type=float, default=200.0,
                   help="droptail queue length in ms at the current rate (default 200)")
    p.add_argument("--queue-bytes", type=int, default=None,
                   help="fixed droptail queue length in bytes (overrides --queue-ms)")
    p.add_argument("--force-nfqueue", action="store_true",
                   help="use the NFQUEUE delay stage even where kernel netem exists")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("netem", help="trace-driven router (tc HTB + delay stage), fidelity",
                       description="Trace-driven network emulation between device and edge.")
    nsub = p.add_subparsers(dest="netem_cmd", metavar="<action>")
    r = nsub.add_parser("run", help="run the router between two interfaces", description=RUN_HELP,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("--up", required=True, help="uplink trace (catalogue name or file)")
    r.add_argument("--down", required=True, help="downlink trace (catalogue name or file)")
    r.add_argument("--dev-if", required=True, help="interface towards the device")
    r.add_argument("--edge-if", required=True, help="interface towards the edge")
    r.add_argument("--dev-addr", help="CIDR to assign to --dev-if (optional)")
    r.add_argument("--edge-addr", help="CIDR to assign to --edge-if (optional)")
    _add_link_args(r)
    r.add_argument("--no-loop", action="store_true",
                   help="do not loop the traces (after the end: outage)")
    r.add_argument("--duration", type=float, default=None, help="stop after this many s")
    r.add_argument("--paused", action="store_true", help="start paused (control: start)")
    r.add_argument("--interval-log", type=Path, default=None,
                   help="append one JSON line per trace interval and direction here")
    r.add_argument("--mgmt-listen", action="append", default=[],
                   help="Zenoh endpoint on the management network, e.g. tcp/10.0.9.2:7448")
    r.add_argument("--mgmt-connect", action="append", default=[],
                   help="Zenoh endpoint to connect to (management network)")
    r.add_argument("--device-id", default="dev0", help="device id in telemetry keys")
    r.add_argument("--queue-num", type=int, default=7100,
                   help="NFQUEUE numbers N (up) and N+1 (down)")
    r.set_defaults(func=_run)

    f = nsub.add_parser(
        "fidelity", help="measure shaping fidelity in three network namespaces",
        description="Build sender/router/receiver namespaces with veth, run the router, "
        "saturate it with one bulk TCP flow (and Zenoh BLOCK publishing with --zenoh), "
        "compare delivered bytes per trace interval (router egress interface counters) with "
        "the trace, and measure the one-way delay. Needs root.")
    f.add_argument("--trace", default="foot1", help="trace (default foot1)")
    f.add_argument("--duration", type=float, default=30.0, help="seconds of bulk TCP")
    f.add_argument("--json", action="store_true", help="print JSON")
    f.add_argument("--zenoh", action="store_true", help="also run the Zenoh BLOCK phase")
    f.add_argument("--zenoh-duration", type=float, default=12.0, help="s of Zenoh publishing")
    f.add_argument("--msg-bytes", type=int, default=40_000, help="Zenoh message size")
    f.add_argument("--no-cpu-peak", action="store_true",
                   help="skip the short run at the trace's peak that measures router CPU")
    _add_link_args(f)
    f.set_defaults(func=_fidelity)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def load_link_trace(name: str, time_scale: float, offset_s: float, loop: bool = True):
    """Trace as the router applies it: time-scaled, offset, looped (share applied later)."""
    from traces import load_trace

    return load_trace(name).scaled(time_scale=time_scale, offset_s=offset_s, loop=loop)


def _run(args: argparse.Namespace) -> int:
    from netem.router import RouterSettings, run_router
    from netem.tc import run

    if not (0 <= args.loss < 1):
        raise ValueError(f"--loss must be in [0, 1), got {args.loss}")
    if args.link_scale <= 0 or args.time_scale <= 0:
        raise ValueError("--link-scale and --time-scale must be > 0")
    up = load_link_trace(args.up, args.time_scale, args.offset_s, not args.no_loop)
    down = load_link_trace(args.down, args.time_scale, args.offset_s, not args.no_loop)
    for dev, addr in ((args.dev_if, args.dev_addr), (args.edge_if, args.edge_addr)):
        if addr:
            run(["ip", "addr", "replace", addr, "dev", dev])
        if addr or Path(f"/sys/class/net/{dev}").exists():
            run(["ip", "link", "set", dev, "up"], check=False)
    s = RouterSettings(
        dev_if=args.dev_if, edge_if=args.edge_if, up=up, down=down, share=args.link_scale,
        delay_ms=args.delay_ms, loss=args.loss, queue_ms=args.queue_ms,
        queue_bytes=args.queue_bytes, duration_s=args.duration, start_paused=args.paused,
        interval_log=args.interval_log, mgmt_listen=args.mgmt_listen,
        mgmt_connect=args.mgmt_connect, device_id=args.device_id, queue_num=args.queue_num,
        force_path="nfqueue" if args.force_nfqueue else None)
    return run_router(s)


def _fidelity(args: argparse.Namespace) -> int:
    from netem.fidelity import format_table, run_fidelity

    res = run_fidelity(args)
    print(json.dumps(res, indent=2, sort_keys=True) if args.json else format_table(res))
    return 0
