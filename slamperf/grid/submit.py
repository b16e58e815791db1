"""Run the unfinished part of a grid as SLURM array jobs, watch them, report what failed.

Why arrays and not one job per point: the scheduler sees one entry per array
(``%max_parallel`` throttles it), accounting shows ``JOB_i`` per configuration, and a rerun
submits exactly the indices whose ``result.json`` is missing. Why not snakemake's own array
mode: in snakemake-executor-plugin-slurm 2.8 one failed task deletes its siblings' outputs.

One array while the rows fit the cluster's ``MaxArraySize`` (task ids 0..MaxArraySize-1);
more rows are split into chunks (``slurm.split_array``), each an array whose task id is the
row index minus the chunk's offset, passed to the tasks as ``SLAMPERF_INDEX_OFFSET``
(:func:`array_task_row`). ``--max-parallel N`` holds for the whole launch: every chunk gets
``%N`` and starts only after the previous chunk ended (``--dependency=afterany``), so at
most N tasks of the grid run at once; the price is a chunk's tail running below N while the
next one waits. Without ``--max-parallel`` the chunks are submitted side by side.

Order of events: create the MLflow store, experiment and the launch's one parent run (so no
task races their creation), ``sbatch --array`` per chunk, poll ``sacct -X`` and ``squeue``
until every task is final in accounting and gone from the queue (a requeued task's last
attempt may read NODE_FAIL in accounting while it waits to run again), cancel every array on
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
from slamperf.flags import ENV_TRACKING_URI
from slamperf.grid import slurm
from slamperf.grid.manifest import Manifest, ManifestRow, read_manifest
from slamperf.grid.slurm import ArrayChunk, TaskState, TaskStatus

log = logging.getLogger(__name__)

#: Environment a task reads (set for sbatch, which exports the submit environment).
ENV_MANIFEST = "SLAMPERF_MANIFEST"
ENV_PYTHON = "SLAMPERF_PYTHON"
# ENV_TRACKING_URI (the store) is spelled in slamperf.flags, which the CLI's store table reads
ENV_EXPERIMENT_ID = "SLAMPERF_MLFLOW_EXPERIMENT_ID"
ENV_PARENT_RUN_ID = "SLAMPERF_MLFLOW_PARENT_RUN_ID"
ENV_INDEX_OFFSET = "SLAMPERF_INDEX_OFFSET"

#: The project's sbatch script for one task, shipped inside the package so that
#: ``grid submit`` finds it from any working directory and in any installation.
DEFAULT_TEMPLATE = Path(__file__).with_name("array.sbatch")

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

    log_dir: Path
    template: Path = DEFAULT_TEMPLATE
    max_parallel: int | None = None
    job_name: str = "slamperf-grid"
    sbatch_args: tuple[str, ...] = ()
    poll_seconds: float = 10.0
    python: str = sys.executable
    #: ``None``: the cluster's own (``scontrol show config``)
    max_array_size: int | None = None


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
    job_ids: list[str] = field(default_factory=list)
    submitted: list[int] = field(default_factory=list)
    already_done: list[int] = field(default_factory=list)
    outcomes: list[TaskOutcome] = field(default_factory=list)
    parent_run_id: str | None = None

    @property
    def job_id(self) -> str | None:
        """The array job ids, comma-separated as ``sacct -j`` and ``scancel`` take them."""
        return ",".join(self.job_ids) or None

    @property
    def failed(self) -> list[TaskOutcome]:
        return [o for o in self.outcomes if not o.ok]

    def to_dict(self) -> dict[str, object]:
        return {
            "manifest": str(self.manifest),
            "job_id": self.job_id,
            "job_ids": self.job_ids,
            "submitted": self.submitted,
            "already_done": self.already_done,
            "failed": [o.row.index for o in self.failed],
            "parent_run_id": self.parent_run_id,
        }


class GridInterrupted(WorkflowError):
    """The launcher got SIGINT/SIGTERM; the array was cancelled."""

    def __init__(self, signum: int, job_ids: Sequence[str]) -> None:
        super().__init__(
            f"interrupted by {signal.Signals(signum).name}; "
            f"cancelled array job {','.join(job_ids) or '(none submitted yet)'}"
        )
        self.signum = signum


@contextlib.contextmanager
def _cancel_on_signal(jobs: list[str]) -> Iterator[None]:
    """Turn SIGINT/SIGTERM into :class:`GridInterrupted` after ``scancel`` of every job."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        for job_id in jobs:
            slurm.scancel(job_id)
        raise GridInterrupted(signum, jobs)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def array_task_row(environ: Mapping[str, str]) -> int:
    """Manifest row of the running array task: ``SLURM_ARRAY_TASK_ID`` + the chunk's offset."""
    try:
        task = int(environ["SLURM_ARRAY_TASK_ID"])
        offset = int(environ.get(ENV_INDEX_OFFSET, "0"))
    except KeyError:
        raise WorkflowError("not an array task: SLURM_ARRAY_TASK_ID is not set") from None
    except ValueError:
        raise WorkflowError(
            f"SLURM_ARRAY_TASK_ID={environ['SLURM_ARRAY_TASK_ID']!r} / {ENV_INDEX_OFFSET}="
            f"{environ.get(ENV_INDEX_OFFSET)!r}: expected integers"
        ) from None
    return task + offset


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


def _watch(jobs: Mapping[str, ArrayChunk], poll_seconds: float) -> dict[int, TaskStatus]:
    """Poll accounting until every row of every array is final; return their last status.

    ``jobs`` maps each array job id to its chunk; the result is keyed by manifest row.
    """
    wanted = {row for chunk in jobs.values() for row in chunk.rows}
    done: dict[int, TaskStatus] = {}
    gone_since: float | None = None
    desc = f"array {','.join(jobs)}" if len(jobs) < 4 else f"{len(jobs)} arrays"
    with tqdm(total=len(wanted), desc=desc, unit="task") as bar:
        while True:
            states: dict[int, TaskStatus] = {}
            queued: set[int] = set()
            going = [j for j, chunk in jobs.items() if not set(chunk.rows) <= done.keys()]
            by_job = slurm.arrays_states(going)
            for job_id, tasks in slurm.arrays_queued(going).items():
                offset = jobs[job_id].offset
                states.update({task + offset: st for task, st in by_job[job_id].items()})
                queued.update(task + offset for task in tasks)
            for index in sorted(wanted - done.keys()):
                seen = states.get(index)
                if seen is None:
                    continue
                # An attempt's end is the task's only once the controller holds it no more: a
                # task on a lost node (NODE_FAIL) or a preempted one (PREEMPTED) with --requeue
                # is pending again, while accounting may still show the old attempt's state.
                ended = seen.state.final or seen.state is TaskState.PREEMPTED
                if ended and index not in queued:
                    done[index] = seen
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
    """Submit every unfinished row of the manifest as array job(s) and wait for them.

    Returns the report; raises :class:`WorkflowError` naming each failed task and its log
    (finished results of the others stay in place, so a rerun submits only those).
    """
    manifest = read_manifest(manifest_path)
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
    template = Path(options.template)
    if not template.is_file():
        raise WorkflowError(f"{template}: sbatch template not found")
    indices = [r.index for r in todo]
    limit = options.max_array_size or slurm.max_array_size()
    chunks = slurm.split_array(indices, limit)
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
    common = [
        f"--job-name={options.job_name}",
        f"--output={log_dir}/%A_%a.out",
        "--export=ALL",
        *options.sbatch_args,
    ]
    jobs: dict[str, ArrayChunk] = {}
    with _cancel_on_signal(report.job_ids):
        for chunk in chunks:
            spec = f"--array={slurm.array_spec(chunk.task_ids, options.max_parallel)}"
            after = []
            if options.max_parallel and report.job_ids:
                # chained: the launch as a whole never runs more than max_parallel tasks
                after = [f"--dependency=afterany:{report.job_ids[-1]}"]
            chunk_env = {**task_env, ENV_INDEX_OFFSET: str(chunk.offset)}
            try:
                job_id = slurm.sbatch([spec, *after, *common], str(template), env=chunk_env)
            except WorkflowError:
                for submitted in report.job_ids:  # all of the launch or none of it
                    slurm.scancel(submitted)
                raise
            report.job_ids.append(job_id)
            jobs[job_id] = chunk
            log.info("submitted array job %s: offset %d, %s", job_id, chunk.offset, spec)
        report.submitted = indices
        statuses = _watch(jobs, options.poll_seconds)
    for job_id, chunk in jobs.items():
        for row in (manifest.row(i) for i in chunk.rows):
            status = statuses[row.index]
            log_path = log_dir / f"{job_id}_{row.index - chunk.offset}.out"
            report.outcomes.append(TaskOutcome(row, status.state, status.exit_code, log_path))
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
            f"{report.job_id} failed (rerun submits only these):\n  {lines}"
        )
    return report
