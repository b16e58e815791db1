"""Datasets that read the preprocessing cache instead of decoding PNGs or projecting scans.

:class:`CachedLidarDataset` gives ``(range image (3, rows, cols) float32, classes, errors)``
from a lidar cache; :class:`CachedStereoDataset` as follows.

Same item contract as :class:`slamperf.train.data.StereoDataset`:
``(pair (2, H, W) uint8, classes (2,) int64, errors (2,) float32)``, classes and errors
ordered (t, r), so the training loop takes either. Items stay uint8 all the way to the
training device; the float conversion, photometric augmentation
(:func:`slamperf.train.augment.augment`) and normalisation (inside
:class:`slamperf.train.model.StereoNet`) then run on whole batches there.

Construction checks everything that could silently give wrong numbers: the cache's
preprocessing parameters against the model's input size, a truncated array, source images
changed since caching, a row whose frame or image paths the cache does not hold, and classes
outside the model's 0..K-1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch.utils.data import Dataset

from slamperf.cache.cache import (
    CacheInput,
    Interpolation,
    LidarParams,
    PreprocessParams,
    SequenceCache,
    open_caches,
)
from slamperf.cache.range_image import RangeImageParams
from slamperf.errors import DatasetError


class CachedDataset(Dataset):
    """Rows of a label-table split, their inputs read from the cache in ``cache_dir``.

    The input kind (``params``) decides which table columns must match the cached sources
    and what one item's first element is (see the subclasses).
    """

    def __init__(
        self, frame: pd.DataFrame, cache_dir: str | Path, params: CacheInput, K: int
    ) -> None:
        self.cache_dir = Path(cache_dir)
        self.params = params
        caches = open_caches(self.cache_dir, frame["sequence"].astype(str), self.params)
        self.sequences = sorted(caches)
        self._check_classes(frame, K)
        seq_index = {s: i for i, s in enumerate(self.sequences)}
        self.which = np.empty(len(frame), np.int64)  # index into self.sequences
        self.row = np.empty(len(frame), np.int64)  # row within that sequence's array
        lookup = {s: _frame_rows(c) for s, c in caches.items()}
        named = zip(*(frame[c] for c in params.columns), strict=True)
        for i, (seq, fr, paths) in enumerate(
            zip(frame["sequence"].astype(str), frame["frame"], named, strict=True)
        ):
            cache = caches[seq]
            j = lookup[seq].get(int(fr))
            if j is None:
                raise DatasetError(
                    f"{self.cache_dir / seq}: frame {fr} of sequence {seq} (row {i}) is not "
                    "cached; rebuild the cache from this table"
                )
            cached = tuple(cache.sources[j][0::3])
            if cached != tuple(str(p) for p in paths):
                raise DatasetError(
                    f"{self.cache_dir / seq}: frame {fr} (row {i}) cached from "
                    f"{cached} but the table names {tuple(paths)}; rebuild"
                )
            self.which[i], self.row[i] = seq_index[seq], j
        self.classes = torch.as_tensor(frame[["class_t", "class_r"]].to_numpy(np.int64, copy=True))
        self.errors = torch.as_tensor(frame[["rpe_t", "rpe_r"]].to_numpy(np.float32, copy=True))
        self._pairs: list[np.ndarray] | None = [caches[s].pairs for s in self.sequences]

    def _check_classes(self, frame: pd.DataFrame, K: int) -> None:
        for column in ("class_t", "class_r"):
            values = frame[column].to_numpy()
            bad = (values < 0) | (values >= K)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise DatasetError(
                    f"row {row}, column {column}: class {values[row]} outside 0..{K - 1}: the "
                    f"model has K={K} classes but the table was labelled with more"
                )

    def _arrays(self) -> list[np.ndarray]:
        # reopened lazily in DataLoader workers: a pickled memmap would be a full copy
        if self._pairs is None:
            caches = open_caches(self.cache_dir, self.sequences, self.params)
            self._pairs = [caches[s].pairs for s in self.sequences]
        return self._pairs

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_pairs": None}

    def __len__(self) -> int:
        return len(self.row)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rows = self._arrays()[self.which[index]]
        item = torch.from_numpy(np.array(rows[self.row[index]]))
        return item, self.classes[index], self.errors[index]


def _frame_rows(cache: SequenceCache) -> dict[int, int]:
    return {int(f): i for i, f in enumerate(cache.frames)}


class CachedStereoDataset(CachedDataset):
    """Items ``(pair (2, H, W) uint8, classes, errors)`` from a stereo cache."""

    def __init__(
        self,
        frame: pd.DataFrame,
        cache_dir: str | Path,
        size: tuple[int, int],
        K: int,
        interpolation: Interpolation = Interpolation.AREA,
    ) -> None:
        params = PreprocessParams((int(size[0]), int(size[1])), interpolation)
        super().__init__(frame, cache_dir, params, K)


class CachedLidarDataset(CachedDataset):
    """Items ``(range image (3, rows, cols) float32, classes, errors)`` from a lidar cache;
    channels range (m), intensity, valid (:mod:`slamperf.cache.range_image`)."""

    def __init__(
        self, frame: pd.DataFrame, cache_dir: str | Path, projection: RangeImageParams, K: int
    ) -> None:
        super().__init__(frame, cache_dir, LidarParams(projection), K)
