"""The evidence figure and table: every model on the held-out data, with intervals and a ceiling.

Built from MLflow alone (``slamperf figures --kind evidence``, ``figures.kind: evidence`` in a
study config). Runs: every FINISHED configuration run of the experiment with the ``where``
tags, one per fold × training seed of a leave-one-sequence-out grid. Per run and head, each
model's score on the split the run was evaluated on (tag ``slamperf.evaluated_split``, ``val``
when the run was not evaluated; for loso folds that is the held-out sequence):

- ``cnn``: ``eval.{split}.{head}.{metric}`` (the calibrated final model, ``slamperf evaluate``),
  else the training's final ``{split}.{head}.{metric}``;
- each baseline of :data:`~slamperf.tracking.tables.BASELINES`:
  ``eval.baseline.{name}.{split}.{head}.{metric}``, else ``baseline.{name}.{split}.{head}.{metric}``
  (fitted on that run's training folds).

Metrics :data:`METRICS` (QWK, Spearman ρ, accuracy, macro-MAE), each summarised over the runs as
their mean and a 95 % percentile bootstrap interval of the mean (:func:`bootstrap_mean`). The
label-noise ceiling (``noise.{head}.{qwk,spearman,agreement}``, logged with the label set by
:class:`~slamperf.tracking.observer.MlflowObserver`: repeat vs repeat over all sequences'
frames) is the mean over the runs that have it; agreement bounds accuracy. Files:
``evidence.png``/``.pdf`` (QWK and Spearman per head, one point with its interval per model, the
ceiling as a dashed line), ``evidence.csv`` (every model × head × metric: n, mean, low, high)
and ``evidence.md``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd

from slamperf.atomic import atomic_path, write_text
from slamperf.errors import TrackingError
from slamperf.tracking import select
from slamperf.tracking.observer import EVAL_PREFIX, EVALUATED_SPLIT_TAG, NOISE_PREFIX
from slamperf.tracking.plots import new_figure, save_figure
from slamperf.tracking.select import HEAD_TITLES, Head
from slamperf.tracking.tables import BASELINES

#: metric → (label, the noise figure that bounds it or None); QWK and Spearman are drawn
METRICS: dict[str, tuple[str, str | None]] = {
    "kappa": ("QWK", "qwk"),
    "spearman": ("Spearman ρ", "spearman"),
    "mae": ("macro-MAE", None),
    "accuracy": ("accuracy", "agreement"),
}
DRAWN = ("kappa", "spearman")
CNN = "cnn"
MODELS = (CNN, *BASELINES)
LEVEL = 0.95
RESAMPLES = 10_000
SEED = 0


def bootstrap_mean(
    values: Sequence[float], level: float = LEVEL, resamples: int = RESAMPLES, seed: int = SEED
) -> tuple[float, float, float]:
    """(mean, low, high): the mean and its percentile bootstrap interval at ``level``.

    ``resamples`` resamples of len(values) drawn with replacement (numpy's default_rng(seed),
    so the same values give the same interval); the interval is the (1 ± level)/2 quantiles of
    the resampled means (numpy's linear percentiles), as scipy.stats.bootstrap's
    ``method="percentile"``. One value gives an interval of width 0: it says nothing about
    spread, which is why the evidence grid has several seeds per fold.
    """
    data = np.asarray(values, dtype=np.float64)
    if data.ndim != 1 or not len(data) or not np.isfinite(data).all():
        raise TrackingError(f"bootstrap: need one or more finite values, got {data.tolist()}")
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, len(data), size=(resamples, len(data)))].mean(axis=1)
    tail = (1.0 - level) / 2.0 * 100.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(data.mean()), float(low), float(high)


@dataclass(frozen=True)
class Evidence:
    """The per-run scores and their summary. ``scores``: one row per run × model × head ×
    metric (run_id, model, head, metric, value); ``summary``: one row per model × head ×
    metric (n, mean, low, high); ``ceiling``: ``{head}.{figure}`` → value."""

    scores: pd.DataFrame
    summary: pd.DataFrame
    ceiling: dict[str, float]


def _key(metrics: Mapping[str, float], *names: str) -> float | None:
    """The first of ``names`` the run has (the evaluation's before training's)."""
    return next((float(metrics[n]) for n in names if n in metrics), None)


def collect(client, experiment_id: str, where: Mapping[str, str] | None = None) -> Evidence:
    """Scores of every selected run, their bootstrap summary and the label-noise ceiling.

    A run without the CNN's metric, or with a baseline only some runs have, is refused: the
    models would be summarised over different runs.
    """
    runs = select.finished_summaries(client, experiment_id, where)
    if not runs:
        described = ", ".join(f"{k}={v}" for k, v in (where or {}).items()) or "any tags"
        raise TrackingError(
            f"evidence: no FINISHED run in experiment {experiment_id} with {described}; "
            "train and evaluate the study's grid first"
        )
    rows: list[dict[str, Any]] = []
    ceilings: dict[str, list[float]] = {}
    for run in runs:
        metrics, split = run.metrics, run.tags.get(EVALUATED_SPLIT_TAG, "val")
        for key, logged in metrics.items():
            if key.startswith(NOISE_PREFIX):
                ceilings.setdefault(key.removeprefix(NOISE_PREFIX), []).append(float(logged))
        for model in MODELS:
            stem = f"{split}." if model == CNN else f"baseline.{model}.{split}."
            for head in Head:
                for metric in METRICS:
                    name = f"{stem}{head}.{metric}"
                    value = _key(metrics, f"{EVAL_PREFIX}{name}", name)
                    if value is None and model == CNN:
                        raise TrackingError(
                            f"evidence: run {run.run_id} has no metric {name} "
                            f"(nor {EVAL_PREFIX}{name}); it did not finish training"
                        )
                    if value is not None:
                        rows.append(
                            {
                                "run_id": run.run_id,
                                "model": model,
                                "head": str(head),
                                "metric": metric,
                                "value": value,
                            }
                        )
    scores = pd.DataFrame(rows, columns=["run_id", "model", "head", "metric", "value"])
    summary = []
    for (model_name, head_name, metric_name), group in scores.groupby(
        ["model", "head", "metric"], sort=False
    ):
        if len(group) != len(runs):
            missing = sorted({r.run_id for r in runs} - set(group["run_id"]))
            raise TrackingError(
                f"evidence: {model_name} {head_name}.{metric_name} is in {len(group)} of "
                f"{len(runs)} runs (missing in {', '.join(missing)}); every model needs every run"
            )
        mean, low, high = bootstrap_mean(group["value"].tolist())
        summary.append(
            {
                "model": model_name,
                "head": head_name,
                "metric": metric_name,
                "n": len(group),
                "mean": mean,
                "low": low,
                "high": high,
            }
        )
    ceiling = {k: float(np.mean(v)) for k, v in sorted(ceilings.items())}
    return Evidence(scores, pd.DataFrame(summary), ceiling)


def evidence_figure(evidence: Evidence):
    """QWK and Spearman (rows) per head (columns): each model's mean with its interval, the
    runs as small dots, the label-noise ceiling as a dashed line where the label set has one."""
    summary = evidence.summary.set_index(["model", "head", "metric"])
    models = [m for m in MODELS if m in set(evidence.summary["model"])]
    fig = new_figure(7.0, 5.6)
    axes = fig.subplots(len(DRAWN), len(Head), squeeze=False, sharex=True)
    for row, metric in enumerate(DRAWN):
        label, bound = METRICS[metric]
        for col, head in enumerate(Head):
            ax = axes[row][col]
            for x, model in enumerate(models):
                cells = summary.loc[(model, str(head), metric), ["mean", "low", "high"]]
                mean, low, high = cells.to_numpy(float)
                runs = evidence.scores.query(
                    "model == @model and head == @head.value and metric == @metric"
                )["value"]
                ax.plot(np.full(len(runs), x + 0.18), runs, ".", color="0.6", ms=3)
                ax.errorbar(
                    [x],
                    [mean],
                    yerr=[[mean - low], [high - mean]],
                    fmt="o",
                    color="C0" if model == CNN else "C1",
                    capsize=4,
                    ms=6,
                )
            ceiling = evidence.ceiling.get(f"{head}.{bound}")
            if ceiling is not None:
                ax.axhline(ceiling, color="C3", ls="--", lw=1.2, label="label-noise ceiling")
                ax.legend(fontsize=7, loc="lower right")
            ax.axhline(0.0, color="0.3", lw=0.6)
            ax.set_xticks(range(len(models)), models)
            ax.set_xlim(-0.6, len(models) - 0.4)
            ax.set_title(f"{HEAD_TITLES[head]}: {label}", fontsize=9)
            ax.grid(True, axis="y", alpha=0.3)
    n = int(evidence.summary["n"].max())
    fig.suptitle(f"held-out scores: mean and 95 % bootstrap interval over {n} runs", fontsize=10)
    return fig


def evidence_markdown(evidence: Evidence) -> str:
    """The table: one row per model × head, ``mean [low, high]`` per metric; then the ceiling."""
    by = evidence.summary.set_index(["model", "head", "metric"])
    header = ["model", "head", "n", *(METRICS[m][0] for m in METRICS)]
    lines = ["| " + " | ".join(header) + " |", "|---|---|---:|" + "---:|" * len(METRICS)]
    models = [m for m in MODELS if m in set(evidence.summary["model"])]
    for model in models:
        for head in Head:
            n = cast(int, by.loc[(model, str(head), "kappa"), "n"])  # one cell: a run count
            cells = [model, str(head), str(int(n))]
            for metric in METRICS:
                mean, low, high = by.loc[(model, str(head), metric), ["mean", "low", "high"]]
                cells.append(f"{mean:.3f} [{low:.3f}, {high:.3f}]")
            lines.append("| " + " | ".join(cells) + " |")
    for head in Head:
        cells = ["label-noise ceiling", str(head), ""]
        for metric in METRICS:
            bound = METRICS[metric][1]
            value = evidence.ceiling.get(f"{head}.{bound}") if bound else None
            cells.append("" if value is None or math.isnan(value) else f"{value:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        "\nHeld-out split of each run (loso: the left-out sequence). Mean over folds × seeds, "
        f"[{LEVEL:.0%} percentile bootstrap interval of the mean, {RESAMPLES} resamples]. "
        "QWK: quadratic weighted kappa; macro-MAE in classes (lower is better); t/r: "
        "translational/rotational RPE head. Ceiling: repeat-vs-repeat agreement of the SLAM "
        "labels (QWK, Spearman ρ; exact class agreement under accuracy).\n"
    )
    return "\n".join(lines) + "\n" + note


def write_evidence(evidence: Evidence, out: Path) -> list[Path]:
    """``evidence.png``/``.pdf``, ``evidence.csv`` (the summary, full precision), ``evidence.md``."""
    files = save_figure(evidence_figure(evidence), out / "evidence")
    csv = out / "evidence.csv"
    with atomic_path(csv) as tmp:
        evidence.summary.to_csv(tmp, index=False, float_format="%.10g")
    write_text(out / "evidence.md", evidence_markdown(evidence))
    return [*files, csv, out / "evidence.md"]
