"""Training loop: ``train(config, run_dir, observers=()) -> result`` (docs/design.md contract).

Layout as in torchvision's reference script: :func:`train_one_epoch`, :func:`evaluate`,
:func:`train`. A run directory holds ``config.resolved.yaml`` (written first),
``checkpoint.pt`` (after every epoch, and on SIGTERM/SIGUSR1 mid-epoch), ``history.jsonl``
(one JSON object of metrics per finished epoch) and ``result.json`` (written last).

Input: the label table's PNGs, or with ``train.cache`` the preprocessing cache (checked,
see :func:`build_datasets`); batches reach the device as uint8 through
:class:`slamperf.learn.feed.Feed` (the CUDA path: pinned memory, non-blocking copies,
channels_last, AMP, persistent workers). :func:`profile_training` (``slamperf train
--profile-steps N``) times data wait vs compute of the same loop into ``profile.json``.

Exactness: the batch order of epoch e is a permutation drawn from a generator seeded by
(seed, e), augmentation draws from one seeded by (seed, e, step), and the checkpoint keeps
the global RNG (dropout), so a run resumed from any checkpoint, even mid-epoch, ends with
the same weights as an uninterrupted one on CPU (deterministic algorithms are switched on
there).

Requeue: SIGTERM and SIGUSR1 (what SLURM sends before a time limit or preemption, see
``--signal``) make the loop finish the current batch, write a checkpoint and raise
:class:`TrainingInterrupted`; the CLI exits with :data:`REQUEUE_EXIT_CODE` (75,
``EX_TEMPFAIL`` of sysexits.h: "temporary failure, try again"), and running the same
command with ``--resume`` continues.
"""

from __future__ import annotations

import contextlib
import json
import logging
import signal
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from slamperf.atomic import write_text
from slamperf.cache.dataset import CachedStereoDataset
from slamperf.errors import DatasetError, TrainingError
from slamperf.learn import checkpoint, freezing, weights
from slamperf.learn.augment import augment
from slamperf.learn.baselines import HEADS, run_baselines
from slamperf.learn.config import Device, TrainConfig, parse_train_config
from slamperf.learn.data import Splits, StereoDataset, load_splits
from slamperf.learn.feed import STOP_SIGNALS, EpochBatches, Feed, StepMeter, seed_for
from slamperf.learn.losses import total_loss
from slamperf.learn.metrics import class_metrics
from slamperf.learn.model import StereoNet, build_model
from slamperf.learn.observer import TrainingObserver
from slamperf.learn.optim import build_optimizer, build_scheduler
from slamperf.learn.targets import Targets

log = logging.getLogger(__name__)

REQUEUE_EXIT_CODE = 75


class TrainingInterrupted(TrainingError):
    """A stop signal arrived; the checkpoint is written and ``--resume`` continues the run."""

    exit_code = REQUEUE_EXIT_CODE


class _StopFlag:
    """Set by SIGTERM/SIGUSR1 while installed; checked between batches."""

    def __init__(self) -> None:
        self.signal: int | None = None

    @contextlib.contextmanager
    def installed(self) -> Iterator[_StopFlag]:
        if threading.current_thread() is not threading.main_thread():
            yield self  # signals are delivered to the main thread only; nothing to catch
            return
        previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _handle(self, signum: int, _frame: object) -> None:
        log.warning("received %s: checkpointing after this batch", signal.Signals(signum).name)
        self.signal = signum


def device_for(cfg: TrainConfig) -> torch.device:
    """The device ``train.device`` names (``auto``: CUDA when present); evaluation uses it too."""
    if cfg.device == Device.CUDA and not torch.cuda.is_available():
        raise TrainingError("train.device: 'cuda' requested but no CUDA device is available")
    if cfg.device == Device.AUTO:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(cfg.device.value)


def build_datasets(cfg: TrainConfig, splits: Splits) -> dict[str, Dataset]:
    """Split name -> Dataset of (uint8 pair, classes, errors): from ``cfg.cache`` when set.

    A cache is checked, never rebuilt here: parameters (model.input_size, the resize filter),
    array length on disk, each row's frame and image paths, source files unchanged since
    caching. Rebuilding belongs to ``slamperf cache build`` (its own stage), because the
    array tasks of a grid share one cache and must not write it concurrently.
    """
    if cfg.cache is None:
        return {name: StereoDataset(frame, cfg.model.input_size) for name, frame in splits.items()}
    out: dict[str, Dataset] = {}
    for name, frame in splits.items():
        try:
            out[name] = CachedStereoDataset(frame, cfg.cache, cfg.model.input_size, cfg.K)
        except DatasetError as err:
            raise TrainingError(
                f"train.cache {cfg.cache} does not fit table {cfg.table} ({name} split) at "
                f"model.input_size {list(cfg.model.input_size)}: {err}"
            ) from err
    return out


def train_one_epoch(
    model: StereoNet,
    loader: DataLoader,
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    cfg: TrainConfig,
    targets: Targets,
    feed: Feed,
    epoch: int,
    start_step: int,
    stop: _StopFlag,
    running: list[float],
    meter: StepMeter | None = None,
) -> int | None:
    """Train batches ``start_step..`` of ``epoch``; None when done, else the next step to run.

    ``loader`` iterates an :class:`EpochBatches` (re-pointed here to this epoch).
    ``running`` = [sum of batch losses x batch size, samples] is updated in place so a
    stopped epoch's running loss survives in the checkpoint. ``meter`` (profiling) times
    each step and stops the epoch once it has seen enough steps.
    """
    model.train()
    batches: EpochBatches = loader.batch_sampler  # type: ignore[assignment]
    batches.set_epoch(epoch, start_step)
    weights_ = (cfg.loss.weight_t, cfg.loss.weight_r)
    bar = tqdm(loader, desc=f"epoch {epoch}", initial=start_step, total=batches.total, disable=None)
    if meter is not None:
        meter.begin()
    for step, (pair, classes, errors) in enumerate(bar, start=start_step):
        pair = feed.batch(pair)
        target = feed.to(targets.target(classes, errors))
        if meter is not None:
            meter.data_ready()
        if cfg.augment.enabled:
            gen = torch.Generator().manual_seed(seed_for(cfg.seed, epoch, step, 7))
            pair = augment(pair, cfg.augment, gen)
        with torch.autocast(device_type=feed.device.type, enabled=feed.amp):
            loss, _ = total_loss(cfg.loss.kind, model(pair), target, weights_)
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        value = loss.item()
        running[0] += value * len(pair)
        running[1] += len(pair)
        log.debug("epoch %d step %d loss %.5f", epoch, step, value)
        if meter is not None:
            meter.step_done(len(pair))
        if (stop.signal is not None or (meter is not None and meter.full)) and (
            step + 1 < batches.total
        ):
            return step + 1
    return None


@torch.no_grad()
def evaluate(
    model: StereoNet,
    dataset: Dataset,
    cfg: TrainConfig,
    targets: Targets,
    device: torch.device,
    split: str,
) -> tuple[dict[str, float], dict[str, list[list[float]]]]:
    """Metrics ``{split}.{head}.*`` and ``{split}.loss`` of ``dataset`` in eval mode."""
    model.eval()
    n = len(dataset)
    feed = Feed.for_device(device, cfg.workers, cfg.amp)
    batches = EpochBatches(n, cfg.batch_size, cfg.seed, shuffle=False)
    weights_ = (cfg.loss.weight_t, cfg.loss.weight_r)
    probs, truth, head_loss = [], [], np.zeros(2)
    for pair, classes, errors in feed.loader(dataset, batches, cfg.seed, persistent=False):
        target = feed.to(targets.target(classes, errors))
        with torch.autocast(device_type=device.type, enabled=feed.amp):
            out = model(feed.batch(pair))
            _, (loss_t, loss_r) = total_loss(cfg.loss.kind, out, target, weights_)
        head_loss += np.array([float(loss_t), float(loss_r)]) * len(pair)
        probs.append(targets.probabilities(out))
        truth.append(classes.numpy())
    all_probs, all_truth = np.concatenate(probs), np.concatenate(truth)
    head_loss /= n
    metrics: dict[str, float] = {f"{split}.loss": float(np.dot(weights_, head_loss))}
    matrices: dict[str, list[list[float]]] = {}
    for h, head in enumerate(HEADS):
        values, mats = class_metrics(all_truth[:, h], all_probs[:, h], cfg.K)
        metrics[f"{split}.{head}.loss"] = float(head_loss[h])
        metrics.update({f"{split}.{head}.{k}": v for k, v in values.items()})
        matrices.update({f"{split}.{head}.{k}": v for k, v in mats.items()})
    return metrics, matrices


def model_identity(cfg: TrainConfig) -> dict[str, Any]:
    """What a checkpoint must match to be loaded for ``cfg`` (architecture, heads, input)."""
    m = cfg.model
    return {
        "arch": m.arch.value,
        "K": cfg.K,
        "formulation": m.formulation.value,
        "input_size": list(m.input_size),
    }


@contextlib.contextmanager
def torch_settings(cfg: TrainConfig, device: torch.device) -> Iterator[None]:
    """Threads, determinism, cuDNN autotuning for this run only; the caller's come back after.

    On CUDA cuDNN picks the fastest convolution algorithm for the (fixed) input size once;
    CPU runs stay deterministic (exact resume) instead.
    """
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    benchmark = torch.backends.cudnn.benchmark
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.use_deterministic_algorithms(device.type == "cpu" or deterministic)
    torch.backends.cudnn.benchmark = device.type == "cuda" and not deterministic
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)
        torch.backends.cudnn.benchmark = benchmark


def _read_history(path: Path, before_epoch: int) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["epoch"] < before_epoch]


def _write_history(path: Path, rows: list[dict[str, Any]]) -> None:
    write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))


def train(
    config: Mapping[str, Any],
    run_dir: str | Path,
    observers: Sequence[TrainingObserver] = (),
    *,
    resume: bool = False,
) -> dict[str, Any]:
    """Train per the ``train`` config section (or a study config holding one) into ``run_dir``.

    Checks everything (config, table, images, weights, checkpoint) before the first step.
    ``resume``: continue from ``run_dir/checkpoint.pt`` if there is one (a fresh start if
    not, so a requeued job can always pass it); a finished run returns its result.json.
    Raises TrainingInterrupted (exit code 75) after checkpointing on SIGTERM/SIGUSR1.
    """
    cfg = parse_train_config(config)
    run_dir = Path(run_dir)
    ckpt_path, result_path = run_dir / "checkpoint.pt", run_dir / "result.json"
    if result_path.exists():
        if resume:
            log.info("%s: run already finished; returning its result", run_dir)
            return json.loads(result_path.read_text())
        raise TrainingError(f"{run_dir}: holds a finished run (result.json); use a new directory")
    if ckpt_path.exists() and not resume:
        raise TrainingError(
            f"{run_dir}: holds a checkpoint; pass --resume to continue it or use a new directory"
        )
    splits = load_splits(cfg.table, cfg.K, cfg.fold)
    datasets = build_datasets(cfg, splits)
    device = device_for(cfg)
    identity = model_identity(cfg)
    ckpt = checkpoint.load(ckpt_path, identity) if ckpt_path.exists() else None
    pretrained = _pretrained(cfg)
    with torch_settings(cfg, device):
        feed = Feed.for_device(device, cfg.workers, cfg.amp)
        model, optimizer, scheduler, scaler = _build(cfg, feed, pretrained)
        return _run(cfg, run_dir, observers, splits, datasets, feed, identity, ckpt, model,
                    optimizer, scheduler, scaler)  # fmt: skip


def _pretrained(cfg: TrainConfig) -> dict[str, torch.Tensor] | None:
    if not cfg.model.pretrained:
        return None
    return weights.load_state(cfg.model.arch, cfg.model.weights)


def _build(
    cfg: TrainConfig, feed: Feed, pretrained: Mapping[str, torch.Tensor] | None
) -> tuple[StereoNet, torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler,
           torch.amp.GradScaler]:  # fmt: skip
    """Seeded model (on the device, channels_last on CUDA), optimiser, scheduler, AMP scaler."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    model = build_model(
        cfg.model.arch, cfg.K, cfg.model.formulation, cfg.model.conv1_init, pretrained
    )
    model = feed.model(model)
    optimizer = build_optimizer(model, cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.epochs)
    scaler = torch.amp.GradScaler(feed.device.type, enabled=feed.amp)
    return model, optimizer, scheduler, scaler  # type: ignore[return-value]


def _train_loader(cfg: TrainConfig, feed: Feed, dataset: Dataset) -> DataLoader:
    """One loader for the whole run, so its workers (if any) persist across epochs."""
    return feed.loader(dataset, EpochBatches(len(dataset), cfg.batch_size, cfg.seed), cfg.seed)


def profile_training(
    config: Mapping[str, Any], run_dir: str | Path, steps: int, warmup: int = 1
) -> dict[str, Any]:
    """Time ``steps`` steps of the configured training (after ``warmup``): data wait vs compute.

    The same loop, loader, device path and epoch-0 freezing stage as :func:`train`; nothing
    is checkpointed. Writes ``run_dir/profile.json`` and returns it. Steps run on into
    later epochs when one epoch has fewer batches.
    """
    if steps < 1 or warmup < 0:
        raise TrainingError(f"--profile-steps {steps}: expected >= 1 (warm-up {warmup} >= 0)")
    cfg = parse_train_config(config)
    splits = load_splits(cfg.table, cfg.K, cfg.fold)
    dataset = build_datasets(cfg, splits)["train"]
    device = device_for(cfg)
    pretrained = _pretrained(cfg)
    with torch_settings(cfg, device):
        feed = Feed.for_device(device, cfg.workers, cfg.amp)
        model, optimizer, _, scaler = _build(cfg, feed, pretrained)
        targets = Targets.fit(cfg.model.formulation, cfg.K, splits.train)
        freezing.apply(model, freezing.trainable_groups(cfg.freeze.schedule, 0, cfg.freeze.every))
        loader = _train_loader(cfg, feed, dataset)
        meter, epoch = StepMeter(device, steps, warmup), 0
        while not meter.full:
            train_one_epoch(model, loader, optimizer, scaler, cfg, targets, feed, epoch, 0,
                            _StopFlag(), [0.0, 0.0], meter)  # fmt: skip
            epoch += 1
    profile = {
        **meter.profile().as_dict(),
        "batch_size": cfg.batch_size,
        "input_size": list(cfg.model.input_size),
        "workers": cfg.workers,
        "source": "cache" if cfg.cache else "png",
        "feed": {k: getattr(feed, k) for k in ("pin_memory", "non_blocking", "channels_last",
                                               "amp", "persistent_workers")},
    }  # fmt: skip
    write_text(Path(run_dir) / "profile.json", json.dumps(profile, indent=1, sort_keys=True) + "\n")
    return profile


def _run(
    cfg: TrainConfig,
    run_dir: Path,
    observers: Sequence[TrainingObserver],
    splits: Splits,
    datasets: Mapping[str, Dataset],
    feed: Feed,
    identity: dict[str, Any],
    ckpt: dict[str, Any] | None,
    model: StereoNet,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler,
) -> dict[str, Any]:
    ckpt_path, history_path = run_dir / "checkpoint.pt", run_dir / "history.jsonl"
    resolved = cfg.resolved
    write_text(run_dir / "config.resolved.yaml", yaml.safe_dump(resolved, sort_keys=True))
    targets = Targets.fit(cfg.model.formulation, cfg.K, splits.train)
    first_epoch, step, running, spent = 0, 0, [0.0, 0.0], [0.0, 0.0]
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        scaler.load_state_dict(ckpt["scaler"])
        first_epoch, step = ckpt["epoch"], ckpt["step"]
        running, spent = ckpt["running"], ckpt["spent"]
        checkpoint.set_rng_state(ckpt["rng"])
        log.info("resuming %s at epoch %d step %d", run_dir, first_epoch, step)
    history = _read_history(history_path, first_epoch)
    for obs in observers:
        obs.on_start(resolved, run_dir)
    started = (time.process_time(), time.perf_counter())

    def save(epoch_: int, step_: int) -> None:
        now = (
            time.process_time() - started[0] + spent[0],
            time.perf_counter() - started[1] + spent[1],
        )
        checkpoint.save(ckpt_path, {
            "model": model.state_dict(), "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(), "scaler": scaler.state_dict(),
            "epoch": epoch_, "step": step_, "running": list(running), "spent": list(now),
            "config": resolved, "identity": identity, "targets": targets.as_dict(),
        })  # fmt: skip

    loader = _train_loader(cfg, feed, datasets["train"])
    stop = _StopFlag()
    metrics: dict[str, float] = {}
    matrices: dict[str, list[list[float]]] = {}
    with stop.installed():
        for epoch in range(first_epoch, cfg.epochs):
            trainable = freezing.trainable_groups(cfg.freeze.schedule, epoch, cfg.freeze.every)
            count = freezing.apply(model, trainable)
            log.info(
                "epoch %d: training %s (%d parameters)",
                epoch,
                sorted(g.value for g in trainable),
                count,
            )
            next_step = train_one_epoch(model, loader, optimizer, scaler, cfg, targets, feed,
                                        epoch, step, stop, running)  # fmt: skip
            if next_step is not None:
                save(epoch, next_step)
                raise TrainingInterrupted(
                    f"stopped by signal {stop.signal} in epoch {epoch} before step {next_step}; "
                    f"checkpoint {ckpt_path}; rerun with --resume"
                )
            scheduler.step()
            metrics, matrices = {}, {}
            for name in ("train", "val"):
                m, mats = evaluate(model, datasets[name], cfg, targets, feed.device, name)
                metrics.update(m)
                matrices.update(mats)
            metrics["train.running_loss"] = running[0] / max(running[1], 1)
            step, running = 0, [0.0, 0.0]
            save(epoch + 1, 0)
            history.append({"epoch": epoch, "stage": freezing.stage_name(
                cfg.freeze.schedule, epoch, cfg.freeze.every), **metrics})  # fmt: skip
            _write_history(history_path, history)
            log.info(
                "epoch %d: train.loss %.4f val.loss %.4f val.t.kappa %.3f val.r.kappa %.3f",
                epoch, metrics["train.loss"], metrics["val.loss"], metrics["val.t.kappa"],
                metrics["val.r.kappa"],
            )  # fmt: skip
            for obs in observers:
                obs.on_epoch_end(epoch, metrics, matrices)
            if stop.signal is not None:
                raise TrainingInterrupted(
                    f"stopped by signal {stop.signal} after epoch {epoch}; checkpoint "
                    f"{ckpt_path}; rerun with --resume"
                )
    if not metrics:  # resumed a checkpoint written after the last epoch
        for name in ("train", "val"):
            m, mats = evaluate(model, datasets[name], cfg, targets, feed.device, name)
            metrics.update(m)
            matrices.update(mats)
    return _finish(cfg, run_dir, observers, splits, datasets, model, targets, feed.device,
                   metrics, matrices, started, spent, identity)  # fmt: skip


def _finish(
    cfg: TrainConfig,
    run_dir: Path,
    observers: Sequence[TrainingObserver],
    splits: Splits,
    datasets: Mapping[str, Dataset],
    model: StereoNet,
    targets: Targets,
    device: torch.device,
    metrics: dict[str, float],
    matrices: dict[str, list[list[float]]],
    started: tuple[float, float],
    spent: list[float],
    identity: dict[str, Any],
) -> dict[str, Any]:
    """Baselines, the observers' on_end, then result.json (last).

    The test split is not scored here: ``slamperf evaluate`` (slamperf.learn.evaluate) owns
    the held-out evaluation, so the final model meets the test frames exactly once.
    """
    metrics, matrices = dict(metrics), dict(matrices)
    train_time = {
        "cpu_s": time.process_time() - started[0] + spent[0],
        "wall_s": time.perf_counter() - started[1] + spent[1],
    }
    if cfg.baselines:
        m, mats = run_baselines(splits, cfg.K, cfg.model.input_size, cfg.seed)
        metrics.update(m)
        matrices.update(mats)
    # flat metric names at the top level (what MLflow logs); config is in config.resolved.yaml
    result = {
        **metrics,
        "matrices": matrices,
        "model": identity,
        "epochs": cfg.epochs,
        "counts": {name: len(frame) for name, frame in splits.items()},
        "time": train_time,
        "table": str(cfg.table),
        "run_dir": str(run_dir),
    }
    example = datasets["val"][0][0].unsqueeze(0).numpy()
    for obs in observers:
        obs.on_end(result, model, example)
    # Last, so a directory with result.json always has its run finished in every observer
    # too; a kill before this line resumes from the final checkpoint and ends again.
    write_text(run_dir / "result.json", json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result
