"""The evidence figure and table: every model on the held-out data, with intervals and a ceiling.

Built from MLflow (``slamperf figures --kind evidence``, ``figures.kind: evidence`` in a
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

The other label sets of the study (``slam.backends`` beyond the one the grid trains on, each
run ``slam.repeats`` times: KISS-ICP's and ORB-SLAM2's beside ORB-SLAM3's) train no model, so
no run logs their ceiling; given their ``noise.json`` (``--noise BACKEND=FILE``, the
workflow passes every such backend's), :func:`with_label_sets` adds their repeat-vs-repeat
ceilings, which the table lists after the runs' own (``label-noise ceiling, BACKEND labels``)
and ``figures.json`` holds under ``label_sets``; the figure's dashed line stays the ceiling of
the labels its models learned.

Runs of different inputs or SLAM backends (:class:`~slamperf.tracking.select.Group`: tags
``slamperf.input``, untagged = stereo, and ``slamperf.slam_backend``) are never pooled: a lidar
and a camera CNN are two models, and two backends' labels two label sets. Every row of the
summary carries its group (``input``, ``backend``), each group's models are summarised over
that group's runs and its ceiling over the same runs; the figure draws the groups side by
side and the table gets ``input`` and ``backend`` columns, as the results table does, when
the study has more than one group (a study of one keeps the table it had).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from slamperf.atomic import atomic_path, write_text
from slamperf.errors import TrackingError
from slamperf.label.noise import noise_ceiling, read_noise
from slamperf.tracking import select
from slamperf.tracking.observer import EVAL_PREFIX, EVALUATED_SPLIT_TAG, NOISE_PREFIX
from slamperf.tracking.plots import new_figure, save_figure
from slamperf.tracking.select import HEAD_TITLES, Group, Head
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
    """The per-run scores and their summary, per :class:`Group` (``groups``, sorted).
    ``scores``: one row per run × model × head × metric (run_id, input, backend, model, head,
    metric, value); ``summary``: one row per group × model × head × metric (input, backend,
    model, head, metric, n, mean, low, high); ``ceiling``: group → ``{head}.{figure}`` → value
    (empty for a group whose runs have no label-noise figures); ``label_sets``: the ceilings of
    the study's other label sets."""

    groups: tuple[Group, ...]
    scores: pd.DataFrame
    summary: pd.DataFrame
    ceiling: dict[Group, dict[str, float]]
    #: backend → ``{head}.{figure}`` of a label set no run trained on (:func:`with_label_sets`)
    label_sets: dict[str, dict[str, float]] = field(default_factory=dict)

    def models(self, group: Group) -> list[str]:
        """The models ``group``'s runs have, in :data:`MODELS` order."""
        mine = self.summary[_in(self.summary, group)]
        return [m for m in MODELS if m in set(mine["model"])]

    def cell(self, group: Group, model: str, head: str, metric: str) -> pd.Series:
        """The summary row (n, mean, low, high, ...) of one group × model × head × metric."""
        s = self.summary
        row = s[
            _in(s, group) & (s["model"] == model) & (s["head"] == head) & (s["metric"] == metric)
        ]
        return row.iloc[0]


def _in(frame: pd.DataFrame, group: Group) -> pd.Series:
    """Rows of ``frame`` (with ``input`` and ``backend`` columns) that belong to ``group``."""
    return (frame["input"] == group.input) & (frame["backend"] == group.backend)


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
    ceilings: dict[Group, dict[str, list[float]]] = {}
    members: dict[Group, set[str]] = {}
    for run in runs:
        metrics, split = run.metrics, run.tags.get(EVALUATED_SPLIT_TAG, "val")
        group = Group.of(run.tags)
        members.setdefault(group, set()).add(run.run_id)
        mine = ceilings.setdefault(group, {})
        for key, logged in metrics.items():
            if key.startswith(NOISE_PREFIX):
                mine.setdefault(key.removeprefix(NOISE_PREFIX), []).append(float(logged))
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
                                "input": group.input,
                                "backend": group.backend,
                                "model": model,
                                "head": str(head),
                                "metric": metric,
                                "value": value,
                            }
                        )
    keys = ["input", "backend", "model", "head", "metric"]
    scores = pd.DataFrame(rows, columns=["run_id", *keys, "value"])
    summary = []
    for (input_, backend, model_name, head_name, metric_name), part in scores.groupby(
        keys, sort=False
    ):
        group = Group(str(input_), str(backend))
        if len(part) != len(members[group]):
            missing = sorted(members[group] - set(part["run_id"]))
            raise TrackingError(
                f"evidence: {model_name} {head_name}.{metric_name} is in {len(part)} of the "
                f"{len(members[group])} runs of {group.label} (missing in {', '.join(missing)}); "
                "every model needs every run of its input and backend"
            )
        mean, low, high = bootstrap_mean(part["value"].tolist())
        summary.append(
            {
                "input": input_,
                "backend": backend,
                "model": model_name,
                "head": head_name,
                "metric": metric_name,
                "n": len(part),
                "mean": mean,
                "low": low,
                "high": high,
            }
        )
    ceiling = {
        group: {k: float(np.mean(v)) for k, v in sorted(figures.items())}
        for group, figures in ceilings.items()
    }
    return Evidence(tuple(sorted(members)), scores, pd.DataFrame(summary), ceiling)


def with_label_sets(evidence: Evidence, reports: Mapping[str, Path]) -> Evidence:
    """``evidence`` with the ceilings of other label sets: backend → its ``noise.json``
    (:func:`slamperf.label.noise.read_noise`; a file that is not one is refused, naming it)."""
    ceilings = {backend: noise_ceiling(read_noise(path)) for backend, path in reports.items()}
    return replace(evidence, label_sets={**evidence.label_sets, **ceilings})


def _slots(evidence: Evidence) -> list[tuple[Group, str, str]]:
    """(group, model, label) of each x position / table block: the groups in order, each
    group's models; labels name the group only when there are several, one part a line (a
    slot is ~0.9 inch wide: ``lidar, kiss-icp`` on one line runs into its neighbours)."""
    several = len(evidence.groups) > 1
    return [
        (group, model, "\n".join((model, *group.label.split(", "))) if several else model)
        for group in evidence.groups
        for model in evidence.models(group)
    ]


def evidence_figure(evidence: Evidence):
    """QWK and Spearman (rows) per head (columns): each model's mean with its interval, the
    runs as small dots, the label-noise ceiling as a dashed line where the label set has one
    (with several groups: one segment over each group's models)."""
    slots = _slots(evidence)
    fig = new_figure(max(7.0, 0.9 * len(slots) + 2.0), 5.6)
    axes = fig.subplots(len(DRAWN), len(Head), squeeze=False, sharex=True)
    scores = evidence.scores
    for row, metric in enumerate(DRAWN):
        label, bound = METRICS[metric]
        for col, head in enumerate(Head):
            ax = axes[row][col]
            for x, (group, model, _) in enumerate(slots):
                cell = evidence.cell(group, model, str(head), metric)
                mean, low, high = (float(cell[k]) for k in ("mean", "low", "high"))
                runs = scores[
                    _in(scores, group)
                    & (scores["model"] == model)
                    & (scores["head"] == str(head))
                    & (scores["metric"] == metric)
                ]["value"]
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
            drawn_ceiling = False
            for group in evidence.groups:
                ceiling = evidence.ceiling.get(group, {}).get(f"{head}.{bound}")
                xs = [x for x, (g, _, _) in enumerate(slots) if g == group]
                if ceiling is None or not xs:
                    continue
                ax.hlines(ceiling, xs[0] - 0.4, xs[-1] + 0.4, color="C3", ls="--", lw=1.2,
                          label=None if drawn_ceiling else "label-noise ceiling")  # fmt: skip
                drawn_ceiling = True
            if drawn_ceiling:
                ax.legend(fontsize=7, loc="lower right")
            ax.axhline(0.0, color="0.3", lw=0.6)
            ax.set_xticks(range(len(slots)), [tick for _, _, tick in slots], fontsize=7)
            ax.set_xlim(-0.6, len(slots) - 0.4)
            ax.set_title(f"{HEAD_TITLES[head]}: {label}", fontsize=9)
            ax.grid(True, axis="y", alpha=0.3)
    n = int(evidence.summary["n"].max())
    over = f"{n} runs" + (" per input and backend" if len(evidence.groups) > 1 else "")
    fig.suptitle(f"held-out scores: mean and 95 % bootstrap interval over {over}", fontsize=10)
    return fig


def evidence_markdown(evidence: Evidence) -> str:
    """The table: one row per model × head, ``mean [low, high]`` per metric; then the ceiling.
    With several groups: ``input`` and ``backend`` columns, one block of rows per group."""
    several = len(evidence.groups) > 1
    names = ["model", *(["input", "backend"] if several else []), "head", "n"]
    header = [*names, *(METRICS[m][0] for m in METRICS)]
    align = "|---" * (len(names) - 1) + "|---:|" + "---:|" * len(METRICS)
    lines = ["| " + " | ".join(header) + " |", align]

    def ids(model: str, group: Group, head: Head) -> list[str]:
        return [model, *([group.input, group.backend] if several else []), str(head)]

    for group in evidence.groups:
        for model in evidence.models(group):
            for head in Head:
                cell = evidence.cell(group, model, str(head), "kappa")
                cells = [*ids(model, group, head), str(int(cell["n"]))]
                for metric in METRICS:
                    row = evidence.cell(group, model, str(head), metric)
                    cells.append(f"{row['mean']:.3f} [{row['low']:.3f}, {row['high']:.3f}]")
                lines.append("| " + " | ".join(cells) + " |")
    ceilings = [  # a group without repeats has no ceiling: no row of blanks
        (ids("label-noise ceiling", group, head), evidence.ceiling[group], head)
        for group in evidence.groups
        if evidence.ceiling.get(group)
        for head in Head
    ]
    ceilings += [
        (
            [
                f"label-noise ceiling, {backend} labels",
                *(["", backend] if several else []),
                str(head),
            ],
            ceiling,
            head,
        )  # fmt: skip
        for backend, ceiling in evidence.label_sets.items()
        for head in Head
    ]
    for row_ids, ceiling, head in ceilings:
        cells = [*row_ids, ""]
        for metric in METRICS:
            bound = METRICS[metric][1]
            value = ceiling.get(f"{head}.{bound}") if bound else None
            cells.append("" if value is None or math.isnan(value) else f"{value:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        "\nHeld-out split of each run (loso: the left-out sequence). Mean over folds × seeds, "
        f"[{LEVEL:.0%} percentile bootstrap interval of the mean, {RESAMPLES} resamples]. "
        "QWK: quadratic weighted kappa; macro-MAE in classes (lower is better); t/r: "
        "translational/rotational RPE head."
    )
    note += (
        " Ceiling: repeat-vs-repeat agreement of the SLAM labels (QWK, Spearman ρ; exact class "
        "agreement under accuracy).\n"
        if ceilings
        else " No ceiling: no label set here has repeated SLAM runs (slam.repeats > 1).\n"
    )
    if evidence.label_sets:
        note += (
            f"{', '.join(evidence.label_sets)} labels: the ceilings of the study's other SLAM "
            "backends' repeats (their label noise reports); no model here trained on them.\n"
        )
    if several:
        note += (
            "Each input × SLAM backend is summarised over its own runs (never pooled): a lidar "
            "and a camera model are two models, two backends' labels two label sets.\n"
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
