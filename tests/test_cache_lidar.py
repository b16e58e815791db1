"""Lidar cache: range images of a table's scans, memory-mapped, keyed, rebuilt in part, refused."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from lidar_scans import LIDAR_SIZE, add_scans, scan
from predict_tables import make_table
from torch.utils.data import DataLoader

from slamperf.cache.cache import LidarParams, build_cache
from slamperf.cache.dataset import CachedLidarDataset
from slamperf.cache.range_image import RangeImageParams, project
from slamperf.cli import main
from slamperf.errors import DatasetError, KittiFormatError
from slamperf.kitti import write_velodyne
from slamperf.label.table import read_rows

PROJECTION = RangeImageParams.from_config({"rows": LIDAR_SIZE[0], "cols": LIDAR_SIZE[1]})
PARAMS = LidarParams(PROJECTION)


@pytest.fixture()
def table(tmp_path: Path) -> Path:
    return add_scans(make_table(tmp_path / "data", {"00": 6, "01": 3}))


def test_cached_items_are_the_projected_scans(table: Path, tmp_path: Path) -> None:
    builds = build_cache(table, tmp_path / "cache", PARAMS, workers=1)
    assert {b.sequence: (b.decoded, b.reused) for b in builds} == {"00": (6, 0), "01": (3, 0)}
    assert all(b.array.name.startswith("scans-") for b in builds)
    frame = read_rows(table)
    cached = CachedLidarDataset(frame, tmp_path / "cache", PROJECTION, K=5)
    assert len(cached) == 9
    for i, (path, c) in enumerate(zip(frame["velodyne"], frame["class_t"], strict=True)):
        image, classes, errors = cached[i]
        assert image.dtype == torch.float32 and image.shape == (3, *LIDAR_SIZE)
        want = project(np.fromfile(path, "<f4").reshape(-1, 4), PROJECTION)
        assert np.array_equal(image.numpy(), want)
        assert classes.tolist() == [c, c] and errors.dtype == torch.float32
    # the scans differ by class: fewer valid pixels for a higher class
    valid = [float(cached[i][0][2].mean()) for i in range(5)]
    assert valid == sorted(valid, reverse=True)


def test_rebuild_projects_only_changed_scans_and_refuses_other_params(
    table: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cache"
    build_cache(table, out, PARAMS, workers=1)
    frame = read_rows(table)
    path = frame["velodyne"][2]
    write_velodyne(path, scan(4, 99))
    st = os.stat(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))
    with pytest.raises(DatasetError, match=r"00/manifest.json: frame 2: source files changed"):
        CachedLidarDataset(frame, out, PROJECTION, K=5)
    again = {b.sequence: (b.decoded, b.reused) for b in build_cache(table, out, PARAMS)}
    assert again == {"00": (1, 5), "01": (0, 3)}
    wide = RangeImageParams.from_config({"rows": 64, "cols": 512})
    with pytest.raises(DatasetError, match=r"cols=256, 512 wanted; rebuild with `slamperf cache "
                       r"build --input lidar --size 64x512`"):  # fmt: skip
        CachedLidarDataset(frame, out, wide, K=5)
    loader = DataLoader(CachedLidarDataset(frame, out, PROJECTION, K=5), batch_size=4,
                        num_workers=1)  # fmt: skip
    assert torch.cat([x for x, _, _ in loader]).shape == (9, 3, *LIDAR_SIZE)


def test_cli_builds_a_lidar_cache_and_names_bad_scans(
    table: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["cache", "build", "--input", "lidar", "--table", str(table), "--size", "64x256",
            "--fov-up", "3", "--workers", "1", "--out"]  # fmt: skip
    assert main([*argv, str(tmp_path / "ok")]) == 0
    assert "00: 6 decoded, 0 reused" in capsys.readouterr().out
    frame = read_rows(table)
    Path(frame["velodyne"][4]).write_bytes(b"\0" * 24)
    assert main([*argv, str(tmp_path / "odd")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{frame['velodyne'][4]}: 24 bytes, expected a non-zero" in err[0]
    with pytest.raises(KittiFormatError, match="multiple of 16"):
        build_cache(table, tmp_path / "odd", PARAMS, workers=1)
    Path(frame["velodyne"][4]).unlink()
    with pytest.raises(DatasetError, match=r"000004.bin: source of frame 4 not readable"):
        build_cache(table, tmp_path / "gone", PARAMS, workers=1)


def test_a_sequence_without_velodyne_is_refused_by_name(
    table: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A camera-only KITTI download: the table's velodyne column is empty for it."""
    frame = pd.read_csv(table, dtype={"sequence": str})
    frame.loc[frame["sequence"] == "01", "velodyne"] = np.nan
    frame.to_csv(table, index=False)
    argv = ["cache", "build", "--input", "lidar", "--table", str(table), "--size", "64x256",
            "--out", str(tmp_path / "c")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(table) in err[0]
    assert "sequence(s) 01 have no velodyne (3 rows)" in err[0]
    assert "lidar preprocessing cache needs velodyne" in err[0]
