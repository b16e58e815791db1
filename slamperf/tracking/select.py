"""Pick the runs a figure or table needs, by tags only (never by run ids typed by hand).

Figures are chosen by what they show, from the tags the grid-point training sets on every
configuration run (``slamperf.grid.task.run_tags``): ``slamperf.freeze`` (the freezing
configuration, ``train.freeze.schedule``; ``new-only``, only the new
layers train, is Experiment 1's frozen baseline; ``+conv5`` is the final
configuration) and ``slamperf.loss`` (:class:`Loss`, ``train.loss.kind``). The
``slamperf.experiment_group`` tag is not used: one grid point feeds several figures (the
``new-only``/CE point is Figure 2 and a line of Figures 3-4). Extra ``where`` tags (e.g.
``slamperf.split=random``, or ``slamperf.experiment_group=exp3``) narrow every selection
when a grid holds several runs per figure slot.
Which tags each figure needs: :mod:`slamperf.tracking.needs`.
Only FINISHED runs of kind ``config`` count.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Mapping
from enum import StrEnum
from pathlib import Path

import numpy as np

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.errors import TrackingError
from slamperf.tracking.observer import FINAL_MATRICES
from slamperf.tracking.runs import KIND_TAG, RunKind


class Loss(StrEnum):
    """The classification losses the figures compare (``mse`` runs have no class matrices)."""

    CE = "ce"
    EMD2 = "emd2"


class Head(StrEnum):
    """RPE components: translation and rotation."""

    T = "t"
    R = "r"


HEAD_TITLES = {Head.T: "translation RPE", Head.R: "rotation RPE"}


def finished_runs(client, experiment_id: str, tags: Mapping[str, str] | None = None) -> list:
    """FINISHED configuration runs whose tags equal ``tags``, ordered by run name then id."""
    from mlflow.entities import ViewType

    wanted = {KIND_TAG: RunKind.CONFIG.value, **(tags or {})}
    clauses = [f"tags.`{k}` = '{v}'" for k, v in wanted.items()]
    clauses.append("attributes.status = 'FINISHED'")
    runs, token = [], None
    while True:
        page = client.search_runs(
            [experiment_id],
            filter_string=" and ".join(clauses),
            run_view_type=ViewType.ACTIVE_ONLY,
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            break
    return sorted(runs, key=lambda r: (r.info.run_name or "", r.info.run_id))


def _describe(tags: Mapping[str, str]) -> str:
    return ", ".join(f"{k}={v}" for k, v in tags.items())


def one_run(client, experiment_id: str, tags: Mapping[str, str], figure: str):
    """The single FINISHED run with ``tags``; a :class:`TrackingError` naming the figure if not."""
    runs = finished_runs(client, experiment_id, tags)
    if not runs:
        raise TrackingError(
            f"{figure}: no FINISHED run in experiment {experiment_id} with {_describe(tags)}; "
            "run that configuration of the grid first"
        )
    if len(runs) > 1:
        ids = ", ".join(r.info.run_id for r in runs)
        raise TrackingError(
            f"{figure}: {len(runs)} FINISHED runs with {_describe(tags)} ({ids}); expected one "
            "— tag them apart (e.g. slamperf.hypothesis) or delete the extra runs"
        )
    return runs[0]


def final_matrix(client, run, name: str, figure: str) -> np.ndarray:
    """The K×K matrix ``name`` logged at the end of ``run`` (in ``matrices/final.json``)."""
    from mlflow.exceptions import MlflowException

    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = Path(client.download_artifacts(run.info.run_id, FINAL_MATRICES, tmp))
            data = json.loads(local.read_text())["matrices"]
        except (MlflowException, OSError, KeyError) as err:
            raise TrackingError(
                f"{figure}: run {run.info.run_id} has no artifact {FINAL_MATRICES}: {err}"
            ) from err
    if name not in data:
        raise TrackingError(
            f"{figure}: run {run.info.run_id} artifact {FINAL_MATRICES} has no matrix {name} "
            f"(has {sorted(data)})"
        )
    matrix = np.asarray(data[name], dtype=float)
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise TrackingError(
            f"{figure}: run {run.info.run_id} {FINAL_MATRICES} {name}: shape {matrix.shape}; "
            "expected K×K"
        )
    return matrix


def history(client, run, key: str, figure: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of metric ``key`` of ``run``, by step; one value per step."""
    points = client.get_metric_history(run.info.run_id, key)
    if not points:
        raise TrackingError(f"{figure}: run {run.info.run_id} has no metric {key}")
    by_step: dict[int, float] = {}
    for point in sorted(points, key=lambda m: (m.step, m.timestamp)):
        by_step.setdefault(point.step, point.value)
    steps = np.array(sorted(by_step), dtype=int)
    return steps, np.array([by_step[s] for s in steps], dtype=float)
