"""Feeding the training device: loader options, batch transfer, and a step profiler.

The GPU path keeps everything uint8 until it is on the device: pinned host memory and
non-blocking copies let the next batch's transfer overlap the current step, persistent
workers keep their cache memory maps open across epochs, channels_last and automatic
mixed precision speed up the convolutions. :func:`profile_steps` times ``N`` training steps
and splits each into *data wait* (from the end of the previous step until the batch is on
the device) and *compute* (forward, backward, optimiser step, synchronised), which is what
``--profile-steps N`` reports.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset

from slamperf.learn.config import LossKind
from slamperf.learn.losses import total_loss


@dataclass(frozen=True)
class PipelineOptions:
    """Input-pipeline switches; pin_memory and amp only take effect on CUDA."""

    workers: int = 2
    pin_memory: bool = True
    non_blocking: bool = True
    channels_last: bool = True
    amp: bool = True
    persistent_workers: bool = True
    prefetch_factor: int = 4


def make_loader(
    dataset: Dataset, batch_size: int, options: PipelineOptions, device: torch.device, seed: int = 0
) -> DataLoader:
    """Shuffled, full batches (a short last batch would distort per-step timings)."""
    workers = options.workers
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        drop_last=True,
        num_workers=workers,
        pin_memory=options.pin_memory and device.type == "cuda",
        persistent_workers=options.persistent_workers and workers > 0,
        prefetch_factor=options.prefetch_factor if workers > 0 else None,
        generator=torch.Generator().manual_seed(seed),
    )


def device_batch(
    pair: torch.Tensor, device: torch.device, options: PipelineOptions
) -> torch.Tensor:
    """(B, 2, H, W) uint8 on the host -> float32 in [0, 255] on ``device``.

    The copy moves uint8 (a quarter of float32's bytes); the conversion runs on the device.
    Augmentation (:func:`slamperf.learn.augment.augment`) and the model's own normalisation
    then work on the whole batch there.
    """
    out = pair.to(device, non_blocking=options.non_blocking).float()
    if options.channels_last:
        out = out.contiguous(memory_format=torch.channels_last)
    return out


def prepare_model(model: torch.nn.Module, device: torch.device, options: PipelineOptions):
    """Move ``model`` to ``device`` (channels_last weights when asked)."""
    model = model.to(device)
    if options.channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model


@dataclass(frozen=True)
class StepProfile:
    """Timings of ``steps`` training steps of ``batch_size`` samples (warm-up excluded)."""

    steps: int
    batch_size: int
    data_wait_s: float
    compute_s: float
    gpu_peak_memory_mb: float | None

    @property
    def step_s(self) -> float:
        return (self.data_wait_s + self.compute_s) / self.steps

    @property
    def samples_per_s(self) -> float:
        return self.steps * self.batch_size / (self.data_wait_s + self.compute_s)

    @property
    def data_wait_share(self) -> float:
        return self.data_wait_s / (self.data_wait_s + self.compute_s)

    def as_dict(self) -> dict[str, Any]:
        return {
            **asdict(self),
            "step_s": self.step_s,
            "samples_per_s": self.samples_per_s,
            "data_wait_share": self.data_wait_share,
        }


def _forever(loader: DataLoader) -> Iterator[Any]:
    while True:
        yield from loader


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def profile_steps(
    model: torch.nn.Module,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    device: torch.device,
    options: PipelineOptions,
    steps: int,
    warmup: int = 1,
    loss_kind: LossKind = LossKind.CE,
) -> StepProfile:
    """Run ``warmup + steps`` training steps; time data wait vs compute of the last ``steps``."""
    use_amp = options.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler(device.type, enabled=use_amp)
    model.train()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    batches = _forever(loader)
    wait = compute = 0.0
    batch_size = loader.batch_size or 0
    for step in range(warmup + steps):
        t0 = time.perf_counter()
        pair, classes, _ = next(batches)
        pair = device_batch(pair, device, options)
        classes = classes.to(device, non_blocking=options.non_blocking)
        _sync(device)
        t1 = time.perf_counter()
        with torch.autocast(device_type=device.type, enabled=use_amp):
            loss, _ = total_loss(loss_kind, model(pair), classes, (1.0, 1.0))
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        _sync(device)
        t2 = time.perf_counter()
        if step >= warmup:
            wait += t1 - t0
            compute += t2 - t1
    peak = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return StepProfile(steps, batch_size, wait, compute, peak)
