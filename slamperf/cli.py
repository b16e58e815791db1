"""The ``slamperf`` command: one subcommand per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its parser(s) and sets
``func`` to a thin wrapper over a plain Python function. Known errors
(:class:`~slamperf.errors.SlamperfError`) are printed as one line with exit code 2;
anything else is a bug and keeps its traceback.

Stage modules pull in heavy libraries (torch, mlflow, OpenCV), so only the module of
the command being run is imported; the others appear in ``--help`` from the registry
below without being loaded. ``slamperf --help`` therefore answers in well under a
second, and ``slamperf label ...`` never pays for torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from slamperf import __version__
from slamperf.errors import SlamperfError

# Explicit registry, in pipeline order: command → (stage module, one-line help).
# A stage that is not built yet is simply not listed.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("slamperf.synth.cli", "synthesise KITTI-format demo sequences"),
    "slam": ("slamperf.slam.cli", "run SLAM systems on KITTI-format sequences"),
    "label": ("slamperf.label.cli", "per-frame RPE labels and the dataset table"),
    "split": ("slamperf.label.cli", "re-split an existing label table"),
    "cache": ("slamperf.cache.cli", "preprocessing cache of resized stereo pairs"),
    "train": ("slamperf.learn.cli", "train the stereo CNN on a label table"),
    "evaluate": ("slamperf.evaluate.cli", "evaluate a finished training run on held-out data"),
    "weights": ("slamperf.learn.cli", "pretrained ImageNet weights (torch hub cache)"),
    "grid": ("slamperf.grid.cli", "training grids as SLURM array jobs"),
    "mlflow": ("slamperf.tracking.cli", "MLflow store: init, serve, merge, launch, summary"),
    "figures": ("slamperf.tracking.cli", "rebuild the paper's figures from MLflow"),
    "predict": ("slamperf.infer.cli", "online per-frame prediction on a sequence"),
    "export": ("slamperf.infer.cli", "export a trained model to TorchScript or ONNX"),
}


def _command_in(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first non-option token), if any."""
    for token in argv:
        if not token.startswith("-"):
            return token if token in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """Build the top-level parser, loading only the stage that ``argv`` asks for."""
    parser = argparse.ArgumentParser(
        prog="slamperf",
        description="Learn per-frame SLAM performance from raw sensor data.",
    )
    parser.add_argument("--version", action="version", version=f"slamperf {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    command = _command_in(argv)
    if command is not None:
        importlib.import_module(COMMANDS[command][0]).register(subparsers)
    for name, (_, help_text) in COMMANDS.items():
        if name not in subparsers.choices:
            subparsers.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        result = args.func(args)
    except SlamperfError as err:
        print(f"slamperf {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Stages clean up in their own finally blocks; the user needs one line, not a trace.
        print(f"slamperf {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
