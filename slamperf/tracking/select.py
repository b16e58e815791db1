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
Only FINISHED runs of kind ``config`` count. :class:`Group` (``slamperf.input`` ×
``slamperf.slam_backend``) is what the figures, the results table and the summary keep apart.
"""

from __future__ import annotations

import itertools
import json
import math
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.errors import TrackingError
from slamperf.tracking.observer import FINAL_MATRICES
from slamperf.tracking.runs import KIND_TAG, RUN_NAME_TAG, RunKind
from slamperf.tracking.store import database_engine, is_database_uri


class Loss(StrEnum):
    """The classification losses the figures compare (``mse`` runs have no class matrices)."""

    CE = "ce"
    EMD2 = "emd2"


class Head(StrEnum):
    """RPE components: translation and rotation."""

    T = "t"
    R = "r"


HEAD_TITLES = {Head.T: "translation RPE", Head.R: "rotation RPE"}

#: The sensor a run's network sees (``train.model.input``, set by the grid-point training) and
#: the SLAM system whose error it predicts (from the label set's SLAM ``run.json``).
INPUT_TAG = "slamperf.input"
BACKEND_TAG = "slamperf.slam_backend"
#: A run without :data:`INPUT_TAG` predates lidar input: it saw stereo images.
DEFAULT_INPUT = "stereo"


@dataclass(frozen=True, order=True)
class Group:
    """Input × SLAM backend: runs of different groups are never compared on one row or curve.

    Scores of a lidar and a stereo model, or of two backends' labels (each its own label
    table and class edges), answer different questions; the table, the summary and the
    figures keep them apart. ``backend`` is ``""`` for a run that does not name one.
    """

    input: str
    backend: str

    @classmethod
    def of(cls, tags: Mapping[str, str]) -> Group:
        return cls(tags.get(INPUT_TAG) or DEFAULT_INPUT, tags.get(BACKEND_TAG) or "")

    @property
    def label(self) -> str:
        """``lidar, kiss_icp`` (``lidar`` without a backend): figure titles, summary lines."""
        return ", ".join(p for p in (self.input, self.backend) if p)

    @property
    def slug(self) -> str:
        """``lidar-kiss_icp``: a file name's suffix (``+`` of ``stereo+lidar`` kept)."""
        return "-".join(p for p in (self.input, self.backend) if p)


def finished_runs(
    client,
    experiment_id: str,
    tags: Mapping[str, str] | None = None,
    group: Group | None = None,
) -> list:
    """FINISHED configuration runs whose tags equal ``tags``, ordered by run name then id;
    with ``group`` only that :class:`Group`'s (filtered here: an untagged run is stereo, which
    no tag filter of MLflow can say).

    MLflow ``Run`` objects, params included; pages of the store's largest size (50,000
    runs), not MLflow's default 1,000; from an ``http(s)://`` server in
    :data:`SERVED_SLICES` concurrent searches (:func:`_served_search`). A table over many
    runs wants :func:`finished_summaries`.
    """
    wanted = {KIND_TAG: RunKind.CONFIG.value, **(tags or {})}
    clauses = [f"tags.`{k}` = '{v}'" for k, v in wanted.items()]
    clauses.append("attributes.status = 'FINISHED'")
    where = " and ".join(clauses)
    if str(client.tracking_uri).startswith(("http://", "https://")):
        runs = _served_search(client, experiment_id, where)
    else:
        runs = _all_pages(client, experiment_id, where)
    if group is not None:
        runs = [r for r in runs if Group.of(r.data.tags) == group]
    return sorted(runs, key=lambda r: (r.info.run_name or "", r.info.run_id))


def _all_pages(client, experiment_id: str, where: str) -> list:
    """Every active run of ``search_runs(where)``, page after page of the largest size."""
    from mlflow.entities import ViewType
    from mlflow.store.tracking import SEARCH_MAX_RESULTS_THRESHOLD

    runs, token = [], None
    while True:
        page = client.search_runs(
            [experiment_id],
            filter_string=where,
            run_view_type=ViewType.ACTIVE_ONLY,
            max_results=SEARCH_MAX_RESULTS_THRESHOLD,
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


#: Start-time slices an ``http://`` server's search is cut into, and how many of them are
#: asked at once. The server builds and serialises every run's ~90 params, tags and metrics
#: in one worker per request: one search of 1,008 runs took ~60 s at load 8 on the 2-core VM
#: while the client parsed its answer in ~4 s of CPU. Slices in flight at once keep both of
#: ``slamperf mlflow serve``'s workers busy and overlap the client's parsing with them.
SERVED_SLICES = 8
SERVED_CONCURRENT = 4


def _served_search(client, experiment_id: str, where: str) -> list:
    """:func:`_all_pages` of ``where`` through the MLflow REST API in start-time slices.

    The first and latest ``attributes.start_time`` of the matching runs (two searches of one
    run each, sorted by the server) bound :data:`SERVED_SLICES` equal intervals; the first
    is open below and the last open above, so every run (one started since included) is in
    exactly one slice whatever the spread of start times. A run found twice (not seen;
    guarded all the same) counts once.
    """
    from concurrent.futures import ThreadPoolExecutor

    from mlflow.entities import ViewType

    def bound(order: str) -> int | None:
        found = client.search_runs(
            [experiment_id],
            filter_string=where,
            run_view_type=ViewType.ACTIVE_ONLY,
            max_results=1,
            order_by=[f"attributes.start_time {order}"],
        )
        return found[0].info.start_time if found else None

    with ThreadPoolExecutor(SERVED_CONCURRENT) as pool:
        first, last = pool.map(bound, ["ASC", "DESC"])
        if first is None or last is None:
            return []
        # SERVED_SLICES - 1 edges (fewer when start times are that close): slices below the
        # first, between each two, from the last on
        edges = sorted(
            {first + (last - first) * k // SERVED_SLICES for k in range(1, SERVED_SLICES)}
        )
        slices = [f"{where} and attributes.start_time < {edges[0]}"]
        slices += [
            f"{where} and attributes.start_time >= {lo} and attributes.start_time < {hi}"
            for lo, hi in itertools.pairwise(edges)
        ]
        slices.append(f"{where} and attributes.start_time >= {edges[-1]}")
        parts = list(pool.map(lambda part: _all_pages(client, experiment_id, part), slices))
    return list({run.info.run_id: run for part in parts for run in part}.values())


@dataclass(frozen=True)
class RunSummary:
    """What the results table, the study summary and the evidence read of a run.

    ``run_name`` as MLflow gives it (the ``mlflow.runName`` tag when the run's name is empty,
    else ``None``); ``tags`` all of the run's tags; ``metrics`` each metric's latest value
    (NaN as NaN). No params and no metric histories.
    """

    run_id: str
    run_name: str | None
    tags: Mapping[str, str]
    metrics: Mapping[str, float]


def finished_summaries(
    client, experiment_id: str, tags: Mapping[str, str] | None = None
) -> list[RunSummary]:
    """:func:`finished_runs`, reduced to :class:`RunSummary` (same runs, same order).

    On a database store (SQLite, PostgreSQL, ...) read straight from its tables by
    :func:`_database_summaries`; on any other store (an ``http://`` server, a file store)
    through ``search_runs``.
    """
    if is_database_uri(client.tracking_uri):
        return _database_summaries(client.tracking_uri, experiment_id, tags or {})
    return [
        RunSummary(r.info.run_id, r.info.run_name, dict(r.data.tags), dict(r.data.metrics))
        for r in finished_runs(client, experiment_id, tags)
    ]


def _database_summaries(uri: str, experiment_id: str, tags: Mapping[str, str]) -> list[RunSummary]:
    """The runs of :func:`finished_runs` from the store's ``runs``, ``tags`` and
    ``latest_metrics`` tables: three queries, whatever the number of runs.

    Why not ``search_runs``: it builds an ORM object for every param, tag and latest metric
    of every run (~90 params a run in this project, none of which a table shows); at 1,000
    runs that was 8 of the results table's 8.6 s on a quiet machine (~40 s at load 15),
    while these rows come back in a fraction of a second. The tables are named by MLflow's
    own models (``mlflow.store.tracking.dbmodels``), which are the schema the installed
    MLflow migrated the store to (the client that found the experiment checked that); the
    selection is ``search_runs``' own: the experiment's active runs, status FINISHED, each
    tag equal, latest metric values with ``is_nan`` turned back into NaN.
    ``tests/test_tracking_select.py`` checks the result against ``search_runs`` on SQLite
    and PostgreSQL.
    """
    import sqlalchemy as sa
    from mlflow.store.tracking.dbmodels.models import SqlLatestMetric, SqlRun, SqlTag

    wanted = {KIND_TAG: RunKind.CONFIG.value, **tags}
    chosen = sa.select(SqlRun.run_uuid, SqlRun.name).where(
        SqlRun.experiment_id == int(experiment_id),
        SqlRun.lifecycle_stage == "active",
        SqlRun.status == "FINISHED",
        *(
            sa.exists().where(
                SqlTag.run_uuid == SqlRun.run_uuid, SqlTag.key == key, SqlTag.value == value
            )
            for key, value in wanted.items()
        ),
    )
    ids = sa.select(chosen.subquery().c.run_uuid)
    engine = database_engine(uri)
    assert engine is not None  # finished_summaries checked the URI
    try:
        with engine.connect() as conn:
            names = dict(conn.execute(chosen).tuples().all())
            run_tags: dict[str, dict[str, str]] = {run: {} for run in names}
            rows = sa.select(SqlTag.run_uuid, SqlTag.key, SqlTag.value)
            for run, key, value in conn.execute(rows.where(SqlTag.run_uuid.in_(ids))):
                run_tags[run][key] = value
            metrics: dict[str, dict[str, float]] = {run: {} for run in names}
            rows = sa.select(
                SqlLatestMetric.run_uuid,
                SqlLatestMetric.key,
                SqlLatestMetric.value,
                SqlLatestMetric.is_nan,
            )
            for run, key, value, is_nan in conn.execute(
                rows.where(SqlLatestMetric.run_uuid.in_(ids))
            ):
                metrics[run][key] = math.nan if is_nan else float(value)
    finally:
        engine.dispose()
    found = [
        RunSummary(run, name or run_tags[run].get(RUN_NAME_TAG), run_tags[run], metrics[run])
        for run, name in names.items()
    ]
    return sorted(found, key=lambda r: (r.run_name or "", r.run_id))


def _describe(tags: Mapping[str, str]) -> str:
    return ", ".join(f"{k}={v}" for k, v in tags.items())


def one_run(
    client, experiment_id: str, tags: Mapping[str, str], figure: str, group: Group | None = None
):
    """The single FINISHED run with ``tags`` (of ``group``); a :class:`TrackingError` naming
    the figure if not."""
    runs = finished_runs(client, experiment_id, tags, group)
    if group is not None:
        tags = {
            **tags,
            INPUT_TAG: group.input,
            **({BACKEND_TAG: group.backend} if group.backend else {}),
        }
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
