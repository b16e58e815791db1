"""Alarm decisions and their score against what SLAM then did.

An alarm at frame i says "the SLAM error at i is of class ≥ K" (K = the alarm class): it is
raised when the alarm head's probability of a class ≥ K reaches the alarm probability P.
The truth is the label stage's: the RPE of the monitored run's own trajectory against the
ground truth (:mod:`slamperf.label.rpe`), classed with the model's training edges. Only labelled frames (SLAM had a usable pose) are scored.

- precision / recall / F1 of the alarms for "true class ≥ K" over the labelled frames;
- false alarms per minute: alarms on labelled frames below K, per minute of the stream
  (``stamps[-1] - stamps[0]`` plus one median frame interval);
- bad stretches: maximal runs of consecutive stream frames that are labelled and bad. The
  lead time of a stretch starting at frame s is s − a, a the first alarm strictly before s
  and after the previous stretch ended (or the stream began); a stretch with no such alarm
  is *missed* (no warning before it began);
- Spearman ρ of the predicted expected class against the true RPE, over labelled frames the
  predictor answered (skipped frames have no prediction of their own).

The baselines (majority, prior, and the hand-engineered features of
:mod:`slamperf.train.baselines`, fitted on the model's training split) answer the frames
the model answered and hold their decision over the ones it skipped, so they are scored on
the same frames with the same alarm rule.

:func:`score_ood` relates the out-of-distribution flag to the alarms and to the truth: on
the frames the predictor answered, the share of flagged and of unflagged frames that were in
alarm, and among the labelled ones the share that were bad. A flag that marks where the
model is unreliable (a condition the training never saw) shows up as flagged frames whose
alarms are less often right.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from slamperf.cache.range_image import RangeImageParams
from slamperf.label.plots import spans
from slamperf.train.baselines import (
    PairSource,
    features_baseline,
    input_features,
    majority_baseline,
    prior_baseline,
)
from slamperf.train.config import InputKind


def alarm_probability(probs: np.ndarray, alarm_class: int) -> np.ndarray:
    """(N, K) class probabilities of one head → (N,) P(class ≥ alarm_class)."""
    return probs[:, alarm_class:].sum(axis=1)


def hold(decisions: np.ndarray, answered: np.ndarray) -> np.ndarray:
    """(N,) bool decisions where ``answered`` (N,) bool, else the last answered one (False first)."""
    out = np.zeros(len(decisions), dtype=bool)
    current = False
    for i, (decision, fresh) in enumerate(zip(decisions, answered, strict=True)):
        current = bool(decision) if fresh else current
        out[i] = current
    return out


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


def _rho(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")  # undefined for a constant (e.g. the majority baseline)
    return float(spearmanr(x, y).statistic)


def _on_stream(
    frames: np.ndarray,
    true_frames: np.ndarray,
    true_rpe: np.ndarray,
    true_class: np.ndarray,
    alarm_class: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truth per stream row: (N,) labelled, bad (class ≥ alarm_class), RPE (NaN)."""
    position = {int(f): i for i, f in enumerate(np.asarray(frames, dtype=np.int64))}
    labelled = np.zeros(len(frames), dtype=bool)
    bad = np.zeros(len(frames), dtype=bool)
    rpe = np.full(len(frames), np.nan)
    for f, value, c in zip(true_frames, true_rpe, true_class, strict=True):
        i = position.get(int(f))
        if i is not None:
            labelled[i], bad[i], rpe[i] = True, c >= alarm_class, value
    return labelled, bad, rpe


def score_alarms(
    frames: np.ndarray,
    stamps: np.ndarray,
    alarms: np.ndarray,
    expected: np.ndarray,
    true_frames: np.ndarray,
    true_rpe: np.ndarray,
    true_class: np.ndarray,
    alarm_class: int,
) -> dict[str, Any]:
    """Score one stream (see the module docstring).

    ``frames``, ``stamps`` (s), ``alarms`` (bool), ``expected`` (NaN where the predictor
    skipped): (N,) per stream row in order; ``true_*`` (M,): the labelled frames, their RPE
    and true class. Returns flat numbers (NaN where undefined) and ``stretches``, a list of
    ``{start, end, lead_frames}`` (frames; ``lead_frames`` None for a missed stretch).
    """
    frames = np.asarray(frames, dtype=np.int64)
    alarms = np.asarray(alarms, dtype=bool)
    expected = np.asarray(expected, dtype=np.float64)
    labelled, bad, rpe = _on_stream(frames, true_frames, true_rpe, true_class, alarm_class)
    tp = int((alarms & bad).sum())
    fp = int((alarms & labelled & ~bad).sum())
    fn = int((~alarms & bad).sum())
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    if math.isnan(precision) or math.isnan(recall):
        f1 = float("nan")
    else:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    stamps = np.asarray(stamps, dtype=np.float64)
    minutes = (
        (stamps[-1] - stamps[0] + float(np.median(np.diff(stamps)))) / 60 if len(stamps) > 1 else 0
    )
    stretches = []
    start_of_window = 0
    for s, e in spans(bad):
        before = np.flatnonzero(alarms[start_of_window:s])
        lead = int(s - (start_of_window + before[0])) if len(before) else None
        stretches.append({"start": int(frames[s]), "end": int(frames[e]), "lead_frames": lead})
        start_of_window = e + 1
    leads = [s["lead_frames"] for s in stretches if s["lead_frames"] is not None]
    answered = labelled & ~np.isnan(expected)
    return {
        "frames": len(frames),
        "frames_labelled": int(labelled.sum()),
        "frames_bad": int(bad.sum()),
        "alarms": int(alarms.sum()),
        "alarm_precision": precision,
        "alarm_recall": recall,
        "alarm_f1": f1,
        "false_alarms": fp,
        "false_alarms_per_min": fp / minutes if minutes > 0 else float("nan"),
        "bad_stretches": len(stretches),
        "bad_stretches_missed": len(stretches) - len(leads),
        "lead_frames_mean": float(np.mean(leads)) if leads else float("nan"),
        "lead_frames_median": float(np.median(leads)) if leads else float("nan"),
        "spearman": _rho(expected[answered], rpe[answered]),
        "stretches": stretches,
    }


def baseline_probabilities(
    train_counts: np.ndarray, n: int, seed: int
) -> dict[str, Callable[[], np.ndarray]]:
    """The training baselines (majority, prior) as (n, K) per-frame probabilities.

    ``train_counts`` (K,): the alarm head's class counts in the model's training split; the
    predictors are :mod:`slamperf.train.baselines`' own, so the monitor scores the same
    baselines as training and evaluation report.
    """
    K = len(train_counts)
    train_y = np.repeat(np.arange(K), np.asarray(train_counts, dtype=np.int64))
    return {
        "majority": lambda: majority_baseline(train_y, K)(n, np.zeros((n, 0))),
        "prior": lambda: prior_baseline(train_y, K, seed)(n, np.zeros((n, 0))),
    }


def score_ood(
    frames: np.ndarray,
    alarms: np.ndarray,
    ood_flag: np.ndarray,
    true_frames: np.ndarray,
    true_rpe: np.ndarray,
    true_class: np.ndarray,
    alarm_class: int,
) -> dict[str, Any]:
    """The out-of-distribution flag against the alarms and the truth (module docstring).

    ``frames``, ``alarms`` (bool), ``ood_flag`` (0/1, NaN where the predictor skipped): (N,)
    per stream row; ``true_*`` as for :func:`score_alarms`. Shares are NaN where their group
    is empty.
    """
    flag = np.asarray(ood_flag, dtype=np.float64)
    answered = ~np.isnan(flag)
    flagged, clean = answered & (flag == 1), answered & (flag == 0)
    alarms = np.asarray(alarms, dtype=bool)
    labelled, bad, _ = _on_stream(frames, true_frames, true_rpe, true_class, alarm_class)
    return {
        "frames_answered": int(answered.sum()),
        "frames_flagged": int(flagged.sum()),
        "alarm_share_flagged": _ratio(int((alarms & flagged).sum()), int(flagged.sum())),
        "alarm_share_unflagged": _ratio(int((alarms & clean).sum()), int(clean.sum())),
        "bad_share_flagged": _ratio(int((bad & flagged).sum()), int((labelled & flagged).sum())),
        "bad_share_unflagged": _ratio(int((bad & clean).sum()), int((labelled & clean).sum())),
    }


def features_probabilities(
    train_pairs: PairSource,
    train_y: np.ndarray,
    pairs: PairSource,
    K: int,
    seed: int,
    kind: InputKind = InputKind.STEREO,
    projection: RangeImageParams | None = None,
) -> np.ndarray:
    """The ``features`` baseline on the stream: fitted on ``train_pairs`` (the training
    split's inputs of a ``kind`` model: pairs at its input size, range images of its
    ``projection``, or both) with classes ``train_y`` (N,), applied to ``pairs`` (one per
    stream row, the same inputs) -> (n, K) probabilities."""
    predict = features_baseline(input_features(train_pairs, kind, projection), train_y, K, seed)
    return predict(len(pairs), input_features(pairs, kind, projection))
