"""The runs the tables read: straight from a database store's tables, as ``search_runs`` does.

:func:`slamperf.tracking.select.finished_summaries` reads a SQLite or PostgreSQL store with
three queries instead of ``search_runs`` (which loads every param of every run); here both
are run on a small store that holds every kind of run the selection must leave out, and
must agree, run for run and cell for cell of the results table. The reference is
``MlflowClient.search_runs`` called directly, and the values logged by hand.
"""

from __future__ import annotations

import math

import pandas as pd
import pytest
from mlflow import MlflowClient
from mlflow.entities import ViewType
from test_tracking_concurrency import postgres_schema_uri  # noqa: F401  (a fixture)
from test_tracking_support import migrated_template, store_copy

from slamperf.tracking import select
from slamperf.tracking.runs import PARENT_TAG
from slamperf.tracking.serve import ServerSpec, running
from slamperf.tracking.store import init_store
from slamperf.tracking.summary import _grid_runs
from slamperf.tracking.tables import results_table

TAGS = {
    "slamperf.experiment_group": "exp1",
    "slamperf.hypothesis": "h",
    "slamperf.config_hash": "abc",
}


def _run(client, exp_id: str, name: str, status: str = "FINISHED", **tags: str) -> str:
    run = client.create_run(exp_id, run_name=name, tags={"slamperf.kind": "config", **TAGS, **tags})
    client.log_param(run.info.run_id, "train.lr", "0.001")  # params the tables never show
    if status != "RUNNING":
        client.set_terminated(run.info.run_id, status)
    return run.info.run_id


def _fill(uri: str) -> tuple[MlflowClient, str, dict[str, str]]:
    """A store with 4 runs the tables list and 5 they must leave out; returns their ids."""
    info = init_store(uri, "sel")
    other = init_store(uri, "other")
    client = MlflowClient(info.tracking_uri)
    exp = info.experiment_id
    ids = {"b": _run(client, exp, "b-run", "RUNNING", **{"slamperf.loss": "ce"})}
    for step, value in enumerate([0.1, 0.2, 0.35]):  # the latest step's value counts
        client.log_metric(ids["b"], "val.t.kappa", value, step=step)
    for key, value in {
        "val.loss": math.nan,
        "train.t.mae": math.inf,
        "eval.test.t.kappa": 0.3,
        "baseline.prior.val.t.kappa": -0.02,
        "monitor.f1": 0.5,
    }.items():
        client.log_metric(ids["b"], key, value, step=0)
    client.set_terminated(ids["b"], "FINISHED")
    ids["a1"] = _run(client, exp, "a-run", **{"slamperf.loss": "emd2", PARENT_TAG: "launch-1"})
    ids["a2"] = _run(client, exp, "a-run", **{"slamperf.loss": "ce"})  # same name: by id
    for key in ("a1", "a2"):
        client.log_metric(ids[key], "val.t.kappa", 0.25, step=0)
        client.log_metric(ids[key], "val.r.mae", 0.9, step=0)
    ids["empty"] = _run(client, exp, "c-no-metrics")
    # left out: not FINISHED, deleted, a launch, another experiment
    for name, status in (("running", "RUNNING"), ("failed", "FAILED")):
        ids[name] = _run(client, exp, name, status)
    ids["deleted"] = _run(client, exp, "deleted")
    ids["launch"] = _run(client, exp, "launch", **{"slamperf.kind": "launch"})
    ids["elsewhere"] = _run(client, other.experiment_id, "elsewhere")
    for key in ("running", "failed", "deleted", "launch", "elsewhere"):
        client.log_metric(ids[key], "val.t.kappa", 0.99, step=0)
    client.delete_run(ids["deleted"])
    return client, exp, ids


def _comparable(runs) -> list:
    """(id, name, tags, metrics) with NaN spelled out, so two reads compare with ==."""
    return [
        (
            r.run_id,
            r.run_name,
            dict(r.tags),
            {k: "nan" if math.isnan(v) else v for k, v in r.metrics.items()},
        )
        for r in runs
    ]


def _reference(client, exp: str, **tags: str) -> list:
    """``search_runs`` itself: FINISHED active configuration runs, by name then id."""
    clauses = [f"tags.`{k}` = '{v}'" for k, v in {"slamperf.kind": "config", **tags}.items()]
    runs = client.search_runs(
        [exp],
        " and ".join([*clauses, "attributes.status = 'FINISHED'"]),
        run_view_type=ViewType.ACTIVE_ONLY,
    )
    runs = sorted(runs, key=lambda r: (r.info.run_name, r.info.run_id))
    return _comparable(
        select.RunSummary(r.info.run_id, r.info.run_name, r.data.tags, r.data.metrics) for r in runs
    )


def _check_store(client, exp: str, ids: dict[str, str], monkeypatch) -> None:
    found = select.finished_summaries(client, exp)
    a_first, a_second = sorted([ids["a1"], ids["a2"]])
    assert [r.run_id for r in found] == [a_first, a_second, ids["b"], ids["empty"]]
    b = found[2]
    assert b.run_name == "b-run" and b.tags["slamperf.loss"] == "ce"
    assert b.metrics["val.t.kappa"] == 0.35
    assert math.isnan(b.metrics["val.loss"])
    assert b.metrics["train.t.mae"] == search_value(client, ids["b"], "train.t.mae")
    assert found[3].metrics == {}
    assert _comparable(found) == _reference(client, exp)
    assert _comparable(select.finished_summaries(client, exp, {"slamperf.loss": "ce"})) == (
        _reference(client, exp, **{"slamperf.loss": "ce"})
    )
    assert select.finished_summaries(client, exp, {"slamperf.loss": "mse"}) == []
    # the study summary's runs of one launch
    assert [r.run_id for r in _grid_runs(client, exp, "launch-1")] == [ids["a1"]]

    table = results_table(client, exp)
    with monkeypatch.context() as m:  # the same table through search_runs
        m.setattr(select, "is_database_uri", lambda _uri: False)
        through_search = results_table(client, exp)
    pd.testing.assert_frame_equal(table, through_search)
    row = table.set_index(["run_id", "split"]).loc[(ids["b"], "val")]
    assert row["t.kappa"] == 0.35 and row["baseline.prior.t.kappa"] == -0.02
    assert table.set_index(["run_id", "split"]).loc[(ids["b"], "test"), "t.kappa"] == 0.3
    assert set(table["run_id"]) == {ids["a1"], ids["a2"], ids["b"]}  # no metrics: no row


def search_value(client, run_id: str, key: str) -> float:
    """What MLflow gives back for a metric (an infinite value comes back as the largest
    float on SQL stores)."""
    return client.get_run(run_id).data.metrics[key]


def test_summaries_and_results_table_match_search_runs_on_sqlite(
    tmp_path, tmp_path_factory, monkeypatch
):
    uri = store_copy(migrated_template(tmp_path_factory), tmp_path / "mlflow.db")
    client, exp, ids = _fill(uri)
    _check_store(client, exp, ids, monkeypatch)


@pytest.mark.postgres
def test_summaries_and_results_table_match_search_runs_on_postgresql(
    postgres_schema_uri,  # noqa: F811  (the fixture imported above)
    monkeypatch,
):
    uri, _, _ = postgres_schema_uri
    client, exp, ids = _fill(uri)
    _check_store(client, exp, ids, monkeypatch)


def test_runs_through_a_server_in_start_time_slices_match_search_runs(
    tmp_path, tmp_path_factory, monkeypatch
):
    """From an ``http://`` server the runs come in start-time slices asked at once; runs on
    a slice's edge, two with one start time, the first and the last all come back once."""
    uri = store_copy(migrated_template(tmp_path_factory), tmp_path / "mlflow.db")
    client, exp, ids = _fill(uri)
    slices = init_store(uri, "slices").experiment_id
    base = 10**12  # ms; 8 slices of 100 ms between the first and the last run below
    for i, offset in enumerate([0, 99, 100, 100, 101, 450, 699, 700, 800]):
        run = client.create_run(
            slices, start_time=base + offset, run_name=f"s{i}", tags={"slamperf.kind": "config"}
        )
        client.set_terminated(run.info.run_id, "FINISHED")
    running_run = client.create_run(slices, start_time=base + 50, tags={"slamperf.kind": "config"})
    client.log_metric(running_run.info.run_id, "val.t.kappa", 0.5)
    monkeypatch.setattr(select, "SERVED_SLICES", 8)
    spec = ServerSpec(uri, tmp_path / "artifacts", port=0)
    with running(spec, timeout=300, log=tmp_path / "server.log") as url:
        served = MlflowClient(url)
        for experiment in (exp, slices):
            assert _comparable(select.finished_summaries(served, experiment)) == _reference(
                client, experiment
            )
        assert len(select.finished_summaries(served, slices)) == 9
        assert _comparable(select.finished_summaries(served, exp, {"slamperf.loss": "ce"})) == (
            _reference(client, exp, **{"slamperf.loss": "ce"})
        )
        pd.testing.assert_frame_equal(results_table(served, exp), results_table(client, exp))
