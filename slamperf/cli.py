"""The ``slamperf`` command: one subcommand per pipeline stage.

Each stage module exposes ``register(subparsers)``, which adds its parser(s) and sets
``func`` to a thin wrapper over a plain Python function. :func:`main` is the one place that
turns failures into one line: known errors (:class:`~slamperf.errors.SlamperfError`), any
``OSError`` on a path (permission, not a directory, no space left, ...) and any failure of a
tracking store the command names (corrupt SQLite file, unreachable server) exit 2; Ctrl-C
exits 130, from parsing and the stage's import to the interpreter's shutdown. Anything else
is a bug and keeps its traceback. Before a command runs, its paths are checked against the
output rule of :mod:`slamperf.outputs` (table: :mod:`slamperf.command_paths`).

Stage modules pull in heavy libraries (torch, mlflow, OpenCV), so only the module of
the command being run is imported; the others appear in ``--help`` from the registry
below without being loaded. ``slamperf --help`` therefore answers in well under a
second, and ``slamperf label ...`` never pays for torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import NoReturn

from slamperf import __version__
from slamperf.command_paths import (
    bound_numbers,
    check_command,
    leaf,
    leaves,
    output_paths,
    store_uris,
)
from slamperf.errors import SlamperfError

# Explicit registry, in pipeline order: command → (stage module, one-line help).
# A stage that is not built yet is simply not listed.
COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("slamperf.synth.cli", "synthesise KITTI-format demo sequences"),
    "slam": ("slamperf.slam.cli", "run SLAM systems on KITTI-format sequences"),
    "label": ("slamperf.label.cli", "per-frame RPE labels and the dataset table"),
    "split": ("slamperf.label.cli", "re-split an existing label table"),
    "cache": ("slamperf.cache.cli", "preprocessing cache of resized stereo pairs"),
    "train": ("slamperf.train.cli", "train the stereo CNN on a label table"),
    "evaluate": ("slamperf.evaluate.cli", "evaluate a finished training run on held-out data"),
    "weights": ("slamperf.train.cli", "pretrained ImageNet weights (torch hub cache)"),
    "grid": ("slamperf.grid.cli", "training grids as SLURM array jobs"),
    "mlflow": ("slamperf.tracking.cli", "MLflow store: init, serve, merge, launch, summary"),
    "figures": ("slamperf.tracking.cli", "rebuild the paper's figures from MLflow"),
    "predict": ("slamperf.predict.cli", "online per-frame prediction on a sequence"),
    "export": ("slamperf.predict.cli", "export a trained model to TorchScript or ONNX"),
    "monitor": ("slamperf.monitor.cli", "SLAM and the predictor side by side; alarms, scores"),
}


def _command_in(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first non-option token), if any."""
    for token in argv:
        if not token.startswith("-"):
            return token if token in COMMANDS else None
    return None


class _Parser(argparse.ArgumentParser):
    """A usage error is one line as well (``--help`` still prints the usage); subcommands'
    parsers are of this class too, since argparse makes them of their parent's class."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """Build the top-level parser, loading only the stage that ``argv`` asks for."""
    parser = _Parser(
        prog="slamperf",
        description="Learn per-frame SLAM performance from raw sensor data.",
    )
    parser.add_argument("--version", action="version", version=f"slamperf {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    command = _command_in(argv)
    if command is not None:
        importlib.import_module(COMMANDS[command][0]).register(subparsers)
        for name, leaf_parser in leaves(command, subparsers.choices[command]):
            bound_numbers(name, leaf_parser)
    for name, (_, help_text) in COMMANDS.items():
        if name not in subparsers.choices:
            subparsers.add_parser(name, help=help_text, add_help=False)
    return parser


def _root_cause(err: BaseException) -> BaseException:
    """The innermost exception of ``err``'s ``__cause__``/``__context__`` chain."""
    seen = {id(err)}
    while (nxt := err.__cause__ or err.__context__) is not None and id(nxt) not in seen:
        seen.add(id(nxt))
        err = nxt
    return err


_STORE_LIBRARIES = ("mlflow", "sqlalchemy", "alembic", "requests", "urllib3", "psycopg", "sqlite3")


def _is_store_failure(err: BaseException) -> bool:
    """Raised by the tracking libraries (or caused by an error they raised)."""
    chain = [err, _root_cause(err), err.__cause__, err.__context__]
    return any(e is not None and type(e).__module__.startswith(_STORE_LIBRARIES) for e in chain)


def _reason(err: BaseException) -> str:
    root = _root_cause(err)
    lines = str(root).strip().splitlines() or [type(root).__name__]
    text = lines[0]
    return text if len(text) <= 300 else text[:297] + "..."


def _os_error(err: OSError, outputs: Sequence[object]) -> str:
    """One line for an OSError: the path(s) it names, else the command's outputs, and why."""
    reason = err.strerror or str(err)
    if err.errno is None and any(_full(Path(str(out))) for out in outputs):
        # numpy's tofile and others report a short write without errno: say why it was short
        reason = f"No space left on device ({reason})"
    if err.filename is not None:
        paths = str(err.filename) + (f" -> {err.filename2}" if err.filename2 is not None else "")
        return f"{paths}: {reason}"
    if outputs:
        return f"writing {', '.join(map(str, outputs))}: {reason}"
    return reason


def _prog(name: str) -> str:
    """``slamperf label`` for ``label rpe``: how every one-line message starts."""
    return f"slamperf {name.split()[0]}" if name else "slamperf"


def _full(path: Path) -> bool:
    """The file system ``path`` would be on has less than 1 MiB left."""
    for folder in (path, *path.parents):
        if folder.exists():
            stat = os.statvfs(folder)
            return stat.f_bavail * stat.f_frsize < 2**20
    return False


def _exit_on_interrupt(signum: int, frame: FrameType | None) -> None:
    """After main has its exit code: a Ctrl-C during shutdown exits at once, quietly."""
    os.write(2, b"slamperf: interrupted\n")
    os._exit(130)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script; returns the process exit code.

    Called without ``argv`` (as the program), SIGINT always interrupts, even when the
    process inherited it ignored, and a Ctrl-C after the command finished (while the
    interpreter joins threads and runs exit handlers) also ends in one line and 130.
    """
    as_program = argv is None
    if as_program:
        # A background job of a non-interactive shell (`make test &`, a script's `cmd &`)
        # starts with SIGINT ignored, and Python keeps that: the command then never stops on
        # Ctrl-C or `kill -INT`, which is how the SIGINT tests once hung. Ask for it.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    argv = list(sys.argv[1:] if argv is None else argv)
    name = _command_in(argv) or ""
    args: argparse.Namespace | None = None
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        name = leaf(parser, args)[0]
        logging.basicConfig(
            level=logging.DEBUG if args.verbose else logging.INFO,
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        )
        check_command(parser, args)
        return int(args.func(args) or 0)
    except SlamperfError as err:
        print(f"{_prog(name)}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Stages clean up in their own finally blocks; the user needs one line, not a trace.
        print(f"{_prog(name)}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        uris = [uri for _, uri in store_uris(name, args)] if args is not None else []
        if uris and (_is_store_failure(err) or isinstance(err, ConnectionError)):
            what = f"tracking store {', '.join(uris)}: {_reason(err)}"
        elif isinstance(err, OSError):
            what = _os_error(err, output_paths(name, args) if args is not None else [])
        else:
            raise
        if args is not None and args.verbose:
            logging.getLogger(__name__).debug("%s failed", name, exc_info=err)
        print(f"{_prog(name)}: error: {what}", file=sys.stderr)
        return 2
    finally:
        if as_program:
            signal.signal(signal.SIGINT, _exit_on_interrupt)


if __name__ == "__main__":
    sys.exit(main())
