"""Which FINISHED runs each paper figure selects, by tags: one table for both sides.

:mod:`slamperf.tracking.figures` draws each figure from the runs this table selects, and the
workflow (:mod:`slamperf.workflow.args`) reads the same table at Snakemake parse time to list
only the figures a grid can feed, so the two never disagree. Kept free of MLflow and
matplotlib imports, because Snakemake imports it on every parse.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum

from slamperf.tracking.tags import PREFIX


class FigureKind(StrEnum):
    """Which figures a study gets (``figures.kind``; ``slamperf figures --kind``)."""

    #: the paper's Figures 2-6: one run per freezing schedule and loss, as this table says
    PAPER = "paper"
    #: every model per head with bootstrap intervals and the label-noise ceiling, over any
    #: number of runs (folds x seeds; :mod:`slamperf.tracking.evidence`)
    EVIDENCE = "evidence"


FREEZE_TAG = f"{PREFIX}freeze"
LOSS_TAG = f"{PREFIX}loss"
#: ``train.freeze.schedule`` of Experiment 1's frozen baseline (only the new layers train).
FROZEN = "new-only"
#: ``train.freeze.schedule`` of the paper's final configuration (Experiment 3).
FINAL = "+conv5"


@dataclass(frozen=True)
class FigureNeed:
    """The tags a figure's runs must carry.

    ``fixed``: what the figure is (a ``--where`` may not contradict them); ``default``: tags
    a ``--where`` may replace (the loss of Figures 2-4: CE, since Experiments 1-2 come before
    the loss comparison); ``one``: the figure draws exactly one run (else one run per
    ``slamperf.freeze``: the loss curves of Figures 3-4).
    """

    fixed: Mapping[str, str]
    default: Mapping[str, str] = field(default_factory=dict)
    one: bool = True


def figure_needs(final: str = FINAL) -> dict[str, FigureNeed]:
    """The table, with ``final`` as the final configuration's freezing (Figures 5 and 6).

    The paper's final configuration fine-tunes from ``+conv5`` down; a study without
    pretrained weights trains every layer (``all``, see :mod:`slamperf.train.freezing`), so
    its final configuration is that schedule instead.
    """
    return {
        "fig2": FigureNeed({FREEZE_TAG: FROZEN}, {LOSS_TAG: "ce"}),
        "fig3": FigureNeed({}, {LOSS_TAG: "ce"}, one=False),
        "fig4": FigureNeed({}, {LOSS_TAG: "ce"}, one=False),
        "fig5": FigureNeed({FREEZE_TAG: final, LOSS_TAG: "emd2"}),
        "fig6": FigureNeed({FREEZE_TAG: final, LOSS_TAG: "ce"}),
    }


FIGURE_NEEDS: dict[str, FigureNeed] = figure_needs()
