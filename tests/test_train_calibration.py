"""Temperature scaling and ECE (slamperf.train.calibration) against independent references.

Logits are hand-built: a known true distribution per frame, labels drawn from it, and a
model whose logits are that distribution's sharpened (over-confident) or flattened
(under-confident) copy, so the temperature that undoes it is known.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom
from sklearn.metrics import log_loss

from slamperf.train.calibration import (
    crossfit_probabilities,
    ece,
    ece_floor,
    fit_temperature,
    fit_temperatures,
    nll,
    reliability,
)


def _draw(rng: np.random.Generator, n: int, K: int) -> tuple[np.ndarray, np.ndarray]:
    """True logits (n, K) and classes drawn from their softmax."""
    z = rng.normal(0.0, 1.5, (n, K))
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    classes = np.array([rng.choice(K, p=row) for row in p])
    return z, classes


def _softmax(z: np.ndarray) -> np.ndarray:
    e = np.exp(z - z.max(1, keepdims=True))
    return e / e.sum(1, keepdims=True)


def test_temperature_fitted_on_val_lowers_held_out_nll_of_an_over_confident_model() -> None:
    rng = np.random.default_rng(0)
    K = 5
    z_val, y_val = _draw(rng, 3000, K)
    z_test, y_test = _draw(rng, 3000, K)
    sharp = 3.0  # the model's logits are 3x the truth's: far too sure of itself
    fitted = fit_temperature(sharp * z_val, y_val)
    assert fitted == pytest.approx(sharp, rel=0.1)
    labels = list(range(K))
    before = log_loss(y_test, _softmax(sharp * z_test), labels=labels)
    after = log_loss(y_test, _softmax(sharp * z_test / fitted), labels=labels)
    truth = log_loss(y_test, _softmax(z_test), labels=labels)
    assert after < before - 0.2  # a large gain on frames the fit never saw
    assert after == pytest.approx(truth, abs=0.01)  # and as good as the true distribution
    assert nll(sharp * z_test, y_test, fitted) == pytest.approx(after, rel=1e-9)
    # calibration error falls too (its own estimate, not the fitted quantity)
    assert (
        ece(_softmax(sharp * z_test / fitted), y_test) < ece(_softmax(sharp * z_test), y_test) / 2
    )


def test_one_temperature_per_head() -> None:
    rng = np.random.default_rng(1)
    z, y = _draw(rng, 3000, 4)
    z2, y2 = _draw(rng, 3000, 4)
    logits = np.stack([3.0 * z, 0.5 * z2], axis=1)  # t over-, r under-confident
    t, r = fit_temperatures(logits, np.stack([y, y2], axis=1))
    assert t == pytest.approx(3.0, rel=0.1) and r == pytest.approx(0.5, rel=0.1)
    # a calibrated model keeps T near 1
    assert fit_temperature(z, y) == pytest.approx(1.0, abs=0.1)


def test_ece_equals_a_hand_computation() -> None:
    # K = 3, M = 5 bins (0,.2] (.2,.4] (.4,.6] (.6,.8] (.8,1]; confidence 0.6 and 0.8 sit on
    # bin edges and belong to the bin they close
    probs = np.array(
        [
            [0.5, 0.3, 0.2],  # conf .5, right   -> bin 3
            [0.6, 0.2, 0.2],  # conf .6, wrong   -> bin 3
            [0.1, 0.9, 0.0],  # conf .9, right   -> bin 5
            [0.2, 0.1, 0.7],  # conf .7, wrong   -> bin 4
            [0.05, 0.15, 0.8],  # conf .8, right -> bin 4
        ]
    )
    classes = np.array([0, 1, 1, 0, 2])
    # bin 3: |0.5 - 0.55| * 2/5; bin 4: |0.5 - 0.75| * 2/5; bin 5: |1 - 0.9| * 1/5
    hand = 0.05 * 2 / 5 + 0.25 * 2 / 5 + 0.1 * 1 / 5
    assert ece(probs, classes, bins=5) == pytest.approx(hand, abs=1e-12)
    rel = reliability(probs, classes, bins=5)
    assert rel.counts.tolist() == [0, 0, 2, 2, 1]
    np.testing.assert_allclose(rel.accuracy[2:], [0.5, 0.5, 1.0])
    np.testing.assert_allclose(rel.confidence[2:], [0.55, 0.75, 0.9])
    assert np.isnan(rel.accuracy[:2]).all()
    # perfectly confident and right: no error; confident and always wrong: error 1
    eye = np.eye(3)
    assert ece(eye, np.arange(3)) == 0.0
    assert ece(eye, np.array([1, 2, 0])) == pytest.approx(1.0)


def test_ece_matches_a_loop_over_bins_on_random_probabilities() -> None:
    rng = np.random.default_rng(2)
    probs = _softmax(rng.normal(0, 2, (500, 4)))
    classes = rng.integers(0, 4, 500)
    conf, right = probs.max(1), probs.argmax(1) == classes
    edges = np.linspace(0, 1, 11)
    want = sum(
        m.sum() / len(conf) * abs(right[m].mean() - conf[m].mean())
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
        if (m := (conf > lo) & (conf <= hi)).any()
    )
    assert ece(probs, classes, bins=10) == pytest.approx(want, abs=1e-12)


def _binomial_gap(n: int, q: float) -> float:
    """E|X / n - q| for X ~ Binomial(n, q), exactly (scipy's pmf)."""
    k = np.arange(n + 1)
    return float((binom.pmf(k, n, q) * np.abs(k / n - q)).sum())


def test_ece_floor_equals_the_binomial_expectation_per_bin() -> None:
    # 60 frames at top probability 0.3 (bin 5 of 15) and 40 at 0.7 (bin 11): a perfectly
    # calibrated predictor's ECE is each bin's expected |acc - conf|, weighted by its share
    probs = np.array([[0.3, 0.25, 0.2, 0.15, 0.1]] * 60 + [[0.1, 0.7, 0.1, 0.05, 0.05]] * 40)
    want = 0.6 * _binomial_gap(60, 0.3) + 0.4 * _binomial_gap(40, 0.7)
    assert ece_floor(probs, draws=20000) == pytest.approx(want, rel=0.02)
    # the same frames in one bin (M = 1) pool the gaps before the absolute value: less
    pooled = sum(
        binom.pmf(a, 60, 0.3) * binom.pmf(b, 40, 0.7) * abs(a + b - 18 - 28) / 100
        for a in range(61)
        for b in range(41)
    )
    assert ece_floor(probs, bins=1, draws=20000) == pytest.approx(pooled, rel=0.02)
    assert ece_floor(np.empty((0, 5))) == 0.0


def test_ece_floor_is_the_mean_ece_of_labels_drawn_from_the_probabilities() -> None:
    # an independent route: draw whole labels from each frame's distribution, score with ece
    rng = np.random.default_rng(3)
    probs = _softmax(rng.normal(0.0, 1.0, (150, 5)))
    draws = [ece(probs, np.array([rng.choice(5, p=row) for row in probs])) for _ in range(400)]
    assert ece_floor(probs) == pytest.approx(np.mean(draws), abs=3 * np.std(draws) / 20)
    # more frames, lower floor (about 1 / sqrt(N))
    assert ece_floor(np.tile(probs, (16, 1))) < ece_floor(probs) / 3


def test_crossfit_scales_each_half_by_the_temperature_of_the_other() -> None:
    rng = np.random.default_rng(4)
    z, y = _draw(rng, 2000, 5)
    sharp = 3.0 * z  # over-confident
    out = crossfit_probabilities(sharp, y)
    grid = np.exp(np.linspace(np.log(2.0), np.log(4.5), 301))  # the truth: 3
    for part, rest in ((slice(0, 1000), slice(1000, None)), (slice(1000, None), slice(0, 1000))):
        losses = [log_loss(y[rest], _softmax(sharp[rest] / t), labels=range(5)) for t in grid]
        t_rest = grid[int(np.argmin(losses))]  # brute force over T with sklearn's log loss
        np.testing.assert_allclose(out[part], _softmax(sharp[part] / t_rest), atol=2e-3)
    assert ece(out, y) < ece(_softmax(sharp), y) / 2
