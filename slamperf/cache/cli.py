"""CLI: ``slamperf cache build`` (thin wrapper over :func:`slamperf.cache.cache.build_cache`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from slamperf.cache.cache import (
    CacheInput,
    Interpolation,
    LidarParams,
    PreprocessParams,
    build_cache,
    parse_size,
)
from slamperf.cache.range_image import RangeImageParams

#: ``--input`` -> what is cached; ``stereo+lidar`` models read one cache of each
INPUTS = ("stereo", "lidar")
#: range-image keys with a flag each (``--fov-up``, ...); unset ones take the schema's
#: defaults (``train.schema.json#/$defs/range_image``)
PROJECTION_FLAGS = ("fov_up", "fov_down", "min_range", "max_range")


def params_from_args(args: argparse.Namespace) -> CacheInput:
    """The cache's parameters: stereo resize, or the range-image projection (``--size``
    is then rows x columns; unset projection flags take the schema defaults)."""
    size = parse_size(args.size)
    if args.input == "lidar":
        section = {k: getattr(args, k) for k in PROJECTION_FLAGS if getattr(args, k) is not None}
        projection = RangeImageParams.from_config({"rows": size[0], "cols": size[1], **section})
        return LidarParams(projection)
    return PreprocessParams(size, Interpolation(args.interpolation))


def _cache_build(args: argparse.Namespace) -> int:
    builds = build_cache(Path(args.table), Path(args.out), params_from_args(args), args.workers)
    for b in builds:
        print(f"{b.sequence}: {b.decoded} decoded, {b.reused} reused -> {b.array}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``cache`` with its ``build`` subcommand."""
    c = subparsers.add_parser(
        "cache", help="preprocessing cache of resized stereo pairs or lidar range images"
    )
    csub = c.add_subparsers(dest="cache_command", required=True)
    b = csub.add_parser(
        "build",
        help="decode every pair (or project every scan) of a label table once "
        "(only changed frames again)",
    )
    b.add_argument("--table", required=True, help="label table (.parquet/.csv)")
    b.add_argument("--out", required=True, help="cache directory (one folder per sequence)")
    b.add_argument(
        "--size",
        required=True,
        help="model input HEIGHTxWIDTH, e.g. 128x416; lidar: ROWSxCOLUMNS, e.g. 64x1024",
    )
    b.add_argument(
        "--input", choices=INPUTS, default=INPUTS[0], help="stereo pairs or velodyne scans"
    )
    b.add_argument("--interpolation", choices=[i.value for i in Interpolation], default="area")
    for flag in PROJECTION_FLAGS:
        b.add_argument(
            f"--{flag.replace('_', '-')}",
            type=float,
            default=None,
            help="lidar: range-image projection (degrees / metres; default: the schema's)",
        )
    b.add_argument("--workers", type=int, default=None, help="decoding threads")
    b.set_defaults(func=_cache_build)
