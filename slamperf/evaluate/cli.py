"""CLI: ``slamperf evaluate`` (a thin wrapper over :func:`slamperf.evaluate.evaluate.evaluate_run`).

With ``--tracking-uri`` the training's MLflow run is found first and handed to the
evaluation as an observer (:class:`slamperf.tracking.observer.MlflowObserver`), as the
training hands its runs to one.
"""

from __future__ import annotations

import argparse
import json

from slamperf.flags import add_training_run, check_training_run


def _evaluate(args: argparse.Namespace) -> int:
    from slamperf.evaluate.evaluate import evaluate_run

    run_id, observers = None, []
    if check_training_run(args, "evaluate"):  # found before the work: a wrong store fails fast
        from slamperf.tracking.observer import MlflowObserver

        observer = MlflowObserver.for_training(
            args.tracking_uri,
            args.experiment,
            args.run_dir,
            run_id=args.run_id,
            config_hash=args.config_hash,
        )
        run_id, observers = observer.run_id, [observer]
    evaluation = evaluate_run(args.run_dir, args.out, table=args.table, observers=observers)
    split = evaluation.split
    summary = {k: v for k, v in evaluation.record.items() if k.startswith(f"{split}.")}
    print(
        json.dumps({"split": split, "mlflow_run_id": run_id, **summary}, indent=1, sort_keys=True)
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``evaluate``."""
    e = subparsers.add_parser(
        "evaluate",
        help="evaluate a finished training run on its held-out split",
        description="Run a finished training run's final model on the test split (else val) "
        "of its label table, with the baselines; write evaluation.json and confusion plots; "
        "with --tracking-uri, log them into the training's MLflow run.",
    )
    e.add_argument("run_dir", help="training run directory (checkpoint.pt, result.json, ...)")
    e.add_argument("--table", help="label table (default: the run's train.table)")
    e.add_argument("--out", required=True, help="folder for evaluation.json and the plots")
    add_training_run(e, "MLflow store holding the training's run")
    e.set_defaults(func=_evaluate)
