"""Quantile classes: K classes per error component, edges from the training split only.

Edges are the K-quantiles (``numpy.quantile``, linear interpolation) of the *training*
values; validation and test frames are classified with those same edges, so nothing about
their distribution leaks into the labels. Class ``c`` holds values in ``[e_{c-1}, e_c)``
(class 0 below the first edge, class K−1 from the last edge up).

Ties: many equal training values (e.g. exact zeros from a perfect estimate) give equal
edges and so classes that are empty in training. That is reported — logged as a warning
and kept in :attr:`ClassEdges.warnings` for the sidecar — never silently passed on. Fewer
distinct training values than K cannot fill K classes at all: an error.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from slamperf.errors import LabelError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassEdges:
    """Interior class edges of one component: ``edges`` (K−1,) non-decreasing, units of the values."""

    component: str
    k: int
    edges: np.ndarray
    train_counts: tuple[int, ...]
    warnings: tuple[str, ...] = ()

    def assign(self, values: np.ndarray) -> np.ndarray:
        """(N,) values → (N,) int64 classes in 0..K−1."""
        return np.searchsorted(self.edges, values, side="right").astype(np.int64)

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form for the sidecar."""
        return {
            "k": self.k,
            "edges": [float(e) for e in self.edges],
            "train_counts": list(self.train_counts),
            "warnings": list(self.warnings),
        }


def class_counts(classes: np.ndarray, k: int) -> list[int]:
    """Number of frames per class 0..K−1 (zeros included)."""
    return [int(c) for c in np.bincount(classes, minlength=k)[:k]]


def fit_edges(train_values: np.ndarray, k: int, component: str, where: str = "") -> ClassEdges:
    """Class edges at the K-quantiles of ``train_values`` (N,), refusing what cannot work.

    ``component`` (e.g. ``"rpe_t"``) and ``where`` (e.g. the fold) name the values in errors
    and warnings.
    """
    label = f"{component}{f' ({where})' if where else ''}"
    values = np.asarray(train_values, dtype=np.float64)
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 2:
        raise LabelError(f"{label}: K = {k!r} classes, expected an integer ≥ 2")
    if len(values) == 0:
        raise LabelError(f"{label}: the training split is empty, cannot place class edges")
    if not np.isfinite(values).all():
        raise LabelError(f"{label}: training values contain NaN or inf")
    distinct, multiplicity = np.unique(values, return_counts=True)
    if len(distinct) < k:
        raise LabelError(
            f"{label}: K = {k} classes but the training split has only {len(distinct)} distinct "
            f"value(s) ({', '.join(f'{v:.6g}' for v in distinct[:5])}"
            f"{', …' if len(distinct) > 5 else ''}); use K ≤ {len(distinct)}"
        )
    edges = np.quantile(values, np.arange(1, k) / k)
    counts = class_counts(np.searchsorted(edges, values, side="right"), k)
    warnings: list[str] = []
    empty = [c for c, n in enumerate(counts) if n == 0]
    if empty:
        tied = [f"{e:.6g}" for e in edges[np.flatnonzero(np.diff(edges) == 0)]]
        top = distinct[np.argmax(multiplicity)]
        share = float(multiplicity.max() / len(values))
        warnings.append(
            f"{label}: class(es) {empty} of {k} are empty in the training split because of "
            f"tied values ({share:.0%} of training values equal {top:.6g}; "
            f"duplicate edge(s) {', '.join(tied) if tied else 'none'}); counts {counts}"
        )
        for message in warnings:
            log.warning(message)
    return ClassEdges(component, k, edges, tuple(counts), tuple(warnings))
