"""``slamperf grid expand|submit|task``: training grids as one SLURM array job."""

from __future__ import annotations

import argparse
import json
import os
import shlex
from pathlib import Path

import yaml

from slamperf.atomic import write_text
from slamperf.errors import WorkflowError

#: ``sbatch`` option per resource flag of ``grid submit`` (values passed through as given).
RESOURCE_FLAGS = {
    "partition": "--partition",
    "account": "--account",
    "time": "--time",
    "mem": "--mem",
    "cpus_per_task": "--cpus-per-task",
    "gpus_per_node": "--gpus-per-node",
}


def _expand(args: argparse.Namespace) -> int:
    from slamperf.config import read_yaml, study_config
    from slamperf.grid.expand import expand_grid, grid_spec, load_spec, set_dotted
    from slamperf.grid.manifest import write_manifest

    raw = read_yaml(args.base)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise WorkflowError(f"--set {item!r}: expected KEY=VALUE")
        set_dotted(raw, key, yaml.safe_load(value), "--set")
    base = study_config(raw, str(args.base), required=("study",))
    spec = load_spec(args.grid) if args.grid is not None else grid_spec(base, str(args.base))
    source = str(args.grid or (base.get("grid") or {}).get("file") or args.base)
    points = expand_grid(spec, base, source, tables_dir=args.tables)
    runs = args.runs if args.runs is not None else Path(args.out).parent / "runs"
    out = write_manifest(points, args.out, runs)
    print(f"{out}: {len(points)} configuration(s)")
    return 0


def _submit(args: argparse.Namespace) -> int:
    from slamperf.grid.submit import SubmitOptions, Tracking, submit_grid

    extra = [
        f"{flag}={getattr(args, name)}"
        for name, flag in RESOURCE_FLAGS.items()
        if getattr(args, name) is not None
    ]
    for chunk in args.sbatch_arg:
        extra.extend(shlex.split(chunk))
    options = SubmitOptions(
        template=args.template,
        log_dir=args.log_dir,
        max_parallel=args.max_parallel,
        job_name=args.job_name,
        sbatch_args=tuple(extra),
        poll_seconds=args.poll_seconds,
    )
    if (args.tracking_uri is None) != (args.experiment is None):
        raise WorkflowError("--tracking-uri and --experiment go together")
    tracking = Tracking(args.tracking_uri, args.experiment) if args.tracking_uri else None
    report = submit_grid(args.manifest, options, tracking)
    done = len(report.already_done) + len(report.outcomes)
    print(f"{args.manifest}: {done} configuration(s) finished (job {report.job_id or '-'})")
    if args.summary:
        write_text(args.summary, json.dumps(report.to_dict(), indent=2) + "\n")
    return 0


def _task(args: argparse.Namespace) -> int:
    from slamperf.grid.submit import ENV_EXPERIMENT_ID, ENV_PARENT_RUN_ID, ENV_TRACKING_URI
    from slamperf.grid.task import TaskOutcome, TrackingTarget, run_task
    from slamperf.learn.train import REQUEUE_EXIT_CODE

    index = args.index
    if index is None:
        if "SLURM_ARRAY_TASK_ID" not in os.environ:
            raise WorkflowError("grid task: no --index and SLURM_ARRAY_TASK_ID is not set")
        index = int(os.environ["SLURM_ARRAY_TASK_ID"])
    uri = args.tracking_uri or os.environ.get(ENV_TRACKING_URI)
    experiment = args.experiment_id or os.environ.get(ENV_EXPERIMENT_ID)
    parent = args.parent_run_id or os.environ.get(ENV_PARENT_RUN_ID)
    if bool(uri) != bool(experiment):
        raise WorkflowError("grid task: a tracking URI needs an experiment id, and vice versa")
    tracking = TrackingTarget(uri, experiment, parent) if uri and experiment else None
    outcome = run_task(args.manifest, index, tracking)
    return REQUEUE_EXIT_CODE if outcome is TaskOutcome.REQUEUED else 0


def _summary(args: argparse.Namespace) -> int:
    figures = sorted(p for p in args.figures.rglob("*") if p.suffix in {".png", ".pdf", ".md"})
    lines = [
        f"study {args.study}: done",
        f"MLflow store: {args.uri}",
        f"open the UI:  mlflow ui --backend-store-uri {args.uri} --host 127.0.0.1 --port 5000",
        "              then browse http://127.0.0.1:5000 (from a cluster: ssh -L 5000:127.0.0.1:5000)",
        f"figures ({len(figures)} files in {args.figures}):",
        *(f"  {p}" for p in figures),
    ]
    text = "\n".join(lines) + "\n"
    write_text(args.out, text)
    print(text, end="")
    return 0


def _images(args: argparse.Namespace) -> int:
    from slamperf.grid.images import check_images
    from slamperf.slam.runtimes import Runtime

    images = dict(item.split("=", 1) for item in args.image)
    found = check_images(Runtime(args.runtime), images)
    write_text(args.out, json.dumps(found, indent=2, sort_keys=True) + "\n")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``grid`` with its ``expand``, ``submit`` and ``task`` subcommands."""
    grid = subparsers.add_parser("grid", help="training grids as SLURM array jobs")
    sub = grid.add_subparsers(dest="grid_command", metavar="ACTION", required=True)

    p = sub.add_parser("expand", help="write a manifest: one row per grid configuration")
    p.add_argument(
        "grid",
        nargs="?",
        type=Path,
        help="grid file (product + hypotheses); default: the base config's grid",
    )
    p.add_argument("--base", type=Path, required=True, help="study config the grid varies")
    p.add_argument("--out", type=Path, required=True, help="manifest.csv or manifest.parquet")
    p.add_argument("--runs", type=Path, help="folder of the runs (default: OUT's folder/runs)")
    p.add_argument(
        "--tables",
        type=Path,
        help="set train.table to TABLES/<labels hash>/table.parquet per point",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a base config value (YAML), e.g. data.kitti_root=/data",
    )
    p.set_defaults(func=_expand)

    p = sub.add_parser("submit", help="submit unfinished rows as ONE sbatch --array and wait")
    p.add_argument("manifest", type=Path)
    p.add_argument("--template", type=Path, default=Path("slurm/array.sbatch"))
    p.add_argument("--log-dir", type=Path, default=Path("results/logs/grid"))
    p.add_argument("--max-parallel", type=int, help="array throttle (%%N)")
    p.add_argument("--job-name", default="slamperf-grid")
    for name, flag in RESOURCE_FLAGS.items():
        p.add_argument(flag.replace("_", "-"), dest=name, help=f"sbatch {flag}")
    p.add_argument(
        "--sbatch-arg",
        action="append",
        default=[],
        help="more sbatch options, e.g. '--qos=normal' (repeatable)",
    )
    p.add_argument("--tracking-uri", help="MLflow store; created with the experiment first")
    p.add_argument("--experiment", help="MLflow experiment name")
    p.add_argument("--poll-seconds", type=float, default=10.0)
    p.add_argument("--summary", type=Path, help="JSON written when every task finished")
    p.set_defaults(func=_submit)

    p = sub.add_parser("task", help="train one manifest row (run inside an array task)")
    p.add_argument("manifest", type=Path)
    p.add_argument("--index", type=int, help="row index (default: $SLURM_ARRAY_TASK_ID)")
    p.add_argument("--tracking-uri", help="default: $SLAMPERF_MLFLOW_TRACKING_URI")
    p.add_argument("--experiment-id", help="default: $SLAMPERF_MLFLOW_EXPERIMENT_ID")
    p.add_argument("--parent-run-id", help="default: $SLAMPERF_MLFLOW_PARENT_RUN_ID")
    p.set_defaults(func=_task)

    p = sub.add_parser("images", help="check the SLAM backends' container images exist")
    p.add_argument("--runtime", required=True, help="native | docker | podman | apptainer")
    p.add_argument("--image", action="append", default=[], metavar="BACKEND=IMAGE")
    p.add_argument("--out", type=Path, required=True, help="JSON: backend -> image id / .sif")
    p.set_defaults(func=_images)

    p = sub.add_parser("summary", help="print where the store, the UI and the figures are")
    p.add_argument("--study", required=True)
    p.add_argument("--uri", required=True, help="MLflow tracking URI")
    p.add_argument("--figures", type=Path, required=True, help="figures folder")
    p.add_argument("--out", type=Path, required=True, help="text file, also printed")
    p.set_defaults(func=_summary)
