"""The label table (written by ``slamperf label``) as checked splits and a stereo Dataset.

Everything that can be wrong with the table is found here, before any training starts:
missing columns, image files that do not exist, classes outside 0..K-1, non-finite
errors, an empty training or validation split. Each DatasetError names the file, the row
(0-based data row) or column, the value and what was expected.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from torch.utils.data import Dataset

from slamperf.cache.dataset import CachedDataset
from slamperf.cache.range_image import RangeImageParams, project_scan
from slamperf.errors import DatasetError
from slamperf.label.table import read_rows, read_sidecar, require_sensor

NAMED_SPLITS = ("train", "val", "test")
#: frames trained on by no model: too close to validation (block splits), or under a
#: condition the training must not see (``labels.split.unseen``)
UNUSED_SPLITS = ("guard", "unseen")


def _check_classes(path: Path, table: pd.DataFrame, K: int) -> None:
    for column in ("class_t", "class_r"):
        values = pd.to_numeric(table[column], errors="coerce")
        bad = ~values.isin(range(K))
        if bad.any():
            row = int(np.flatnonzero(bad.to_numpy())[0])
            raise DatasetError(
                f"{path}: row {row}, column {column}: class {table[column].tolist()[row]!r} "
                f"outside 0..{K - 1} (K={K}); {int(bad.sum())} row(s) affected"
            )
        # Quantile classes give every class its share; fewer distinct ones means the errors
        # were degenerate (every frame tied), and a model would learn nothing from them.
        present = sorted(int(v) for v in values.unique())
        if len(present) < K:
            raise DatasetError(
                f"{path}: column {column} has {len(present)} distinct class(es) {present}, "
                f"expected all {K} (K={K}); the labels are degenerate (rebuild them with a "
                "smaller labels.classes or from a run with varied errors)"
            )


def _check_errors(path: Path, table: pd.DataFrame) -> None:
    for column in ("rpe_t", "rpe_r"):
        values = pd.to_numeric(table[column], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise DatasetError(
                f"{path}: row {row}, column {column}: {table[column].tolist()[row]!r} is not a "
                "finite number (metres or degrees expected)"
            )


def _check_sources(path: Path, table: pd.DataFrame, columns: Sequence[str]) -> None:
    """Every row has an existing file in each of ``columns`` (the model input's sensors)."""
    if "velodyne" in columns:
        require_sensor(table, path, ["velodyne"], "a lidar model")
    if "image_0" in columns:
        require_sensor(table, path, ["image_0", "image_1"], "the stereo model")
    for column in columns:
        exists = np.fromiter((os.path.isfile(p) for p in table[column]), bool, len(table))
        if not exists.all():
            rows = np.flatnonzero(~exists)
            what = "scan" if column == "velodyne" else "image"
            raise DatasetError(
                f"{path}: row {int(rows[0])}, column {column}: {what} "
                f"{table[column].iloc[rows[0]]!r} does not exist; {len(rows)} missing in "
                f"{column} (absolute paths expected)"
            )


@dataclass(frozen=True)
class Splits:
    """Row subsets of the table (each with a fresh 0..n-1 index)."""

    train: pd.DataFrame
    val: pd.DataFrame
    test: pd.DataFrame

    def items(self) -> list[tuple[str, pd.DataFrame]]:
        """Non-empty splits in the order train, val, test."""
        out = [("train", self.train), ("val", self.val), ("test", self.test)]
        return [(name, frame) for name, frame in out if len(frame)]


def _check_sidecar(path: Path, K: int) -> None:
    """The sidecar (same stem, .json) names the labels' class count; it must be K."""
    sidecar = read_sidecar(path) or {}
    classes = (sidecar.get("config") or {}).get("classes")
    if classes is not None and classes != K:
        raise DatasetError(
            f"{path.with_suffix('.json')}: labels were cut into {classes} classes but the "
            f"config's labels.classes is {K}; set labels.classes to match (or relabel)"
        )


def _fold_classes(path: Path, table: pd.DataFrame, fold: int) -> pd.DataFrame:
    """A loso table carries classes per fold (``class_t_f{i}``): take fold ``fold``'s."""
    columns = {f"class_{h}": f"class_{h}_f{fold}" for h in ("t", "r")}
    if not any(c.startswith("class_t_f") for c in table.columns):
        return table
    missing = [c for c in columns.values() if c not in table.columns]
    if missing:
        raise DatasetError(f"{path}: no fold {fold} in this table (no column(s) {missing})")
    return table.assign(**{ours: table[theirs] for ours, theirs in columns.items()})


def load_splits(
    path: Path, K: int, fold: int | None = None, columns: Sequence[str] = ("image_0", "image_1")
) -> Splits:
    """Read and check the table; split by name, or by fold number when ``fold`` is given.

    For a fold, every row takes that fold's classes (edges fitted on its training part).
    ``columns``: the source files the model reads (``InputKind.columns``), checked to exist.
    """
    _check_sidecar(path, K)
    table = read_rows(path)
    table["split"] = table["split"].astype(str)  # fold numbers compare as names
    if fold is not None:
        table = _fold_classes(path, table, fold)
    _check_classes(path, table, K)
    _check_errors(path, table)
    _check_sources(path, table, columns)
    table = table[~table["split"].isin(UNUSED_SPLITS)]
    split = table["split"]
    if fold is None:
        unknown = sorted(set(split) - set(NAMED_SPLITS))
        if unknown:
            raise DatasetError(
                f"{path}: column split has {unknown[:5]}; expected {list(NAMED_SPLITS)} "
                "(a fold-numbered table needs train.fold)"
            )
        parts = {name: table[split == name] for name in NAMED_SPLITS}
    else:
        is_val = split == str(fold)
        parts = {"train": table[~is_val], "val": table[is_val], "test": table.iloc[:0]}
    for name in ("train", "val"):
        if parts[name].empty:
            where = f"fold {fold}" if fold is not None else f"split == {name!r}"
            raise DatasetError(f"{path}: the {name} split is empty ({where} has no rows)")
    return Splits(**{k: v.reset_index(drop=True) for k, v in parts.items()})


def load_pair(left: str, right: str, size: tuple[int, int]) -> np.ndarray:
    """Read both grey images and resize to ``size`` = (H, W) -> (2, H, W) uint8 (left, right).

    INTER_AREA averages source pixels, which is the right filter when shrinking KITTI's
    1241x376 frames several times.
    """
    height, width = size
    out = np.empty((2, height, width), np.uint8)
    for i, p in enumerate((left, right)):
        img = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{p}: cannot decode image")
        out[i] = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return out


class StereoDataset(Dataset):
    """Item i: ``(pair (2, H, W) uint8, classes (2,) int64, errors (2,) float32)``.

    classes and errors are ordered (t, r): translational (m) and rotational (deg) RPE.
    """

    def __init__(self, frame: pd.DataFrame, size: tuple[int, int]) -> None:
        self.left: Sequence[str] = frame["image_0"].tolist()
        self.right: Sequence[str] = frame["image_1"].tolist()
        self.classes = torch.tensor(frame[["class_t", "class_r"]].to_numpy(np.int64))
        self.errors = torch.tensor(frame[["rpe_t", "rpe_r"]].to_numpy(np.float32))
        self.size = size

    def __len__(self) -> int:
        return len(self.left)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pair = torch.from_numpy(load_pair(self.left[index], self.right[index], self.size))
        return pair, self.classes[index], self.errors[index]


class LidarDataset(Dataset):
    """Item i: ``(range image (3, rows, cols) float32, classes, errors)``, projected from the
    row's ``velodyne`` scan on every read (``train.lidar_cache`` does it once instead)."""

    def __init__(self, frame: pd.DataFrame, projection: RangeImageParams) -> None:
        self.scans: Sequence[str] = frame["velodyne"].tolist()
        self.classes = torch.tensor(frame[["class_t", "class_r"]].to_numpy(np.int64))
        self.errors = torch.tensor(frame[["rpe_t", "rpe_r"]].to_numpy(np.float32))
        self.projection = projection

    def __len__(self) -> int:
        return len(self.scans)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        image = torch.from_numpy(project_scan(self.scans[index], self.projection))
        return image, self.classes[index], self.errors[index]


class FusedDataset(Dataset):
    """Item i: ``((pair, range image), classes, errors)`` from a stereo and a lidar Dataset
    of the same rows (a ``stereo+lidar`` model's two inputs)."""

    def __init__(
        self, stereo: StereoDataset | CachedDataset, lidar: LidarDataset | CachedDataset
    ) -> None:
        self.stereo, self.lidar = stereo, lidar

    def __len__(self) -> int:
        return len(self.stereo)

    def __getitem__(
        self, index: int
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], torch.Tensor, torch.Tensor]:
        pair, classes, errors = self.stereo[index]
        return (pair, self.lidar[index][0]), classes, errors


#: A Dataset that training builds for ``train.model.input`` (item: input, classes, errors),
#: decoded from the sources or read from the preprocessing caches. Each has a length, which
#: torch's Dataset type does not promise.
TrainDataset = StereoDataset | LidarDataset | FusedDataset | CachedDataset
