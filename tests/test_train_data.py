"""The label table's checks, the stereo Dataset, and stereo-respecting augmentation."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from train_tables import TEST_SIZE, make_table

from slamperf.errors import ConfigError, DatasetError
from slamperf.train.augment import augment
from slamperf.train.config import AugmentConfig, parse_train_config
from slamperf.train.data import StereoDataset, load_splits


def _rewrite(path, change) -> None:
    table = pd.read_csv(path, dtype={"sequence": str, "split": str})
    change(table)
    table.to_csv(path, index=False)


def test_splits_and_dataset_items(tmp_path) -> None:
    path = make_table(tmp_path, {"train": 10, "val": 5, "test": 3}, fmt="parquet")
    splits = load_splits(path, K=5)
    assert [len(f) for _, f in splits.items()] == [10, 5, 3]
    pair, classes, errors = StereoDataset(splits.val, TEST_SIZE)[2]
    assert pair.shape == (2, *TEST_SIZE) and pair.dtype == torch.uint8
    row = splits.val.iloc[2]
    assert classes.tolist() == [row.class_t, row.class_r]
    assert errors.tolist() == pytest.approx([row.rpe_t, row.rpe_r])


def test_guard_rows_of_block_splits_are_left_out(tmp_path) -> None:
    path = make_table(tmp_path, {"train": 8, "guard": 3, "val": 4})
    splits = load_splits(path, K=5)
    assert (len(splits.train), len(splits.val), len(splits.test)) == (8, 4, 0)


def test_fold_numbered_tables_split_by_fold(tmp_path) -> None:
    path = make_table(tmp_path, {"0": 6, "1": 4, "2": 5})
    splits = load_splits(path, K=5, fold=1)
    assert (len(splits.train), len(splits.val), len(splits.test)) == (11, 4, 0)
    with pytest.raises(DatasetError, match=r"column split has \['0', '1', '2'\].*train.fold"):
        load_splits(path, K=5)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda t: t.__delitem__("rpe_r") or t.__delitem__("split"), r"missing column\(s\) \['rpe_r', 'split'\]"),
        (lambda t: t.loc.__setitem__((3, "image_1"), "/no/such.png"), r"row 3, column image_1: image '/no/such.png' does not exist"),
        (lambda t: t.loc.__setitem__((5, "class_t"), 5), r"row 5, column class_t: class 5 outside 0..4"),
        (lambda t: t.loc.__setitem__((2, "class_r"), -1), r"row 2, column class_r: class -1 outside"),
        (lambda t: t.loc.__setitem__((1, "rpe_t"), np.nan), r"row 1, column rpe_t: .* not a finite number"),
        (lambda t: t.__setitem__("split", "train"), r"the val split is empty"),
    ],
)  # fmt: skip
def test_bad_tables_are_clear_errors(tmp_path, change, message) -> None:
    path = make_table(tmp_path)
    _rewrite(path, change)
    with pytest.raises(DatasetError, match=message) as info:
        load_splits(path, K=5)
    assert str(path) in str(info.value)


def test_missing_table_and_wrong_format(tmp_path) -> None:
    with pytest.raises(DatasetError, match="label table not found"):
        load_splits(tmp_path / "none.parquet", K=5)
    other = tmp_path / "labels.txt"
    other.write_text("x")
    with pytest.raises(DatasetError, match=r"expected a \.parquet or \.csv"):
        load_splits(other, K=5)


def test_augmentation_changes_both_images_alike() -> None:
    torch.manual_seed(0)
    base = torch.rand(6, 1, 16, 24) * 200 + 20
    same = base.repeat(1, 2, 1, 1)  # left == right
    cfg = AugmentConfig(brightness=0.1, contrast=0.3, gamma=0.3, mirror=False)
    out = augment(same, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(out[:, 0], out[:, 1])  # one change for both images
    assert not torch.allclose(out, same)
    # brightness alone: the same offset on both images of a sample, different across samples
    pair = torch.rand(6, 2, 16, 24) * 100 + 60
    shifted = augment(pair, AugmentConfig(0.1, 0.0, 0.0, False), torch.Generator().manual_seed(2))
    delta = shifted - pair
    torch.testing.assert_close(delta, delta[:, :1, :1, :1].expand_as(delta), atol=1e-4, rtol=0)
    assert delta[:, 0, 0, 0].unique().numel() == 6
    # the same generator seed draws the same changes (exact resume)
    again = augment(same, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(out, again)


def test_mirroring_swaps_left_and_right() -> None:
    pair = torch.rand(64, 2, 8, 12) * 255
    out = augment(pair, AugmentConfig(0.0, 0.0, 0.0, True), torch.Generator().manual_seed(3))
    mirrored = torch.stack([pair[:, 1].flip(-1), pair[:, 0].flip(-1)], dim=1)
    is_mirrored = torch.tensor(
        [torch.allclose(o, m, atol=1e-3) for o, m in zip(out, mirrored, strict=True)]
    )
    is_same = torch.tensor(
        [torch.allclose(o, p, atol=1e-3) for o, p in zip(out, pair, strict=True)]
    )
    assert torch.all(is_mirrored ^ is_same)
    assert 10 < int(is_mirrored.sum()) < 54  # about half


def test_loso_tables_use_the_folds_own_classes(tmp_path) -> None:
    path = make_table(tmp_path, {"0": 6, "1": 4})
    # fold 1's classes: the table's own shifted by one (t) and two (r), every class present
    shifts = {"class_t_f0": ("class_t", 0), "class_r_f0": ("class_r", 0),
              "class_t_f1": ("class_t", 1), "class_r_f1": ("class_r", 2)}  # fmt: skip
    _rewrite(path, lambda t: [t.__setitem__(c, (t[src] + k) % 5) for c, (src, k) in shifts.items()])
    rows = pd.read_csv(path)
    splits = load_splits(path, K=5, fold=1)
    assert list(splits.train.class_t) == list((rows.class_t[rows.split != 1] + 1) % 5)
    assert list(splits.val.class_r) == list((rows.class_r[rows.split == 1] + 2) % 5)
    with pytest.raises(DatasetError, match=r"no fold 2 in this table"):
        load_splits(path, K=5, fold=2)


def test_sidecar_class_count_must_match_k(tmp_path) -> None:
    path = make_table(tmp_path)
    path.with_suffix(".json").write_text(json.dumps({"config": {"classes": 5}}))
    assert len(load_splits(path, K=5).train) == 16
    with pytest.raises(
        DatasetError,
        match=r"labels.json: labels were cut into 5 classes but the config's labels.classes is 6",
    ):
        load_splits(path, K=6)


def test_the_class_count_has_one_name_labels_classes() -> None:
    study = {"labels": {"classes": 3}, "train": {"table": "t.csv", "epochs": 2}}
    assert parse_train_config(study).K == 3
    assert parse_train_config(study["train"]).K == 5  # a lone train section: the default
    with pytest.raises(
        ConfigError, match=r"^<mapping>: train.K: not a key; the class count is labels.classes"
    ):
        parse_train_config({**study, "train": {**study["train"], "K": 4}})
