"""What :mod:`slamperf.train.train` passes between its steps: a fixed :class:`Run`, a changing
:class:`TrainState`.

As in torchvision's reference script, ``train_one_epoch``, ``evaluate`` and the checkpoint
functions each take what they need; these two objects keep that to a couple of arguments
instead of a dozen loose ones. :class:`TrainState` is exactly what a checkpoint restores
(:func:`slamperf.train.checkpoint.save_state` / :func:`~slamperf.train.checkpoint.restore_state`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from slamperf.train.config import TrainConfig
from slamperf.train.data import Splits, TrainDataset
from slamperf.train.feed import Feed
from slamperf.train.model import StereoNet
from slamperf.train.targets import Targets

CHECKPOINT = "checkpoint.pt"


def clock() -> tuple[float, float]:
    """(CPU seconds of this process, wall seconds): what a run's ``time`` adds up."""
    return time.process_time(), time.perf_counter()


@dataclass(frozen=True)
class Run:
    """What stays fixed while a run trains: its config, directory, data, device feed, targets."""

    cfg: TrainConfig
    run_dir: Path
    splits: Splits
    datasets: Mapping[str, TrainDataset]
    feed: Feed
    targets: Targets

    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / CHECKPOINT


@dataclass
class TrainState:
    """What changes while a run trains; a checkpoint holds it (plus RNG, config, identity).

    ``epoch`` is the epoch in progress and ``step`` the batches of it already done (0: not
    started). ``running`` = [sum of batch loss x batch size, samples] of that epoch so far,
    so a stopped epoch's running loss survives a requeue; ``spent`` = [CPU s, wall s] of
    the processes before this one, ``started`` this process's :func:`clock` when it began.
    """

    model: StereoNet
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    scaler: torch.amp.GradScaler
    epoch: int = 0
    step: int = 0
    running: list[float] = field(default_factory=lambda: [0.0, 0.0])
    spent: list[float] = field(default_factory=lambda: [0.0, 0.0])
    started: tuple[float, float] = field(default_factory=clock)

    def elapsed(self) -> list[float]:
        """[CPU s, wall s] of the whole run so far, earlier processes included."""
        now = clock()
        return [now[i] - self.started[i] + self.spent[i] for i in range(2)]
