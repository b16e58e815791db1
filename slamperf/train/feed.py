"""Feeding the training device: batch order, loader settings, transfer, and a step meter.

Batches stay uint8 (a quarter of float32's bytes) until they are on the device; the float
conversion, augmentation (:mod:`slamperf.train.augment`) and normalisation (inside
:class:`slamperf.train.model.StereoNet`) then run on whole batches there. On CUDA,
:class:`Feed` switches on pinned host memory with non-blocking copies (the next batch's
transfer overlaps the current step), channels_last (the layout tensor cores want) and mixed
precision; with loader workers they persist across epochs, which is why the batch order is
a sampler object re-pointed per epoch (:meth:`EpochBatches.set_epoch`) rather than a new
DataLoader per epoch. :class:`StepMeter` splits steps into data wait and compute for
``slamperf train --profile-steps N``.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
from torch.utils.data import DataLoader, Dataset, Sampler

ModuleT = TypeVar("ModuleT", bound=torch.nn.Module)

#: what SLURM sends before a time limit or preemption; the training loop checkpoints on them
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)


def seed_for(*parts: int) -> int:
    """A 63-bit seed from integers, stable across runs and platforms."""
    value = 0
    for p in parts:
        value = (value * 1_000_003 + int(p) + 1) % (2**63 - 1)
    return value


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The shuffled batches of ``epoch``: a function of (seed, epoch) only."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed_for(seed, epoch)))
    return [order[i : i + batch_size].tolist() for i in range(0, n, batch_size)]


class EpochBatches(Sampler[list[int]]):
    """Batch sampler: shuffled batches of the epoch set last, from a start step on.

    Unshuffled (evaluation) it yields 0..n-1 in order. The loader iterates the sampler in
    the main process, so re-pointing it between epochs works with persistent workers too.
    """

    def __init__(self, n: int, batch_size: int, seed: int, shuffle: bool = True) -> None:
        self.n, self.batch_size, self.seed, self.shuffle = n, batch_size, seed, shuffle
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    @property
    def total(self) -> int:
        """Batches in a whole epoch (what a progress bar counts to)."""
        return -(-self.n // self.batch_size)

    def _batches(self) -> list[list[int]]:
        if self.shuffle:
            return epoch_batches(self.n, self.batch_size, self.seed, self.epoch)
        starts = range(0, self.n, self.batch_size)
        return [list(range(i, min(i + self.batch_size, self.n))) for i in starts]

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self._batches()[self.start :])

    def __len__(self) -> int:
        return self.total - self.start


def ignore_stop_signals(_worker_id: int) -> None:
    """Loader-worker init: leave stop signals to the training process.

    SLURM signals every process of a job step, workers included; a worker killed by SIGTERM
    makes the DataLoader raise in the main process instead of letting it checkpoint. Workers
    still end when the loader shuts them down or their parent dies.
    """
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)


@dataclass(frozen=True)
class Feed:
    """How batches reach ``device``; build it with :meth:`for_device` so CUDA gets it all."""

    device: torch.device
    workers: int
    pin_memory: bool
    non_blocking: bool
    channels_last: bool
    amp: bool

    @classmethod
    def for_device(cls, device: torch.device, workers: int, amp: bool) -> Feed:
        """Everything on for CUDA (amp if asked); off on CPU, where exact results matter more."""
        cuda = device.type == "cuda"
        return cls(
            device,
            workers,
            pin_memory=cuda,
            non_blocking=cuda,
            channels_last=cuda,
            amp=cuda and amp,
        )

    @property
    def persistent_workers(self) -> bool:
        return self.workers > 0

    def loader(
        self, dataset: Dataset, batches: EpochBatches, seed: int, persistent: bool = True
    ) -> DataLoader:
        """A DataLoader over ``batches``; ``persistent=False`` for a loader used only once."""
        # An explicit generator keeps the DataLoader from drawing on the global RNG (dropout's).
        return DataLoader(
            dataset,
            batch_sampler=batches,
            num_workers=self.workers,
            pin_memory=self.pin_memory,
            persistent_workers=persistent and self.persistent_workers,
            worker_init_fn=ignore_stop_signals if self.workers else None,
            generator=torch.Generator().manual_seed(seed),
        )

    def batch(self, pair: torch.Tensor) -> torch.Tensor:
        """(B, 2, H, W) uint8 on the host -> float32 in [0, 255] on the device."""
        out = pair.to(self.device, non_blocking=self.non_blocking).float()
        if self.channels_last:
            out = out.contiguous(memory_format=torch.channels_last)
        return out

    def to(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor.to(self.device, non_blocking=self.non_blocking)

    def model(self, model: ModuleT) -> ModuleT:
        """Move ``model`` to the device (its weights channels_last on CUDA)."""
        model = model.to(self.device)
        return model.to(memory_format=torch.channels_last) if self.channels_last else model


@dataclass(frozen=True)
class StepProfile:
    """Timings of ``steps`` training steps (after ``warmup`` untimed ones), seconds."""

    device: str
    steps: int
    warmup: int
    samples: int
    data_wait_s: float
    compute_s: float
    gpu_peak_memory_mb: float | None

    def as_dict(self) -> dict[str, Any]:
        total = self.data_wait_s + self.compute_s
        return {
            "device": self.device,
            "steps": self.steps,
            "warmup": self.warmup,
            "samples": self.samples,
            "data_wait_s": self.data_wait_s,
            "compute_s": self.compute_s,
            "step_s": total / self.steps,
            "samples_per_s": self.samples / total,
            "data_wait_share": self.data_wait_s / total,
            "compute_share": self.compute_s / total,
            "gpu_peak_memory_mb": self.gpu_peak_memory_mb,
        }


class StepMeter:
    """Data wait = from the end of the previous step until the batch is on the device;
    compute = from then until the optimiser step is done. On CUDA the clock is read after
    synchronising, or queued kernels would be billed to whichever phase waits for them.
    """

    def __init__(self, device: torch.device, steps: int, warmup: int = 1) -> None:
        if steps < 1 or warmup < 0:
            raise ValueError(f"steps {steps} must be >= 1 and warmup {warmup} >= 0")
        self.device, self.steps, self.warmup = device, steps, warmup
        self.seen = self.samples = 0
        self.data_wait_s = self.compute_s = 0.0
        self._mark = self._ready = 0.0
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def begin(self) -> None:
        """Before asking the loader for the first batch of an epoch."""
        self._mark = self._now()

    def data_ready(self) -> None:
        self._ready = self._now()

    def step_done(self, batch_size: int) -> None:
        now = self._now()
        if self.seen >= self.warmup:
            self.data_wait_s += self._ready - self._mark
            self.compute_s += now - self._ready
            self.samples += batch_size
        self.seen += 1
        self._mark = now

    @property
    def full(self) -> bool:
        return self.seen >= self.warmup + self.steps

    def profile(self) -> StepProfile:
        cuda = self.device.type == "cuda"
        peak = torch.cuda.max_memory_allocated(self.device) / 2**20 if cuda else None
        name = torch.cuda.get_device_name(self.device) if cuda else "cpu"
        return StepProfile(
            name,
            self.seen - self.warmup,
            self.warmup,
            self.samples,
            self.data_wait_s,
            self.compute_s,
            peak,
        )
