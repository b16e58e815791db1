"""Rebuild the paper's figures from MLflow alone.

Runs are selected by what each figure shows (tags ``slamperf.freeze``/``slamperf.loss``,
see :mod:`slamperf.tracking.select`), not by experiment group, so one grid point can feed
several figures:

- Figure 2: aggregated probability matrices (translation, rotation) of Experiment 1's frozen
  baseline: ``freeze=new-only``, trained with CE (Experiments 1-2 come before the loss
  choice of Experiment 3); ``--where slamperf.loss=emd2`` shows the EMD² one instead.
- Figures 3 and 4: training and validation loss (``train.loss``, ``val.loss``) per epoch,
  one line per freezing configuration (every ``slamperf.freeze`` found), CE runs by default
  (``--where slamperf.loss=emd2`` for the EMD² ones; losses of different kinds are not
  comparable on one axis).
- Figures 5 and 6: aggregated probability matrices of the final configuration
  (``freeze=+conv5``) trained with EMD² (``loss=emd2``) and with CE (``loss=ce``).

A ``where`` tag may choose a default (the loss of Figures 2-4) but not contradict what a
figure is (the freeze of Figures 2, 5, 6, the loss of 5 and 6): that is refused.

Aggregated probability matrix: row i = true class i, column j = mean predicted probability
of class j over the frames of class i (the ``{split}.{head}.aggregated_probs`` the training
logs, K×K). Each figure is written as ``figN.png`` and ``figN.pdf``; the numbers behind all
figures go to ``figures.json`` so they can be checked against the store.

A study with more than one input × SLAM backend (:class:`~slamperf.tracking.select.Group`:
tags ``slamperf.input``, a run without it stereo, and ``slamperf.slam_backend``) gets every
figure once per group, ``figN-{group}.png``/``.pdf`` (e.g. ``fig2-lidar-kiss_icp``), its title
naming the group and its data under the same key in ``figures.json``: a lidar and a stereo
run of one freezing schedule are two models, and a curve or matrix mixing them would show
neither. A study of one group keeps ``figN`` and its titles.

``kind=evidence`` (:class:`~slamperf.tracking.needs.FigureKind`) builds instead the evidence
figure and table of :mod:`slamperf.tracking.evidence` (every model with bootstrap intervals
over folds × seeds, and the label-noise ceiling), which need no run per freezing schedule.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.ticker import MaxNLocator

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.atomic import write_text
from slamperf.errors import TrackingError
from slamperf.tracking import evidence as evidence_
from slamperf.tracking import select
from slamperf.tracking.needs import (
    FINAL,
    FREEZE_TAG,
    LOSS_TAG,
    FigureKind,
    FigureNeed,
    figure_needs,
)
from slamperf.tracking.plots import draw_matrix, new_figure, save_figure
from slamperf.tracking.select import HEAD_TITLES, Head, Loss
from slamperf.tracking.store import experiment_id
from slamperf.tracking.tables import results_table, write_results_table


@dataclass
class FigureSet:
    """What :func:`build_figures` wrote: the data behind each figure and the files."""

    data: dict[str, Any] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)


def _matrices_figure(client, exp_id: str, sel: Selection, tags: dict[str, str], label: str):
    split = sel.split
    run = select.one_run(client, exp_id, tags, label, sel.group)
    matrices = {
        head.value: select.final_matrix(client, run, f"{split}.{head}.aggregated_probs", label)
        for head in Head
    }
    fig = new_figure(7.0, 3.3)
    axes = fig.subplots(1, 2)
    for ax, head in zip(axes, Head, strict=True):
        draw_matrix(ax, matrices[head.value], HEAD_TITLES[head], vmax=1.0)
    fig.suptitle(label)
    data = {"run_id": run.info.run_id, "matrices": {k: v.tolist() for k, v in matrices.items()}}
    return fig, data


@dataclass(frozen=True)
class Selection:
    """What every figure shares: the matrices' split, extra tags all its runs must have, and
    the final configuration's freezing schedule (Figures 5-6; ``all`` without pretraining), and
    the group drawn."""

    split: str = "val"
    where: Mapping[str, str] = field(default_factory=dict)
    final: str = FINAL
    #: only this input × backend's runs, named in every title; None: the study has one
    group: select.Group | None = None

    def titled(self, label: str) -> str:
        """``label``, with ``[lidar, kiss_icp]`` after it when drawing one group of several."""
        return f"{label} [{self.group.label}]" if self.group else label

    def need(self, name: str) -> FigureNeed:
        """The tags figure ``name`` selects its runs by (:mod:`slamperf.tracking.needs`)."""
        return figure_needs(self.final)[name]

    def tags(
        self, label: str, fixed: Mapping[str, str], default: Mapping[str, str] | None = None
    ) -> dict[str, str]:
        """``fixed`` (what the figure is) + ``where`` + ``default`` (``where`` may override).

        A ``where`` tag that contradicts ``fixed`` is refused: it would silently draw another
        figure under this one's title.
        """
        for key, value in fixed.items():
            if key in self.where and self.where[key] != value:
                raise TrackingError(
                    f"{label}: --where {key}={self.where[key]} contradicts this figure's "
                    f"{key}={value}; leave it out or build the other figures with --only"
                )
        return {**(default or {}), **self.where, **fixed}


def figure2(client, exp_id: str, sel: Selection):
    """Experiment 1, frozen baseline: aggregated probabilities per RPE component."""
    label = sel.titled(f"Figure 2: frozen baseline ({sel.split})")
    need = sel.need("fig2")
    tags = sel.tags(label, need.fixed, need.default)
    return _matrices_figure(client, exp_id, sel, tags, label)


def _loss_figure(client, exp_id: str, sel: Selection, split: str, number: int):
    label = sel.titled(f"Figure {number}: {'training' if split == 'train' else 'validation'} loss")
    need = sel.need(f"fig{number}")
    tags = sel.tags(label, need.fixed, need.default)
    described = ", ".join(f"{k}={v}" for k, v in tags.items())
    runs = select.finished_runs(client, exp_id, tags, sel.group)
    if not runs:
        raise TrackingError(
            f"{label}: no FINISHED run in experiment {exp_id} with {described}; "
            "run the freezing configurations of the grid first"
        )
    curves: dict[str, dict[str, Any]] = {}
    for run in runs:
        freeze = run.data.tags.get(FREEZE_TAG)
        if not freeze:
            raise TrackingError(f"{label}: run {run.info.run_id} has no tag {FREEZE_TAG}")
        if freeze in curves:
            raise TrackingError(
                f"{label}: two FINISHED runs with {FREEZE_TAG}={freeze}, {described} "
                f"({curves[freeze]['run_id']}, {run.info.run_id}); expected one per freezing "
                "configuration — narrow the selection, e.g. --where slamperf.split=random"
            )
        steps, values = select.history(client, run, f"{split}.loss", label)
        curves[freeze] = {
            "run_id": run.info.run_id,
            "epochs": steps.tolist(),
            "loss": values.tolist(),
        }
    fig = new_figure(5.0, 3.4)
    ax = fig.add_subplot()
    for freeze in sorted(curves):
        ax.plot(curves[freeze]["epochs"], curves[freeze]["loss"], marker="o", ms=4, label=freeze)
    _epoch_axis(ax, [e for c in curves.values() for e in c["epochs"]])
    ax.set_ylabel(f"{split}.loss ({tags[LOSS_TAG]})")
    ax.set_title(label)
    ax.grid(True, alpha=0.3)
    ax.legend(title="freezing", fontsize=7)
    return fig, {"loss": tags[LOSS_TAG], "curves": {k: curves[k] for k in sorted(curves)}}


def _epoch_axis(ax, epochs: list[int]) -> None:
    """Integer epoch ticks, half an epoch of margin each side (one epoch reads as one tick).

    Epochs are MLflow's steps, 0 = the first epoch.
    """
    first, last = min(epochs), max(epochs)
    ax.set_xlim(first - 0.5, last + 0.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))
    ax.set_xlabel("epoch (0 = first)")


def _final_figure(client, exp_id: str, sel: Selection, number: int):
    need = sel.need(f"fig{number}")
    name = "EMD²" if need.fixed[LOSS_TAG] == Loss.EMD2 else "CE"
    label = sel.titled(f"Figure {number}: final configuration ({sel.final}), {name} ({sel.split})")
    tags = sel.tags(label, need.fixed, need.default)
    return _matrices_figure(client, exp_id, sel, tags, label)


FIGURES: dict[str, Callable[[Any, str, Selection], tuple[Any, dict]]] = {
    "fig2": figure2,
    "fig3": lambda c, e, s: _loss_figure(c, e, s, "train", 3),
    "fig4": lambda c, e, s: _loss_figure(c, e, s, "val", 4),
    "fig5": lambda c, e, s: _final_figure(c, e, s, 5),
    "fig6": lambda c, e, s: _final_figure(c, e, s, 6),
}


def build_figures(
    uri: str,
    experiment: str,
    out: Path,
    *,
    split: str = "val",
    only: list[str] | None = None,
    where: Mapping[str, str] | None = None,
    final: str = FINAL,
    kind: FigureKind = FigureKind.PAPER,
    noise: Mapping[str, Path] | None = None,
) -> FigureSet:
    """Write the figures (``only`` a subset of :data:`FIGURES`) and the results table to ``out``.

    ``split``: whose matrices Figures 2, 5 and 6 show (``val`` by default). ``where``: tags
    every figure's runs must also have (the results table lists all runs). ``final``: the
    freezing schedule of the final configuration that Figures 5 and 6 show. Every figure
    needs its runs: a missing or ambiguous run raises :class:`TrackingError` before anything
    of that figure is written; with several input × backend groups each figure is drawn per
    group (see the module docstring). ``kind=evidence``: the evidence figure and table of the runs
    with the ``where`` tags instead (``only``, ``split`` and ``final`` are the paper's), and
    with ``noise`` (backend → ``noise.json``) the ceilings of label sets no run trained on.
    """
    from mlflow import MlflowClient

    kind = FigureKind(kind)
    if kind is FigureKind.EVIDENCE and only:
        raise TrackingError(
            "figures: --only chooses among the paper's figures, not --kind evidence"
        )
    if kind is not FigureKind.EVIDENCE and noise:
        raise TrackingError("figures: --noise adds label sets' ceilings to --kind evidence only")
    names = only or list(FIGURES)
    unknown = sorted(set(names) - set(FIGURES))
    if unknown:
        raise TrackingError(f"figures: unknown {unknown}; expected some of {sorted(FIGURES)}")
    client = MlflowClient(tracking_uri=uri)
    exp_id = experiment_id(uri, experiment)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = FigureSet()
    if kind is FigureKind.EVIDENCE:
        found = evidence_.collect(client, exp_id, dict(where or {}))
        found = evidence_.with_label_sets(found, dict(noise or {}))
        result.files += evidence_.write_evidence(found, out)
        result.data["evidence"] = {
            "summary": found.summary.to_dict(orient="records"),
            "ceiling": [
                {"input": g.input, "backend": g.backend, **found.ceiling[g]}
                for g in found.groups
                if found.ceiling.get(g)  # label sets with repeats only
            ],
            "label_sets": found.label_sets,
        }
    else:
        where = dict(where or {})
        runs = select.finished_summaries(client, exp_id, where)
        groups = sorted({select.Group.of(r.tags) for r in runs})
        drawn = [(None, "")] if len(groups) < 2 else [(g, f"-{g.slug}") for g in groups]
        for group, suffix in drawn:
            sel = Selection(split, where, final, group)
            for name in names:
                fig, data = FIGURES[name](client, exp_id, sel)
                result.files += save_figure(fig, out / f"{name}{suffix}")
                result.data[f"{name}{suffix}"] = data
    table = results_table(client, exp_id)
    result.files += write_results_table(table, out / "results")
    write_text(out / "figures.json", json.dumps(result.data, indent=1, sort_keys=True) + "\n")
    result.files.append(out / "figures.json")
    return result
