"""Preprocessing cache: same pixels as the training Dataset, partial rebuilds, refusals."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from predict_tables import SMALL, make_table, write_pair
from torch.utils.data import DataLoader

from slamperf.cache import cache as cache_mod
from slamperf.cache.cache import Interpolation, PreprocessParams, build_cache, parse_size
from slamperf.cache.dataset import CachedStereoDataset
from slamperf.errors import DatasetError
from slamperf.label.table import read_rows
from slamperf.train.data import StereoDataset, load_pair

PARAMS = PreprocessParams(SMALL)


@pytest.fixture()
def table(tmp_path: Path) -> Path:
    return make_table(tmp_path / "data")


def _touch_later(path: str) -> None:
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))


def test_cached_items_equal_the_learn_dataset(table: Path, tmp_path: Path) -> None:
    builds = build_cache(table, tmp_path / "cache", PARAMS)
    assert {b.sequence: (b.decoded, b.reused) for b in builds} == {"00": (12, 0), "01": (6, 0)}
    frame = read_rows(table)
    cached = CachedStereoDataset(frame, tmp_path / "cache", SMALL, K=5)
    naive = StereoDataset(frame, SMALL)
    assert len(cached) == len(naive) == 18
    for i in range(len(frame)):
        for got, want in zip(cached[i], naive[i], strict=True):
            assert got.dtype == want.dtype
            assert torch.equal(got, want)
    pair = load_pair(frame["image_0"][3], frame["image_1"][3], SMALL)
    assert pair.shape == (2, *SMALL) and np.array_equal(cached[3][0].numpy(), pair)
    assert not np.array_equal(pair[0], pair[1])  # left and right are not mixed up or copied


def test_rebuild_decodes_only_changed_frames(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    first = {b.sequence: b for b in build_cache(table, out, PARAMS)}
    again = {b.sequence: b for b in build_cache(table, out, PARAMS)}
    assert [(b.decoded, b.reused) for b in again.values()] == [(0, 12), (0, 6)]
    assert again["00"].array == first["00"].array
    frame = read_rows(table)
    # frame 5 of sequence 00 gets new content (class 4's texture instead of class 0's)
    write_pair(table.parent, "00", 5, 4, (40, 120), seed=99)
    _touch_later(frame["image_0"][5])
    with pytest.raises(DatasetError, match=r"00/manifest.json: frame 5: source files changed"):
        CachedStereoDataset(frame, out, SMALL, K=5)
    third = {b.sequence: b for b in build_cache(table, out, PARAMS)}
    assert (third["00"].decoded, third["00"].reused) == (1, 11)
    assert (third["01"].decoded, third["01"].reused) == (0, 6)
    assert not first["00"].array.exists()  # the superseded array is gone
    cached = CachedStereoDataset(frame, out, SMALL, K=5)
    for i in (4, 5, 6):
        want = load_pair(frame["image_0"][i], frame["image_1"][i], SMALL)
        assert np.array_equal(cached[i][0].numpy(), want)


def test_other_parameters_are_refused_then_rebuilt(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    build_cache(table, out, PARAMS)
    frame = read_rows(table)
    with pytest.raises(DatasetError, match=r"cache built with size=\[32, 96\], \[24, 64\] wanted"):
        CachedStereoDataset(frame, out, (24, 64), K=5)
    with pytest.raises(DatasetError, match="interpolation='area', 'linear' wanted"):
        CachedStereoDataset(frame, out, SMALL, K=5, interpolation=Interpolation.LINEAR)
    rebuilt = build_cache(table, out, PreprocessParams((24, 64)))
    assert [(b.decoded, b.reused) for b in rebuilt] == [(12, 0), (6, 0)]
    cached = CachedStereoDataset(frame, out, (24, 64), K=5)
    assert cached[0][0].shape == (2, 24, 64)
    assert np.array_equal(
        cached[0][0].numpy(), load_pair(frame["image_0"][0], frame["image_1"][0], (24, 64))
    )


def test_truncated_array_is_refused_then_rebuilt(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    array = {b.sequence: b for b in build_cache(table, out, PARAMS)}["01"].array
    size = array.stat().st_size
    with array.open("r+b") as f:
        f.truncate(size - 100)
    frame = read_rows(table)
    with pytest.raises(DatasetError, match=rf"{size - 100} bytes on disk, {size} expected"):
        CachedStereoDataset(frame, out, SMALL, K=5)
    rebuilt = {b.sequence: b for b in build_cache(table, out, PARAMS)}
    assert (rebuilt["01"].decoded, rebuilt["00"].decoded) == (6, 0)
    assert len(CachedStereoDataset(frame, out, SMALL, K=5)) == 18


def test_interrupted_build_leaves_the_old_cache_in_use(
    table: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "cache"
    build_cache(table, out, PARAMS)
    frame = read_rows(table)
    before = CachedStereoDataset(frame, out, SMALL, K=5)[2][0].clone()
    real, calls = cache_mod.decode_pair, []

    def dies_on_third(left: str, right: str, params: PreprocessParams) -> np.ndarray:
        calls.append(left)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(left, right, params)

    monkeypatch.setattr(cache_mod, "decode_pair", dies_on_third)
    with pytest.raises(KeyboardInterrupt):
        build_cache(table, out, PreprocessParams((24, 64)), workers=1)
    assert sorted(p.name for p in (out / "00").iterdir() if p.name.startswith(".")) == []
    assert len(list((out / "00").glob("pairs-*.npy"))) == 1
    with pytest.raises(DatasetError, match="size="):  # the old cache is what is there
        CachedStereoDataset(frame, out, (24, 64), K=5)
    assert torch.equal(CachedStereoDataset(frame, out, SMALL, K=5)[2][0], before)
    fresh = tmp_path / "fresh"
    with pytest.raises(KeyboardInterrupt):
        calls.clear()
        build_cache(table, fresh, PARAMS, workers=1)
    with pytest.raises(DatasetError, match="no cache manifest"):
        CachedStereoDataset(frame, fresh, SMALL, K=5)


def test_model_K_and_table_rows_must_fit_the_cache(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    build_cache(table, out, PARAMS)
    frame = read_rows(table)
    with pytest.raises(DatasetError, match=r"class 3 outside 0..2: the model has K=3"):
        CachedStereoDataset(frame, out, SMALL, K=3)
    extra = pd.concat([frame, frame.iloc[[0]].assign(frame=40)], ignore_index=True)
    with pytest.raises(DatasetError, match="frame 40 of sequence 00 .row 18. is not cached"):
        CachedStereoDataset(extra, out, SMALL, K=5)
    moved = frame.copy()
    moved.loc[1, "image_1"] = moved.loc[2, "image_1"]
    with pytest.raises(DatasetError, match="frame 1 .row 1. cached from"):
        CachedStereoDataset(moved, out, SMALL, K=5)


def test_unequal_stereo_sources_are_refused(table: Path, tmp_path: Path) -> None:
    frame = read_rows(table)
    write_pair(table.parent, "99", 0, 0, (50, 100), seed=1)
    bad = frame.copy()
    bad.loc[0, "image_1"] = str(table.parent / "sequences" / "99" / "image_1" / "000000.png")
    bad.to_csv(table, index=False)
    with pytest.raises(DatasetError, match=r"is 120x40 but .* is 100x50: a stereo pair"):
        build_cache(table, tmp_path / "cache", PARAMS)


def test_dataloader_workers_read_the_cache(table: Path, tmp_path: Path) -> None:
    out = tmp_path / "cache"
    build_cache(table, out, PARAMS)
    frame = read_rows(table)
    dataset = CachedStereoDataset(frame, out, SMALL, K=5)
    loader = DataLoader(dataset, batch_size=8, num_workers=1)
    pairs = torch.cat([pair for pair, _, _ in loader])
    assert pairs.dtype == torch.uint8 and pairs.shape == (18, 2, *SMALL)
    assert torch.equal(pairs[17], dataset[17][0])


def test_parse_size() -> None:
    assert parse_size("128x416") == (128, 416)
    with pytest.raises(DatasetError, match="expected HEIGHTxWIDTH"):
        parse_size("128")
