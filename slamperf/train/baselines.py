"""Baselines reported next to every trained model, so its numbers read against simple ones.

- ``majority``: always the most frequent training class (probability 1).
- ``prior``: a class drawn at random from the training class frequencies (seeded); its
  predicted distribution is the prior itself.
- ``features``: multinomial logistic regression on hand-engineered image statistics of
  both images: ORB keypoint count, gradient energy (mean squared Sobel magnitude) and
  grey-level histogram entropy (bits), i.e. the texture and contrast that feature-based
  SLAM depends on. A lidar model's ``features`` are those of its range image instead
  (:func:`scan_features`: valid-pixel share, range mean, spread and 90th percentile, and
  two degeneracy ratios of the surface normals, the geometry ICP-style lidar odometry needs);
  a ``stereo+lidar`` model's are both sets side by side.

All are fitted on the training split only and evaluated on every split with the same
metric functions as the network; names follow ``baseline.{name}.{split}.{head}.{metric}``.
The features are computed on the same stereo pairs the network sees (the training's
Datasets: the preprocessing cache when ``train.cache`` is set, else the resized PNGs), so a
grid point with a cache decodes no PNG for its baselines either.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

import cv2
import numpy as np
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from tqdm import tqdm

from slamperf.cache.range_image import RangeImageParams
from slamperf.errors import TrainingError
from slamperf.train.config import InputKind
from slamperf.train.data import Splits
from slamperf.train.metrics import class_metrics

HEADS = ("t", "r")
FEATURE_NAMES = tuple(
    f"{side}_{name}" for side in ("left", "right") for name in ("orb", "grad", "entropy")
)


def image_features(image: np.ndarray, orb: cv2.ORB) -> tuple[float, float, float]:
    """image (H, W) uint8 -> (ORB keypoint count, mean squared gradient, entropy in bits)."""
    count = len(orb.detect(image, None))
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3)
    energy = float(np.mean(gx**2 + gy**2))
    hist = np.bincount(image.ravel(), minlength=256) / image.size
    nonzero = hist[hist > 0]
    entropy = float(-(nonzero * np.log2(nonzero)).sum())
    return float(count), energy, entropy


LIDAR_FEATURE_NAMES = (
    "valid_share",
    "range_mean",
    "range_std",
    "range_p90",
    "normal_min_ratio",
    "normal_mid_ratio",
)


def scan_features(image: np.ndarray, fov_up: float, fov_down: float) -> np.ndarray:
    """Range image (3, rows, cols) -> the :data:`LIDAR_FEATURE_NAMES` values, (6,) float64.

    The pixels become points at their centres' elevation and azimuth (the projection of
    :mod:`slamperf.cache.range_image`); each 2x2 block of valid pixels gives a surface
    normal (cross product of its two edges). The eigenvalues l1 <= l2 <= l3 of the normals'
    scatter matrix say which directions the surfaces constrain: in a corridor or on an
    open field, where scan matching slides, l1 / l3 (and on an open field l2 / l3) drop
    towards 0; in a cluttered street they approach 1/3 each.
    """
    rng, valid = image[0].astype(np.float64), image[2] > 0
    rows, cols = rng.shape
    ranges = rng[valid]
    if ranges.size == 0:
        return np.zeros(len(LIDAR_FEATURE_NAMES))
    elev = np.radians(fov_up - (np.arange(rows) + 0.5) * (fov_up - fov_down) / rows)[:, None]
    az = np.pi * (1.0 - 2.0 * (np.arange(cols) + 0.5) / cols)[None, :]
    xyz = np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az),
                    np.sin(elev) * np.ones_like(az)]) * rng  # fmt: skip
    du = xyz[:, :-1, 1:] - xyz[:, :-1, :-1]
    dv = xyz[:, 1:, :-1] - xyz[:, :-1, :-1]
    block = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1]
    normals = np.cross(du, dv, axis=0)[:, block].T
    length = np.linalg.norm(normals, axis=1)
    normals = normals[length > 0] / length[length > 0, None]
    if len(normals) < 3:
        ratios = [0.0, 0.0]
    else:
        eig = np.linalg.eigvalsh(normals.T @ normals / len(normals))
        ratios = [eig[0] / eig[2], eig[1] / eig[2]] if eig[2] > 0 else [0.0, 0.0]
    return np.array([valid.mean(), ranges.mean(), ranges.std(), np.percentile(ranges, 90), *ratios])


def lidar_features(scans: PairSource, fov_up: float, fov_down: float) -> np.ndarray:
    """:func:`scan_features` of each item's range image -> (N, 6) float64."""
    out = np.empty((len(scans), len(LIDAR_FEATURE_NAMES)))
    for i in tqdm(range(len(scans)), desc="features", disable=None):
        out[i] = scan_features(np.asarray(scans[i][0]), fov_up, fov_down)
    return out


class _Part:
    """Item ``i`` of a fused Dataset as one of its two inputs (0: pair, 1: range image)."""

    def __init__(self, dataset: PairSource, part: int) -> None:
        self.dataset, self.part = dataset, part

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> tuple:
        return (self.dataset[index][0][self.part],)


def input_features(
    dataset: PairSource, kind: InputKind, projection: RangeImageParams | None
) -> np.ndarray:
    """The ``features`` baseline's inputs for a model reading ``kind``; ``projection``: the
    range image's parameters (a lidar input needs them to place its pixels in 3-D)."""
    if kind == InputKind.STEREO:
        return pair_features(dataset)
    if projection is None:
        raise TrainingError(f"lidar features of a {kind.value} model need model.range_image")
    fov = (projection.fov_up, projection.fov_down)
    if kind == InputKind.LIDAR:
        return lidar_features(dataset, *fov)
    return np.hstack([pair_features(_Part(dataset, 0)), lidar_features(_Part(dataset, 1), *fov)])


class PairSource(Protocol):
    """A Dataset whose item ``i`` starts with the stereo pair (2, H, W) uint8 (left, right)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> tuple: ...


def pair_features(pairs: PairSource) -> np.ndarray:
    """Features of each stereo pair, at the size the Dataset gives them -> (N, 6) float64."""
    orb = cv2.ORB.create(nfeatures=2000, edgeThreshold=15, patchSize=15)
    out = np.empty((len(pairs), len(FEATURE_NAMES)))
    for i in tqdm(range(len(pairs)), desc="features", disable=None):
        pair = np.ascontiguousarray(np.asarray(pairs[i][0], dtype=np.uint8))
        out[i] = image_features(pair[0], orb) + image_features(pair[1], orb)
    return out


def _onehot(classes: np.ndarray, K: int) -> np.ndarray:
    return np.eye(K)[classes]


def majority_baseline(train_y: np.ndarray, K: int) -> Callable[[int, np.ndarray], np.ndarray]:
    majority = int(np.bincount(train_y, minlength=K).argmax())
    return lambda n, _x: np.tile(np.eye(K)[majority], (n, 1))


def prior_baseline(
    train_y: np.ndarray, K: int, seed: int
) -> Callable[[int, np.ndarray], np.ndarray]:
    prior = np.bincount(train_y, minlength=K) / train_y.size
    rng = np.random.default_rng(seed)
    # the prediction is a draw; one-hot of the draw makes argmax = the drawn class
    return lambda n, _x: _onehot(rng.choice(K, size=n, p=prior), K)


def features_baseline(
    train_x: np.ndarray, train_y: np.ndarray, K: int, seed: int
) -> Callable[[int, np.ndarray], np.ndarray]:
    """The ``features`` baseline fitted on ``train_x`` (N, F), ``train_y`` (N,): a predictor
    (n, x (n, F)) -> (n, K) probabilities; the majority's when training has one class only
    (nothing to fit). The monitor fits it the same way on the same training pairs."""
    if np.unique(train_y).size < 2:
        return majority_baseline(train_y, K)
    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, random_state=seed))
    model.fit(train_x, train_y)
    classes = model.classes_

    def predict(_n: int, x: np.ndarray) -> np.ndarray:
        probs = np.zeros((len(x), K))
        probs[:, classes] = model.predict_proba(x)
        return probs

    return predict


def run_baselines(
    splits: Splits,
    K: int,
    seed: int,
    pairs: Mapping[str, PairSource],
    kind: InputKind = InputKind.STEREO,
    projection: RangeImageParams | None = None,
) -> tuple[dict[str, float], dict[str, list[list[float]]]]:
    """Fit every baseline on ``splits.train``; metrics and matrices on every non-empty split.

    ``pairs``: split name -> the Dataset of that split's rows (same order as ``splits``),
    whose items hold the ``kind`` input; ``projection``: its range image's parameters.
    """
    features = {name: input_features(pairs[name], kind, projection) for name, _ in splits.items()}
    metrics: dict[str, float] = {}
    matrices: dict[str, list[list[float]]] = {}
    for h, head in enumerate(HEADS):
        train_y = splits.train[f"class_{head}"].to_numpy(np.int64)
        predictors: Mapping[str, Callable[[int, np.ndarray], np.ndarray]] = {
            "majority": majority_baseline(train_y, K),
            "prior": prior_baseline(train_y, K, seed + h),
            "features": features_baseline(features["train"], train_y, K, seed),
        }
        for name, predict in predictors.items():
            for split, frame in splits.items():
                y = frame[f"class_{head}"].to_numpy(np.int64)
                values, mats = class_metrics(y, predict(len(y), features[split]), K)
                prefix = f"baseline.{name}.{split}.{head}"
                metrics.update({f"{prefix}.{k}": v for k, v in values.items()})
                matrices.update({f"{prefix}.{k}": v for k, v in mats.items()})
    return metrics, matrices
