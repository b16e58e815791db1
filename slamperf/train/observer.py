"""The training <-> tracking contract (docs/design.md): what a run reports, and when.

Training reports to :class:`TrainingObserver` s, the evaluation of a finished run
(``slamperf evaluate``) to :class:`EvaluationObserver` s; one MLflow class implements both.

``slamperf.train.train.train`` calls every observer it is given; the MLflow implementation
lives in ``slamperf.tracking.observer.MlflowObserver``. Metric names are
``{split}.{head}.{metric}`` (split train|val, head t|r) and ``{split}.loss``; matrices are
``{split}.{head}.confusion`` and ``{split}.{head}.aggregated_probs`` (K x K nested lists).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch


@runtime_checkable
class TrainingObserver(Protocol):
    def on_start(self, config: Mapping[str, Any], run_dir: Path) -> None:
        """Before the first epoch (also on resume).

        ``config``: the study config given to ``train`` (or ``{"train": section}``) with the
        train section validated and its defaults filled in; stable across resumes.
        """

    def on_epoch_end(
        self,
        epoch: int,
        metrics: Mapping[str, float],
        matrices: Mapping[str, list[list[float]]],
    ) -> None:
        """After epoch ``epoch`` (0-based) has been evaluated and checkpointed.

        On resume also once for every epoch a previous attempt finished (from
        ``history.jsonl``, before the next epoch trains), since that attempt may have ended
        before its observers heard of its last epoch: an observer must ignore an epoch it
        already has. A replayed epoch's ``matrices`` are empty for a history written before
        they were kept there.
        """

    def on_end(
        self, result: Mapping[str, Any], model: torch.nn.Module, input_example: np.ndarray | None
    ) -> None:
        """After result.json is written; ``input_example``: one input of the model's kind
        ((1, 2, H, W) uint8 stereo pair, or the range image), None for a fused model's two."""


@runtime_checkable
class EvaluationObserver(Protocol):
    def on_evaluation(self, record: Mapping[str, Any], files: Sequence[Path]) -> None:
        """After ``evaluation.json`` is written.

        ``record``: its content (flat ``{split}.{head}.{metric}`` and ``baseline.*`` keys,
        ``matrices``, ``split``, ``epochs``, ...); ``files``: the plots and the JSON.
        """
