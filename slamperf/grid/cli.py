"""``slamperf grid expand|submit``: training grids as SLURM array jobs."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from slamperf.atomic import write_text
from slamperf.errors import WorkflowError
from slamperf.flags import add_tracking_uri
from slamperf.paths import RESULTS

#: Former ``grid`` subcommands (before 0.2) -> the command that does it now.
MOVED = {
    "task": "slamperf train --manifest MANIFEST --index N",
    "images": "slamperf slam images",
    "summary": "slamperf mlflow summary",
}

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
    from slamperf.config import parse_value, read_yaml, study_config
    from slamperf.grid.expand import expand_grid, grid_spec, load_spec, set_dotted
    from slamperf.grid.manifest import write_manifest

    raw = read_yaml(args.base)
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            raise WorkflowError(f"--set {item!r}: expected KEY=VALUE")
        set_dotted(raw, key, parse_value(value), "--set")
    base = study_config(raw, str(args.base), required=("study",))
    spec = load_spec(args.grid) if args.grid is not None else grid_spec(base, str(args.base))
    source = str(args.grid or (base.get("grid") or {}).get("file") or args.base)
    points = expand_grid(spec, base, source, tables_dir=args.tables)
    runs = args.runs if args.runs is not None else Path(args.out).parent / "runs"
    out = write_manifest(points, args.out, runs)
    print(f"{out}: {len(points)} configuration(s)")
    return 0


def _submit(args: argparse.Namespace) -> int:
    from slamperf.grid.submit import DEFAULT_TEMPLATE, SubmitOptions, Tracking, submit_grid

    extra = [
        f"{flag}={getattr(args, name)}"
        for name, flag in RESOURCE_FLAGS.items()
        if getattr(args, name) is not None
    ]
    for chunk in args.sbatch_arg:
        extra.extend(shlex.split(chunk))
    options = SubmitOptions(
        template=args.template or DEFAULT_TEMPLATE,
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


def _launch(args: argparse.Namespace) -> int:
    from slamperf.grid.manifest import read_manifest
    from slamperf.grid.submit import launch_run

    print(launch_run(args.tracking_uri, args.experiment_id, read_manifest(args.manifest)))
    return 0


def _moved(args: argparse.Namespace) -> int:
    raise WorkflowError(
        f"'slamperf grid {args.grid_command}' moved: use '{MOVED[args.grid_command]}'"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``grid`` with its ``expand`` and ``submit`` subcommands."""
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

    p = sub.add_parser("submit", help="submit unfinished rows as sbatch --array job(s) and wait")
    p.add_argument("manifest", type=Path)
    p.add_argument(
        "--template",
        type=Path,
        help="sbatch script per task (default: the package's grid/array.sbatch)",
    )
    p.add_argument("--log-dir", type=Path, default=Path(RESULTS) / "logs" / "grid")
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
    add_tracking_uri(p, "MLflow store; created with the experiment first")
    p.add_argument("--experiment", help="MLflow experiment name")
    p.add_argument("--poll-seconds", type=float, default=10.0)
    p.add_argument("--summary", type=Path, help="JSON written when every task finished")
    p.set_defaults(func=_submit)

    p = sub.add_parser("launch", help="find or create the grid launch's parent run; print its id")
    p.add_argument("manifest", type=Path)
    p.add_argument("--tracking-uri", required=True, help="MLflow store (already initialised)")
    p.add_argument("--experiment-id", required=True, help="from `slamperf mlflow init`")
    p.set_defaults(func=_launch)

    for name, where in MOVED.items():  # refused with a hint, for one release
        p = sub.add_parser(name, help=f"moved: {where}", add_help=False, prefix_chars="\0")
        p.add_argument("rest", nargs="*", help=argparse.SUPPRESS)
        p.set_defaults(func=_moved)
