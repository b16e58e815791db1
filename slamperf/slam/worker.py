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
    """Parse the job's arguments and run it; returns the exit code (2 for known errors).

    One subcommand per native backend of the registry, with the flags the backend's
    ``worker_arguments`` declares (what its job passes); the backend's ``work`` runs it.
    """
    from slamperf.slam.backends import BACKENDS

    parser = argparse.ArgumentParser(prog="python -m slamperf.slam.worker")
    sub = parser.add_subparsers(dest="backend", required=True)
    for name, cls in BACKENDS.items():
        if not cls.native:
            continue
        p = sub.add_parser(name)
        p.add_argument("--sequence", type=Path, required=True)
        p.add_argument("--out", type=Path, required=True)
        cls.worker_arguments(p)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        BACKENDS[args.backend].work(args)
    except SlamperfError as err:
        print(f"slamperf worker {args.backend}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(run_worker())
