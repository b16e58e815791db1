"""Find-or-create runs, so that a retried or requeued task never duplicates its run.

A configuration's run is identified by the tag ``slamperf.config_hash`` within the study's
experiment (not by the parent: a relaunched grid reuses the runs its configurations already
have). A grid launch's parent run is identified the same way by ``slamperf.grid_hash``.
What a task does with the run it finds depends on the run's status, see :class:`RunOutcome`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.config import config_hash
from slamperf.errors import TrackingError
from slamperf.tracking.tags import PREFIX, clean

log = logging.getLogger(__name__)

CONFIG_HASH_TAG = f"{PREFIX}config_hash"
GRID_HASH_TAG = f"{PREFIX}grid_hash"
KIND_TAG = f"{PREFIX}kind"
PARENT_TAG = "mlflow.parentRunId"  # what the MLflow UI nests runs by
RUN_NAME_TAG = "mlflow.runName"


class RunKind(StrEnum):
    """``slamperf.kind`` of a run."""

    LAUNCH = "launch"
    CONFIG = "config"


class RunOutcome(StrEnum):
    """What :func:`find_or_create_run` did."""

    CREATED = "created"  # no run had this hash: a new one, RUNNING
    RESUMED = "resumed"  # a RUNNING/FAILED/KILLED run (a crashed try): set RUNNING again
    FINISHED = "finished"  # a FINISHED run: the task should skip its work


@dataclass(frozen=True)
class RunHandle:
    run_id: str
    outcome: RunOutcome


def _client(uri: str):
    from mlflow import MlflowClient

    return MlflowClient(tracking_uri=uri)


def find_runs(uri: str, experiment_id: str, tag: str, value: str) -> list:
    """Active (not deleted) runs of the experiment whose ``tag`` equals ``value``, oldest first."""
    from mlflow.entities import ViewType

    if "'" in value:
        raise TrackingError(f"tag {tag}: value {value!r} must not contain a quote")
    runs = _client(uri).search_runs(
        [experiment_id],
        filter_string=f"tags.`{tag}` = '{value}'",
        run_view_type=ViewType.ACTIVE_ONLY,
        max_results=1000,
        order_by=["attributes.start_time ASC"],
    )
    return list(runs)


def find_or_create_run(
    uri: str,
    experiment_id: str,
    tag: str,
    value: str,
    *,
    run_name: str | None = None,
    tags: Mapping[str, Any] | None = None,
) -> RunHandle:
    """The run whose ``tag`` is ``value`` in the experiment, created when there is none.

    A found run that is not FINISHED is set RUNNING again and gets ``tags`` re-applied (a
    requeued task may run on another node under another SLURM job id). If several runs carry
    the value (only possible if two launchers raced), the oldest wins and the others are
    reported in the log, never silently merged.
    """
    from mlflow.entities import RunStatus, RunTag

    client = _client(uri)
    all_tags = clean({**(tags or {}), tag: value})
    found = find_runs(uri, experiment_id, tag, value)
    if not found:
        run = client.create_run(experiment_id, tags=all_tags, run_name=run_name)
        return RunHandle(run.info.run_id, RunOutcome.CREATED)
    run = found[0]
    if len(found) > 1:
        others = ", ".join(r.info.run_id for r in found[1:])
        log.warning(
            "%s=%s has %d runs; using %s (others: %s)",
            tag,
            value,
            len(found),
            run.info.run_id,
            others,
        )
    if run.info.status == RunStatus.to_string(RunStatus.FINISHED):
        return RunHandle(run.info.run_id, RunOutcome.FINISHED)
    client.update_run(run.info.run_id, status="RUNNING")
    client.log_batch(run.info.run_id, tags=[RunTag(k, v) for k, v in all_tags.items()])
    return RunHandle(run.info.run_id, RunOutcome.RESUMED)


def start_launch_run(
    uri: str,
    experiment_id: str,
    grid: Mapping[str, Any],
    *,
    name: str | None = None,
    tags: Mapping[str, Any] | None = None,
) -> RunHandle:
    """Parent run of one grid launch, found again by the grid's hash on a relaunch."""
    return find_or_create_run(
        uri,
        experiment_id,
        GRID_HASH_TAG,
        config_hash(grid),
        run_name=name,
        tags={**(tags or {}), KIND_TAG: RunKind.LAUNCH.value},
    )


def finish_run(uri: str, run_id: str, status: str = "FINISHED") -> None:
    """Mark a run terminated (``FINISHED``, ``FAILED`` or ``KILLED``)."""
    if status not in {"FINISHED", "FAILED", "KILLED"}:
        raise TrackingError(f"run {run_id}: status {status!r}; expected FINISHED|FAILED|KILLED")
    _client(uri).set_terminated(run_id, status=status)


def find_training_run(
    uri: str,
    experiment: str,
    run_dir: str | Path,
    *,
    run_id: str | None = None,
    config_hash: str | None = None,
) -> str:
    """The MLflow run that logged the training of ``run_dir``.

    As a resumed training finds its run again: by the tag
    ``slamperf.config_hash`` (the grid point's id, what the grid-point training tags) when given,
    else by ``slamperf.run_dir`` (the run directory the observer recorded); ``run_id``
    skips the search.
    """
    from mlflow import MlflowClient
    from mlflow.exceptions import MlflowException

    from slamperf.tracking.store import experiment_id

    if run_id:
        try:
            MlflowClient(tracking_uri=uri).get_run(run_id)
        except MlflowException as err:
            raise TrackingError(f"{uri}: no run {run_id}: {err}") from err
        return run_id
    exp_id = experiment_id(uri, experiment)
    tag, value = (
        (CONFIG_HASH_TAG, config_hash)
        if config_hash
        else (f"{PREFIX}run_dir", str(Path(run_dir).resolve()))
    )
    found = find_runs(uri, exp_id, tag, value)
    if not found:
        raise TrackingError(
            f"{uri}: experiment {experiment!r} has no run with {tag}={value}; was the training "
            "logged there (slamperf train --manifest --tracking-uri)? Or pass --run-id"
        )
    if len(found) > 1:
        log.warning("%s=%s has %d runs; using the oldest", tag, value, len(found))
    return found[0].info.run_id
