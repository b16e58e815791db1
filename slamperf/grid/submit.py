"""Run the unfinished part of a grid as ONE SLURM array job, watch it, report what failed.

Why one array and not one job per point: the scheduler sees one entry (``%max_parallel``
throttles it), accounting shows ``JOB_i`` per configuration, and a rerun submits exactly
the indices whose ``result.json`` is missing. Why not snakemake's own array mode: in
snakemake-executor-plugin-slurm 2.8 one failed task deletes its siblings' outputs.

Order of events: refuse an array the cluster cannot take (``MaxArraySize``), create the
MLflow store, experiment and the launch's parent run (so no task races their creation),
``sbatch --array``, poll ``sacct -X`` until every task is final, cancel the array on
SIGINT/SIGTERM, then judge each task by its state and its result file.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType

from tqdm import tqdm

from slamperf.errors import WorkflowError
from slamperf.grid import slurm
from slamperf.grid.manifest import Manifest, ManifestRow, read_manifest
from slamperf.grid.slurm import TaskState, TaskStatus

log = logging.getLogger(__name__)

#: Environment a task reads (set for sbatch, which exports the submit environment).
ENV_MANIFEST = "SLAMPERF_MANIFEST"
ENV_PYTHON = "SLAMPERF_PYTHON"
ENV_TRACKING_URI = "SLAMPERF_MLFLOW_TRACKING_URI"
ENV_EXPERIMENT_ID = "SLAMPERF_MLFLOW_EXPERIMENT_ID"
ENV_PARENT_RUN_ID = "SLAMPERF_MLFLOW_PARENT_RUN_ID"

#: How long tasks may be missing from both squeue and a final sacct state (accounting lag).
ACCOUNTING_GRACE_S = 120.0


@dataclass(frozen=True)
class Tracking:
    """Where tasks log: created before submission, passed to tasks by id."""

    uri: str
    experiment: str
    artifact_location: str | None = None


@dataclass(frozen=True)
class SubmitOptions:
    """How to submit: template, throttle, logs and extra sbatch options (resources)."""

    template: Path
    log_dir: Path
    max_parallel: int | None = None
    job_name: str = "slamperf-grid"
    sbatch_args: tuple[str, ...] = ()
    poll_seconds: float = 10.0
    python: str = sys.executable


@dataclass(frozen=True)
class TaskOutcome:
    """One submitted configuration after the array ended."""

    row: ManifestRow
    state: TaskState
    exit_code: str
    log_path: Path

    @property
    def ok(self) -> bool:
        return self.state is TaskState.COMPLETED and self.row.result_path.is_file()

    def describe(self) -> str:
        why = f"{self.state.value} (exit {self.exit_code})"
        if self.state is TaskState.COMPLETED and not self.row.result_path.is_file():
            why = f"COMPLETED without writing {self.row.result_path}"
        return (
            f"index {self.row.index} id {self.row.id} ({self.row.hypothesis}): {why}; "
            f"log: {self.log_path}"
        )


@dataclass
class SubmitReport:
    """What one call of :func:`submit_grid` did."""

    manifest: Path
    job_id: str | None = None
    submitted: list[int] = field(default_factory=list)
    already_done: list[int] = field(default_factory=list)
    outcomes: list[TaskOutcome] = field(default_factory=list)
    parent_run_id: str | None = None

    @property
    def failed(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if not o.ok]

    def to_dict(self) -> dict[str, object]:
        return {
            "manifest": str(self.manifest),
            "job_id": self.job_id,
            "submitted": self.submitted,
            "already_done": self.already_done,
            "failed": [o.row.index for o in self.failed],
            "parent_run_id": self.parent_run_id,
        }


class GridInterrupted(WorkflowError):
    """The launcher got SIGINT/SIGTERM; the array was cancelled."""

    def __init__(self, signum: int, job_id: str | None) -> None:
        super().__init__(
            f"interrupted by {signal.Signals(signum).name}; cancelled array job {job_id}"
        )
        self.signum = signum


@contextlib.contextmanager
def _cancel_on_signal(job: list[str]) -> Iterator[None]:
    """Turn SIGINT/SIGTERM into :class:`GridInterrupted` after ``scancel`` of ``job[0]``."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        job_id = job[0] if job else None
        if job_id:
            slurm.scancel(job_id)
        raise GridInterrupted(signum, job_id)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def launch_run(uri: str, experiment_id: str, manifest: Manifest) -> str:
    """Id of the grid launch's parent run, created on first use.

    Found again by the hash of the manifest's name and point ids, so the array launcher,
    the per-point jobs of ``grid.executor: jobs`` (``slamperf grid launch``) and a rerun
    all name the same parent.
    """
    from slamperf.tracking.runs import start_launch_run

    grid = {"manifest": manifest.path.name, "ids": sorted(r.id for r in manifest.rows)}
    return start_launch_run(uri, experiment_id, grid, name=manifest.path.parent.name).run_id


def _prepare_tracking(tracking: Tracking, manifest: Manifest) -> dict[str, str]:
    """Create store, experiment and the launch's parent run; return the tasks' env vars."""
    from slamperf.tracking.store import init_store

    info = init_store(tracking.uri, tracking.experiment, tracking.artifact_location)
    parent_id = launch_run(info.tracking_uri, info.experiment_id, manifest)
    return {
        ENV_TRACKING_URI: info.tracking_uri,
        ENV_EXPERIMENT_ID: info.experiment_id,
        ENV_PARENT_RUN_ID: parent_id,
    }


def _watch(job_id: str, indices: Sequence[int], poll_seconds: float) -> dict[int, TaskStatus]:
    """Poll accounting until every task in ``indices`` is final; return their last status."""
    wanted = set(indices)
    done: dict[int, TaskStatus] = {}
    gone_since: float | None = None
    with tqdm(total=len(wanted), desc=f"array {job_id}", unit="task") as bar:
        while True:
            states = slurm.array_states(job_id)
            queued = slurm.queued_tasks(job_id)
            for index in sorted(wanted - done.keys()):
                status = states.get(index)
                if status is None:
                    continue
                preempted_for_good = status.state is TaskState.PREEMPTED and index not in queued
                if status.state.final or preempted_for_good:
                    done[index] = status
                    bar.update(1)
            left = wanted - done.keys()
            if not left:
                return done
            if left.isdisjoint(queued):
                # Neither queued nor final: accounting is late, or lost the tasks.
                gone_since = gone_since or time.monotonic()
                if time.monotonic() - gone_since > ACCOUNTING_GRACE_S:
                    for index in left:
                        done[index] = TaskStatus(index, TaskState.UNKNOWN, "?", "?")
                    return done
            else:
                gone_since = None
            time.sleep(poll_seconds)


def submit_grid(
    manifest_path: str | Path,
    options: SubmitOptions,
    tracking: Tracking | None = None,
    env: Mapping[str, str] | None = None,
) -> SubmitReport:
    """Submit every unfinished row of the manifest as one array job and wait for it.

    Returns the report; raises :class:`WorkflowError` naming each failed task and its log
    (finished results of the others stay in place, so a rerun submits only those).
    """
    manifest = read_manifest(manifest_path)
    template = Path(options.template)
    if not template.is_file():
        raise WorkflowError(f"{template}: sbatch template not found")
    todo = manifest.missing()
    report = SubmitReport(manifest.path)
    report.already_done = [r.index for r in manifest.rows if r.result_path.is_file()]
    if not todo:
        log.info("%s: all %d configurations finished", manifest.path, len(manifest.rows))
        if tracking is not None:
            # points trained elsewhere (grid.executor: jobs) under this launch: close it
            from slamperf.tracking.runs import finish_run

            env_ = _prepare_tracking(tracking, manifest)
            report.parent_run_id = env_[ENV_PARENT_RUN_ID]
            finish_run(env_[ENV_TRACKING_URI], report.parent_run_id, "FINISHED")
        return report
    indices = [r.index for r in todo]
    slurm.check_array_size(indices)
    task_env = {
        **os.environ,
        **(env or {}),
        ENV_MANIFEST: str(manifest.path.resolve()),
        ENV_PYTHON: options.python,
        "MLFLOW_DISABLE_TELEMETRY": "true",
    }
    if tracking is not None:
        task_env.update(_prepare_tracking(tracking, manifest))
        report.parent_run_id = task_env[ENV_PARENT_RUN_ID]
    log_dir = options.log_dir.resolve()
    log_dir.mkdir(parents=True, exist_ok=True)
    args = [
        f"--array={slurm.array_spec(indices, options.max_parallel)}",
        f"--job-name={options.job_name}",
        f"--output={log_dir}/%A_%a.out",
        "--export=ALL",
        *options.sbatch_args,
    ]
    job: list[str] = []
    with _cancel_on_signal(job):
        job_id = slurm.sbatch(args, str(template), env=task_env)
        job.append(job_id)
        report.job_id = job_id
        report.submitted = indices
        log.info("submitted array job %s: %d task(s) %s", job_id, len(indices), args[0])
        statuses = _watch(job_id, indices, options.poll_seconds)
    for row in todo:
        status = statuses[row.index]
        report.outcomes.append(
            TaskOutcome(row, status.state, status.exit_code, log_dir / f"{job_id}_{row.index}.out")
        )
    if tracking is not None and report.parent_run_id:
        from slamperf.tracking.runs import finish_run

        finish_run(
            task_env[ENV_TRACKING_URI],
            report.parent_run_id,
            "FAILED" if report.failed else "FINISHED",
        )
    if report.failed:
        lines = "\n  ".join(o.describe() for o in report.failed)
        raise WorkflowError(
            f"{manifest.path}: {len(report.failed)} of {len(indices)} task(s) of array job "
            f"{job_id} failed (rerun submits only these):\n  {lines}"
        )
    return report
