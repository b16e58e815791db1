"""train() with the real MlflowObserver on a SQLite store: the contract seen from MLflow."""

from __future__ import annotations

import mlflow
import mlflow.pytorch
import numpy as np
import pytest
import torch
from mlflow import MlflowClient
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import init_store, sqlite_uri
from slamperf.train.train import train


def test_a_training_run_lands_in_mlflow(tmp_path) -> None:
    table = make_table(tmp_path / "data", {"train": 8, "val": 4})
    model = {"arch": "resnet18", "pretrained": False, "input_size": list(TEST_SIZE)}
    study = {
        "study": {"name": "learn-test", "seed": 0},
        "train": tiny_config(table, model=model, baselines=True, epochs=2),
    }
    store = init_store(sqlite_uri(tmp_path / "mlflow.db"), "learn-test")
    observer = MlflowObserver(
        store.tracking_uri, store.experiment_id, tags={"slamperf.freeze": "new-only"}
    )
    result = train(study, tmp_path / "run", observers=[observer])
    client = MlflowClient(store.tracking_uri)
    run = client.get_run(observer.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["train.freeze.schedule"] == "new-only"
    history = client.get_metric_history(observer.run_id, "val.t.kappa")
    assert sorted(m.step for m in history) == [0, 1]
    assert run.data.metrics["val.t.kappa"] == pytest.approx(result["val.t.kappa"])
    key = "baseline.features.val.t.kappa"
    assert run.data.metrics[key] == pytest.approx(result[key])
    artifacts = {a.path for a in client.list_artifacts(observer.run_id)}
    assert "result.json" in artifacts
    previous = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(store.tracking_uri)
    try:
        logged = mlflow.pytorch.load_model(f"runs:/{observer.run_id}/model")
    finally:
        mlflow.set_tracking_uri(previous)
    example = np.zeros((1, 2, *TEST_SIZE), np.uint8)
    assert logged(torch.from_numpy(example)).shape == (1, 2, 5)


def test_a_rerun_after_on_end_failed_past_the_model_logs_it_once(tmp_path, monkeypatch) -> None:
    """on_end fails once the model is logged: the store refuses the run's end (FINISHED),
    so the run stays RUNNING and result.json is not written; the rerun resumes from the
    final checkpoint and ends again. Was: a second model logged into the run."""
    from mlflow.exceptions import MlflowException

    table = make_table(tmp_path / "data", {"train": 8, "val": 4})
    study = {"study": {"name": "once", "seed": 0}, "train": tiny_config(table, epochs=1)}
    store = init_store(sqlite_uri(tmp_path / "mlflow.db"), "once")
    client = MlflowClient(store.tracking_uri)
    first = MlflowObserver(store.tracking_uri, store.experiment_id)

    def unreachable(*args, **kwargs):
        raise MlflowException("the tracking server went away")

    with monkeypatch.context() as gone:  # every client's, the fluent API's end_run too
        gone.setattr(MlflowClient, "set_terminated", unreachable)
        with pytest.raises(MlflowException, match="went away"):
            train(study, tmp_path / "run", observers=[first])
    assert not (tmp_path / "run" / "result.json").exists()
    assert client.get_run(first.run_id).info.status == "RUNNING"

    def models() -> list[tuple[str, str]]:
        query = f"source_run_id = '{first.run_id}'"
        found = client.search_logged_models([store.experiment_id], query)
        return [(m.name, str(m.status)) for m in found]

    assert models() == [("model", "READY")]  # logged before the failure
    again = MlflowObserver(store.tracking_uri, store.experiment_id)
    train(study, tmp_path / "run", observers=[again], resume=True)
    assert again.run_id == first.run_id
    assert client.get_run(first.run_id).info.status == "FINISHED"
    assert models() == [("model", "READY")]
    assert (tmp_path / "run" / "result.json").is_file()
