"""CLI: ``slamperf monitor`` (a thin wrapper over :func:`slamperf.monitor.monitor.run_monitor`).

With ``--tracking-uri`` the model's training run is found first (as ``evaluate`` finds it)
and the score, stream and timeline are logged into it (``monitor.*``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from slamperf.flags import add_training_run, check_training_run
from slamperf.slam.cli import backend_options

BACKENDS = ("orbslam3", "kiss-icp", "orbslam2", "loam")


def _monitor(args: argparse.Namespace) -> int:
    from slamperf.monitor.monitor import AlarmRule, Rate, run_monitor
    from slamperf.monitor.stream import HEADS

    rate = Rate.parse(args.rate)  # refused before any process starts
    observers = []
    if check_training_run(args, "monitor"):  # found before the work: a wrong store fails fast
        from slamperf.tracking.observer import MlflowObserver

        observers.append(
            MlflowObserver.for_training(
                args.tracking_uri,
                args.experiment,
                args.model,
                run_id=args.run_id,
                config_hash=args.config_hash,
            )
        )
    record = run_monitor(
        Path(args.sequence),
        args.backend,
        Path(args.model),
        Path(args.out),
        rate=rate,
        rule=AlarmRule(HEADS.index(args.head), args.alarm_class, args.alarm_prob),
        precision=args.precision,
        table=Path(args.table) if args.table else None,
        options=backend_options(args),
        observers=observers,
        **({} if args.predictor_nice is None else {"predictor_nice": args.predictor_nice}),
        predictor_realtime=args.predictor_realtime,
    )
    keys = ("status", "frames", "skipped", "latency_ms_p99", "slam_frames_per_s", "alarms")
    print(json.dumps({k: record.get(k) for k in keys} | {"out": args.out}, indent=1))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``monitor``."""
    m = subparsers.add_parser(
        "monitor",
        help="run SLAM and the predictor side by side in real time; alarms and their score",
        description="Replay a sequence into a SLAM system and the predictor at once (separate "
        "processes), write the per-frame stream as it goes, then score the alarms against the "
        "run's true RPE (with ground truth) and draw the timeline.",
    )
    m.add_argument("--sequence", required=True, help="KITTI-layout sequence folder")
    m.add_argument("--backend", required=True, choices=BACKENDS)
    m.add_argument("--model", required=True, help="training run directory, checkpoint or export")
    m.add_argument("--out", required=True, help="output folder (stream.csv, score.json, ...)")
    m.add_argument(
        "--rate",
        default="stamps",
        help="replay speed: stamps (default: the sequence's timestamps), frames per second, "
        "or max (each frame once both sides answered the last)",
    )
    m.add_argument("--head", choices=("t", "r"), default="t", help="the head the alarm reads")
    m.add_argument(
        "--alarm-class", type=int, help="alarm for true class >= K (default: the top class)"
    )
    m.add_argument("--alarm-prob", type=float, default=0.5, help="alarm when P(class >= K) >= P")
    m.add_argument(
        "--precision",
        choices=("auto", "fp32", "int8"),
        default="auto",
        help="of a run, as for predict (an exported file runs at its own)",
    )
    m.add_argument(
        "--table", help="label table of the class edges (default: the run's train.table)"
    )
    m.add_argument(
        "--predictor-nice",
        type=int,
        metavar="N",
        help="the predictor's CPU priority below SLAM's, 0-19 (default: run_monitor's "
        "PREDICTOR_NICE, 0: equal; higher gives SLAM the cores first but can skip frames)",
    )
    m.add_argument(
        "--predictor-realtime",
        action="store_true",
        help="run the predictor under the FIFO real-time policy (needs root, CAP_SYS_NICE or "
        "ulimit -r >= 1): it scores each frame as it arrives instead of sharing a core with "
        "SLAM's threads",
    )
    m.add_argument("--vocabulary", help="orbslam2, orbslam3: DBoW2 text vocabulary")
    m.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="backend option (YAML value), as for slam run; repeatable",
    )
    add_training_run(m, "MLflow store holding the model's training run")
    m.set_defaults(func=_monitor)
