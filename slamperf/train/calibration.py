"""Calibration of the class probabilities: temperature scaling and expected calibration error.

Why: a network trained to low loss is usually over-confident (its top probability exceeds
how often it is right), and an online consumer that thresholds "P(class >= K) > p" needs the
probabilities to mean what they say. Temperature scaling (Guo et al., 2017, "On Calibration
of Modern Neural Networks") divides each head's logits by one scalar ``T > 0`` fitted on the
validation split after training; it keeps every argmax (so accuracy, kappa and the
confusion matrices do not move) and only reshapes the confidence.

The fit minimises the negative log-likelihood (a proper scoring rule: its expectation is
lowest for the true distribution), not accuracy or ECE, which a constant can game. It is a
one-dimensional convex problem in ``log T`` (the NLL of ``softmax(z / T)`` is convex in
``1 / T``), solved by bounded Brent search (:func:`scipy.optimize.minimize_scalar`) over
``T`` in [:data:`T_MIN`, :data:`T_MAX`].

ECE (Naeini et al., 2015; Guo et al., 2017), with ``M`` equal-width confidence bins
``B_m = ((m - 1) / M, m / M]``, ``m = 1..M`` (right-closed; the top probability of a
``K``-class distribution is at least ``1 / K > 0``, so every frame falls in one bin)::

    ECE = sum_m |B_m| / N * |acc(B_m) - conf(B_m)|

with ``conf`` the mean top probability of the bin's frames and ``acc`` the share of them
whose argmax is the true class. Default ``M`` = :data:`ECE_BINS` = 15 (Guo et al.).

ECE is biased upwards on few frames: even a predictor whose probabilities are exactly right
shows ``|acc - conf| > 0`` in every bin, by sampling alone (``acc`` of ``n`` frames is a
binomial share). :func:`ece_floor` is that floor for given probabilities: the expected ECE
when each frame's argmax is right with probability equal to its top probability (Monte Carlo
over :data:`FLOOR_DRAWS` draws, seeded), so an ECE near it says the calibration error cannot
be told from noise on that many frames, and no recalibration can be expected to lower it.
On a held-out split that is also the split the temperature was fitted on (the validation
sequence of a leave-one-sequence-out fold), :func:`crossfit_probabilities` gives the
out-of-sample view: each contiguous part of the split scaled by the temperature fitted on
the other parts.

Out of distribution: a frame unlike the training data (fog the model never saw, a blank or
broken camera) gets probabilities that mean nothing, however calibrated. The score of a frame
is the squared distance of its penultimate features ``f`` (the backbone's output, (D,)) to
the training split's, per feature standardised and averaged::

    ood(f) = mean_d ((f_d - mu_d) / s_d)^2,   s_d = sqrt(var_d + FLOOR * mean_d var_d)

(a Mahalanobis distance with a diagonal covariance, Lee et al., 2018, divided by D): near 1
on training-like frames, large on frames whose features the training split never produced.
``mu``, ``var``: mean and variance over the training frames; the floor keeps a feature that
never varied in training (a ReLU that was always 0) from dividing by zero while still
making its firing count heavily. Diagonal, not full covariance: AlexNet's D = 4096 would need
a 4096x4096 precision matrix from a few thousand frames, singular and 64 MB. The flag
threshold is the :data:`OOD_QUANTILE` quantile of the validation split's scores, so about
5 % of in-distribution frames are flagged (its false-alarm rate).

Shapes: logits ``(N, K)`` per head or ``(N, 2, K)`` for both heads (``[:, 0]``
translational, ``[:, 1]`` rotational, as the model outputs); classes ``(N,)`` / ``(N, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.special import log_softmax

ECE_BINS = 15
T_MIN, T_MAX = 0.05, 20.0  # bounds of the fit; a T at a bound means the data pushed it there
OOD_QUANTILE = 0.95  # of the val scores: the flag threshold (~5 % false alarms on val)
FLOOR = 1e-2  # variance floor, relative to the mean feature variance
FLOOR_DRAWS = 2000  # Monte Carlo draws of ece_floor
CROSSFIT_PARTS = 2  # contiguous parts of crossfit_probabilities


def nll(logits: np.ndarray, classes: np.ndarray, temperature: float = 1.0) -> float:
    """Mean negative log-likelihood of ``classes`` under ``softmax(logits / T)`` (nats)."""
    logp = log_softmax(np.asarray(logits, np.float64) / temperature, axis=-1)
    return float(-np.take_along_axis(logp, classes[:, None], axis=-1).mean())


def fit_temperature(logits: np.ndarray, classes: np.ndarray) -> float:
    """The ``T`` minimising :func:`nll` on (``logits`` (N, K), ``classes`` (N,)).

    Searched over ``log T`` (symmetric in sharpening and softening); 1.0 for an empty set.
    """
    if len(classes) == 0:
        return 1.0
    z = np.asarray(logits, np.float64)
    found = minimize_scalar(
        lambda log_t: nll(z, classes, float(np.exp(log_t))),
        bounds=(np.log(T_MIN), np.log(T_MAX)),
        method="bounded",
        options={"xatol": 1e-6},
    )
    return float(np.exp(found.x))


def fit_temperatures(logits: np.ndarray, classes: np.ndarray) -> tuple[float, float]:
    """One temperature per head: logits (N, 2, K), classes (N, 2) -> (T_t, T_r)."""
    t, r = (fit_temperature(logits[:, h], classes[:, h]) for h in range(2))
    return t, r


def softmax(logits: np.ndarray, temperature: float = 1.0) -> np.ndarray:
    """``softmax(logits / T)`` over the last axis, float64."""
    return np.exp(log_softmax(np.asarray(logits, np.float64) / temperature, axis=-1))


@dataclass(frozen=True)
class Reliability:
    """Per-bin counts, accuracy and mean confidence of :func:`reliability` (each (M,))."""

    edges: np.ndarray  # (M + 1,) bin edges 0, 1/M, ..., 1
    counts: np.ndarray  # frames per bin
    accuracy: np.ndarray  # share right per bin (NaN for an empty bin)
    confidence: np.ndarray  # mean top probability per bin (NaN for an empty bin)

    @property
    def ece(self) -> float:
        """Expected calibration error (module docstring); 0.0 for no frames."""
        n = self.counts.sum()
        if n == 0:
            return 0.0
        full = self.counts > 0
        gaps = np.abs(self.accuracy[full] - self.confidence[full])
        return float((self.counts[full] * gaps).sum() / n)


def _bin_index(confidence: np.ndarray, bins: int) -> np.ndarray:
    """Each frame's confidence bin ``m - 1`` (right-closed bins, module docstring)."""
    return np.clip(np.ceil(confidence * bins).astype(int) - 1, 0, bins - 1)


def reliability(probs: np.ndarray, classes: np.ndarray, bins: int = ECE_BINS) -> Reliability:
    """Bin frames by top probability: probs (N, K), classes (N,) -> :class:`Reliability`."""
    probs = np.asarray(probs, np.float64)
    confidence = probs.max(axis=1)
    right = probs.argmax(axis=1) == classes
    index = _bin_index(confidence, bins)
    counts = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        accuracy = np.bincount(index, right.astype(float), bins) / counts
        mean_conf = np.bincount(index, confidence, bins) / counts
    return Reliability(np.linspace(0.0, 1.0, bins + 1), counts, accuracy, mean_conf)


def ece(probs: np.ndarray, classes: np.ndarray, bins: int = ECE_BINS) -> float:
    """Expected calibration error of probs (N, K) against classes (N,); module docstring."""
    return reliability(probs, classes, bins).ece


def ece_floor(
    probs: np.ndarray, bins: int = ECE_BINS, draws: int = FLOOR_DRAWS, seed: int = 0
) -> float:
    """Expected ECE of a perfectly calibrated predictor with probs (N, K) on these N frames
    (module docstring): per draw, frame ``i`` is right with probability ``conf_i``, and the
    ECE is ``sum_m |sum_{i in B_m} (right_i - conf_i)| / N``. 0.0 for no frames."""
    confidence = np.asarray(probs, np.float64).max(axis=1)
    n = len(confidence)
    if n == 0:
        return 0.0
    members = np.zeros((n, bins))
    members[np.arange(n), _bin_index(confidence, bins)] = 1.0
    right = np.random.default_rng(seed).random((draws, n)) < confidence
    gaps = (right - confidence) @ members  # (draws, M): per bin, count x (acc - conf)
    return float(np.abs(gaps).sum(axis=1).mean() / n)


def crossfit_probabilities(
    logits: np.ndarray, classes: np.ndarray, parts: int = CROSSFIT_PARTS
) -> np.ndarray:
    """``softmax(z / T)`` of logits (N, K) with each of ``parts`` contiguous runs of frames
    scaled by the temperature fitted on the others (module docstring); (N, K)."""
    z = np.asarray(logits, np.float64)
    out = np.empty_like(z)
    for part in np.array_split(np.arange(len(z)), parts):
        rest = np.setdiff1d(np.arange(len(z)), part)
        out[part] = softmax(z[part], fit_temperature(z[rest], classes[rest]))
    return out


@dataclass(frozen=True)
class FeatureStats:
    """The training split's penultimate features: per-feature mean and spread (each (D,))."""

    mean: np.ndarray
    scale: np.ndarray  # sqrt(var + FLOOR * mean var), > 0

    @classmethod
    def fit(cls, features: np.ndarray) -> FeatureStats:
        """features (N, D) of the training frames, N >= 1."""
        f = np.asarray(features, np.float64)
        var = f.var(axis=0)
        floor = FLOOR * float(var.mean()) or 1e-12  # all-constant features: still positive
        return cls(f.mean(axis=0), np.sqrt(var + floor))

    def score(self, features: np.ndarray) -> np.ndarray:
        """features (N, D) -> (N,) out-of-distribution scores (module docstring)."""
        z = (np.asarray(features, np.float64) - self.mean) / self.scale
        return (z**2).mean(axis=1)


def ood_threshold(val_scores: np.ndarray, quantile: float = OOD_QUANTILE) -> float:
    """The flag threshold: the ``quantile`` of the validation frames' scores."""
    return float(np.quantile(np.asarray(val_scores, np.float64), quantile))
