"""CLI: ``slamperf train``, ``slamperf weights fetch|path`` (thin wrappers).

``slamperf train`` trains either one config (``--config``/``--table``/``--out``: a plain run
directory, no tracking) or one grid point (``--manifest M --index N``: the row's resolved
config into the row's run directory, logged to MLflow when a store is given; what the
workflow's ``train`` rule and every SLURM array task run, :mod:`slamperf.train.task`).
It exits 0 when the run finished, 75 when a stop signal checkpointed it (requeue and rerun;
a grid point requeues itself and resumes), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from slamperf.config import read_yaml
from slamperf.errors import ConfigError, TrainingError
from slamperf.flags import add_tracking_uri
from slamperf.train import weights
from slamperf.train.config import Arch
from slamperf.train.profile import profile_training
from slamperf.train.train import TrainingInterrupted, train

log = logging.getLogger(__name__)


def _train_point(args: argparse.Namespace) -> int:
    """``--manifest``: one grid point, tracked when a store is given (flags or environment)."""
    import os

    from slamperf.flags import ENV_TRACKING_URI
    from slamperf.grid.submit import ENV_EXPERIMENT_ID, ENV_PARENT_RUN_ID, array_task_row
    from slamperf.train.task import TrackingTarget, TrainOutcome, run_task
    from slamperf.train.train import REQUEUE_EXIT_CODE

    plain = [flag for flag, value in (("--config", args.config), ("--table", args.table),
             ("--cache", args.cache), ("--out", args.out)) if value]  # fmt: skip
    if plain or args.resume or args.profile_steps is not None:
        raise ConfigError(
            f"train --manifest: the row gives config, table, cache and run directory "
            f"(and always resumes); drop {plain or ['--resume/--profile-steps']}"
        )
    index = args.index
    if index is None:
        if "SLURM_ARRAY_TASK_ID" not in os.environ:
            raise ConfigError("train --manifest: no --index and SLURM_ARRAY_TASK_ID is not set")
        index = array_task_row(os.environ)
    uri = args.tracking_uri or os.environ.get(ENV_TRACKING_URI)
    experiment = args.experiment_id or os.environ.get(ENV_EXPERIMENT_ID)
    parent = args.parent_run_id or os.environ.get(ENV_PARENT_RUN_ID)
    if bool(uri) != bool(experiment):
        raise ConfigError("train --manifest: a tracking URI needs an experiment id, and vice versa")
    tracking = TrackingTarget(uri, experiment, parent) if uri and experiment else None
    outcome = run_task(args.manifest, index, tracking)
    return REQUEUE_EXIT_CODE if outcome is TrainOutcome.REQUEUED else 0


def _train(args: argparse.Namespace) -> int:
    if args.manifest is not None:
        return _train_point(args)
    if args.index is not None or args.tracking_uri or args.experiment_id or args.parent_run_id:
        raise ConfigError("train: --index and the MLflow flags go with --manifest")
    if not args.out:
        raise ConfigError("train: --out (the run directory) is required without --manifest")
    config = read_yaml(args.config) if args.config else {}
    section = dict(config.get("train", config) or {})
    if args.table:
        section["table"] = args.table
    if args.cache:
        section["cache"] = args.cache
    if args.profile_steps is not None:
        profile = profile_training(section, args.out, args.profile_steps)
        print(json.dumps(profile, indent=1, sort_keys=True))
        return 0
    done = [Path(args.out) / name for name in ("checkpoint.pt", "result.json")]
    if args.resume and not any(path.exists() for path in done):
        # train() itself starts afresh then (a requeued grid task always resumes); a user
        # who asks to continue a run that is not there has the wrong directory.
        raise TrainingError(f"--resume: {done[0]} does not exist; nothing to continue")
    try:
        result = train(section, args.out, resume=args.resume)
    except TrainingInterrupted as err:
        log.warning("%s", err)
        return err.exit_code
    summary = {k: v for k, v in result.items() if k.endswith((".kappa", ".loss"))}
    print(json.dumps({"run_dir": result["run_dir"], **summary}, indent=1, sort_keys=True))
    return 0


def _weights_fetch(args: argparse.Namespace) -> int:
    print(weights.fetch(Arch(args.arch), args.url, args.sha256, args.timeout))
    return 0


def _weights_path(args: argparse.Namespace) -> int:
    path = weights.cache_path(Arch(args.arch))
    print(path)
    return 0 if path.is_file() else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the stereo model on a label table",
        description="Train per the config's train section; exit 75 = checkpointed on "
        "SIGTERM/SIGUSR1, rerun with --resume.",
    )
    p.add_argument(
        "--config", help="YAML: a study config (its train section is used) or a train section"
    )
    p.add_argument("--table", help="label table (.parquet/.csv); overrides train.table")
    p.add_argument("--cache", help="cache directory (slamperf cache build); overrides train.cache")
    p.add_argument("--out", help="run directory (not with --manifest)")
    p.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoint.pt")
    p.add_argument(
        "--profile-steps",
        type=int,
        metavar="N",
        help="only time N training steps (after one warm-up step): data wait vs compute "
        "seconds and shares, printed and written to RUN_DIR/profile.json; no checkpoint",
    )
    p.add_argument("--manifest", type=Path, help="grid manifest: train one of its rows")
    p.add_argument(
        "--index",
        type=int,
        help="row index (default: $SLURM_ARRAY_TASK_ID + $SLAMPERF_INDEX_OFFSET)",
    )
    add_tracking_uri(p, "with --manifest; default: $SLAMPERF_MLFLOW_TRACKING_URI")
    p.add_argument(
        "--experiment-id", help="with --manifest; default: $SLAMPERF_MLFLOW_EXPERIMENT_ID"
    )
    p.add_argument(
        "--parent-run-id", help="with --manifest; default: $SLAMPERF_MLFLOW_PARENT_RUN_ID"
    )
    p.set_defaults(func=_train)

    w = subparsers.add_parser("weights", help="pretrained ImageNet weights (torch hub cache)")
    wsub = w.add_subparsers(dest="weights_command", required=True)
    for name, func, text in (
        ("fetch", _weights_fetch, "download into $TORCH_HOME/hub/checkpoints (needs internet)"),
        ("path", _weights_path, "print where training looks for them; exit 1 if absent"),
    ):
        sp = wsub.add_parser(name, help=text)
        sp.add_argument("--arch", choices=[a.value for a in Arch], default=Arch.ALEXNET.value)
        if name == "fetch":
            sp.add_argument("--url", help="a mirror of torchvision's file (default: its URL)")
            sp.add_argument("--sha256", help="full SHA-256 to check (default: the name's prefix)")
            sp.add_argument("--timeout", type=float, default=60.0, help="seconds without data")
        sp.set_defaults(func=func)
