"""The ``slamperf`` command: one subcommand per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a thin wrapper over a plain Python function. Known errors
(:class:`~slamperf.errors.SlamperfError`) are printed as one line with exit code 2;
anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from slamperf import __version__
from slamperf.errors import SlamperfError

# Explicit registry of stage modules, in pipeline order. A stage that is not built
# yet is simply not listed.
STAGES: tuple[str, ...] = (
    "slamperf.synth.cli",
    "slamperf.slam.cli",
    "slamperf.labels.cli",
    "slamperf.learn.cli",
    "slamperf.tracking.cli",
    "slamperf.infer.cli",
    "slamperf.grid.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every registered stage's subcommand."""
    parser = argparse.ArgumentParser(
        prog="slamperf",
        description="Learn per-frame SLAM performance from raw sensor data.",
    )
    parser.add_argument("--version", action="version", version=f"slamperf {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in STAGES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        result = args.func(args)
    except SlamperfError as err:
        print(f"slamperf {args.command}: error: {err}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
