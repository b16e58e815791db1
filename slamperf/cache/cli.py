"""CLI: ``slamperf cache build`` (thin wrapper over :func:`slamperf.cache.cache.build_cache`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from slamperf.cache.cache import Interpolation, PreprocessParams, build_cache, parse_size


def _cache_build(args: argparse.Namespace) -> int:
    params = PreprocessParams(parse_size(args.size), Interpolation(args.interpolation))
    builds = build_cache(Path(args.table), Path(args.out), params, args.workers)
    for b in builds:
        print(f"{b.sequence}: {b.decoded} decoded, {b.reused} reused -> {b.array}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``cache`` with its ``build`` subcommand."""
    c = subparsers.add_parser("cache", help="preprocessing cache of resized stereo pairs")
    csub = c.add_subparsers(dest="cache_command", required=True)
    b = csub.add_parser(
        "build",
        help="decode and resize every pair of a label table once (only changed frames again)",
    )
    b.add_argument("--table", required=True, help="label table (.parquet/.csv)")
    b.add_argument("--out", required=True, help="cache directory (one folder per sequence)")
    b.add_argument("--size", required=True, help="model input HEIGHTxWIDTH, e.g. 128x416")
    b.add_argument("--interpolation", choices=[i.value for i in Interpolation], default="area")
    b.add_argument("--workers", type=int, default=None, help="decoding threads")
    b.set_defaults(func=_cache_build)
