"""16 concurrent processes log full runs; afterwards nothing is missing or duplicated.

Against the default store (one SQLite file, written directly by every process) and against a
tracking server with a PostgreSQL backend (marker ``postgres``; the database comes from
tests/services/start.sh, and each test works in a fresh schema of it so the store is new).
The store and experiment are created first, as ``slamperf mlflow init`` does for a grid.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import uuid
from pathlib import Path

import pytest
from mlflow import MlflowClient
from test_tracking_support import epoch_values, migrated_template, simulate_training, store_copy

from slamperf.config import config_hash
from slamperf.tracking.observer import FINAL_MATRICES, MlflowObserver
from slamperf.tracking.runs import CONFIG_HASH_TAG, PARENT_TAG, start_launch_run
from slamperf.tracking.serve import ServerSpec, running
from slamperf.tracking.store import init_store

N = 16
EPOCHS = 3


def _config(index: int) -> dict:
    return {"study": {"name": "conc"}, "train": {"lr": 1e-3 * (index + 1), "epochs": EPOCHS}}


def _task(uri: str, experiment_id: str, parent: str, index: int, out: str) -> None:
    """One grid task: a full run (params, tags, metrics per epoch, dicts, figures, an artifact)."""
    plot = Path(out) / f"plot{index}.txt"
    plot.write_text(f"label plot of task {index}\n")
    observer = MlflowObserver(
        uri,
        experiment_id,
        parent,
        {"slamperf.hypothesis": f"h{index}"},
        label_plots=[plot],
        log_model=False,
    )
    simulate_training(
        observer, _config(index), Path(out) / f"run{index}", seed=index, epochs=EPOCHS
    )


def _run_tasks(uri: str, experiment_id: str, parent: str, out: Path) -> list[int]:
    # fork: the children start at once without re-importing mlflow; each opens its own client.
    ctx = multiprocessing.get_context("fork")
    procs = [
        ctx.Process(target=_task, args=(uri, experiment_id, parent, i, str(out))) for i in range(N)
    ]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(timeout=300)
    return [proc.exitcode for proc in procs]


def _check_store(uri: str, experiment_id: str, parent: str, tmp: Path) -> None:
    client = MlflowClient(uri)
    runs = client.search_runs([experiment_id], max_results=1000)
    children = [r for r in runs if r.info.run_id != parent]
    assert len(children) == N
    hashes = sorted(r.data.tags[CONFIG_HASH_TAG] for r in children)
    assert hashes == sorted(config_hash(_config(i)) for i in range(N))  # none duplicated
    for run in children:
        index = int(run.data.tags["slamperf.hypothesis"][1:])
        assert run.info.status == "FINISHED"
        assert run.info.experiment_id == experiment_id
        assert run.data.tags[PARENT_TAG] == parent
        assert run.data.params["train.lr"] == repr(1e-3 * (index + 1))
        history = client.get_metric_history(run.info.run_id, "val.loss")
        assert sorted(m.step for m in history) == list(range(EPOCHS))
        assert {a.path for a in client.list_artifacts(run.info.run_id, "labels")} == {
            f"labels/plot{index}.txt"
        }
        local = client.download_artifacts(run.info.run_id, FINAL_MATRICES, str(tmp))
        final = json.loads(Path(local).read_text())["matrices"]
        assert final == epoch_values(index, EPOCHS - 1)[1]
        assert len(client.list_artifacts(run.info.run_id, "figures")) == 2
    # nothing went to the Default experiment
    assert not client.search_runs(["0"])


@pytest.mark.slow
def test_sixteen_processes_on_the_default_sqlite_store(tmp_path, tmp_path_factory):
    uri = store_copy(migrated_template(tmp_path_factory), tmp_path / "results" / "mlflow.db")
    info = init_store(uri, "concurrency")
    parent = start_launch_run(uri, info.experiment_id, {"n": N}).run_id
    assert _run_tasks(uri, info.experiment_id, parent, tmp_path) == [0] * N
    _check_store(uri, info.experiment_id, parent, tmp_path)


@pytest.fixture
def postgres_schema_uri():
    """A fresh, empty schema in the test database; dropped afterwards."""
    import psycopg

    uri = os.environ["SLAMPERF_TEST_POSTGRES_URI"]
    conninfo = uri.replace("postgresql+psycopg://", "postgresql://", 1)
    schema = f"t_{uuid.uuid4().hex[:12]}"
    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f"CREATE SCHEMA {schema}")
    sep = "&" if "?" in uri else "?"
    yield f"{uri}{sep}options=-csearch_path%3D{schema}", conninfo, schema
    with psycopg.connect(conninfo, autocommit=True) as conn:
        conn.execute(f"DROP SCHEMA {schema} CASCADE")


@pytest.mark.slow
@pytest.mark.postgres
def test_sixteen_processes_through_a_server_on_postgresql(tmp_path, postgres_schema_uri):
    import psycopg

    backend, conninfo, schema = postgres_schema_uri
    spec = ServerSpec(backend, tmp_path / "artifacts", port=0, workers=2)
    with running(spec, log=tmp_path / "server.log") as url:
        info = init_store(url, "concurrency")
        assert info.artifact_location.startswith("mlflow-artifacts:")  # proxied by the server
        parent = start_launch_run(url, info.experiment_id, {"n": N}).run_id
        assert _run_tasks(url, info.experiment_id, parent, tmp_path) == [0] * N
        _check_store(url, info.experiment_id, parent, tmp_path)
    # the runs really are in PostgreSQL, in this test's schema, and the artifacts on disk
    with psycopg.connect(conninfo) as conn:
        count = conn.execute(f"SELECT count(*) FROM {schema}.runs").fetchone()[0]
    assert count == N + 1
    assert len(list((tmp_path / "artifacts").rglob("plot*.txt"))) == N
