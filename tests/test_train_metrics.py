"""Metrics against hand-computed values and independent implementations (scipy, numpy)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from slamperf.train.metrics import bin_values, class_metrics, inner_edges


def _qwk(y: np.ndarray, p: np.ndarray, K: int) -> float:
    """Quadratic weighted kappa written out: 1 - sum(W O) / sum(W E)."""
    observed = np.zeros((K, K))
    np.add.at(observed, (y, p), 1)
    expected = np.outer(observed.sum(1), observed.sum(0)) / observed.sum()
    i, j = np.meshgrid(range(K), range(K), indexing="ij")
    w = (i - j) ** 2 / (K - 1) ** 2
    return 1 - (w * observed).sum() / (w * expected).sum()


def test_hand_computed_example() -> None:
    y = np.array([0, 0, 0, 0, 1])
    probs = np.eye(3)[[0, 0, 0, 0, 0]] * 0.4 + 0.2  # (0.6, 0.2, 0.2): argmax 0 everywhere
    m, mats = class_metrics(y, probs, K=3)
    assert m["accuracy"] == pytest.approx(0.8)
    assert m["mae"] == pytest.approx(0.5)  # class 0: 0, class 1: 1 -> macro 0.5 (plain: 0.2)
    assert m["recall_c0"] == 1.0 and m["recall_c1"] == 0.0 and m["recall_c2"] == 0.0
    assert m["precision_c0"] == pytest.approx(0.8) and m["precision_c1"] == 0.0
    assert m["macro_f1"] == pytest.approx((2 * 0.8 / 1.8) / 3)  # F1 only for class 0
    assert m["spearman"] == 0.0  # constant prediction: correlation undefined -> 0
    assert m["kappa"] == pytest.approx(0.0)
    assert mats["confusion"] == [[4, 0, 0], [1, 0, 0], [0, 0, 0]]
    np.testing.assert_allclose(mats["aggregated_probs"][0], [0.6, 0.2, 0.2])
    assert mats["aggregated_probs"][2] == [0.0, 0.0, 0.0]  # no frame of class 2


def test_against_independent_implementations() -> None:
    rng = np.random.default_rng(1)
    K = 5
    y = rng.integers(0, K, 200)
    logits = rng.normal(size=(200, K)) + 2.5 * np.eye(K)[y]
    probs = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    pred = probs.argmax(1)
    m, mats = class_metrics(y, probs, K)
    assert m["kappa"] == pytest.approx(_qwk(y, pred, K), abs=1e-12)
    assert m["spearman"] == pytest.approx(stats.spearmanr(pred, y).statistic, abs=1e-12)
    per_class = [np.abs(pred[y == k] - k).mean() for k in range(K)]
    assert m["mae"] == pytest.approx(np.mean(per_class), abs=1e-12)
    for k in range(K):
        assert m[f"recall_c{k}"] == pytest.approx(np.mean(pred[y == k] == k))
        assert m[f"precision_c{k}"] == pytest.approx(np.mean(y[pred == k] == k))
    agg = np.array(mats["aggregated_probs"])
    np.testing.assert_allclose(agg.sum(1), 1.0)
    np.testing.assert_allclose(agg[3], probs[y == 3].mean(0))
    assert np.trace(np.array(mats["confusion"])) == np.sum(pred == y)


def test_kappa_rewards_near_misses_over_far_misses() -> None:
    y = np.repeat(np.arange(5), 10)
    near = np.clip(y + np.tile([0, 1], 25), 0, 4)
    far = np.where(np.tile([0, 1], 25) == 1, 4 - y, y)
    k_near = class_metrics(y, np.eye(5)[near], 5)[0]["kappa"]
    k_far = class_metrics(y, np.eye(5)[far], 5)[0]["kappa"]
    assert k_near > k_far


def test_regression_outputs_are_binned_with_the_training_cut_points() -> None:
    values = np.array([0.1, 0.2, 0.35, 0.5, 0.9])
    classes = np.array([0, 0, 1, 1, 2])
    edges = inner_edges(values, classes, K=3)
    np.testing.assert_allclose(edges, [0.275, 0.7])
    np.testing.assert_array_equal(
        bin_values(np.array([0.0, 0.3, 0.69, 0.71, 5.0]), edges), [0, 1, 1, 2, 2]
    )
    np.testing.assert_array_equal(bin_values(values, edges), classes)
