"""A stereo Dataset that reads the preprocessing cache instead of decoding PNGs.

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

from slamperf.cache.cache import Interpolation, PreprocessParams, SequenceCache, open_caches
from slamperf.errors import DatasetError


class CachedStereoDataset(Dataset):
    """Rows of a label-table split, their pairs read from the cache in ``cache_dir``."""

    def __init__(
        self,
        frame: pd.DataFrame,
        cache_dir: str | Path,
        size: tuple[int, int],
        K: int,
        interpolation: Interpolation = Interpolation.AREA,
    ) -> None:
        self.cache_dir = Path(cache_dir)
        self.params = PreprocessParams((int(size[0]), int(size[1])), interpolation)
        caches = open_caches(self.cache_dir, frame["sequence"].astype(str), self.params)
        self.sequences = sorted(caches)
        self._check_classes(frame, K)
        seq_index = {s: i for i, s in enumerate(self.sequences)}
        self.which = np.empty(len(frame), np.int64)  # index into self.sequences
        self.row = np.empty(len(frame), np.int64)  # row within that sequence's array
        lookup = {s: _frame_rows(c) for s, c in caches.items()}
        for i, (seq, fr, left, right) in enumerate(
            zip(
                frame["sequence"].astype(str),
                frame["frame"],
                frame["image_0"],
                frame["image_1"],
                strict=True,
            )
        ):
            cache = caches[seq]
            j = lookup[seq].get(int(fr))
            if j is None:
                raise DatasetError(
                    f"{self.cache_dir / seq}: frame {fr} of sequence {seq} (row {i}) is not "
                    "cached; rebuild the cache from this table"
                )
            key = cache.sources[j]
            if (key[0], key[3]) != (str(left), str(right)):
                raise DatasetError(
                    f"{self.cache_dir / seq}: frame {fr} (row {i}) cached from "
                    f"({key[0]}, {key[3]}) but the table names ({left}, {right}); rebuild"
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
        pairs = self._arrays()[self.which[index]]
        pair = torch.from_numpy(np.array(pairs[self.row[index]]))
        return pair, self.classes[index], self.errors[index]


def _frame_rows(cache: SequenceCache) -> dict[int, int]:
    return {int(f): i for i, f in enumerate(cache.frames)}
