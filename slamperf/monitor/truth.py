"""What the model's label table says about the truth: class edges, training counts, image size.

The monitor classes the true per-frame RPE of its own SLAM run with the edges the model was
trained on (the table's sidecar: the fold that holds the sequence out, else the first), so
"true class ≥ K" means what it meant in training. A table without a sidecar (a hand-made
CSV) gets edges fitted on its train rows with the label stage's own :func:`fit_edges`. The
baselines need the training class counts; the input check needs the training images' size.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slamperf import kitti
from slamperf.label.labelset import COMPONENTS
from slamperf.label.quantiles import class_counts, fit_edges
from slamperf.label.rpe import Anchor
from slamperf.label.table import read_rows, read_sidecar


@dataclass(frozen=True)
class Truth:
    """``edges[h]`` (K−1,) interior edges of head h (t: rpe_t metres, r: rpe_r degrees);
    ``train_counts[h]`` (K,); ``image_size`` (height, width) of the training images or None;
    ``fold``: the numbered fold whose classes these are (a loso table), else None."""

    table: Path
    K: int
    edges: tuple[np.ndarray, np.ndarray]
    train_counts: tuple[np.ndarray, np.ndarray]
    delta: int
    anchor: Anchor
    image_size: tuple[int, int] | None
    fold: int | None = None

    def classes(self, head: int, values: np.ndarray) -> np.ndarray:
        """(N,) RPE values of the head's component → (N,) classes 0..K−1."""
        return np.searchsorted(self.edges[head], values, side="right").astype(np.int64)


def _fold(sidecar: dict[str, Any], sequence: str) -> dict[str, Any] | None:
    folds = (sidecar.get("split") or {}).get("folds") or []
    for fold in folds:
        if sequence in fold.get("held_out", []) and fold.get("index") is not None:
            return fold
    return folds[0] if folds else None


def _image_size(rows: Any) -> tuple[int, int] | None:
    path = Path(str(rows["image_0"].iloc[0])) if len(rows) else None
    if path is None or not path.is_file():
        return None  # images moved: nothing to compare the sequence with
    height, width = kitti.load_image(path).shape
    return int(height), int(width)


def read_truth(table: Path, sequence: str) -> Truth:
    """The truth definitions of ``table`` for the monitored sequence id ``sequence``."""
    rows = read_rows(table)
    sidecar = read_sidecar(table) or {}
    fold = _fold(sidecar, sequence)
    config = (sidecar.get("split") or {}).get("config") or {}
    edges, counts = [], []
    if fold is not None:
        for value_col, _ in COMPONENTS:
            edges.append(np.asarray(fold["edges"][value_col]["edges"], dtype=np.float64))
            counts.append(np.asarray(fold["class_counts"][value_col]["train"], dtype=np.int64))
        K = len(edges[0]) + 1
    else:
        train = rows[rows["split"].astype(str) == "train"]
        K = int(max(rows["class_t"].max(), rows["class_r"].max())) + 1
        for value_col, class_col in COMPONENTS:
            fitted = fit_edges(train[value_col].to_numpy(np.float64), K, value_col, str(table))
            edges.append(fitted.edges)
            counts.append(np.asarray(class_counts(train[class_col].to_numpy(np.int64), K)))
    return Truth(
        table,
        K,
        (edges[0], edges[1]),
        (counts[0], counts[1]),
        int(config.get("delta", 1)),
        Anchor(config.get("anchor", Anchor.START.value)),
        _image_size(rows),
        None if fold is None or fold.get("index") is None else int(fold["index"]),
    )
