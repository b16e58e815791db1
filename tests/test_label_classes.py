"""Quantile classes, splits, leakage and their combination on raw RPE values."""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd
import pytest
from sklearn.preprocessing import KBinsDiscretizer

from slamperf.config import load_config
from slamperf.errors import ConfigError, LabelError
from slamperf.label.labelset import LabelConfig, apply_labels, fold_view
from slamperf.label.leakage import near_train
from slamperf.label.quantiles import fit_edges
from slamperf.label.splits import Part, SplitConfig, SplitKind, make_split


def _table(lengths: dict[str, int], seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for seq, n in lengths.items():
        rows.append(
            pd.DataFrame(
                {
                    "sequence": seq,
                    "frame": np.arange(n),
                    "rpe_t": rng.lognormal(-4, 1, n),
                    "rpe_r": rng.lognormal(-3, 1, n),
                }
            )
        )
    return pd.concat(rows, ignore_index=True)


def test_edges_match_sklearn_quantile_bins():
    rng = np.random.default_rng(0)
    train, val = rng.lognormal(-4, 1, 5000), rng.lognormal(-3.5, 1, 1000)
    edges = fit_edges(train, 5, "rpe_t")
    ref = KBinsDiscretizer(
        n_bins=5, encode="ordinal", strategy="quantile", quantile_method="linear"
    )
    ref.fit(train[:, None])
    np.testing.assert_allclose(edges.edges, ref.bin_edges_[0][1:-1], rtol=1e-12)
    np.testing.assert_array_equal(edges.assign(val), ref.transform(val[:, None])[:, 0])
    assert edges.train_counts == (1000,) * 5
    assert edges.warnings == ()
    # Edges come from training only: shifted validation data is not re-balanced.
    assert np.bincount(edges.assign(val))[4] > 300


def test_ties_warn_and_too_few_distinct_values_fail(caplog):
    values = np.concatenate([np.zeros(600), np.linspace(1, 2, 400)])
    with caplog.at_level(logging.WARNING):
        edges = fit_edges(values, 5, "rpe_t", "fold 0")
    assert edges.train_counts[0] == 0 and edges.train_counts[1] == 0
    assert sum(edges.train_counts) == 1000
    (message,) = edges.warnings
    assert "rpe_t (fold 0): class(es) [0, 1] of 5 are empty" in message
    assert "60% of training values equal 0" in message
    assert message in caplog.text
    with pytest.raises(LabelError, match=r"rpe_r: K = 5 classes but the training split has only 3"):
        fit_edges(np.array([1.0, 2.0, 3.0, 3.0, 1.0, 2.0]), 5, "rpe_r")
    with pytest.raises(LabelError, match=r"only 1 distinct value\(s\) \(0.5\)"):
        fit_edges(np.full(100, 0.5), 5, "rpe_t")
    with pytest.raises(LabelError, match="training split is empty"):
        fit_edges(np.array([]), 5, "rpe_t")
    with pytest.raises(LabelError, match="NaN or inf"):
        fit_edges(np.array([1.0, np.nan, 2.0]), 2, "rpe_t")


def test_near_train_against_brute_force():
    rng = np.random.default_rng(1)
    seqs = rng.integers(0, 3, 400)
    frames = rng.permutation(400)
    train = rng.random(400) < 0.3
    query = ~train
    got = near_train(seqs, frames, train, query, 5)
    want = np.array(
        [
            q
            and any(
                train[j] and seqs[j] == seqs[i] and abs(frames[j] - frames[i]) <= 5
                for j in range(400)
            )
            for i, q in enumerate(query)
        ]
    )
    np.testing.assert_array_equal(got, want)


def test_random_split_is_seeded_and_leaks_nearly_everything():
    table = _table({"00": 1000, "01": 500})
    cfg = LabelConfig(split=SplitConfig(kind=SplitKind.RANDOM, seed=7))
    out, meta = apply_labels(table, cfg)
    again, _ = apply_labels(table, cfg)
    other, _ = apply_labels(table, LabelConfig(split=SplitConfig(seed=8)))
    assert (out["split"] == again["split"]).all() and not (out["split"] == other["split"]).all()
    assert (out["split"] == "val").sum() == 300
    (fold,) = meta["folds"]
    leak = fold["leakage"]["val"]["1"]
    assert leak["frames"] == 300 and leak["fraction"] > 0.9
    assert "nearly every frame leaks" in fold["leakage"]["note"]
    # Class edges come from the training rows only.
    train = out["split"] == "train"
    ref = np.quantile(out.loc[train, "rpe_t"], [0.2, 0.4, 0.6, 0.8])
    np.testing.assert_allclose(fold["edges"]["rpe_t"]["edges"], ref)
    assert fold["class_counts"]["rpe_t"]["train"] == [240] * 5
    assert sum(fold["class_counts"]["rpe_r"]["val"]) == 300
    np.testing.assert_array_equal(out["rpe_t"], table["rpe_t"])  # raw values kept


def test_sequence_split_and_bad_names():
    table = _table({"00": 200, "01": 100, "02": 100})
    cfg = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("01",), test_sequences=("02",))
    out, meta = apply_labels(table, LabelConfig(split=cfg))
    assert out.groupby("sequence")["split"].unique().map(tuple).to_dict() == {
        "00": ("train",),
        "01": ("val",),
        "02": ("test",),
    }
    (fold,) = meta["folds"]
    assert fold["leakage"]["val"]["10"]["with_train_neighbour"] == 0
    assert fold["leakage"]["test"]["1"]["fraction"] == 0.0
    assert "no evaluation frame" in fold["leakage"]["note"]
    bad = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("11",))
    with pytest.raises(
        LabelError, match=r"val_sequences: sequence\(s\) 11 do not exist.*00, 01, 02"
    ):
        apply_labels(table, LabelConfig(split=bad))
    everything = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("00", "01", "02"))
    with pytest.raises(LabelError, match=r"the train part is empty"):
        apply_labels(table, LabelConfig(split=everything))
    overlap = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("01",), test_sequences=("01",))
    with pytest.raises(LabelError, match="01 in both val and test"):
        apply_labels(table, LabelConfig(split=overlap))


def test_loso_folds_have_their_own_edges():
    table = _table({"00": 300, "01": 200, "02": 100})
    out, meta = apply_labels(table, LabelConfig(split=SplitConfig(kind=SplitKind.LOSO)))
    assert [f["held_out"] for f in meta["folds"]] == [["00"], ["01"], ["02"]]
    np.testing.assert_array_equal(out["split"], np.repeat([0, 1, 2], [300, 200, 100]))
    for fold in meta["folds"]:
        i = fold["index"]
        train = out["split"] != i
        ref = np.quantile(out.loc[train, "rpe_r"], [0.2, 0.4, 0.6, 0.8])
        np.testing.assert_allclose(fold["edges"]["rpe_r"]["edges"], ref)
        assert fold["frames"] == {"train": int(train.sum()), "val": int((~train).sum())}
        view = fold_view(out, i)
        assert set(view["split"]) == {"train", "val"}
        np.testing.assert_array_equal(view["class_r"], out[f"class_r_f{i}"])
        assert not any(c.startswith("class_r_f") for c in view.columns)
    held = out["split"].to_numpy()
    np.testing.assert_array_equal(out.loc[held == 2, "class_t"], out.loc[held == 2, "class_t_f2"])
    with pytest.raises(LabelError, match="only one sequence"):
        apply_labels(_table({"00": 50}), LabelConfig(split=SplitConfig(kind=SplitKind.LOSO)))


def test_block_split_guard_removes_leakage():
    table = _table({"00": 1000, "01": 600})
    cfg = SplitConfig(kind=SplitKind.BLOCK, block_size=100, guard=10, seed=3)
    out, meta = apply_labels(table, LabelConfig(leakage_k=(1, 10, 11), split=cfg))
    val = out["split"] == "val"
    assert val.sum() == 300  # round(0.2 * 16 blocks) = 3 blocks
    for _, group in out[val].groupby(["sequence", out.loc[val, "frame"] // 100]):
        assert len(group) == 100
    leak = meta["folds"][0]["leakage"]["val"]
    assert leak["10"]["with_train_neighbour"] == 0
    assert leak["11"]["with_train_neighbour"] > 0
    guard = out["split"] == "guard"
    assert 10 <= guard.sum() <= 6 * 20
    split = make_split(out["sequence"], out["frame"], cfg)
    assert split.folds[0].parts[Part.GUARD].sum() == guard.sum()
    with pytest.raises(LabelError, match="need at least 2"):
        make_split(np.array(["00"] * 50), np.arange(50), cfg)


def test_empty_parts_and_tiny_tables():
    table = _table({"00": 3})
    with pytest.raises(LabelError, match=r"'random': the val part is empty \(3 frames"):
        apply_labels(table, LabelConfig(split=SplitConfig(val_fraction=0.1)))
    with pytest.raises(LabelError, match=r"K = 5 classes but the training split has only 4"):
        apply_labels(_table({"00": 5}), LabelConfig(split=SplitConfig(val_fraction=0.2)))
    with pytest.raises(LabelError, match="no labelled frames"):
        apply_labels(table.iloc[:0], LabelConfig())


def test_config_round_trip():
    section = {"delta": 2, "anchor": "end", "classes": 3, "split": {"kind": "block", "guard": 4}}
    cfg = LabelConfig.from_dict(section)
    assert cfg.split.kind is SplitKind.BLOCK and cfg.split.guard == 4 and cfg.classes == 3
    assert LabelConfig.from_dict(cfg.as_dict()) == cfg


def test_schema_validates_and_fills_defaults():
    cfg = LabelConfig.from_dict(load_config({"split": {"kind": "loso"}}, "labels"))
    assert cfg == LabelConfig(split=SplitConfig(kind=SplitKind.LOSO))
    assert LabelConfig.from_dict(load_config({}, "labels")) == LabelConfig()
    with pytest.raises(ConfigError, match=r"split.val_fractoin: unknown key"):
        load_config({"split": {"val_fractoin": 0.3}}, "labels")
    with pytest.raises(ConfigError, match=r"classes: 1 is less than the minimum of 2"):
        load_config({"classes": 1}, "labels")
