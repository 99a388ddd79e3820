"""The `adaptslam` command: one entry point, subcommands contributed by each package.

Each subcommand lives in its package as a module exposing `register(subparsers)`, which adds
an argparse parser and sets `func` (called with the parsed args; returns an exit code).
Modules are imported when the CLI starts, so they must keep heavy imports (cv2, gtsam,
zenoh, rerun) inside their functions: `adaptslam --help` must stay fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from adaptslam.config import ConfigError
from adaptslam.paths import DataNotFoundError

# The SLAM and selection maths work on small matrices (tens of rows), where a multi-threaded
# BLAS costs far more in thread hand-offs than it gains (measured ~10x slower upload selection
# on a loaded 2-core machine). Single-threaded unless the user says otherwise; set before
# numpy (adaptslam.config/paths do not import it) is first imported by any subcommand.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# subcommand name -> module with register(subparsers). Missing modules are skipped quietly
# only while the project is being built; every listed one should exist.
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "sequences.cli",
    "traces.cli",
    "device.cli",
    "edge.cli",
    "netem.cli",
    "evaluation.cli",
    "experiments.cli",
    "adaptslam.bench",
)


class UserError(Exception):
    """An error caused by the user's input; printed as one line, exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="adaptslam",
        description=(
            "Edge-assisted SLAM testbed reproducing AdaptSLAM (INFOCOM 2023). "
            "Run `adaptslam <command> --help` for each command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name in SUBCOMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name == name:
                continue
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse, dispatch, turn user errors into one clear line and exit code 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        return int(args.func(args) or 0)
    except (ConfigError, DataNotFoundError, UserError, ValueError, FileNotFoundError) as e:
        print(f"adaptslam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:         # `adaptslam sweep fig4 --dry-run | head`: the reader left
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
