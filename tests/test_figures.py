"""``slamperf figures``: the paper's figures and results table rebuilt from MLflow alone.

The stores hold runs tagged exactly as the paper grid's tasks tag them: the points of
configs/experiments/paper.yaml expanded against configs/kitti.yaml, tags from
``slamperf.train.task.run_tags``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_tracking_support import migrated_template, simulate_training, store_copy

from slamperf.cli import main
from slamperf.config import read_yaml, study_config
from slamperf.errors import TrackingError
from slamperf.grid.expand import expand_grid, grid_spec
from slamperf.grid.manifest import ManifestRow
from slamperf.tracking.figures import build_figures
from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import init_store
from slamperf.train.task import run_tags

REPO = Path(__file__).resolve().parents[1]
FREEZES = ("+conv5", "+fc-all", "+fc-last", "new-only")
EPOCHS = 3
RANDOM = {"slamperf.split": "random"}


def _paper_points():
    config = study_config({**read_yaml(REPO / "configs/kitti.yaml"), "kitti_root": "/x"})
    return expand_grid(grid_spec(config), config)


PAPER = _paper_points()


def _point(freeze: str, loss: str, split: str = "random"):
    """The paper grid's point with this freezing schedule, loss kind and split kind."""
    (point,) = [
        p
        for p in PAPER
        if (
            p.config["train"]["freeze"]["schedule"],
            p.config["train"]["loss"]["kind"],
            p.config["labels"]["split"]["kind"],
        )
        == (freeze, loss, split)
    ]
    return point


def _log(info, tmp, seed, freeze, loss, split="random"):
    """Simulated training of one paper grid point, observed with the grid-point training's tags."""
    point = _point(freeze, loss, split)
    row = ManifestRow(
        point.index, point.id, point.hypothesis, tmp / "c.yaml", tmp, {}, dict(point.tags)
    )
    observer = MlflowObserver(
        info.tracking_uri, info.experiment_id, tags=run_tags(row, point.config), log_model=False
    )
    return simulate_training(observer, point.config, tmp / f"run{seed}", seed=seed, epochs=EPOCHS)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Random-split CE runs of every freezing configuration, new-only and +conv5 with EMD²,
    the MSE regression, and one sequence-split run that only ``slamperf.split`` tells apart."""
    tmp = tmp_path_factory.mktemp("figures")
    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp / "mlflow.db"), "paper")
    logged = {}
    for i, freeze in enumerate(FREEZES):
        logged[f"{freeze}-ce"] = _log(info, tmp, 10 + i, freeze, "ce")
    logged["new-only-emd2"] = _log(info, tmp, 20, "new-only", "emd2")
    logged["+conv5-emd2"] = _log(info, tmp, 21, "+conv5", "emd2")
    logged["mse"] = _log(info, tmp, 22, "+conv5", "mse")
    logged["sequence"] = _log(info, tmp, 23, "+conv5", "emd2", "sequence")
    return info, logged


def _assert_matrices(data, run):
    assert data["run_id"] == run.run_id
    for head in ("t", "r"):
        expected = run.matrices[EPOCHS - 1][f"val.{head}.aggregated_probs"]
        np.testing.assert_array_equal(data["matrices"][head], expected)


def test_figures_show_the_logged_values(study, tmp_path):
    info, logged = study
    result = build_figures(info.tracking_uri, "paper", tmp_path, where=RANDOM)
    _assert_matrices(result.data["fig2"], logged["new-only-ce"])
    _assert_matrices(result.data["fig5"], logged["+conv5-emd2"])
    _assert_matrices(result.data["fig6"], logged["+conv5-ce"])
    for figure, split in (("fig3", "train"), ("fig4", "val")):
        assert result.data[figure]["loss"] == "ce"
        curves = result.data[figure]["curves"]
        assert sorted(curves) == sorted(FREEZES)  # the mse and emd2 runs are not lines
        for freeze, curve in curves.items():
            run = logged[f"{freeze}-ce"]
            assert curve["run_id"] == run.run_id
            assert curve["epochs"] == list(range(EPOCHS))
            assert curve["loss"] == [run.metrics[e][f"{split}.loss"] for e in range(EPOCHS)]
    for name in ("fig2", "fig3", "fig4", "fig5", "fig6"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / f"{name}.pdf").read_bytes()[:5] == b"%PDF-"
    assert json.loads((tmp_path / "figures.json").read_text()) == json.loads(
        json.dumps(result.data)
    )


def test_where_chooses_a_default_but_cannot_contradict_a_figure(study, tmp_path):
    info, logged = study
    emd2 = {**RANDOM, "slamperf.loss": "emd2"}
    result = build_figures(info.tracking_uri, "paper", tmp_path, only=["fig2", "fig4"], where=emd2)
    _assert_matrices(result.data["fig2"], logged["new-only-emd2"])
    curves = result.data["fig4"]["curves"]
    assert result.data["fig4"]["loss"] == "emd2"
    assert {k: c["run_id"] for k, c in curves.items()} == {
        "+conv5": logged["+conv5-emd2"].run_id,
        "new-only": logged["new-only-emd2"].run_id,
    }
    with pytest.raises(TrackingError, match=r"Figure 6.*slamperf.loss=emd2 contradicts.*=ce"):
        build_figures(info.tracking_uri, "paper", tmp_path / "x", only=["fig6"], where=emd2)
    # without the split the EMD² final configuration is there twice (random, sequence)
    with pytest.raises(TrackingError, match=r"Figure 5.*2 FINISHED runs with .*freeze=\+conv5"):
        build_figures(info.tracking_uri, "paper", tmp_path / "y", only=["fig5"])
    assert not (tmp_path / "y" / "fig5.png").exists()


def test_results_table_has_every_metric_and_baseline(study, tmp_path):
    info, logged = study
    build_figures(info.tracking_uri, "paper", tmp_path, only=["fig2"], where=RANDOM)
    table = pd.read_csv(tmp_path / "results.csv")
    assert len(table) == len(logged) * 3  # runs × (train, val, and the split-less "all" row)
    row = table[(table.run_id == logged["+conv5-ce"].run_id) & (table.split == "val")].iloc[0]
    final = logged["+conv5-ce"].result
    assert row["loss"] == pytest.approx(final["val.loss"])
    assert row["t.kappa"] == pytest.approx(final["val.t.kappa"])
    assert row["baseline.majority.r.accuracy"] == pytest.approx(
        final["baseline.majority.val.r.accuracy"]
    )
    assert (row["experiment_group"], row["freeze"], row["loss_fn"]) == ("exp3", "+conv5", "ce")
    # results.md is the compact table (its content: the test below), also as HTML
    markdown = (tmp_path / "results.md").read_text().splitlines()
    assert markdown[0].startswith("| model | loss_fn | freeze | val t QWK | val t Spearman |")
    assert (tmp_path / "results.html").read_text().startswith("<!DOCTYPE html>")


def _known_run(client, exp_id: str, name: str, loss: str, metrics: dict[str, float]) -> str:
    """A FINISHED configuration run tagged as the grid task tags it, with given metrics."""
    run = client.create_run(
        exp_id,
        run_name=name,
        tags={"slamperf.kind": "config", "slamperf.loss": loss, "slamperf.freeze": "all"},
    )
    for key, value in metrics.items():
        client.log_metric(run.info.run_id, key, value, step=0)
    client.set_terminated(run.info.run_id, "FINISHED")
    return run.info.run_id


def test_compact_table_on_a_store_with_known_metrics(tmp_path, tmp_path_factory):
    """Rows per run and per baseline, headline columns per split and head, best marked."""
    from mlflow import MlflowClient

    from slamperf.tracking.summary import comparison_lines
    from slamperf.tracking.tables import best_rows, compact_markdown, compact_table, results_table

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "k.db"), "known")
    client = MlflowClient(info.tracking_uri)
    base = {  # the same label table: the same baseline numbers in both runs
        "baseline.majority.val.t.kappa": 0.0, "baseline.majority.val.r.kappa": 0.0,
        "baseline.prior.val.t.kappa": -0.02, "baseline.prior.val.r.kappa": 0.01,
        "baseline.features.val.t.kappa": 0.25, "baseline.features.val.r.kappa": 0.35,
        "baseline.features.val.t.mae": 0.8, "baseline.features.test.t.kappa": 0.2,
    }  # fmt: skip
    _known_run(client, info.experiment_id, "ce-run", "ce", {
        **base, "val.t.kappa": 0.31, "val.r.kappa": 0.30, "val.t.mae": 0.7, "val.t.accuracy": 0.4,
        "val.t.spearman": 0.33, "val.loss": 1.2, "train.t.kappa": 0.9,
        "eval.test.t.kappa": 0.28, "eval.baseline.features.test.t.kappa": 0.2})  # fmt: skip
    _known_run(client, info.experiment_id, "emd2-run", "emd2", {
        **base, "val.t.kappa": 0.27, "val.r.kappa": 0.41, "val.t.mae": 0.9,
        "val.t.accuracy": 0.4})  # fmt: skip
    compact = compact_table(results_table(client, info.experiment_id))
    assert compact["model"].tolist() == [
        "ce-run", "emd2-run", "baseline: majority", "baseline: prior", "baseline: features"]  # fmt: skip
    assert compact.columns[:5].tolist() == [
        "model", "loss_fn", "freeze", "val t QWK", "val t Spearman"]  # fmt: skip
    assert "test t QWK" in compact.columns and "train t QWK" not in compact.columns
    by = compact.set_index("model")
    assert by.loc["ce-run", "val t QWK"] == pytest.approx(0.31)
    assert by.loc["ce-run", "test t QWK"] == pytest.approx(0.28)
    assert np.isnan(by.loc["emd2-run", "test t QWK"])  # evaluated on val only
    assert by.loc["baseline: features", "val r QWK"] == pytest.approx(0.35)
    assert by.loc["baseline: features", "test t QWK"] == pytest.approx(0.2)
    assert by.loc["emd2-run", "loss_fn"] == "emd2"
    best = best_rows(compact)
    assert best["val t QWK"] == [0] and best["val r QWK"] == [1]
    assert best["val t MAE"] == [0]  # lower is better: 0.7 < 0.8 < 0.9
    assert best["val t acc"] == [0, 1]  # a tie marks both
    lines = compact_markdown(compact).splitlines()
    assert lines[2].split(" | ")[3] == "**0.310**"
    assert lines[3].split(" | ")[3] == "0.270"
    assert lines[6].startswith("| baseline: features |")
    # the summary compares on the held-out split: test where a run has it
    assert comparison_lines(compact) == [
        "test QWK t: best CNN ce-run 0.280 beats features 0.200",
        "test QWK r: no CNN run has it",
    ]
    without_test = compact.drop(columns=[c for c in compact.columns if c.startswith("test")])
    assert comparison_lines(without_test) == [
        "val QWK t: best CNN ce-run 0.310 beats majority 0.000; beats prior -0.020; "
        "beats features 0.250",
        "val QWK r: best CNN emd2-run 0.410 beats majority 0.000; beats prior 0.010; "
        "beats features 0.350",
    ]
    # runs on different label tables: a baseline's differing numbers get a row each
    _known_run(client, info.experiment_id, "other-table", "ce",
               {"val.t.kappa": 0.1, "baseline.features.val.t.kappa": 0.5})  # fmt: skip
    again = compact_table(results_table(client, info.experiment_id))
    features = [m for m in again["model"] if m.startswith("baseline: features")]
    assert features == ["baseline: features (ce-run)", "baseline: features (other-table)"]


def test_same_store_gives_byte_identical_pngs(study, tmp_path):
    info, _ = study
    first = build_figures(info.tracking_uri, "paper", tmp_path / "a", where=RANDOM)
    second = build_figures(info.tracking_uri, "paper", tmp_path / "b", where=RANDOM)
    pngs = [p for p in first.files if p.suffix == ".png"]
    assert len(pngs) == 5
    for path in pngs:
        assert path.read_bytes() == (tmp_path / "b" / path.name).read_bytes(), path.name
    assert (tmp_path / "a" / "results.csv").read_text() == (
        tmp_path / "b" / "results.csv"
    ).read_text()
    assert [p.name for p in first.files] == [p.name for p in second.files]


def test_missing_or_ambiguous_runs_are_refused(tmp_path, tmp_path_factory):
    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "m.db"), "part")
    _log(info, tmp_path, 30, "+fc-last", "emd2")
    with pytest.raises(
        TrackingError,
        match=r"Figure 2.*no FINISHED run.*slamperf.loss=ce.*slamperf.freeze=new-only",
    ):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig2"])
    assert not (tmp_path / "out" / "fig2.png").exists()
    with pytest.raises(TrackingError, match=r"Figure 3.*no FINISHED run.*slamperf.loss=ce"):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig3"])
    emd2 = {"slamperf.loss": "emd2"}
    build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig3"], where=emd2)
    _log(info, tmp_path, 31, "+conv5", "ce")
    _log(info, tmp_path, 32, "+conv5", "ce", "sequence")
    with pytest.raises(TrackingError, match=r"Figure 6.*2 FINISHED runs with .*slamperf.loss=ce"):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig6"])
    # a --where tag narrows the selection to one run
    narrowed = build_figures(
        info.tracking_uri, "part", tmp_path / "out", only=["fig6"], where=RANDOM
    )
    assert narrowed.data["fig6"]["run_id"] == _point_run_id(info, "+conv5", "ce", "random")
    cli = ["figures", "--experiment", "part", "--out", str(tmp_path / "cli")]
    cli += [
        "--tracking-uri",
        info.tracking_uri,
        "--only",
        "fig6",
        "--where",
        "slamperf.split=random",
    ]
    assert main(cli) == 0
    assert (tmp_path / "cli" / "fig6.pdf").is_file()
    with pytest.raises(
        TrackingError, match=r"Figure 3: training loss: two FINISHED runs with .*\+conv5.*--where"
    ):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig3"])
    with pytest.raises(TrackingError, match="no experiment named 'nope'"):
        build_figures(info.tracking_uri, "nope", tmp_path / "out")
    cli = ["figures", "--experiment", "part", "--out", str(tmp_path / "cli")]
    assert main([*cli, "--tracking-uri", info.tracking_uri, "--only", "fig5"]) == 2


def _point_run_id(info, freeze, loss, split):
    from mlflow import MlflowClient

    point_id = _point(freeze, loss, split).id
    (run,) = MlflowClient(info.tracking_uri).search_runs(
        [info.experiment_id], f"tags.`slamperf.config_hash` = '{point_id}'"
    )
    return run.info.run_id


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("val.t.kappa", ("val", "t.kappa")),
        ("baseline.prior.val.r.mae", ("val", "baseline.prior.r.mae")),
        ("eval.test.t.kappa", ("test", "t.kappa")),
        ("eval.baseline.features.test.r.accuracy", ("test", "baseline.features.r.accuracy")),
        ("eval.val.loss", ("val", "loss")),
        ("eval.seconds", ("all", "eval.seconds")),
        ("train_time_s", ("all", "train_time_s")),
    ],
)
def test_metric_keys_go_to_their_split_row(key, expected) -> None:
    from slamperf.tracking.tables import split_key

    assert split_key(key) == expected
