"""Thin wrappers over the SLURM commands the grid launcher needs: sbatch, sacct, scancel.

Task states come from accounting (``sacct -X``), as on the Alliance clusters, where array
tasks appear by their own rows (``1234_7``) and the not-yet-started rest as one row
(``1234_[8-15%4]``). A state that is not final is treated as "still going"; whether a
configuration succeeded is decided by its result file, not by the state alone.
"""

from __future__ import annotations

import bisect
import logging
import re
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum

from slamperf.errors import WorkflowError

log = logging.getLogger(__name__)


class TaskState(StrEnum):
    """SLURM job states as sacct prints them (first word; ``CANCELLED by 0`` → CANCELLED)."""

    PENDING = "PENDING"
    RUNNING = "RUNNING"
    REQUEUED = "REQUEUED"
    SUSPENDED = "SUSPENDED"
    COMPLETING = "COMPLETING"
    PREEMPTED = "PREEMPTED"
    COMPLETED = "COMPLETED"
    FAILED = "FAILED"
    CANCELLED = "CANCELLED"
    TIMEOUT = "TIMEOUT"
    OUT_OF_MEMORY = "OUT_OF_MEMORY"
    NODE_FAIL = "NODE_FAIL"
    BOOT_FAIL = "BOOT_FAIL"
    DEADLINE = "DEADLINE"
    UNKNOWN = "UNKNOWN"

    @classmethod
    def parse(cls, text: str) -> TaskState:
        word = text.split()[0] if text.strip() else "UNKNOWN"
        try:
            return cls(word)
        except ValueError:
            return cls.UNKNOWN

    @property
    def final(self) -> bool:
        """No further change to this attempt; a ``--requeue`` task may run again (NODE_FAIL,
        PREEMPTED): the watcher also asks the queue."""
        return self in _FINAL


_FINAL = frozenset(
    {
        TaskState.COMPLETED,
        TaskState.FAILED,
        TaskState.CANCELLED,
        TaskState.TIMEOUT,
        TaskState.OUT_OF_MEMORY,
        TaskState.NODE_FAIL,
        TaskState.BOOT_FAIL,
        TaskState.DEADLINE,
    }
)


@dataclass(frozen=True)
class TaskStatus:
    """One array task as accounting sees it."""

    index: int
    state: TaskState
    exit_code: str
    raw_job_id: str


def _run(cmd: Sequence[str], timeout: float = 60, env: Mapping[str, str] | None = None) -> str:
    try:
        done = subprocess.run(list(cmd), capture_output=True, text=True, timeout=timeout, env=env)
    except FileNotFoundError:
        raise WorkflowError(f"{cmd[0]}: not found; is SLURM installed on this machine?") from None
    except subprocess.TimeoutExpired:
        raise WorkflowError(f"{' '.join(cmd)}: no answer within {timeout:.0f} s") from None
    if done.returncode != 0:
        raise WorkflowError(
            f"{' '.join(cmd)}: exit {done.returncode}: {(done.stderr or done.stdout).strip()}"
        )
    return done.stdout


def array_spec(indices: Iterable[int], max_parallel: int | None = None) -> str:
    """``--array`` value for ``indices``: ranges compressed, ``%max_parallel`` appended.

    >>> array_spec([0, 1, 2, 5, 7, 8], 4)
    '0-2,5,7-8%4'
    """
    values = sorted(set(indices))
    if not values:
        raise WorkflowError("array_spec: no indices to submit")
    parts: list[str] = []
    start = prev = values[0]
    for value in [*values[1:], None]:
        if value is not None and value == prev + 1:
            prev = value
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if value is not None:
            start = prev = value
    spec = ",".join(parts)
    return f"{spec}%{max_parallel}" if max_parallel else spec


def max_array_size() -> int:
    """The cluster's ``MaxArraySize``: array indices must be below it."""
    for line in _run(["scontrol", "show", "config"]).splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "MaxArraySize":
            return int(value.strip())
    raise WorkflowError("scontrol show config: no MaxArraySize line")


@dataclass(frozen=True)
class ArrayChunk:
    """Manifest rows submitted as one array job: task id = row index - ``offset``."""

    offset: int
    rows: tuple[int, ...]

    @property
    def task_ids(self) -> list[int]:
        return [row - self.offset for row in self.rows]


def split_array(indices: Iterable[int], limit: int) -> list[ArrayChunk]:
    """Rows as the fewest array jobs whose task ids stay below ``limit`` (``MaxArraySize``).

    Rows that all fit make one array whose task ids are the row indices (``JOB_i`` is row
    i in accounting). Otherwise each chunk starts at its smallest row (its offset) and takes
    every further row below offset + limit, so n consecutive rows make ceil(n / limit)
    arrays and a rerun's few scattered rows as few as their spread needs.

    >>> [(c.offset, c.task_ids) for c in split_array([0, 1, 2, 5, 9], 3)]
    [(0, [0, 1, 2]), (5, [0]), (9, [0])]
    """
    if limit < 1:
        raise WorkflowError(f"MaxArraySize is {limit}: this cluster takes no array jobs")
    values = sorted(set(indices))
    if values and values[-1] < limit:
        return [ArrayChunk(0, tuple(values))]
    chunks: list[ArrayChunk] = []
    start = 0
    while start < len(values):
        offset = values[start]
        end = bisect.bisect_left(values, offset + limit, lo=start)
        chunks.append(ArrayChunk(offset, tuple(values[start:end])))
        start = end
    return chunks


def sbatch(args: Sequence[str], script: str, env: Mapping[str, str] | None = None) -> str:
    """Submit ``script`` with ``args`` (and ``env`` exported to it); return the job id."""
    out = _run(["sbatch", "--parsable", *args, script], env=env).strip()
    job_id = out.split(";")[0]
    if not job_id.isdigit():
        raise WorkflowError(f"sbatch: unexpected answer {out!r}; expected a job id")
    return job_id


_TASK = re.compile(r"^(\d+)_(\d+)$")
_PENDING = re.compile(r"^(\d+)_\[([^\]]+)\]$")


def _expand(spec: str) -> list[int]:
    """Indices of a sacct pending group such as ``3-5,9%2``."""
    out: list[int] = []
    for part in spec.split("%")[0].split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def parse_sacct(text: str, job_id: str) -> dict[int, TaskStatus]:
    """Parse ``sacct -X -n -P -o JobID,JobIDRaw,State,ExitCode`` lines of array ``job_id``."""
    tasks: dict[int, TaskStatus] = {}
    for line in text.splitlines():
        fields = line.strip().split("|")
        if len(fields) < 4:
            continue
        name, raw, state, exit_code = fields[:4]
        if (m := _TASK.match(name)) and m.group(1) == job_id:
            index = int(m.group(2))
            tasks[index] = TaskStatus(index, TaskState.parse(state), exit_code, raw)
        elif (m := _PENDING.match(name)) and m.group(1) == job_id:
            for index in _expand(m.group(2)):
                # not started yet: the group's state (PENDING, or CANCELLED if cancelled)
                tasks.setdefault(index, TaskStatus(index, TaskState.parse(state), exit_code, raw))
    return tasks


def array_states(job_id: str) -> dict[int, TaskStatus]:
    """Accounting's view of every task of array ``job_id`` that it knows about yet."""
    out = _run(["sacct", "-X", "-n", "-P", "-j", job_id, "-o", "JobID,JobIDRaw,State,ExitCode"])
    return parse_sacct(out, job_id)


def arrays_states(job_ids: Sequence[str]) -> dict[str, dict[int, TaskStatus]]:
    """:func:`array_states` of several arrays in one ``sacct`` call (one launch's chunks)."""
    out = _run(
        ["sacct", "-X", "-n", "-P", "-j", ",".join(job_ids), "-o", "JobID,JobIDRaw,State,ExitCode"]
    )
    return {job_id: parse_sacct(out, job_id) for job_id in job_ids}


def arrays_queued(job_ids: Sequence[str]) -> dict[str, set[int]]:
    """:func:`queued_tasks` of several arrays in one ``squeue`` call.

    One call per poll whatever the number of chunks (a call per array took 13.5 s a poll for
    91 arrays on a loaded 2-core machine). When the controller has purged one of them and
    refuses the list, each is asked on its own.
    """
    try:
        out = _run(["squeue", "-h", "-r", "-j", ",".join(job_ids), "-o", "%i"], timeout=60)
    except WorkflowError as err:
        if "Invalid job id" in str(err):
            return {job_id: queued_tasks(job_id) for job_id in job_ids}
        raise
    queued: dict[str, set[int]] = {job_id: set() for job_id in job_ids}
    for line in out.split():
        if (m := _TASK.match(line)) and m.group(1) in queued:
            queued[m.group(1)].add(int(m.group(2)))
    return queued


def queued_tasks(job_id: str) -> set[int]:
    """Indices of array ``job_id`` still known to the controller (pending or running)."""
    try:
        out = _run(["squeue", "-h", "-r", "-j", job_id, "-o", "%i"], timeout=60)
    except WorkflowError as err:
        if "Invalid job id" in str(err):  # purged from the controller: nothing queued
            return set()
        raise
    indices: set[int] = set()
    for line in out.split():
        if (m := _TASK.match(line)) and m.group(1) == job_id:
            indices.add(int(m.group(2)))
    return indices


def scancel(job_id: str) -> None:
    """Cancel the whole array (best effort: the job may have just ended)."""
    try:
        _run(["scancel", job_id], timeout=30)
    except WorkflowError as err:
        log.warning("%s", err)
