"""`adaptslam traces list|info|convert`: inspect and convert bandwidth traces."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from adaptslam.paths import atomic_write_text


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "traces", help="bandwidth traces: list, statistics, convert",
        description="Bandwidth traces (Ghent 4G logs foot1..foot8, Mahimahi, CSV t_s,mbps).",
    )
    tsub = p.add_subparsers(dest="traces_cmd", metavar="<action>")
    lp = tsub.add_parser("list", help="list catalogue traces",
                         description="List the catalogue traces with duration and mean rate.")
    lp.add_argument("--json", action="store_true", help="print JSON")
    lp.set_defaults(func=_list)

    ip = tsub.add_parser(
        "info", help="per-interval statistics of a trace",
        description="Statistics over the per-interval (per log line) rates, Mbit/s, as "
        "defined in shared/traces/ghent-4g/PROVENANCE.md.")
    ip.add_argument("name", help="catalogue name (foot1..foot8) or a trace file path")
    ip.add_argument("--json", action="store_true", help="print JSON")
    ip.add_argument("--granularity-ms", type=int, default=100,
                    help="Mahimahi input: aggregation bin, ms (default 100)")
    ip.set_defaults(func=_info)

    cp = tsub.add_parser(
        "convert", help="write a trace in another format",
        description="Convert a trace (optionally scaled) to Mahimahi format (one line per "
        "1500-byte delivery opportunity, ms) or CSV (t_s,mbps). Written atomically.")
    cp.add_argument("name", help="catalogue name or trace file path")
    cp.add_argument("--to", choices=["mahimahi", "csv"], required=True, help="output format")
    cp.add_argument("out", type=Path, help="output file")
    cp.add_argument("--scale", type=float, default=1.0, help="capacity × scale (default 1)")
    cp.add_argument("--time-scale", type=float, default=1.0,
                    help="time-scale s: stretch by 1/s, capacity × s (DESIGN §5)")
    cp.set_defaults(func=_convert)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _list(args: argparse.Namespace) -> int:
    from traces.catalogue import CATALOGUE, load_trace

    rows = []
    for name in CATALOGUE:
        s = load_trace(name).stats()
        rows.append({"name": name, "file": str(CATALOGUE[name]), **s})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'name':6} {'duration_s':>10} {'mean_mbps':>9} {'zeros':>5}  file")
        for r in rows:
            print(f"{r['name']:6} {r['duration_s']:10.3f} {r['mean_mbps']:9.2f} "
                  f"{r['zero_intervals']:5d}  {r['file']}")
    return 0


def _info(args: argparse.Namespace) -> int:
    from traces.catalogue import load_trace

    s = load_trace(args.name, granularity_ms=args.granularity_ms).stats()
    if args.json:
        print(json.dumps(s, indent=2))
    else:
        for k, v in s.items():
            print(f"{k:24} {v:.3f}" if isinstance(v, float) else f"{k:24} {v}")
    return 0


def _convert(args: argparse.Namespace) -> int:
    from traces.catalogue import load_trace
    from traces.readers import mahimahi_text

    t = load_trace(args.name).scaled(bandwidth=args.scale, time_scale=args.time_scale)
    if args.to == "mahimahi":
        text = mahimahi_text(t)
    else:
        rows = [f"{s:.6f},{b / 1e6:.6f}" for s, b in zip(t.starts_s, t.bps, strict=True)]
        text = "t_s,mbps\n" + "\n".join(rows) + "\n"
    atomic_write_text(args.out, text)
    print(f"wrote {args.out} ({args.to}, {t.duration_s:.3f} s)")
    return 0
