"""Baselines reported next to every trained model, so its numbers read against simple ones.

- ``majority``: always the most frequent training class (probability 1).
- ``prior``: a class drawn at random from the training class frequencies (seeded); its
  predicted distribution is the prior itself.
- ``features``: multinomial logistic regression on hand-engineered image statistics of
  both images: ORB keypoint count, gradient energy (mean squared Sobel magnitude) and
  grey-level histogram entropy (bits), i.e. the texture and contrast that feature-based
  SLAM depends on.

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


class PairSource(Protocol):
    """A Dataset whose item ``i`` starts with the stereo pair (2, H, W) uint8 (left, right)."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> tuple: ...


def pair_features(pairs: PairSource) -> np.ndarray:
    """Features of each stereo pair, at the size the Dataset gives them -> (N, 6) float64."""
    orb = cv2.ORB_create(nfeatures=2000, edgeThreshold=15, patchSize=15)
    out = np.empty((len(pairs), len(FEATURE_NAMES)))
    for i in tqdm(range(len(pairs)), desc="features"):
        pair = np.ascontiguousarray(np.asarray(pairs[i][0], dtype=np.uint8))
        out[i] = image_features(pair[0], orb) + image_features(pair[1], orb)
    return out


def _onehot(classes: np.ndarray, K: int) -> np.ndarray:
    return np.eye(K)[classes]


def _majority(train_y: np.ndarray, K: int) -> Callable[[int, np.ndarray], np.ndarray]:
    majority = int(np.bincount(train_y, minlength=K).argmax())
    return lambda n, _x: np.tile(np.eye(K)[majority], (n, 1))


def _prior(train_y: np.ndarray, K: int, seed: int) -> Callable[[int, np.ndarray], np.ndarray]:
    prior = np.bincount(train_y, minlength=K) / train_y.size
    rng = np.random.default_rng(seed)
    # the prediction is a draw; one-hot of the draw makes argmax = the drawn class
    return lambda n, _x: _onehot(rng.choice(K, size=n, p=prior), K)


def _features_model(
    train_x: np.ndarray, train_y: np.ndarray, K: int, seed: int
) -> Callable[[int, np.ndarray], np.ndarray]:
    model = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, random_state=seed))
    model.fit(train_x, train_y)
    classes = model.classes_

    def predict(_n: int, x: np.ndarray) -> np.ndarray:
        probs = np.zeros((len(x), K))
        probs[:, classes] = model.predict_proba(x)
        return probs

    return predict


def run_baselines(
    splits: Splits, K: int, seed: int, pairs: Mapping[str, PairSource]
) -> tuple[dict[str, float], dict[str, list[list[float]]]]:
    """Fit every baseline on ``splits.train``; metrics and matrices on every non-empty split.

    ``pairs``: split name -> the Dataset of that split's rows (same order as ``splits``).
    """
    features = {name: pair_features(pairs[name]) for name, _ in splits.items()}
    metrics: dict[str, float] = {}
    matrices: dict[str, list[list[float]]] = {}
    for h, head in enumerate(HEADS):
        train_y = splits.train[f"class_{head}"].to_numpy(np.int64)
        predictors: Mapping[str, Callable[[int, np.ndarray], np.ndarray]] = {
            "majority": _majority(train_y, K),
            "prior": _prior(train_y, K, seed + h),
            "features": (
                _features_model(features["train"], train_y, K, seed)
                if np.unique(train_y).size > 1
                else _majority(train_y, K)  # one class only: nothing to fit
            ),
        }
        for name, predict in predictors.items():
            for split, frame in splits.items():
                y = frame[f"class_{head}"].to_numpy(np.int64)
                values, mats = class_metrics(y, predict(len(y), features[split]), K)
                prefix = f"baseline.{name}.{split}.{head}"
                metrics.update({f"{prefix}.{k}": v for k, v in values.items()})
                matrices.update({f"{prefix}.{k}": v for k, v in mats.items()})
    return metrics, matrices
