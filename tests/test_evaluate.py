"""``slamperf evaluate``: a finished run's final model on its held-out split, into its MLflow run.

Real training runs (tiny tables, one epoch) on a real SQLite MLflow store; the evaluation
must reproduce the numbers training computed for the same split with the same model, and
the baselines must score what their definition says.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from mlflow import MlflowClient
from train_tables import make_table, tiny_config

from slamperf.cli import main
from slamperf.errors import TrackingError, TrainingError
from slamperf.evaluate.evaluate import evaluate_run, read_evaluation
from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.runs import find_training_run
from slamperf.tracking.store import init_store, sqlite_uri
from slamperf.train import checkpoint
from slamperf.train.observer import EvaluationObserver
from slamperf.train.train import train

METRICS = ("accuracy", "macro_f1", "kappa", "mae", "spearman")


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory):
    """One training run on a train/val table, logged to MLflow under a grid-style hash."""
    tmp = tmp_path_factory.mktemp("eval")
    table = make_table(tmp / "data", {"train": 16, "val": 8})
    store = init_store(sqlite_uri(tmp / "mlflow.db"), "eval-test")
    observer = MlflowObserver(
        store.tracking_uri,
        store.experiment_id,
        tags={"slamperf.config_hash": "abc123"},
        log_model=False,
    )
    study = {"study": {"name": "eval-test", "seed": 0}, "train": tiny_config(table, epochs=1)}
    result = train(study, tmp / "run", observers=[observer])
    return {"dir": tmp, "run": tmp / "run", "table": table, "result": result,
            "uri": store.tracking_uri, "run_id": observer.run_id}  # fmt: skip


class _Recorder:
    """An EvaluationObserver that keeps what it was told."""

    def __init__(self) -> None:
        self.calls: list[tuple[dict, list]] = []

    def on_evaluation(self, record, files) -> None:
        self.calls.append((dict(record), list(files)))


def test_val_evaluation_reproduces_training_and_scores_baselines(logged_run, tmp_path) -> None:
    recorder = _Recorder()
    assert isinstance(recorder, EvaluationObserver)
    ev = evaluate_run(logged_run["run"], tmp_path / "eval", observers=[recorder])
    # the observer hears once, after the files exist, the record as written
    assert recorder.calls == [(ev.record, ev.files)] and all(p.is_file() for p in ev.files)
    assert json.loads((tmp_path / "eval" / "evaluation.json").read_text()) == ev.record
    assert read_evaluation(tmp_path / "eval") == ev.record
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "evaluation.json").write_text("[1, 2]")
    with pytest.raises(TrainingError, match=r"bad/evaluation.json: not an evaluation record"):
        read_evaluation(tmp_path / "bad")
    with pytest.raises(TrainingError, match=r"none/evaluation.json: unreadable evaluation"):
        read_evaluation(tmp_path / "none")
    record, result = ev.record, logged_run["result"]
    assert ev.split == "val" and record["counts"] == {"train": 16, "val": 8}
    # same final model, same split, deterministic CPU: training's last-epoch val numbers
    for head in ("t", "r"):
        for metric in (*METRICS, "loss"):
            key = f"val.{head}.{metric}"
            assert record[key] == pytest.approx(result[key], abs=1e-6), key
        confusion = np.array(record["matrices"][f"val.{head}.confusion"])
        assert confusion.sum() == 8
        assert confusion.tolist() == result["matrices"][f"val.{head}.confusion"]
    # training ran without baselines, so evaluate fitted them on train, scored val only
    assert record["baselines_from"] == "computed"
    assert record["baseline_names"] == ["features", "majority", "prior"]
    assert not any(k.startswith("baseline.") and ".train." in k for k in record)
    frame = pd.read_csv(logged_run["table"])
    for head in ("t", "r"):
        majority = frame[frame.split == "train"][f"class_{head}"].value_counts().idxmax()
        val = frame[frame.split == "val"][f"class_{head}"]
        expected = float((val == majority).mean())
        assert record[f"baseline.majority.val.{head}.accuracy"] == pytest.approx(expected)
        assert np.array(record["matrices"][f"baseline.majority.val.{head}.confusion"])[
            :, majority
        ].sum() == len(val)
    on_disk = json.loads((tmp_path / "eval/evaluation.json").read_text())
    assert on_disk == json.loads(json.dumps(record))
    for suffix in (".png", ".pdf"):
        assert (tmp_path / "eval" / f"confusion{suffix}").stat().st_size > 10_000
        assert (tmp_path / "eval" / f"reliability{suffix}").stat().st_size > 10_000
    # calibration: the temperature training fitted on val and saved with the model, the
    # raw NLL equal to training's cross-entropy loss, and T never worse on the split it fitted
    saved = checkpoint.load(logged_run["run"] / "checkpoint.pt", result["model"])["calibration"]
    assert saved["temperature"] == result["calibration"]["temperature"]
    for head in ("t", "r"):
        assert record[f"val.{head}.temperature"] == saved["temperature"][head] > 0
        assert record[f"val.{head}.nll_uncalibrated"] == pytest.approx(
            result[f"val.{head}.loss"], abs=1e-5
        )
        assert record[f"val.{head}.nll"] <= record[f"val.{head}.nll_uncalibrated"] + 1e-9
        assert record[f"val.{head}.nll"] == pytest.approx(
            result["calibration"][f"val.{head}.nll"], abs=1e-9
        )
        for key in ("ece", "ece_uncalibrated", "ece_crossfit"):
            assert 0.0 <= record[f"val.{head}.{key}"] <= 1.0
        assert 0.0 < record[f"val.{head}.ece_floor"] < 1.0  # a few frames: never exactly 0
    # the run directory is read, never changed
    assert sorted(p.name for p in logged_run["run"].iterdir()) == [
        "checkpoint.pt", "config.resolved.yaml", "history.jsonl", "result.json"]  # fmt: skip


def test_cli_logs_into_the_training_run(logged_run, tmp_path, capsys) -> None:
    uri, run_id = logged_run["uri"], logged_run["run_id"]
    code = main(["evaluate", str(logged_run["run"]), "--out", str(tmp_path / "eval"),
                 "--tracking-uri", uri, "--experiment", "eval-test",
                 "--config-hash", "abc123"])  # fmt: skip
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["mlflow_run_id"] == run_id and printed["split"] == "val"
    record = json.loads((tmp_path / "eval/evaluation.json").read_text())
    client = MlflowClient(uri)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert run.data.tags["slamperf.evaluated_split"] == "val"
    for key in ("val.t.kappa", "val.r.macro_f1", "baseline.features.val.t.kappa",
                "val.t.ece", "val.t.ece_uncalibrated", "val.r.temperature"):  # fmt: skip
        assert run.data.metrics[f"eval.{key}"] == pytest.approx(record[key])
    # training's own history is untouched: one val.t.kappa per epoch
    assert len(client.get_metric_history(run_id, "val.t.kappa")) == 1
    files = {a.path for a in client.list_artifacts(run_id, "evaluation")}
    assert files == {f"evaluation/{n}" for n in ("evaluation.json", "confusion.png",
                                                  "confusion.pdf", "reliability.png",
                                                  "reliability.pdf")}  # fmt: skip
    # without a hash the run is found by the run directory the observer recorded
    assert find_training_run(uri, "eval-test", logged_run["run"]) == run_id
    with pytest.raises(TrackingError, match="no run with slamperf.config_hash=nope"):
        find_training_run(uri, "eval-test", logged_run["run"], config_hash="nope")


def test_test_split_is_preferred_and_training_baselines_reused(tmp_path) -> None:
    table = make_table(tmp_path / "data", {"train": 12, "val": 5, "test": 6})
    result = train(tiny_config(table, epochs=1, baselines=True), tmp_path / "run")
    ev = evaluate_run(tmp_path / "run", tmp_path / "eval")
    assert ev.split == "test" and ev.record["counts"] == {"train": 12, "test": 6}
    # training leaves the test split to evaluate: the final model meets it once, here
    assert not any(k.startswith("test.") for k in result)
    for key in ("test.t.kappa", "test.r.accuracy", "test.loss"):
        assert np.isfinite(ev.record[key])
    assert sum(map(sum, ev.record["matrices"]["test.t.confusion"])) == 6
    assert ev.record["baselines_from"] == "result.json"
    key = "baseline.features.test.t.kappa"
    assert ev.record[key] == result[key]
    assert not any(k.startswith(("val.", "baseline.features.val.")) for k in ev.record)


def test_unfinished_or_foreign_runs_refused(logged_run, tmp_path, capsys) -> None:
    partial = tmp_path / "partial"
    shutil.copytree(logged_run["run"], partial)
    (partial / "result.json").unlink()
    assert main(["evaluate", str(partial), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert f"{partial}: missing ['result.json']; expected a finished training run" in err
    (partial / "result.json").write_text(json.dumps(logged_run["result"]))
    ckpt = checkpoint.load(partial / "checkpoint.pt", logged_run["result"]["model"])
    checkpoint.save(partial / "checkpoint.pt", {**ckpt, "epoch": 0, "step": 2})
    with pytest.raises(TrainingError, match="checkpoint is at epoch 0 step 2; expected the end"):
        evaluate_run(partial, tmp_path / "e")
    assert not (tmp_path / "e" / "evaluation.json").exists()
    with pytest.raises(TrackingError, match="no experiment named 'other'"):
        find_training_run(logged_run["uri"], "other", partial)


def test_a_run_trained_from_the_cache_is_evaluated_from_it(logged_run, tmp_path) -> None:
    import yaml

    from slamperf.cache.cache import PreprocessParams, build_cache

    cached = tmp_path / "run"
    shutil.copytree(logged_run["run"], cached)
    config = yaml.safe_load((cached / "config.resolved.yaml").read_text())
    size = tuple(config["train"]["model"]["input_size"])
    build_cache(logged_run["table"], tmp_path / "cache", PreprocessParams(size))
    config["train"]["cache"] = str(tmp_path / "cache")
    (cached / "config.resolved.yaml").write_text(yaml.safe_dump(config))
    record = evaluate_run(cached, tmp_path / "eval").record
    # the cache holds the same resized pixels the PNG path decodes: the same numbers
    assert record["val.t.kappa"] == pytest.approx(logged_run["result"]["val.t.kappa"], abs=1e-6)
    assert record["val.r.loss"] == pytest.approx(logged_run["result"]["val.r.loss"], abs=1e-5)
    build_cache(logged_run["table"], tmp_path / "small", PreprocessParams((32, 96)))
    config["train"]["cache"] = str(tmp_path / "small")
    (cached / "config.resolved.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(TrainingError, match=f"train.cache {tmp_path / 'small'} does not fit"):
        evaluate_run(cached, tmp_path / "eval2")
