"""One grid point: read its manifest row, train, log to MLflow, leave result.json.

``slamperf train --manifest M --index N``: run by each SLURM array task
(``slamperf/grid/array.sbatch``: row = ``$SLURM_ARRAY_TASK_ID`` + the chunk's offset) or by
one snakemake job per point (the ``train`` rule). It wires training to tracking
(``slamperf.train.train.train`` with a ``slamperf.tracking.observer.MlflowObserver``); the
MLflow run is found again by the row's id (tag ``slamperf.config_hash``), so a retried or
requeued task continues the same run, and training continues from ``checkpoint.pt``.

Requeue: when training stops on SIGTERM/SIGUSR1 (SLURM's warning before a time limit or
preemption) after writing its checkpoint, the task asks SLURM to requeue itself
(``scontrol requeue``; the template submits with ``--requeue``) and exits with
``slamperf.train.train.REQUEUE_EXIT_CODE`` (75); the next attempt resumes.
"""

from __future__ import annotations

import logging
import os
import subprocess
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

from slamperf.errors import WorkflowError
from slamperf.grid.manifest import ManifestRow, read_manifest_row
from slamperf.label.table import read_sidecar

log = logging.getLogger(__name__)

#: the label_noise rule's report beside the label table (``StudyPaths.label_noise``)
NOISE_FILE = "noise.json"


class TrainOutcome(StrEnum):
    """How training one grid point ended."""

    ALREADY_DONE = "already_done"
    TRAINED = "trained"
    REQUEUED = "requeued"


@dataclass(frozen=True)
class TrackingTarget:
    """Store, experiment and parent run made by ``slamperf grid submit`` before the tasks."""

    uri: str
    experiment_id: str
    parent_run_id: str | None = None


def _get(config: Mapping[str, Any], dotted: str) -> Any:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def run_tags(row: ManifestRow, config: Mapping[str, Any]) -> dict[str, str]:
    """MLflow tags that let figures select this run (see slamperf.tracking.tags)."""
    tags = {
        "slamperf.config_hash": row.id,
        "slamperf.hypothesis": row.hypothesis,
        "slamperf.grid_index": str(row.index),
    }
    derived = (
        ("freeze", "train.freeze.schedule"),
        ("loss", "train.loss.kind"),
        ("input", "train.model.input"),
        ("split", "labels.split.kind"),
    )
    for tag, key in derived:
        value = _get(config, key)
        if value is not None:
            tags[f"slamperf.{tag}"] = str(value)
    tags.update({f"slamperf.{k}": v for k, v in row.tags.items()})
    return tags


def label_inputs(sidecar: Path) -> tuple[list[Path], Path | None]:
    """Label plots and one SLAM ``run.json`` behind a label table, where they still exist.

    The sidecar names the SLAM run directories (``runs.<seq>.run_dir``) and, for a re-split
    table, the table it was re-split from (``resplit_from.table``); the label rule writes its
    plots into ``plots/`` beside that table, and with ``slam.repeats`` > 1 the label_noise
    rule its ``noise.json`` and ``noise_plots/`` (workflow/rules/label.smk, paths
    ``StudyPaths.label_noise*``): logged with the label set, they are the repeat-vs-repeat
    ceiling beside the run's scores. Every sequence's ``run.json`` names the same backend and
    image, so the first sequence's stands for all.
    """
    data = read_sidecar(sidecar) or {}
    source = Path((data.get("resplit_from") or {}).get("table") or sidecar)
    plots = []
    for folder in (source.parent / "plots", source.parent / "noise_plots"):
        plots += sorted(p for p in folder.iterdir() if p.is_file()) if folder.is_dir() else []
    if (source.parent / NOISE_FILE).is_file():
        plots.append(source.parent / NOISE_FILE)
    runs = data.get("runs") or {}
    run_dir = (runs[min(runs)] or {}).get("run_dir") if runs else None
    run_json = Path(run_dir) / "run.json" if run_dir else None
    return plots, run_json if run_json and run_json.is_file() else None


def _observer(row: ManifestRow, config: Mapping[str, Any], tracking: TrackingTarget) -> Any:
    from slamperf.tracking.observer import MlflowObserver

    table = _get(config, "train.table")
    sidecar = Path(table).with_suffix(".json") if table else None
    if not (sidecar and sidecar.is_file()):
        sidecar = None
    plots, run_json = label_inputs(sidecar) if sidecar else ([], None)
    return MlflowObserver(
        tracking.uri,
        tracking.experiment_id,
        tracking.parent_run_id,
        run_tags(row, config),
        label_sidecar=sidecar,
        label_plots=plots,
        label_noise=next((p for p in plots if p.name == NOISE_FILE), None),
        slam_run_json=run_json,
    )


def _requeue() -> None:
    job = os.environ.get("SLURM_JOB_ID")
    if not job:
        raise WorkflowError("training was interrupted outside SLURM; rerun it to resume")
    subprocess.run(["scontrol", "requeue", job], check=True, timeout=60)


def run_task(
    manifest_path: str | Path, index: int, tracking: TrackingTarget | None = None
) -> TrainOutcome:
    """Train row ``index`` of the manifest unless its result file already exists."""
    from slamperf.train.train import TrainingInterrupted, train

    row = read_manifest_row(manifest_path, index)
    if row.result_path.is_file():
        log.info("row %d (%s): %s exists; nothing to do", index, row.id, row.result_path)
        return TrainOutcome.ALREADY_DONE
    config = row.load_config()
    observers = [_observer(row, config, tracking)] if tracking else []
    # Nothing logged or made before train() has checked its input: bad input is one line
    # (train() says where it trains once the checks passed, and makes the run directory).
    try:
        # resume=True: continue from checkpoint.pt when a previous attempt left one
        train(config, row.run_dir, observers=observers, resume=True)
    except TrainingInterrupted:
        log.warning("row %d (%s): interrupted after checkpoint; requeueing", index, row.id)
        _requeue()
        return TrainOutcome.REQUEUED
    if not row.result_path.is_file():
        raise WorkflowError(f"row {index} ({row.id}): training returned without {row.result_path}")
    log.info("row %d (%s, %s): trained into %s", index, row.id, row.hypothesis, row.run_dir)
    return TrainOutcome.TRAINED
