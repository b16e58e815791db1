"""Per-head ordinal classification metrics, named as the tracking contract says.

Given true classes (N,) in 0..K-1 and predicted distributions (N, K) (rows sum to 1),
the predicted class is the argmax. Names (without the ``{split}.{head}.`` prefix):
``accuracy, macro_f1, kappa`` (quadratic weighted Cohen's kappa), ``mae`` (macro-averaged
mean absolute class error: the mean over true classes present of the per-class MAE, so a
model that ignores rare classes cannot hide behind the frequent ones), ``spearman``
(rank correlation of predicted vs true class; 0.0 when either is constant, where the
correlation is undefined), ``recall_c{k}``, ``precision_c{k}`` (0.0 for a class never
predicted). Matrices: ``confusion`` (K, K) counts with rows = true, columns = predicted,
and ``aggregated_probs`` (K, K): row i is the mean predicted distribution over the frames
of true class i (zeros for a class without frames).
"""

from __future__ import annotations

import numpy as np
from scipy import stats
from sklearn import metrics as skm


def class_metrics(
    y_true: np.ndarray, probs: np.ndarray, K: int
) -> tuple[dict[str, float], dict[str, list[list[float]]]]:
    """y_true (N,) int, probs (N, K) float -> (scalar metrics, matrices as nested lists)."""
    y_true = np.asarray(y_true, dtype=np.int64)
    probs = np.asarray(probs, dtype=np.float64)
    y_pred = probs.argmax(axis=1)
    labels = list(range(K))
    counts = np.bincount(y_true, minlength=K)
    weights = 1.0 / counts[y_true]  # each present class weighs 1 in total
    precision, recall, _, _ = skm.precision_recall_fscore_support(
        y_true, y_pred, labels=labels, zero_division=0
    )
    constant = np.unique(y_true).size < 2 or np.unique(y_pred).size < 2
    out = {
        "accuracy": float(skm.accuracy_score(y_true, y_pred)),
        "macro_f1": float(
            skm.f1_score(y_true, y_pred, labels=labels, average="macro", zero_division=0)
        ),
        "kappa": _kappa(y_true, y_pred, labels),
        "mae": float(skm.mean_absolute_error(y_true, y_pred, sample_weight=weights)),
        "spearman": 0.0 if constant else float(stats.spearmanr(y_pred, y_true).statistic),
    }
    for k in labels:
        out[f"recall_c{k}"] = float(recall[k])
        out[f"precision_c{k}"] = float(precision[k])
    aggregated = np.zeros((K, K))
    for k in labels:
        if counts[k]:
            aggregated[k] = probs[y_true == k].mean(axis=0)
    matrices = {
        "confusion": skm.confusion_matrix(y_true, y_pred, labels=labels).astype(float).tolist(),
        "aggregated_probs": aggregated.tolist(),
    }
    return out, matrices


def _kappa(y_true: np.ndarray, y_pred: np.ndarray, labels: list[int]) -> float:
    """Quadratic weighted kappa; 0.0 (chance agreement) when sklearn's value is undefined."""
    value = skm.cohen_kappa_score(y_true, y_pred, labels=labels, weights="quadratic")
    return float(value) if np.isfinite(value) else 0.0


def bin_values(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Classes of raw errors given K-1 inner edges: class k holds edges[k-1] < v <= edges[k]."""
    return np.searchsorted(edges, values, side="left").astype(np.int64)


def inner_edges(values: np.ndarray, classes: np.ndarray, K: int) -> np.ndarray:
    """K-1 class boundaries recovered from labelled raw values (midpoints between classes).

    Used to read regression outputs as classes with the training split's own cut points.
    """
    edges = []
    for k in range(K - 1):
        below, above = values[classes <= k], values[classes > k]
        lo = below.max() if below.size else (above.min() if above.size else 0.0)
        hi = above.min() if above.size else lo
        edges.append((lo + hi) / 2)
    return np.maximum.accumulate(np.asarray(edges, dtype=np.float64))
