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


def reliability(probs: np.ndarray, classes: np.ndarray, bins: int = ECE_BINS) -> Reliability:
    """Bin frames by top probability: probs (N, K), classes (N,) -> :class:`Reliability`."""
    probs = np.asarray(probs, np.float64)
    confidence = probs.max(axis=1)
    right = probs.argmax(axis=1) == classes
    index = np.clip(np.ceil(confidence * bins).astype(int) - 1, 0, bins - 1)  # right-closed
    counts = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        accuracy = np.bincount(index, right.astype(float), bins) / counts
        mean_conf = np.bincount(index, confidence, bins) / counts
    return Reliability(np.linspace(0.0, 1.0, bins + 1), counts, accuracy, mean_conf)


def ece(probs: np.ndarray, classes: np.ndarray, bins: int = ECE_BINS) -> float:
    """Expected calibration error of probs (N, K) against classes (N,); module docstring."""
    return reliability(probs, classes, bins).ece
