"""Store creation, run logging, resume/skip, merge and the CLI, on real SQLite stores."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow import MlflowClient
from test_tracking_support import (
    K,
    migrated_template,
    simulate_training,
    store_copy,
    write_sidecar,
)

from slamperf.cli import main
from slamperf.config import config_hash
from slamperf.errors import DatasetError, TrackingError
from slamperf.tracking import params, tags
from slamperf.tracking.merge import MERGE_COMPLETE_TAG, MERGED_FROM_TAG, merge
from slamperf.tracking.observer import FINAL_MATRICES, MlflowObserver
from slamperf.tracking.offline import OFFLINE_ENV
from slamperf.tracking.runs import (
    CONFIG_HASH_TAG,
    PARENT_TAG,
    RunOutcome,
    start_launch_run,
)
from slamperf.tracking.store import experiment_id, init_store, sqlite_uri

CONFIG = {
    "study": {"name": "demo", "seed": 3},
    "train": {"loss": "emd2", "freeze": "fc", "lrs": [1e-3, 1e-4], "epochs": 3, "none": None},
    "labels": {"delta": 1, "K": K, "notes": "x" * 7000},
}


@pytest.fixture(scope="session")
def migrated_db(tmp_path_factory):
    return migrated_template(tmp_path_factory)


@pytest.fixture
def store(tmp_path, migrated_db):
    return init_store(store_copy(migrated_db, tmp_path / "store" / "mlflow.db"), "study")


def _history(client, run_id, key):
    return [(m.step, m.value) for m in client.get_metric_history(run_id, key)]


def test_offline_environment_is_set():
    for key, value in OFFLINE_ENV.items():
        assert os.environ[key] == value


def test_flatten_dotted_keys_json_lists_and_length_limit():
    flat = params.config_params(CONFIG)
    assert flat["train.lrs"] == "[0.001,0.0001]"
    assert flat["train.none"] == "null"
    assert flat["labels.K"] == "5"
    limited = params.config_params(CONFIG)
    assert len(limited["labels.notes"]) == params.MAX_PARAM_VALUE
    assert limited["labels.notes"].endswith(params.TRUNCATED_MARK)
    assert params.config_params({"a": {}}) == {"a": "{}"}


def test_config_hash_ignores_key_order():
    assert config_hash({"a": 1, "b": {"c": 2, "d": 3}}) == config_hash(
        {"b": {"d": 3, "c": 2}, "a": 1}
    )
    assert config_hash({"a": 1}) != config_hash({"a": 2})


def test_slurm_and_label_tags(tmp_path):
    env = {
        "SLURM_JOB_ID": "17",
        "SLURM_ARRAY_JOB_ID": "16",
        "SLURM_ARRAY_TASK_ID": "1",
        "SLURMD_NODENAME": "n01",
    }
    assert tags.slurm_tags(env) == {
        "slamperf.slurm_job_id": "17",
        "slamperf.slurm_array_job_id": "16",
        "slamperf.slurm_array_task_id": "1",
        "slamperf.slurm_restart_count": "0",
        "slamperf.node": "n01",
    }
    requeued = tags.slurm_tags({**env, "SLURM_RESTART_COUNT": "2"})
    assert requeued["slamperf.slurm_restart_count"] == "2"
    found = tags.label_tags(write_sidecar(tmp_path / "labels.json"))
    assert found["slamperf.dataset_sha256"] == "ab" * 32
    assert len(found["slamperf.labels_sha256"]) == 64
    bad = tmp_path / "bad.json"
    bad.write_text('{"provenance": ')
    with pytest.raises(DatasetError, match=r"bad.json: unreadable label sidecar"):
        tags.label_tags(bad)


def test_init_is_idempotent_and_uses_absolute_artifacts(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uri = sqlite_uri(tmp_path / "results" / "mlflow.db")
    first = init_store(uri, "my study")
    again = init_store(uri, "my study")
    assert first.created and not again.created
    assert first.experiment_id == again.experiment_id == experiment_id(uri, "my study")
    assert first.artifact_location == (tmp_path / "results" / "artifacts" / "my_study").as_uri()
    with pytest.raises(TrackingError, match="no experiment named 'other'.*slamperf mlflow init"):
        experiment_id(uri, "other")


def test_observer_logs_a_full_run(store, tmp_path):
    client = MlflowClient(store.tracking_uri)
    parent = start_launch_run(store.tracking_uri, store.experiment_id, {"grid": [1, 2]}, name="g")
    sidecar = write_sidecar(tmp_path / "labels.json")
    plot = tmp_path / "labels_hist.png"
    plot.write_bytes(b"\x89PNG fake plot bytes")
    observer = MlflowObserver(
        store.tracking_uri,
        store.experiment_id,
        parent.run_id,
        {"slamperf.hypothesis": "h1", "slamperf.freeze": "fc"},
        label_sidecar=sidecar,
        label_plots=[plot],
    )
    model = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(6 * 4 * 4, 2 * K))
    example = np.zeros((1, 6, 4, 4), dtype=np.float32)
    logged = simulate_training(
        observer, CONFIG, tmp_path / "run", seed=1, model=model, input_example=example
    )
    run = client.get_run(logged.run_id)
    assert run.info.status == "FINISHED"
    assert run.info.experiment_id == store.experiment_id
    assert run.data.tags[PARENT_TAG] == parent.run_id
    assert run.data.tags[CONFIG_HASH_TAG] == config_hash(CONFIG)
    assert run.data.tags["slamperf.hypothesis"] == "h1"
    assert run.data.tags["slamperf.checkpoint"] == str(tmp_path / "run" / "checkpoint.pt")
    assert run.data.tags["slamperf.dataset_sha256"] == "ab" * 32
    assert len(run.data.tags["slamperf.git_commit"]) in (40, 7)  # a hash or "unknown"
    assert run.data.tags["slamperf.git_dirty"] in {"true", "false", "unknown"}
    assert run.data.params["train.loss"] == "emd2"
    assert run.data.params["labels.K"] == "5"
    for key in ("val.t.kappa", "train.r.loss", "val.loss"):
        assert _history(client, logged.run_id, key) == [
            (e, logged.metrics[e][key]) for e in range(3)
        ]
    assert run.data.metrics["baseline.prior.val.r.accuracy"] == pytest.approx(0.21)
    local = client.download_artifacts(logged.run_id, "matrices/epoch_0001.json")
    assert json.loads(Path(local).read_text())["matrices"] == logged.matrices[1]
    final = json.loads(Path(client.download_artifacts(logged.run_id, FINAL_MATRICES)).read_text())
    assert final == {"epoch": 2, "matrices": logged.matrices[2]}
    figures = {a.path for a in client.list_artifacts(logged.run_id, "figures")}
    assert figures == {"figures/train.matrices.png", "figures/val.matrices.png"}
    labels = {a.path for a in client.list_artifacts(logged.run_id, "labels")}
    assert labels == {"labels/labels.json", "labels/labels_hist.png", "labels/quantile_edges.json"}
    edges = json.loads(
        Path(client.download_artifacts(logged.run_id, "labels/quantile_edges.json")).read_text()
    )
    assert edges["quantile_edges.t"] == [0.0, 0.1, 0.2, 0.3, 0.4, 9.0]
    # the model loads back as the original module and gives the same output
    import mlflow.pytorch

    (logged_model,) = client.search_logged_models([store.experiment_id])
    assert logged_model.source_run_id == logged.run_id
    loaded = mlflow.pytorch.load_model(logged_model.artifact_location)
    x = torch.randn(2, 6, 4, 4)
    assert torch.equal(loaded(x), model(x))


def test_retry_resumes_without_duplicates_and_finished_run_is_skipped(store, tmp_path):
    client = MlflowClient(store.tracking_uri)
    uri, exp = store.tracking_uri, store.experiment_id
    first = simulate_training(
        MlflowObserver(uri, exp, tags={"slamperf.slurm_job_id": "1"}),
        CONFIG,
        tmp_path / "run",
        seed=2,
        crash_after=1,
    )
    assert client.get_run(first.run_id).info.status == "RUNNING"
    # the requeued task re-runs epoch 1 (its checkpoint was from epoch 0) with other numbers
    retry = MlflowObserver(uri, exp, tags={"slamperf.slurm_job_id": "2"})
    assert retry.existing_outcome(CONFIG) is RunOutcome.RESUMED
    second = simulate_training(retry, CONFIG, tmp_path / "run", seed=3, start_epoch=1)
    assert retry.outcome is RunOutcome.RESUMED and second.run_id == first.run_id
    runs = client.search_runs([exp])
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.tags["slamperf.slurm_job_id"] == "2"
    # one value per epoch: epochs 0-1 from the first try, epoch 2 from the retry
    expected = [
        (0, first.metrics[0]["val.t.mae"]),
        (1, first.metrics[1]["val.t.mae"]),
        (2, second.metrics[2]["val.t.mae"]),
    ]
    assert _history(client, run.info.run_id, "val.t.mae") == expected
    # a third try of a FINISHED run logs nothing
    third = MlflowObserver(uri, exp)
    assert third.existing_outcome(CONFIG) is RunOutcome.FINISHED
    simulate_training(third, CONFIG, tmp_path / "run", seed=4)
    assert third.skipped
    assert len(client.search_runs([exp])) == 1
    assert _history(client, run.info.run_id, "val.t.mae") == expected


def test_resume_with_a_changed_config_is_refused(store, tmp_path):
    uri, exp = store.tracking_uri, store.experiment_id
    hashed = {"slamperf.config_hash": "fixed"}
    simulate_training(
        MlflowObserver(uri, exp, tags=hashed), CONFIG, tmp_path, seed=1, crash_after=0
    )
    changed = {**CONFIG, "study": {"name": "other", "seed": 3}}
    with pytest.raises(TrackingError, match="param study.name was 'demo', now 'other'"):
        MlflowObserver(uri, exp, tags=hashed).on_start(changed, tmp_path)


def test_observer_needs_on_start_first(store):
    with pytest.raises(TrackingError, match="on_start must be called"):
        MlflowObserver(store.tracking_uri, store.experiment_id).on_epoch_end(0, {}, {})


def test_merge_copies_everything_once(tmp_path, migrated_db):
    target = init_store(store_copy(migrated_db, tmp_path / "main.db"), "study")
    parent = start_launch_run(target.tracking_uri, target.experiment_id, {"grid": 1})
    sources, logged = [], []
    for i in range(2):
        src = init_store(store_copy(migrated_db, tmp_path / f"task{i}.db"), "study")
        obs = MlflowObserver(src.tracking_uri, src.experiment_id, parent.run_id)
        cfg = {**CONFIG, "task": i}
        model = torch.nn.Linear(3, 2) if i == 0 else None
        logged.append(
            simulate_training(
                obs,
                cfg,
                tmp_path / f"r{i}",
                seed=i,
                model=model,
                input_example=np.zeros((1, 3), np.float32),
            )
        )
        sources.append(str(tmp_path / f"task{i}.db"))
    # a store with its own parent and child, to check the parent link is rewritten
    own = init_store(store_copy(migrated_db, tmp_path / "own.db"), "study")
    own_parent = start_launch_run(own.tracking_uri, own.experiment_id, {"grid": 2})
    own_child = simulate_training(
        MlflowObserver(own.tracking_uri, own.experiment_id, own_parent.run_id),
        CONFIG,
        tmp_path,
        seed=9,
    )
    sources.append(own.tracking_uri)

    report = merge(sources, str(tmp_path / "main.db"))
    assert (report.copied, report.skipped, report.models) == (4, 0, 1)
    client = MlflowClient(target.tracking_uri)
    runs = {r.data.tags.get(MERGED_FROM_TAG): r for r in client.search_runs([target.experiment_id])}
    assert len(runs) == 5  # 4 copies + the target's own parent (no merged_from tag)
    for item in logged:
        copy = runs[item.run_id]
        assert copy.data.tags[PARENT_TAG] == parent.run_id
        assert copy.data.tags[MERGE_COMPLETE_TAG] == "true"
        assert copy.info.status == "FINISHED"
        assert _history(client, copy.info.run_id, "train.loss") == [
            (e, item.metrics[e]["train.loss"]) for e in range(3)
        ]
        final = Path(client.download_artifacts(copy.info.run_id, FINAL_MATRICES, str(tmp_path)))
        assert json.loads(final.read_text())["matrices"] == item.matrices[2]
    assert runs[own_child.run_id].data.tags[PARENT_TAG] == runs[own_parent.run_id].info.run_id
    (model,) = client.search_logged_models([target.experiment_id])
    assert model.source_run_id == runs[logged[0].run_id].info.run_id

    again = merge(sources, str(tmp_path / "main.db"))
    assert (again.copied, again.skipped, again.models) == (0, 4, 0)
    assert len(client.search_runs([target.experiment_id])) == 5
    with pytest.raises(TrackingError, match="no such store file"):
        merge([str(tmp_path / "missing.db")], str(tmp_path / "main.db"))


def _logged_store(path: Path, migrated_db, seed: int) -> tuple[str, list[str]]:
    """A task store with a parent and two children logged by hand through MlflowClient:
    histories of several steps, two values at one step, NaN and inf, params, tags, and the
    statuses FINISHED and FAILED."""
    from mlflow.entities import Metric, Param, RunTag

    info = init_store(store_copy(migrated_db, path), "study")
    client = MlflowClient(info.tracking_uri)
    rng = np.random.default_rng(seed)
    parent = client.create_run(info.experiment_id, run_name=f"launch-{seed}").info.run_id
    ids = [parent]
    for child, status in enumerate(("FINISHED", "FAILED")):
        run = client.create_run(
            info.experiment_id, tags={PARENT_TAG: parent, "slamperf.task": str(child)}
        )
        run_id = run.info.run_id
        params = [Param(f"p.{i}", f"v{seed}.{child}.{i}") for i in range(130)]
        metrics = [
            Metric(f"m.{k}", float(rng.normal()), 1000 + step, step)
            for k in range(12)
            for step in range(7)
        ]
        metrics += [Metric("m.0", 5.5, 2000, 3), Metric("odd", math.nan, 10, 0)]
        metrics += [Metric("odd", math.inf, 11, 1), Metric("odd", -2.0, 12, 2)]
        client.log_batch(run_id, metrics=metrics, params=params[:100])
        client.log_batch(run_id, params=params[100:], tags=[RunTag("x", f"{seed}-{child}")])
        client.set_terminated(run_id, status, end_time=5000 + child)
        ids.append(run_id)
    client.set_terminated(parent, "FINISHED")
    return info.tracking_uri, ids


def _run_view(client, run) -> dict:
    """What a run holds, as MlflowClient reads it: every metric's full history in order."""
    merge_tags = {MERGED_FROM_TAG, MERGE_COMPLETE_TAG, PARENT_TAG}
    return {
        "name": run.info.run_name,
        "status": run.info.status,
        "start": run.info.start_time,
        "end": run.info.end_time,
        "params": run.data.params,
        "tags": {k: v for k, v in run.data.tags.items() if k not in merge_tags},
        "metrics": {
            key: sorted(
                (m.step, m.timestamp, "nan" if math.isnan(m.value) else m.value)
                for m in client.get_metric_history(run.info.run_id, key)
            )
            for key in run.data.metrics
        },
    }


def test_a_merged_store_equals_its_sources(tmp_path, migrated_db):
    sources = [_logged_store(tmp_path / f"task{i}.db", migrated_db, i) for i in range(2)]
    target = init_store(store_copy(migrated_db, tmp_path / "main.db"), "study")
    report = merge([uri for uri, _ in sources], target.tracking_uri)
    assert (report.copied, report.skipped) == (6, 0)
    client = MlflowClient(target.tracking_uri)
    copies = {r.data.tags[MERGED_FROM_TAG]: r for r in client.search_runs([target.experiment_id])}
    assert len(copies) == 6
    for uri, ids in sources:
        src = MlflowClient(uri)
        for run_id in ids:
            run, copy = src.get_run(run_id), copies[run_id]
            want = _run_view(src, run)
            assert _run_view(client, copy) == want
            assert len(want["params"]) in (0, 130)
            assert sum(len(h) for h in want["metrics"].values()) in (0, 12 * 7 + 4)
            assert copy.data.tags[MERGE_COMPLETE_TAG] == "true"
            if run_id != ids[0]:  # the children point at the parent's copy
                assert copy.data.tags[PARENT_TAG] == copies[ids[0]].info.run_id
        # the histories as logged (inf is stored as the largest float, as MLflow does)
        odd = [
            (m.step, m.value) for m in client.get_metric_history(copies[ids[1]].info.run_id, "odd")
        ]
        assert math.isnan(odd[0][1]) and odd[1:] == [(1, np.finfo(float).max), (2, -2.0)]
        step3 = [m.value for m in client.get_metric_history(copies[ids[1]].info.run_id, "m.0")
                 if m.step == 3]  # fmt: skip
        assert len(step3) == 2 and 5.5 in step3


def test_a_store_merged_from_a_server_equals_it(tmp_path, migrated_db, monkeypatch):
    """From an ``http://`` server the histories come a metric at a time for many runs
    (``get-history-bulk``), whose answers the server cuts at 25,000 rows without saying so:
    answers cut between runs and within one (5-row answers), and a history longer than the
    server's own cap, come over whole. Every run, param, tag and history equals the served
    store's as ``MlflowClient`` reads it from the SQLite file (the long one: as logged)."""
    from mlflow.entities import Metric

    from slamperf.tracking import merge as merging
    from slamperf.tracking.serve import ServerSpec, running

    uri, ids = _logged_store(tmp_path / "served.db", migrated_db, 0)
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("study").experiment_id
    paged: list[str] = []  # the histories the merge read through get_metric_history
    by_metric = MlflowClient.get_metric_history

    def counted(self, run_id, key):
        paged.append(key)
        return by_metric(self, run_id, key)

    def merged_copies(url: str, name: str, runs: int) -> tuple[MlflowClient, dict]:
        target = init_store(store_copy(migrated_db, tmp_path / name), "study")
        paged.clear()
        assert merge([url], target.tracking_uri).copied == runs
        merged = MlflowClient(target.tracking_uri)
        found = merged.search_runs([target.experiment_id])
        return merged, {r.data.tags[MERGED_FROM_TAG]: r for r in found}

    full_answers = merging.SERVED_ROWS
    spec = ServerSpec(uri, tmp_path / "artifacts", port=0)
    with running(spec, timeout=300, log=tmp_path / "server.log") as url:
        monkeypatch.setattr(MlflowClient, "get_metric_history", counted)
        monkeypatch.setattr(merging, "SERVED_ROWS", 5)
        merged, copies = merged_copies(url, "small-answers.db", 3)
        # every history of more than 4 values was paged alone, after its answers were halved
        assert sorted(paged) == sorted([f"m.{k}" for k in range(12)] * 2)
        assert copies.keys() == set(ids)
        for run_id in ids:
            assert _run_view(merged, copies[run_id]) == _run_view(client, client.get_run(run_id))
        odd = [m.value for m in merged.get_metric_history(copies[ids[2]].info.run_id, "odd")]
        assert math.isnan(odd[0]) and odd[1:] == [np.finfo(float).max, -2.0]

        monkeypatch.setattr(merging, "SERVED_ROWS", full_answers)
        long_run = client.create_run(exp, tags={PARENT_TAG: ids[0]}).info.run_id
        steps = 25_001  # one more than the server's cap on a get-history-bulk answer
        history = [Metric("long", step / 7, 10_000 + step, step) for step in range(steps)]
        for start in range(0, steps, 1000):
            client.log_batch(long_run, metrics=history[start : start + 1000])
        client.log_batch(long_run, metrics=[Metric("m.0", 1.5, 5, 0), Metric("m.0", 2.5, 6, 1)])
        client.set_terminated(long_run, "FINISHED")
        merged, copies = merged_copies(url, "main.db", 4)
        assert paged == ["long"]  # only the history longer than an answer was paged
    copy = copies[long_run]
    assert copy.data.tags[PARENT_TAG] == copies[ids[0]].info.run_id
    assert sorted(merged.get_metric_history(copy.info.run_id, "m.0"), key=lambda m: m.step) == [
        Metric("m.0", 1.5, 5, 0),
        Metric("m.0", 2.5, 6, 1),
    ]
    got = merged.get_metric_history(copy.info.run_id, "long")
    assert sorted((m.step, m.timestamp, m.value) for m in got) == [
        (m.step, m.timestamp, m.value) for m in history
    ]
    for run_id in ids:  # the 3 runs of the first merge, copied again in full
        assert _run_view(merged, copies[run_id]) == _run_view(client, client.get_run(run_id))


def test_cli_init_and_launch(tmp_path, capsys, migrated_db):
    uri = store_copy(migrated_db, tmp_path / "cli.db")
    assert main(["mlflow", "init", "--tracking-uri", uri, "--experiment", "s"]) == 0
    exp = capsys.readouterr().out.strip()
    assert exp == experiment_id(uri, "s")
    grid = tmp_path / "grid.yaml"
    grid.write_text("freeze: [frozen, fc]\n")
    args = ["mlflow", "launch", "--tracking-uri", uri, "--experiment-id", exp, "--grid-file"]
    args.append(str(grid))
    assert main(args) == 0
    first = capsys.readouterr().out.strip()
    assert main(args) == 0
    assert capsys.readouterr().out.strip() == first  # a relaunch finds the same parent
    assert main([*args[:-1], str(tmp_path / "nope.yaml")]) == 2
    assert "nope.yaml: cannot read: " in capsys.readouterr().err
    target = store_copy(migrated_db, tmp_path / "merged.db")
    assert main(["mlflow", "merge", str(tmp_path / "cli.db"), "--into", target]) == 0
    assert "1 runs copied (0 redone), 0 already present" in capsys.readouterr().out


def test_cli_init_defaults_to_results_under_the_working_directory(
    tmp_path, capsys, monkeypatch, migrated_db
):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    store_copy(migrated_db, tmp_path / "results" / "mlflow" / "mlflow.db")
    assert main(["mlflow", "init", "--experiment", "s"]) == 0
    exp = capsys.readouterr().out.strip()
    uri = sqlite_uri(tmp_path / "results" / "mlflow" / "mlflow.db")
    assert experiment_id(uri, "s") == exp
    artifacts = MlflowClient(uri).get_experiment(exp).artifact_location
    assert artifacts == (tmp_path / "results" / "mlflow" / "artifacts" / "s").as_uri()


def test_resume_after_the_last_epoch_takes_final_matrices_from_the_store(store, tmp_path):
    uri, exp = store.tracking_uri, store.experiment_id
    first = simulate_training(MlflowObserver(uri, exp), CONFIG, tmp_path, seed=5, crash_after=2)
    retry = MlflowObserver(uri, exp)
    simulate_training(retry, CONFIG, tmp_path, seed=5, start_epoch=3)  # only on_end is left
    client = MlflowClient(uri)
    final = json.loads(Path(client.download_artifacts(retry.run_id, FINAL_MATRICES)).read_text())
    assert retry.run_id == first.run_id
    assert final["matrices"] == first.matrices[2]
    assert client.get_run(retry.run_id).info.status == "FINISHED"


def test_mlflow_section_schema(tmp_path):
    from slamperf.config import SCHEMA_DIR, load_study
    from slamperf.errors import ConfigError

    # only the schemas this section needs, so that other sections' edits cannot interfere
    for name in ("common", "study", "mlflow"):
        shutil.copy(Path(SCHEMA_DIR) / f"{name}.schema.json", tmp_path)
    good = {
        "study": {"name": "s"},
        "mlflow": {"tracking_uri": "sqlite:////a.db", "experiment": "s"},
    }
    assert load_study(good, schema_dir=tmp_path)["mlflow"]["experiment"] == "s"
    with pytest.raises(ConfigError, match="uri"):
        load_study({"study": {"name": "s"}, "mlflow": {"uri": "x"}}, schema_dir=tmp_path)
