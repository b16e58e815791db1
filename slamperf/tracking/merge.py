"""Import per-task stores into one store, idempotently.

For clusters whose compute nodes cannot reach a tracking server: each task logs into its own
SQLite store (on node-local or its own file), and ``slamperf mlflow merge SRC... --into URI``
copies every run — tags, params, full metric histories, artifacts and logged models —
into the experiment of the same name in the target. MLflow cannot create a run with a given
id, so a copied run carries ``slamperf.merged_from`` = its source run id, and
``slamperf.merge_complete`` = ``true`` once everything is copied: a second merge skips
complete copies (adds nothing) and redoes a copy that a crash left half done. Parent links
(``mlflow.parentRunId``) are rewritten to the copied parent, or kept when the parent already
lives in the target (a launcher that created the parent there).
"""

from __future__ import annotations

import logging
import math
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.errors import TrackingError
from slamperf.tracking.runs import PARENT_TAG
from slamperf.tracking.store import database_engine, init_store, sqlite_uri
from slamperf.tracking.tags import PREFIX

if TYPE_CHECKING:
    import sqlalchemy as sa
    from mlflow.entities import Metric, Run

log = logging.getLogger(__name__)

MERGED_FROM_TAG = f"{PREFIX}merged_from"
MERGE_COMPLETE_TAG = f"{PREFIX}merge_complete"


@dataclass
class MergeReport:
    """Counts of what one merge did."""

    copied: int = 0
    skipped: int = 0
    redone: int = 0
    models: int = 0
    experiments: set[str] = field(default_factory=set)


def as_uri(source: str) -> str:
    """A store URI for ``source``: URIs pass through, a ``.db`` file becomes ``sqlite:///``."""
    if "://" in source:
        return source
    path = Path(source)
    if not path.is_file():
        raise TrackingError(f"{source}: no such store file (expected a .db file or a store URI)")
    return sqlite_uri(path)


def _paged(fetch) -> Iterable:
    token = None
    while True:
        page = fetch(token)
        yield from page
        token = page.token
        if not token:
            return


def _all_runs(client, experiment_id: str) -> list:
    from mlflow.entities import ViewType

    return list(
        _paged(
            lambda token: client.search_runs(
                [experiment_id], run_view_type=ViewType.ACTIVE_ONLY, page_token=token
            )
        )
    )


def _parents_first(runs: Sequence) -> list:
    """Order runs so that a parent in the same source comes before its children."""
    ids = {r.info.run_id for r in runs}
    done: set[str] = set()
    ordered: list = []
    pending = list(runs)
    while pending:
        rest = []
        for run in pending:
            parent = run.data.tags.get(PARENT_TAG)
            if parent in ids and parent not in done and parent != run.info.run_id:
                rest.append(run)
            else:
                ordered.append(run)
                done.add(run.info.run_id)
        if len(rest) == len(pending):  # a cycle: cannot happen in MLflow, but never loop
            ordered.extend(rest)
            break
        pending = rest
    return ordered


class _Target:
    """The store runs are merged into, with an index of what it already holds."""

    def __init__(self, uri: str) -> None:
        from mlflow import MlflowClient

        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        self.experiments: dict[str, str] = {}
        self.copies: dict[str, Run] = {}  # source run id -> copied run

    def experiment(self, name: str) -> str:
        if name not in self.experiments:
            exp_id = init_store(self.uri, name).experiment_id
            self.experiments[name] = exp_id
            for run in _all_runs(self.client, exp_id):
                source = run.data.tags.get(MERGED_FROM_TAG)
                if source:
                    self.copies[source] = run
        return self.experiments[name]

    def has_run(self, run_id: str) -> bool:
        from mlflow.exceptions import MlflowException

        try:
            self.client.get_run(run_id)
        except MlflowException:
            return False
        return True


#: runs whose histories an ``http(s)://`` source is asked for together: MLflow's server takes
#: at most 100 run ids per ``get-history-bulk`` request
SERVED_RUNS = 100
#: rows asked of one ``get-history-bulk`` request, MLflow's server's own cap (25,000 in 3.18),
#: which it applies by cutting the answer short without saying so: an answer this long may be
#: cut, so its runs are asked again in halves, and one run's history that long is paged by
#: ``get_metric_history``
SERVED_ROWS = 25_000
BULK_ENDPOINT = "/ajax-api/2.0/mlflow/metrics/get-history-bulk"


def _histories(src, runs: Sequence[Run], engine: sa.Engine | None) -> dict[str, list[Metric]]:
    """Every logged value of every metric of each of ``runs``: the full histories, by run id.

    On a database store one query a run for its rows of MLflow's ``metrics`` table
    (``mlflow.store.tracking.dbmodels``, the schema the source's client checked; NaN as
    MLflow's own ``SqlMetric.to_mlflow_entity`` turns it back). An ``http(s)://`` server:
    one ``get-history-bulk`` request a metric for up to :data:`SERVED_RUNS` runs
    (:func:`_served_histories`). Why: ``get_metric_history`` is one query (or REST call) per
    metric, 66 a run in this project: a fifth of a merge's time on SQLite, ~20 s a run over
    REST. Any other store goes through ``get_metric_history``.
    """
    from mlflow.entities import Metric

    if _served(src):
        return _served_histories(src, runs)
    if engine is None:
        return {
            run.info.run_id: [
                Metric(m.key, m.value, m.timestamp, m.step)
                for key in run.data.metrics
                for m in src.get_metric_history(run.info.run_id, key)
            ]
            for run in runs
        }
    import sqlalchemy as sa
    from mlflow.store.tracking.dbmodels.models import SqlMetric

    out = {}
    with engine.connect() as conn:
        for run in runs:
            columns = (SqlMetric.key, SqlMetric.value, SqlMetric.timestamp, SqlMetric.step)
            rows = sa.select(*columns, SqlMetric.is_nan).where(
                SqlMetric.run_uuid == run.info.run_id
            )
            out[run.info.run_id] = [
                Metric(key, math.nan if is_nan else float(value), timestamp, step)
                for key, value, timestamp, step, is_nan in conn.execute(rows)
            ]
    return out


def _served(src) -> bool:
    """Whether the client ``src`` talks to a tracking server (MLflow's REST store)."""
    from mlflow.store.tracking.rest_store import RestStore

    return isinstance(src._tracking_client.store, RestStore)


def _served_histories(src, runs: Sequence[Run]) -> dict[str, list[Metric]]:
    """The histories of ``runs`` (at most :data:`SERVED_RUNS`) from an MLflow server: for each
    metric key, one ``get-history-bulk`` request (the route MLflow's UI charts use) for the
    runs that logged it; an answer of :data:`SERVED_ROWS` rows may be cut, so its runs are
    asked again in halves, down to one run paged by ``get_metric_history``."""
    from mlflow.entities import Metric
    from mlflow.utils.rest_utils import http_request, verify_rest_response

    out: dict[str, list[Metric]] = {run.info.run_id: [] for run in runs}
    by_key: dict[str, list[str]] = {}
    for run in runs:
        for key in run.data.metrics:
            by_key.setdefault(key, []).append(run.info.run_id)
    for key, run_ids in by_key.items():
        pending = [run_ids]
        while pending:
            ids = pending.pop()
            query = {"run_id": ids, "metric_key": key, "max_results": SERVED_ROWS}
            creds = src._tracking_client.store.get_host_creds()
            response = http_request(creds, BULK_ENDPOINT, "GET", params=query)
            rows = verify_rest_response(response, BULK_ENDPOINT).json().get("metrics", [])
            if len(rows) < SERVED_ROWS:
                for row in rows:
                    out[row["run_id"]].append(
                        Metric(key, float(row["value"]), int(row["timestamp"]), int(row["step"]))
                    )
            elif len(ids) > 1:
                pending += [ids[: len(ids) // 2], ids[len(ids) // 2 :]]
            else:
                out[ids[0]] += [
                    Metric(key, m.value, m.timestamp, m.step)
                    for m in src.get_metric_history(ids[0], key)
                ]
    return out


def _copy_run(
    src, target: _Target, run, exp_id: str, id_map: dict[str, str], metrics: list[Metric]
) -> str:
    from mlflow.entities import Param

    tags = dict(run.data.tags)
    parent = tags.get(PARENT_TAG)
    if parent:
        if parent in id_map:
            tags[PARENT_TAG] = id_map[parent]
        elif not target.has_run(parent):
            log.warning("run %s: parent %s is in neither store; link kept", run.info.run_id, parent)
    tags[MERGED_FROM_TAG] = run.info.run_id
    tags.pop(MERGE_COMPLETE_TAG, None)
    client = target.client
    new = client.create_run(
        exp_id, start_time=run.info.start_time, tags=tags, run_name=run.info.run_name
    )
    new_id = new.info.run_id
    params = [Param(k, v) for k, v in run.data.params.items()]
    for start in range(0, len(params), 100):
        client.log_batch(new_id, params=params[start : start + 100])
    for start in range(0, len(metrics), 1000):
        client.log_batch(new_id, metrics=metrics[start : start + 1000])
    if src.list_artifacts(run.info.run_id):
        with tempfile.TemporaryDirectory() as tmp:
            local = src.download_artifacts(run.info.run_id, "", tmp)
            client.log_artifacts(new_id, local)
    return new_id


def _copy_models(src, target: _Target, src_exp: str, exp_id: str, fresh: dict[str, str]) -> int:
    """Copy the logged models (MLflow 3 keeps them outside the run) of freshly copied runs.

    ``fresh``: source run id → id of its copy made by this merge.
    """
    import mlflow.artifacts

    count = 0
    models = list(_paged(lambda t: src.search_logged_models([src_exp], page_token=t)))
    for model in models:
        new_run = fresh.get(model.source_run_id or "")
        if new_run is None:
            continue
        copy = target.client.create_logged_model(
            exp_id,
            name=model.name,
            source_run_id=new_run,
            tags={**model.tags, MERGED_FROM_TAG: model.model_id},
            params=model.params,
            model_type=model.model_type,
        )
        with tempfile.TemporaryDirectory() as tmp:
            local = mlflow.artifacts.download_artifacts(
                artifact_uri=model.artifact_location, dst_path=tmp, tracking_uri=src.tracking_uri
            )
            target.client.log_model_artifacts(copy.model_id, local)
        target.client.finalize_logged_model(copy.model_id, "READY")
        count += 1
    return count


def merge(sources: Sequence[str], into: str) -> MergeReport:
    """Copy every active run of every experiment with runs in ``sources`` into ``into``."""
    from mlflow import MlflowClient

    if not sources:
        raise TrackingError("merge: no source stores given")
    target = _Target(as_uri(into))
    report = MergeReport()
    for source in sources:
        uri = as_uri(source)
        if uri == target.uri:
            raise TrackingError(f"merge: source {source} is the target store")
        src = MlflowClient(tracking_uri=uri)
        engine = database_engine(uri)
        try:
            _merge_source(src, engine, target, report)
        finally:
            if engine is not None:
                engine.dispose()
    return report


def _merge_source(src, engine: sa.Engine | None, target: _Target, report: MergeReport) -> None:
    """Copy the runs of one source store (``engine``: :func:`~slamperf.tracking.store.database_engine` of it)."""
    for experiment in src.search_experiments():
        runs = _all_runs(src, experiment.experiment_id)
        if not runs:
            continue
        exp_id = target.experiment(experiment.name)
        report.experiments.add(experiment.name)
        id_map: dict[str, str] = {}
        fresh: dict[str, str] = {}
        ordered = _parents_first(runs)
        done = {
            rid: copy.info.run_id
            for rid, copy in target.copies.items()
            if copy.data.tags.get(MERGE_COMPLETE_TAG) == "true"
        }
        todo = [run for run in ordered if run.info.run_id not in done]
        id_map.update(
            {r.info.run_id: done[r.info.run_id] for r in ordered if r.info.run_id in done}
        )
        report.skipped += len(ordered) - len(todo)
        bar = tqdm(total=len(todo), desc=f"merge {experiment.name}", leave=False)
        # a server's runs are read SERVED_RUNS at a time; a database's one at a time, so that
        # long histories are never all in memory at once
        step = SERVED_RUNS if _served(src) else 1
        for start in range(0, len(todo), step):
            chunk = todo[start : start + step]
            histories = _histories(src, chunk, engine)
            for run in chunk:
                rid = run.info.run_id
                existing = target.copies.get(rid)
                if existing is not None:
                    target.client.delete_run(existing.info.run_id)
                    report.redone += 1
                metrics = histories.pop(rid)
                id_map[rid] = fresh[rid] = _copy_run(src, target, run, exp_id, id_map, metrics)
                report.copied += 1
                bar.update()
        bar.close()
        report.models += _copy_models(src, target, experiment.experiment_id, exp_id, fresh)
        for run in runs:
            if run.info.run_id in fresh:
                _finish_copy(target.client, run, fresh[run.info.run_id])


def _finish_copy(client, run, new_id: str) -> None:
    """Give the copy its source's status and end time, then mark it complete."""
    status = run.info.status
    if status in {"FINISHED", "FAILED", "KILLED"}:
        client.set_terminated(new_id, status=status, end_time=run.info.end_time)
    else:
        client.update_run(new_id, status=status)
    client.set_tag(new_id, MERGE_COMPLETE_TAG, "true")
