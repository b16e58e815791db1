"""The job side of the native backends: ``python -m slamperf.slam.worker BACKEND ...``.

Runs in a child process (natively) or inside the project's image, so that a crash of a C++
core, a hang or a memory blow-up cannot take the caller down, and so that everything the
system prints lands in ``log.txt``. Writes only the backend's raw files into ``--out``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from slamperf.errors import SlamperfError


def run_worker(argv: Sequence[str] | None = None) -> int:
    """Parse the job's arguments and run it; returns the exit code (2 for known errors)."""
    parser = argparse.ArgumentParser(prog="python -m slamperf.slam.worker")
    sub = parser.add_subparsers(dest="backend", required=True)
    for name in ("orbslam3", "kiss-icp", "replay"):
        p = sub.add_parser(name)
        p.add_argument("--sequence", type=Path, required=True)
        p.add_argument("--out", type=Path, required=True)
        if name == "orbslam3":
            p.add_argument("--vocabulary", type=Path, required=True)
            p.add_argument("--pace", action="store_true", help="no faster than the timestamps")
        elif name == "kiss-icp":
            for opt in ("voxel-size", "max-range", "min-range"):
                p.add_argument(f"--{opt}", type=float, required=True)
            p.add_argument("--max-points-per-voxel", type=int, required=True)
        else:
            p.add_argument("--trajectory", type=Path, required=True)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.backend == "orbslam3":
            from slamperf.slam.backends import orbslam3

            orbslam3.track(args.sequence, args.out, args.vocabulary, args.pace)
        elif args.backend == "kiss-icp":
            from slamperf.slam.backends import kissicp
            from slamperf.slam.settings import KissIcpOptions

            opts = KissIcpOptions(
                args.voxel_size, args.max_range, args.min_range, args.max_points_per_voxel
            )
            kissicp.register_scans(args.sequence, args.out, opts)
        else:
            from slamperf.slam.backends import replay

            replay.copy(args.trajectory, args.out)
    except SlamperfError as err:
        print(f"slamperf worker {args.backend}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(run_worker())
