"""``slamperf figures``: the paper's figures and results table rebuilt from MLflow alone."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from mlflow import MlflowClient
from test_tracking_support import migrated_template, simulate_training, store_copy

from slamperf.cli import main
from slamperf.errors import TrackingError
from slamperf.tracking.figures import build_figures
from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import init_store

FREEZES = ("+conv5", "+fc-all", "+fc-last", "new-only")
EPOCHS = 3


def _log(info, tmp, seed, group, freeze, loss):
    tags = {
        "slamperf.experiment_group": group,
        "slamperf.freeze": freeze,
        "slamperf.loss": loss,
        "slamperf.hypothesis": f"{group}-{freeze}-{loss}",
    }
    config = {"train": {"freeze": freeze, "loss": loss}, "group": group}
    observer = MlflowObserver(info.tracking_uri, info.experiment_id, tags=tags, log_model=False)
    return simulate_training(observer, config, tmp / f"run{seed}", seed=seed, epochs=EPOCHS)


def _run_id(info, hypothesis):
    (run,) = MlflowClient(info.tracking_uri).search_runs(
        [info.experiment_id], f"tags.`slamperf.hypothesis` = '{hypothesis}'"
    )
    return run.info.run_id


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A store with every run the figures need: exp1 frozen, exp2 × 4 freezes, exp3 ce/emd2."""
    tmp = tmp_path_factory.mktemp("figures")
    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp / "mlflow.db"), "paper")
    logged = {"exp1": _log(info, tmp, 1, "exp1", "new-only", "emd2")}
    for i, freeze in enumerate(FREEZES):
        logged[f"exp2-{freeze}"] = _log(info, tmp, 10 + i, "exp2", freeze, "emd2")
    logged["exp3-emd2"] = _log(info, tmp, 20, "exp3", "+conv5", "emd2")
    logged["exp3-ce"] = _log(info, tmp, 21, "exp3", "+conv5", "ce")
    return info, logged


def test_figures_show_the_logged_values(study, tmp_path):
    info, logged = study
    result = build_figures(info.tracking_uri, "paper", tmp_path)
    last = EPOCHS - 1
    for figure, key in (("fig2", "exp1"), ("fig5", "exp3-emd2"), ("fig6", "exp3-ce")):
        data = result.data[figure]
        assert data["run_id"] == logged[key].run_id
        for head in ("t", "r"):
            expected = logged[key].matrices[last][f"val.{head}.aggregated_probs"]
            np.testing.assert_array_equal(data["matrices"][head], expected)
    for figure, split in (("fig3", "train"), ("fig4", "val")):
        curves = result.data[figure]["curves"]
        assert sorted(curves) == sorted(FREEZES)
        for freeze, curve in curves.items():
            run = logged[f"exp2-{freeze}"]
            assert curve["run_id"] == run.run_id
            assert curve["epochs"] == list(range(EPOCHS))
            assert curve["loss"] == [run.metrics[e][f"{split}.loss"] for e in range(EPOCHS)]
    for name in ("fig2", "fig3", "fig4", "fig5", "fig6"):
        assert (tmp_path / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / f"{name}.pdf").read_bytes()[:5] == b"%PDF-"
    assert json.loads((tmp_path / "figures.json").read_text()) == json.loads(
        json.dumps(result.data)
    )


def test_results_table_has_every_metric_and_baseline(study, tmp_path):
    info, logged = study
    build_figures(info.tracking_uri, "paper", tmp_path, only=["fig2"])
    table = pd.read_csv(tmp_path / "results.csv")
    assert len(table) == 7 * 3  # 7 runs × (train, val, and the split-less "all" row)
    row = table[(table.run_id == logged["exp3-ce"].run_id) & (table.split == "val")].iloc[0]
    final = logged["exp3-ce"].result
    assert row["loss"] == pytest.approx(final["val.loss"])
    assert row["t.kappa"] == pytest.approx(final["val.t.kappa"])
    assert row["baseline.majority.r.accuracy"] == pytest.approx(
        final["baseline.majority.val.r.accuracy"]
    )
    assert (row["experiment_group"], row["freeze"], row["loss_fn"]) == ("exp3", "+conv5", "ce")
    markdown = (tmp_path / "results.md").read_text().splitlines()
    assert markdown[0].startswith("| run_id | run_name | experiment_group |")
    assert len(markdown) == 2 + len(table)


def test_same_store_gives_byte_identical_pngs(study, tmp_path):
    info, _ = study
    first = build_figures(info.tracking_uri, "paper", tmp_path / "a")
    second = build_figures(info.tracking_uri, "paper", tmp_path / "b")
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
    _log(info, tmp_path, 30, "exp2", "+fc-last", "emd2")
    with pytest.raises(TrackingError, match=r"Figure 2.*no FINISHED run.*slamperf.freeze=new-only"):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig2"])
    assert not (tmp_path / "out" / "fig2.png").exists()
    build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig3"])  # exp2 is there
    _log(info, tmp_path, 31, "exp3", "+fc-last", "ce")
    _log(info, tmp_path, 32, "exp3", "+conv5", "ce")
    with pytest.raises(TrackingError, match=r"Figure 6.*2 FINISHED runs with .*slamperf.loss=ce"):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig6"])
    # a --where tag narrows the selection to one run
    narrowed = build_figures(
        info.tracking_uri,
        "part",
        tmp_path / "out",
        only=["fig6"],
        where={"slamperf.freeze": "+conv5"},
    )
    assert narrowed.data["fig6"]["run_id"] == _run_id(info, "exp3-+conv5-ce")
    cli = [
        "figures",
        "--experiment",
        "part",
        "--out",
        str(tmp_path / "cli"),
        "--uri",
        info.tracking_uri,
        "--only",
        "fig6",
        "--where",
        "slamperf.freeze=+conv5",
    ]
    assert main(cli) == 0
    assert (tmp_path / "cli" / "fig6.pdf").is_file()
    _log(info, tmp_path, 33, "exp2", "+fc-last", "ce")
    with pytest.raises(
        TrackingError, match=r"Figure 3: training loss: two FINISHED exp2 runs.*--where"
    ):
        build_figures(info.tracking_uri, "part", tmp_path / "out", only=["fig3"])
    with pytest.raises(TrackingError, match="no experiment named 'nope'"):
        build_figures(info.tracking_uri, "nope", tmp_path / "out")
    code = main(
        [
            "figures",
            "--experiment",
            "part",
            "--out",
            str(tmp_path / "cli"),
            "--uri",
            info.tracking_uri,
            "--only",
            "fig5",
        ]
    )
    assert code == 2
