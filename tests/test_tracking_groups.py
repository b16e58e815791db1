"""Results table, study summary and figures keep input × SLAM backend apart (issue 16).

The stores are built here: runs tagged as the grid-point training tags them, with
``slamperf.input`` and ``slamperf.slam_backend`` set (or, for a run from before lidar input,
``slamperf.input`` absent), and the expected rows, bold cells and summary lines computed from
the numbers logged.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from test_figures import EPOCHS, RANDOM, _point
from test_tracking_support import migrated_template, simulate_training, store_copy

from slamperf.config import config_hash
from slamperf.grid.manifest import ManifestRow
from slamperf.tracking.figures import build_figures
from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import init_store
from slamperf.train.task import run_tags

HEADLINE_T = "val t QWK"


def _run(client, exp_id: str, name: str, tags: dict[str, str], metrics: dict[str, float]) -> str:
    """A FINISHED configuration run with these tags and metrics (logged at step 0)."""
    run = client.create_run(
        exp_id,
        run_name=name,
        tags={"slamperf.kind": "config", "slamperf.loss": "ce", "slamperf.freeze": "all", **tags},
    )
    for key, value in metrics.items():
        client.log_metric(run.info.run_id, key, value, step=0)
    client.set_terminated(run.info.run_id, "FINISHED")
    return run.info.run_id


# run name -> (tags, val t QWK, the features baseline's val t QWK on its label table)
RUNS = {
    "cam-kiss": ({"slamperf.slam_backend": "kiss_icp"}, 0.30, 0.20),  # no input tag: stereo
    "cam-kiss-2": ({"slamperf.input": "stereo", "slamperf.slam_backend": "kiss_icp"}, 0.35, 0.20),
    "lidar-kiss": ({"slamperf.input": "lidar", "slamperf.slam_backend": "kiss_icp"}, 0.25, 0.40),
    "fused-orb": (
        {"slamperf.input": "stereo+lidar", "slamperf.slam_backend": "orbslam2"},
        0.5,
        0.1,
    ),
}


def test_table_and_summary_separate_input_and_backend(tmp_path, tmp_path_factory):
    from mlflow import MlflowClient

    from slamperf.tracking.summary import comparison_lines
    from slamperf.tracking.tables import best_rows, compact_markdown, compact_table, results_table

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "g.db"), "g")
    client = MlflowClient(info.tracking_uri)
    for name, (tags, qwk, features) in RUNS.items():
        _run(client, info.experiment_id, name, tags, {
            "val.t.kappa": qwk, "val.r.kappa": qwk / 2,
            "baseline.features.val.t.kappa": features,
            "baseline.features.val.r.kappa": features / 2})  # fmt: skip
    full = results_table(client, info.experiment_id)
    ident = full.drop_duplicates("run_id").set_index("run_name")
    expected_group = {
        name: (tags.get("slamperf.input", "stereo"), tags["slamperf.slam_backend"])
        for name, (tags, _, _) in RUNS.items()
    }
    assert {n: (r["input"], r["slam_backend"]) for n, r in ident.iterrows()} == expected_group
    # the full dump: rows ordered by input, then backend
    order = sorted(RUNS, key=lambda n: (*expected_group[n], n))
    assert list(ident.index) == order

    compact = compact_table(full)
    assert compact.columns[:5].tolist() == ["model", "input", "backend", "loss_fn", "freeze"]
    # per group: its runs, then its own baselines (one features row per group)
    expected_rows, groups = [], sorted(set(expected_group.values()))
    for group in groups:
        runs = sorted(n for n, g in expected_group.items() if g == group)
        expected_rows += [(n, *group) for n in runs] + [("baseline: features", *group)]
    got = list(zip(compact["model"], compact["input"], compact["backend"], strict=True))
    assert got == expected_rows
    by = compact.set_index(["model", "input", "backend"])
    for group in groups:
        features = {RUNS[n][2] for n, g in expected_group.items() if g == group}
        assert by.loc[("baseline: features", *group), HEADLINE_T] == pytest.approx(*features)

    # bold: the best of each column within its group, not over the whole table
    best = best_rows(compact)
    expected_best = []
    for group in groups:
        rows = [i for i, r in enumerate(got) if r[1:] == group]
        values = [compact[HEADLINE_T].iloc[i] for i in rows]
        expected_best += [i for i, v in zip(rows, values, strict=True) if v == max(values)]
    assert best[HEADLINE_T] == expected_best
    assert "best in its column within its input and backend" in compact_markdown(compact)

    # the summary: one line per group and head, the CNN against its own group's baselines
    lines = comparison_lines(compact)
    expected_lines = []
    for group in groups:
        runs = {n: RUNS[n] for n, g in expected_group.items() if g == group}
        for head, scale in (("t", 1.0), ("r", 0.5)):
            name = max(runs, key=lambda n: runs[n][1])
            cnn, features = runs[name][1] * scale, runs[name][2] * scale
            verdict = "beats" if cnn > features else "does not beat"
            expected_lines.append(
                f"[{', '.join(group)}] val QWK {head}: best CNN {name} {cnn:.3f} "
                f"{verdict} features {features:.3f}"
            )
    assert lines == expected_lines


def test_a_single_input_study_keeps_its_table(tmp_path, tmp_path_factory):
    """Runs without the input tag are stereo; one group: no group columns, no prefixes."""
    from mlflow import MlflowClient

    from slamperf.tracking.summary import comparison_lines
    from slamperf.tracking.tables import NAME_COLUMNS, compact_table, results_table

    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "s.db"), "s")
    client = MlflowClient(info.tracking_uri)
    for name, qwk in (("a", 0.3), ("b", 0.1)):
        _run(client, info.experiment_id, name, {}, {"val.t.kappa": qwk, "val.r.kappa": qwk})
    full = results_table(client, info.experiment_id)
    assert set(full["input"]) == {"stereo"} and set(full["slam_backend"]) == {""}
    compact = compact_table(full)
    assert compact.columns[: len(NAME_COLUMNS)].tolist() == NAME_COLUMNS
    assert "input" not in compact.columns
    assert comparison_lines(compact)[0] == "val QWK t: best CNN a 0.300 (no baselines logged)"


def _log(info, tmp, seed, freeze, group: dict[str, str | None]):
    """A simulated paper-grid training (CE, random split) of the group's input (None: the
    run carries no input tag), its config and config hash those of that input."""
    point = _point(freeze, "ce")
    config = copy.deepcopy(point.config)
    config["train"]["model"]["input"] = group["slamperf.input"] or "stereo"
    row = ManifestRow(
        point.index,
        config_hash(config),
        point.hypothesis,
        tmp / "c.yaml",
        tmp,
        {},
        dict(point.tags),
    )
    tags = {**run_tags(row, config), **group}
    tags = {k: v for k, v in tags.items() if v is not None}
    observer = MlflowObserver(info.tracking_uri, info.experiment_id, tags=tags, log_model=False)
    return simulate_training(observer, config, tmp / f"run{seed}", seed=seed, epochs=EPOCHS)


def test_figures_are_drawn_per_input_and_backend(tmp_path, tmp_path_factory):
    info = init_store(store_copy(migrated_template(tmp_path_factory), tmp_path / "f.db"), "f")
    stereo = {"slamperf.input": None, "slamperf.slam_backend": "kiss_icp"}  # untagged: stereo
    lidar = {"slamperf.input": "lidar", "slamperf.slam_backend": "kiss_icp"}
    logged = {
        ("stereo", "new-only"): _log(info, tmp_path, 40, "new-only", stereo),
        ("stereo", "+conv5"): _log(info, tmp_path, 41, "+conv5", stereo),
        ("lidar", "new-only"): _log(info, tmp_path, 42, "new-only", lidar),
        ("lidar", "+conv5"): _log(info, tmp_path, 43, "+conv5", lidar),
    }
    out = tmp_path / "out"
    result = build_figures(info.tracking_uri, "f", out, only=["fig2", "fig3"], where=RANDOM)
    assert sorted(result.data) == sorted(
        f"{fig}-{inp}-kiss_icp" for fig in ("fig2", "fig3") for inp in ("lidar", "stereo")
    )
    for inp in ("lidar", "stereo"):
        fig2 = result.data[f"fig2-{inp}-kiss_icp"]
        run = logged[(inp, "new-only")]
        assert fig2["run_id"] == run.run_id
        for head in ("t", "r"):
            expected = run.matrices[EPOCHS - 1][f"val.{head}.aggregated_probs"]
            np.testing.assert_array_equal(fig2["matrices"][head], expected)
        curves = result.data[f"fig3-{inp}-kiss_icp"]["curves"]
        assert {f: c["run_id"] for f, c in curves.items()} == {
            f: logged[(inp, f)].run_id for f in ("new-only", "+conv5")
        }
        for freeze, curve in curves.items():
            losses = logged[(inp, freeze)].metrics
            assert curve["loss"] == [losses[e]["train.loss"] for e in range(EPOCHS)]
        for fig in ("fig2", "fig3"):
            assert (out / f"{fig}-{inp}-kiss_icp.png").read_bytes()[:4] == b"\x89PNG"
    assert not (out / "fig2.png").exists()
    assert json.loads((out / "figures.json").read_text()).keys() == result.data.keys()
    # narrowed to one group by --where, the figures keep their plain names
    only = build_figures(
        info.tracking_uri, "f", tmp_path / "one", only=["fig2"], where={**RANDOM, **lidar}
    )
    assert only.data["fig2"]["run_id"] == logged[("lidar", "new-only")].run_id
