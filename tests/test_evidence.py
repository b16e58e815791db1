"""The evidence figure and table (``slamperf figures --kind evidence``) on a store with known
metrics, its bootstrap interval against scipy's, and the label-noise ceiling as MLflow metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from label_runs import drive, noisy, write_replay, write_sequence
from scipy import stats
from test_tracking_support import migrated_template, store_copy

from slamperf.cli import main
from slamperf.errors import TrackingError
from slamperf.label.labelset import LabelConfig
from slamperf.label.noise import label_noise
from slamperf.tracking.evidence import bootstrap_mean
from slamperf.tracking.figures import build_figures
from slamperf.tracking.needs import FigureKind
from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import init_store

MODELS = ("cnn", "majority", "prior", "features")
METRICS = ("kappa", "spearman", "mae", "accuracy")
FOLDS, SEEDS = 3, 2


def test_bootstrap_interval_is_scipys_percentile_interval() -> None:
    """Same data, same method (percentile, 95 %): the intervals agree to the Monte Carlo error
    of 10 000 resamples, and the mean is numpy's."""
    data = np.random.default_rng(7).normal(0.4, 0.1, size=18)
    mean, low, high = bootstrap_mean(data.tolist(), resamples=10_000, seed=3)
    ref = stats.bootstrap(
        (data,), np.mean, confidence_level=0.95, method="percentile", n_resamples=10_000,
        random_state=np.random.default_rng(11),
    ).confidence_interval  # fmt: skip
    sem = data.std(ddof=1) / np.sqrt(len(data))
    assert mean == pytest.approx(data.mean(), abs=1e-15)
    assert low == pytest.approx(ref.low, abs=0.1 * sem)
    assert high == pytest.approx(ref.high, abs=0.1 * sem)
    assert low < mean < high
    # the normal-theory interval of the mean is close for 18 normal values
    assert high - low == pytest.approx(2 * 1.96 * sem, rel=0.25)
    assert bootstrap_mean(data.tolist(), seed=3) == bootstrap_mean(data.tolist(), seed=3)
    assert bootstrap_mean([0.5]) == (0.5, 0.5, 0.5)
    with pytest.raises(TrackingError, match="finite"):
        bootstrap_mean([0.1, float("nan")])


def _noise_report(tmp: Path, seeds: tuple[int, int, int] = (10, 10, 20)) -> Path:
    """A real noise.json: two sequences, three repeats (by default 1 and 2 identical, 3
    noisier; each repeat's noise drawn from its seed)."""
    root, given = tmp / "root", []
    for k, (seq, n) in enumerate((("00", 30), ("01", 30))):
        gt = drive(n, k)
        write_sequence(root, seq, gt, velodyne=False)
        for r in (1, 2, 3):
            est = noisy(gt, seeds[r - 1] + k)
            has = np.ones(n, dtype=bool)
            given.append(write_replay(tmp / "runs" / seq / f"r{r}", est, has, sequence=seq))
    out = tmp / "labels" / "noise.json"
    label_noise(root, given, LabelConfig(classes=5), out)
    return out


def _values(fold: int, seed: int) -> dict[str, float]:
    """Known held-out scores of one run: ``{model}.{head}.{metric}``."""
    rng = np.random.default_rng([fold, seed])
    return {
        f"{model}.{head}.{metric}": float(rng.uniform(0, 1))
        for model in MODELS
        for head in ("t", "r")
        for metric in METRICS
    }


def _key(name: str, split: str = "val") -> str:
    model, rest = name.split(".", 1)
    return f"{split}.{rest}" if model == "cnn" else f"baseline.{model}.{split}.{rest}"


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """FOLDS × SEEDS runs logged through the training observer with the label noise; the
    runs of fold 0 also evaluated (eval.* wins over training's numbers), one RUNNING run."""
    tmp = tmp_path_factory.mktemp("evidence")
    noise = _noise_report(tmp)
    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp / "m.db"), "evidence")
    known = {}
    for fold in range(FOLDS):
        for seed in range(SEEDS):
            observer = MlflowObserver(
                info.tracking_uri, info.experiment_id, tags={"slamperf.split": "loso"},
                label_noise=noise, log_model=False,
            )  # fmt: skip
            observer.on_start({"train": {"fold": fold, "seed": seed}}, tmp / f"run{fold}{seed}")
            values = _values(fold, seed)
            result = {_key(k): v for k, v in values.items()}
            if fold == 0:  # training's numbers differ; the evaluation's count
                result = {k: v + 5.0 for k, v in result.items()}
            observer.on_end({**result, "epochs": 1}, None, None)
            if fold == 0:
                evaluation = MlflowObserver.for_run(info.tracking_uri, observer.run_id)
                record = {"epochs": 1, "split": "val"}
                record.update({_key(k): v for k, v in values.items()})
                evaluation.on_evaluation(record, [])
            known[(fold, seed)] = values
    extra = MlflowObserver(info.tracking_uri, info.experiment_id, log_model=False)
    extra.on_start({"train": {"fold": 9}}, tmp / "running")  # never finished: left out
    return info, noise, known


def test_noise_ceiling_is_logged_with_the_label_set(store) -> None:
    from mlflow import MlflowClient

    info, noise, _ = store
    report = json.loads(noise.read_text())["all"]["pairwise"]
    client = MlflowClient(info.tracking_uri)
    (run, *_) = client.search_runs([info.experiment_id], "attributes.status = 'FINISHED'")
    for head in ("t", "r"):
        for figure in ("qwk", "spearman", "agreement"):
            assert run.data.metrics[f"noise.{head}.{figure}"] == pytest.approx(
                report[f"rpe_{head}"][figure]["mean"], abs=1e-12
            )
    assert 0 < run.data.metrics["noise.t.qwk"] < 1  # repeat 3 disagrees with 1 and 2


def test_evidence_figure_and_table_from_mlflow(store, tmp_path, capsys) -> None:
    info, noise, known = store
    out = tmp_path / "fig"
    code = main(["figures", "--kind", "evidence", "--experiment", "evidence", "--out", str(out),
                 "--tracking-uri", info.tracking_uri])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    for suffix, magic in ((".png", b"\x89PNG\r\n\x1a\n"), (".pdf", b"%PDF-")):
        assert (out / f"evidence{suffix}").read_bytes()[: len(magic)] == magic
    assert not (out / "fig3.png").exists()
    summary = pd.read_csv(out / "evidence.csv").set_index(["model", "head", "metric"])
    assert len(summary) == len(MODELS) * 2 * len(METRICS)
    for model in MODELS:
        for head in ("t", "r"):
            for metric in METRICS:
                values = [v[f"{model}.{head}.{metric}"] for v in known.values()]
                row = summary.loc[(model, head, metric)]
                assert row["n"] == FOLDS * SEEDS
                assert row["mean"] == pytest.approx(np.mean(values), abs=1e-9)
                ref = stats.bootstrap(
                    (np.array(values),), np.mean, method="percentile", n_resamples=10_000,
                    random_state=np.random.default_rng(5),
                ).confidence_interval  # fmt: skip
                sem = np.std(values, ddof=1) / np.sqrt(len(values))
                assert row["low"] == pytest.approx(ref.low, abs=0.15 * sem)
                assert row["high"] == pytest.approx(ref.high, abs=0.15 * sem)
    report = json.loads(noise.read_text())["all"]["pairwise"]
    data = json.loads((out / "figures.json").read_text())["evidence"]
    (ceiling,) = data["ceiling"]  # one group: untagged runs are stereo, no backend named
    assert (ceiling["input"], ceiling["backend"]) == ("stereo", "")
    assert ceiling["t.qwk"] == pytest.approx(report["rpe_t"]["qwk"]["mean"], abs=1e-12)
    assert ceiling["r.spearman"] == pytest.approx(report["rpe_r"]["spearman"]["mean"])
    table = (out / "evidence.md").read_text().splitlines()
    assert table[0] == "| model | head | n | QWK | Spearman ρ | macro-MAE | accuracy |"
    cnn_t = summary.loc[("cnn", "t", "kappa")]
    assert table[2].startswith(
        f"| cnn | t | 6 | {cnn_t['mean']:.3f} [{cnn_t['low']:.3f}, {cnn_t['high']:.3f}] |"
    )
    ceiling_t = next(line for line in table if line.startswith("| label-noise ceiling | t |"))
    assert f"{report['rpe_t']['qwk']['mean']:.3f}" in ceiling_t
    assert (out / "results.csv").is_file()  # the full dump comes too


def test_other_label_sets_ceilings_join_the_table(store, tmp_path, capsys) -> None:
    """The study's other SLAM backends train no model, so no run logs their label noise:
    ``--noise BACKEND=noise.json`` adds each one's repeat-vs-repeat ceiling to the table (the
    report's own pairwise means), while the figure's ceiling stays the runs' labels'."""
    info, noise, _ = store
    others = {
        "kiss-icp": _noise_report(tmp_path / "k", seeds=(30, 31, 32)),
        "orbslam2": _noise_report(tmp_path / "o", seeds=(40, 40, 40)),
    }
    out = tmp_path / "fig"
    flags = [f"--noise={backend}={path}" for backend, path in others.items()]
    code = main(["figures", "--kind", "evidence", "--experiment", "evidence", "--out", str(out),
                 "--tracking-uri", info.tracking_uri, *flags])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    data = json.loads((out / "figures.json").read_text())["evidence"]
    mine = json.loads(noise.read_text())["all"]["pairwise"]
    (ceiling,) = data["ceiling"]  # the runs' own: the line the figure draws
    assert ceiling["t.qwk"] == pytest.approx(mine["rpe_t"]["qwk"]["mean"], abs=1e-12)
    table = (out / "evidence.md").read_text().splitlines()
    header = [c.strip() for c in table[0].strip("|").split("|")]
    column = {name: header.index(name) for name in ("QWK", "Spearman ρ", "accuracy")}
    for backend, path in others.items():
        report = json.loads(path.read_text())["all"]["pairwise"]
        for head in ("t", "r"):
            figures = report[f"rpe_{head}"]
            assert data["label_sets"][backend][f"{head}.qwk"] == pytest.approx(
                figures["qwk"]["mean"], abs=1e-12
            )
            (row,) = [line for line in table
                      if line.startswith(f"| label-noise ceiling, {backend} labels | {head} |")]  # fmt: skip
            cells = [c.strip() for c in row.strip("|").split("|")]
            for name, figure in (("QWK", "qwk"), ("Spearman ρ", "spearman"),
                                 ("accuracy", "agreement")):  # fmt: skip
                assert cells[column[name]] == f"{figures[figure]['mean']:.3f}"
    # identical repeats agree exactly; three different draws do not
    assert data["label_sets"]["orbslam2"]["t.agreement"] == pytest.approx(1.0)
    assert data["label_sets"]["kiss-icp"]["t.agreement"] < 1.0
    assert "kiss-icp, orbslam2 labels: the ceilings of the study's other SLAM" in "\n".join(table)
    capsys.readouterr()
    paper = ["figures", "--experiment", "evidence", "--out", str(tmp_path / "p"),
             "--tracking-uri", info.tracking_uri, flags[0]]  # fmt: skip
    assert main(paper) == 2
    assert "--noise adds label sets' ceilings to --kind evidence only" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    wrong = ["figures", "--kind", "evidence", "--experiment", "evidence", "--out",
             str(tmp_path / "w"), "--tracking-uri", info.tracking_uri, f"--noise=orbslam2={bad}"]  # fmt: skip
    assert main(wrong) == 2
    err = capsys.readouterr().err.strip()
    assert f"{bad}: not a label noise report" in err and len(err.splitlines()) == 1


def test_evidence_refuses_missing_runs_and_metrics(store, tmp_path, tmp_path_factory) -> None:
    from mlflow import MlflowClient

    info, _, _ = store
    with pytest.raises(TrackingError, match="no FINISHED run .* slamperf.split=random"):
        build_figures(info.tracking_uri, "evidence", tmp_path, where={"slamperf.split": "random"},
                      kind=FigureKind.EVIDENCE)  # fmt: skip
    with pytest.raises(TrackingError, match="--only"):
        build_figures(info.tracking_uri, "evidence", tmp_path, only=["fig2"], kind="evidence")
    other = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "o.db"), "o")
    client = MlflowClient(other.tracking_uri)
    for metrics in ({"val.t.kappa": 0.3}, {"val.t.kappa": 0.2}):
        run = client.create_run(other.experiment_id, tags={"slamperf.kind": "config"})
        for key, value in metrics.items():
            client.log_metric(run.info.run_id, key, value)
        client.set_terminated(run.info.run_id, "FINISHED")
    with pytest.raises(TrackingError, match=r"has no metric val\.t\.spearman"):
        build_figures(other.tracking_uri, "o", tmp_path, kind="evidence")


def test_evidence_keeps_inputs_apart(tmp_path, tmp_path_factory) -> None:
    """Two stereo and three lidar runs (tag slamperf.input) in one experiment: each input's
    models are summarised over its own runs, a baseline only the lidar runs have is no gap
    in the stereo ones, and each input gets its own ceiling and rows in the table."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "g.db"), "g")
    client = MlflowClient(info.tracking_uri)
    rng = np.random.default_rng(4)
    known: dict[tuple[str, str], list[float]] = {}
    noise = {"stereo": 0.61, "lidar": 0.83}
    for input_, runs in (("stereo", 2), ("lidar", 3)):
        for _ in range(runs):
            tags = {"slamperf.kind": "config", "slamperf.input": input_}
            run = client.create_run(info.experiment_id, tags=tags)
            models = ("cnn", "features") if input_ == "lidar" else ("cnn",)
            values = {
                _key(f"{model}.{head}.{metric}"): float(rng.uniform(0.5, 1) if input_ == "lidar" else rng.uniform(0, 0.5))
                for model in models
                for head in ("t", "r")
                for metric in METRICS
            }  # fmt: skip
            values["noise.t.qwk"] = noise[input_]
            for model in models:
                known.setdefault((input_, model), []).append(values[_key(f"{model}.t.kappa")])
            client.log_batch(run.info.run_id, [Metric(k, v, 0, 0) for k, v in values.items()])
            client.set_terminated(run.info.run_id, "FINISHED")
    out = tmp_path / "fig"
    build_figures(info.tracking_uri, "g", out, kind="evidence")
    summary = pd.read_csv(out / "evidence.csv", keep_default_na=False)
    kappa_t = summary[(summary["head"] == "t") & (summary["metric"] == "kappa")]
    got = {(r.input, r.model): (r.n, r.mean) for r in kappa_t.itertuples()}
    assert got.keys() == known.keys()
    for key, values in known.items():
        assert got[key][0] == len(values)
        assert got[key][1] == pytest.approx(np.mean(values), abs=1e-9)
    assert set(summary["backend"]) == {""}
    data = json.loads((out / "figures.json").read_text())["evidence"]
    ceilings = {c["input"]: c["t.qwk"] for c in data["ceiling"]}
    assert ceilings == pytest.approx(noise)
    table = (out / "evidence.md").read_text().splitlines()
    assert table[0].startswith("| model | input | backend | head | n | QWK |")
    lidar_cnn = next(line for line in table if line.startswith("| cnn | lidar |  | t | 3 |"))
    assert f"{np.mean(known[('lidar', 'cnn')]):.3f} [" in lidar_cnn
    assert any(line.startswith("| label-noise ceiling | stereo |  | t |") for line in table)
    assert (out / "evidence.png").read_bytes()[:4] == b"\x89PNG"


def test_no_ceiling_rows_without_repeats(tmp_path, tmp_path_factory) -> None:
    """Runs whose label set had one SLAM run each (no ``noise.*`` metrics): the table has no
    ceiling rows (a row of blanks reads as a ceiling of nothing) and says why."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "n.db"), "n")
    client = MlflowClient(info.tracking_uri)
    for fold in range(2):
        run = client.create_run(info.experiment_id, tags={"slamperf.kind": "config"})
        values = {_key(k): v for k, v in _values(fold, 0).items() if not k.startswith("noise.")}
        client.log_batch(run.info.run_id, [Metric(k, v, 0, 0) for k, v in values.items()])
        client.set_terminated(run.info.run_id, "FINISHED")
    out = tmp_path / "fig"
    build_figures(info.tracking_uri, "n", out, kind="evidence")
    table = (out / "evidence.md").read_text()
    assert "| cnn | t | 2 |" in table
    assert "label-noise ceiling" not in table and "repeat-vs-repeat" not in table
    assert "No ceiling: no label set here has repeated SLAM runs" in table
    assert json.loads((out / "figures.json").read_text())["evidence"]["ceiling"] == []
