"""`adaptslam bench <name>`: benchmarks that print ratios measured within one run.

Each benchmark is a function `run(args) -> dict` in its package; `--json` prints the dict.
"""

from __future__ import annotations

import argparse
import importlib
import json

# benchmark name -> ("module", "function", "one-line help")
BENCHMARKS: dict[str, tuple[str, str, str]] = {
    "selection": ("slam.selection.bench", "run", "selection policies: time, reuse speed-up, gap"),
    "device": ("device.bench", "run", "tracking fps and local-map latency per policy"),
    "netem": ("netem.fidelity", "bench", "trace-shaping fidelity in network namespaces"),
    "evaluation": ("evaluation.bench", "run", "report time, .rrd size, ATE vs evo"),
    "sequences": ("sequences.bench", "run",
                  "renderer CPU ms per stereo frame, ORB density on renders vs real frames"),
    "edge": ("experiments.edge_bench", "run_bench",
             "keyframe message sizes, encode/decode time, link use under a binding budget"),
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark (prints measured ratios)",
                       description=__doc__)
    bsub = p.add_subparsers(dest="bench", metavar="<benchmark>")
    for name, (_mod, _fn, helptext) in BENCHMARKS.items():
        bp = bsub.add_parser(name, help=helptext, description=helptext)
        bp.add_argument("--json", action="store_true", help="print the result as JSON")
        bp.add_argument("--quick", action="store_true", help="smaller sizes (for CI)")
        if name == "selection":
            bp.add_argument("--graph", metavar="FILE", default=None,
                            help="recorded pose graph (JSON, see slam/selection/graphgen.py) "
                                 "instead of the generated run")
        bp.set_defaults(func=_run, bench_name=name)


def _run(args: argparse.Namespace) -> int:
    mod_name, fn_name, _ = BENCHMARKS[args.bench_name]
    fn = getattr(importlib.import_module(mod_name), fn_name)
    result = fn(args)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    return 0
