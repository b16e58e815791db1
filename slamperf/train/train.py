"""Training loop: ``train(config, run_dir, observers=()) -> result`` (docs/design.md contract).

Layout as in torchvision's reference script (references/classification/train.py):
:func:`train_one_epoch`, :func:`evaluate`, checkpoint save/load and :func:`train` as its
``main``. Two small objects (:mod:`slamperf.train.state`) carry what those pass around:
:class:`~slamperf.train.state.Run` (fixed for the run: config, data, device feed, targets)
and :class:`~slamperf.train.state.TrainState` (what changes: model, optimiser, scheduler,
AMP scaler, position, running loss, time spent; what a checkpoint holds).

A run directory holds ``config.resolved.yaml`` (written first), ``checkpoint.pt`` (after
every epoch, and on SIGTERM/SIGUSR1 mid-epoch), ``history.jsonl`` (one JSON object per
finished epoch: ``epoch``, ``stage``, the metrics and, under ``matrices``, the epoch's
matrices) and ``result.json`` (written last).

Observers on resume: an attempt can end after an epoch's checkpoint but before its
observers heard of it (the tracking server was down for longer than the client retries, a
SIGKILL or requeue in between); the resumed run starts after that epoch, so a resume first
hands every epoch of ``history.jsonl`` to the observers again (:func:`_replay`). Observers
ignore an epoch they already have (the contract, :mod:`slamperf.train.observer`).

Input: the label table's PNGs, or with ``train.cache`` the preprocessing cache (checked,
see :func:`build_datasets`); batches reach the device as uint8 through
:class:`slamperf.train.feed.Feed` (the CUDA path: pinned memory, non-blocking copies,
channels_last, AMP, persistent workers). ``slamperf train --profile-steps N`` times data wait
vs compute of the same loop (:mod:`slamperf.train.profile`).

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
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd
import torch
import yaml
from torch.utils.data import DataLoader
from tqdm import tqdm

from slamperf.atomic import write_text
from slamperf.cache.dataset import CachedDataset, CachedLidarDataset, CachedStereoDataset
from slamperf.errors import DatasetError, TrainingError
from slamperf.train import checkpoint, freezing, weights
from slamperf.train.augment import augment
from slamperf.train.baselines import HEADS, run_baselines
from slamperf.train.calibration import (
    OOD_QUANTILE,
    FeatureStats,
    fit_temperatures,
    nll,
    ood_threshold,
)
from slamperf.train.config import Device, Formulation, InputKind, TrainConfig, parse_train_config
from slamperf.train.data import (
    FusedDataset,
    LidarDataset,
    Splits,
    StereoDataset,
    TrainDataset,
    load_splits,
)
from slamperf.train.feed import STOP_SIGNALS, EpochBatches, Feed, StepMeter, seed_for
from slamperf.train.losses import total_loss
from slamperf.train.metrics import class_metrics
from slamperf.train.model import StereoNet, build_network
from slamperf.train.observer import TrainingObserver
from slamperf.train.optim import build_optimizer, build_scheduler
from slamperf.train.state import CHECKPOINT, Run, TrainState, clock
from slamperf.train.targets import Targets

log = logging.getLogger(__name__)

REQUEUE_EXIT_CODE = 75
HISTORY, RESULT, RESOLVED = "history.jsonl", "result.json", "config.resolved.yaml"
#: Keys of a history row that are not metrics.
_HISTORY_META = frozenset({"epoch", "stage", "matrices"})

Metrics = dict[str, float]
Matrices = dict[str, list[list[float]]]


class TrainingInterrupted(TrainingError):
    """A stop signal arrived; the checkpoint is written and ``--resume`` continues the run."""

    exit_code = REQUEUE_EXIT_CODE


class StopFlag:
    """Set by SIGTERM/SIGUSR1 while installed; checked between batches."""

    def __init__(self) -> None:
        self.signal: int | None = None

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopFlag]:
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


def _stereo_dataset(
    cfg: TrainConfig, name: str, frame: pd.DataFrame
) -> StereoDataset | CachedDataset:
    if cfg.cache is None:
        return StereoDataset(frame, cfg.model.input_size)
    try:
        return CachedStereoDataset(frame, cfg.cache, cfg.model.input_size, cfg.K)
    except DatasetError as err:
        raise TrainingError(
            f"train.cache {cfg.cache} does not fit table {cfg.table} ({name} split) at "
            f"model.input_size {list(cfg.model.input_size)}: {err}"
        ) from err


def _lidar_dataset(
    cfg: TrainConfig, name: str, frame: pd.DataFrame
) -> LidarDataset | CachedDataset:
    projection = cfg.model.range_image
    assert projection is not None  # parse_train_config always sets it
    if cfg.lidar_cache is None:
        return LidarDataset(frame, projection)
    try:
        return CachedLidarDataset(frame, cfg.lidar_cache, projection, cfg.K)
    except DatasetError as err:
        raise TrainingError(
            f"train.lidar_cache {cfg.lidar_cache} does not fit table {cfg.table} ({name} "
            f"split) at model.range_image {projection.rows}x{projection.cols}: {err}"
        ) from err


def build_datasets(cfg: TrainConfig, splits: Splits) -> dict[str, TrainDataset]:
    """Split name -> Dataset of (input, classes, errors) for ``train.model.input``: the uint8
    pair, the float32 range image, or both as a tuple; from the caches when set.

    A cache is checked, never rebuilt here: parameters (model.input_size, the resize filter;
    model.range_image), array length on disk, each row's frame and source paths, source files
    unchanged since caching. Rebuilding belongs to ``slamperf cache build`` (its own stage),
    because the array tasks of a grid share one cache and must not write it concurrently.
    """
    kind = cfg.model.input
    out: dict[str, TrainDataset] = {}
    for name, frame in splits.items():
        if kind == InputKind.STEREO:
            out[name] = _stereo_dataset(cfg, name, frame)
        elif kind == InputKind.LIDAR:
            out[name] = _lidar_dataset(cfg, name, frame)
        else:
            stereo, lidar = _stereo_dataset(cfg, name, frame), _lidar_dataset(cfg, name, frame)
            out[name] = FusedDataset(stereo, lidar)
    return out


def model_inputs(feed: Feed, x: torch.Tensor | Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """A loader batch's input (a tensor, or a fused model's pair and range image) on the
    device as float32: the model's positional arguments."""
    parts = (x,) if isinstance(x, torch.Tensor) else tuple(x)
    return tuple(feed.batch(part) for part in parts)


def train_one_epoch(
    state: TrainState,
    loader: DataLoader,
    run: Run,
    stop: StopFlag,
    meter: StepMeter | None = None,
) -> bool:
    """Train the batches of ``state.epoch`` from ``state.step`` on; True when it is done.

    ``loader`` iterates an :class:`EpochBatches` (re-pointed here to this epoch).
    ``state.step`` and ``state.running`` follow every batch, so when a stop signal (or a
    full ``meter``, when profiling) ends the epoch early they say where to resume.
    """
    cfg, feed, model = run.cfg, run.feed, state.model
    model.train()
    # train_loader gives every loader an EpochBatches; DataLoader types it as any sampler
    batches = cast(EpochBatches, loader.batch_sampler)
    batches.set_epoch(state.epoch, state.step)
    weights_ = (cfg.loss.weight_t, cfg.loss.weight_r)
    bar = tqdm(
        loader, desc=f"epoch {state.epoch}", initial=state.step, total=batches.total, disable=None
    )
    if meter is not None:
        meter.begin()
    for step, (x, classes, errors) in enumerate(bar, start=state.step):
        inputs = model_inputs(feed, x)
        target = feed.to(run.targets.target(classes, errors))
        if meter is not None:
            meter.data_ready()
        if cfg.augment.enabled and cfg.model.input.stereo:  # photometric: the pair only
            gen = torch.Generator().manual_seed(seed_for(cfg.seed, state.epoch, step, 7))
            inputs = (augment(inputs[0], cfg.augment, gen), *inputs[1:])
        with torch.autocast(device_type=feed.device.type, enabled=feed.amp):
            loss, _ = total_loss(cfg.loss.kind, model(*inputs), target, weights_)
        state.optimizer.zero_grad(set_to_none=True)
        state.scaler.scale(loss).backward()
        state.scaler.step(state.optimizer)
        state.scaler.update()
        value = loss.item()
        state.running[0] += value * len(classes)
        state.running[1] += len(classes)
        state.step = step + 1
        log.debug("epoch %d step %d loss %.5f", state.epoch, step, value)
        if meter is not None:
            meter.step_done(len(classes))
        stopping = stop.signal is not None or (meter is not None and meter.full)
        if stopping and state.step < batches.total:
            return False
    return True


@torch.no_grad()
def evaluate(
    model: StereoNet,
    dataset: TrainDataset,
    cfg: TrainConfig,
    targets: Targets,
    device: torch.device,
    split: str,
) -> tuple[Metrics, Matrices]:
    """Metrics ``{split}.{head}.*`` and ``{split}.loss`` of ``dataset`` in eval mode."""
    model.eval()
    n = len(dataset)
    feed = Feed.for_device(device, cfg.workers, cfg.amp)
    batches = EpochBatches(n, cfg.batch_size, cfg.seed, shuffle=False)
    weights_ = (cfg.loss.weight_t, cfg.loss.weight_r)
    probs, truth, head_loss = [], [], np.zeros(2)
    for x, classes, errors in feed.loader(dataset, batches, cfg.seed, persistent=False):
        target = feed.to(targets.target(classes, errors))
        with torch.autocast(device_type=device.type, enabled=feed.amp):
            out = model(*model_inputs(feed, x))
            _, (loss_t, loss_r) = total_loss(cfg.loss.kind, out, target, weights_)
        head_loss += np.array([float(loss_t), float(loss_r)]) * len(classes)
        probs.append(targets.probabilities(out))
        truth.append(classes.numpy())
    all_probs, all_truth = np.concatenate(probs), np.concatenate(truth)
    head_loss /= n
    metrics: Metrics = {f"{split}.loss": float(np.dot(weights_, head_loss))}
    matrices: Matrices = {}
    for h, head in enumerate(HEADS):
        values, mats = class_metrics(all_truth[:, h], all_probs[:, h], cfg.K)
        metrics[f"{split}.{head}.loss"] = float(head_loss[h])
        metrics.update({f"{split}.{head}.{k}": v for k, v in values.items()})
        matrices.update({f"{split}.{head}.{k}": v for k, v in mats.items()})
    return metrics, matrices


@torch.no_grad()
def split_outputs(
    model: StereoNet, dataset: TrainDataset, cfg: TrainConfig, device: torch.device
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw outputs (N, 2, n) float64 (logits for classification), penultimate features
    (N, D) float64 and classes (N, 2) of ``dataset`` in order, eval mode: what calibration
    and the out-of-distribution score are fitted and measured on."""
    model.eval()
    feed = Feed.for_device(device, cfg.workers, cfg.amp)
    batches = EpochBatches(len(dataset), cfg.batch_size, cfg.seed, shuffle=False)
    outs, feats, truth = [], [], []
    for x, classes, _ in feed.loader(dataset, batches, cfg.seed, persistent=False):
        with torch.autocast(device_type=device.type, enabled=feed.amp):
            features = model.features(*model_inputs(feed, x))
            outs.append(model.heads(features).float().cpu().numpy())
        feats.append(features.float().cpu().numpy())
        truth.append(classes.numpy())
    raw, penultimate = (np.concatenate(x).astype(np.float64) for x in (outs, feats))
    return raw, penultimate, np.concatenate(truth)


def calibrate(state: TrainState, run: Run) -> dict[str, Any] | None:
    """What the predictor needs to mean its probabilities, fitted after the last epoch
    (:mod:`slamperf.train.calibration`): per-head temperatures on val (NLL), the training
    split's feature statistics and the out-of-distribution threshold on val; with the val
    NLL before/after. None for regression (no logits to scale)."""
    cfg, device = run.cfg, run.feed.device
    if cfg.model.formulation != Formulation.CLASSIFICATION:
        return None
    logits, val_features, classes = split_outputs(state.model, run.datasets["val"], cfg, device)
    _, train_features, _ = split_outputs(state.model, run.datasets["train"], cfg, device)
    temperature = fit_temperatures(logits, classes)
    stats = FeatureStats.fit(train_features)
    val_scores = stats.score(val_features)
    record: dict[str, Any] = {
        "temperature": dict(zip(HEADS, temperature, strict=True)),
        "ood": {
            "mean": stats.mean.tolist(),
            "scale": stats.scale.tolist(),
            "quantile": OOD_QUANTILE,
            "threshold": ood_threshold(val_scores),
            "val_median": float(np.median(val_scores)),
        },
    }
    for h, head in enumerate(HEADS):
        record[f"val.{head}.nll_uncalibrated"] = nll(logits[:, h], classes[:, h])
        record[f"val.{head}.nll"] = nll(logits[:, h], classes[:, h], temperature[h])
    log.info(
        "calibration on val: T_t %.3f T_r %.3f, ood threshold %.3f",
        *temperature,
        record["ood"]["threshold"],
    )
    return record


def _evaluate_train_val(state: TrainState, run: Run) -> tuple[Metrics, Matrices]:
    metrics: Metrics = {}
    matrices: Matrices = {}
    for name in ("train", "val"):
        m, mats = evaluate(
            state.model, run.datasets[name], run.cfg, run.targets, run.feed.device, name
        )
        metrics.update(m)
        matrices.update(mats)
    return metrics, matrices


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


def pretrained_state(cfg: TrainConfig) -> dict[str, torch.Tensor] | None:
    """The ImageNet weights ``model.pretrained`` asks for (read before any step), else None."""
    if not cfg.model.pretrained:
        return None
    return weights.load_state(cfg.model.arch, cfg.model.weights)


def build_state(
    cfg: TrainConfig, feed: Feed, pretrained: Mapping[str, torch.Tensor] | None
) -> TrainState:
    """Seeded model (on the device, channels_last on CUDA), optimiser, scheduler, AMP scaler."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    model = feed.model(build_network(cfg.model, cfg.K, pretrained))
    optimizer = build_optimizer(model, cfg.optim)
    scheduler = build_scheduler(optimizer, cfg.optim, cfg.epochs)
    scaler = torch.amp.GradScaler(feed.device.type, enabled=feed.amp)
    return TrainState(model, optimizer, scheduler, scaler)


def train_loader(cfg: TrainConfig, feed: Feed, dataset: TrainDataset) -> DataLoader:
    """One loader for the whole run, so its workers (if any) persist across epochs."""
    return feed.loader(dataset, EpochBatches(len(dataset), cfg.batch_size, cfg.seed), cfg.seed)


def _read_history(path: Path, before_epoch: int) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["epoch"] < before_epoch]


def _write_history(path: Path, rows: list[dict[str, Any]]) -> None:
    write_text(path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))


def _replay(observers: Sequence[TrainingObserver], history: list[dict[str, Any]]) -> None:
    """The epochs a previous attempt finished, handed to the observers again (module doc).

    Without it the metrics of an epoch whose observer call failed or never happened would
    be missing from the tracker for good: the checkpoint already counts the epoch as done.
    """
    for row in history:
        metrics = {k: v for k, v in row.items() if k not in _HISTORY_META}
        for obs in observers:
            obs.on_epoch_end(int(row["epoch"]), metrics, row.get("matrices") or {})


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
    ckpt_path, result_path = run_dir / CHECKPOINT, run_dir / RESULT
    if result_path.exists():
        if resume:
            log.info("%s: run already finished; returning its result", run_dir)
            return json.loads(result_path.read_text())
        raise TrainingError(f"{run_dir}: holds a finished run (result.json); use a new directory")
    if ckpt_path.exists() and not resume:
        raise TrainingError(
            f"{run_dir}: holds a checkpoint; pass --resume to continue it or use a new directory"
        )
    splits = load_splits(cfg.table, cfg.K, cfg.fold, cfg.model.input.columns)
    datasets = build_datasets(cfg, splits)
    device = device_for(cfg)
    ckpt = (
        checkpoint.load(ckpt_path, checkpoint.model_identity(cfg)) if ckpt_path.exists() else None
    )
    freezing.warn_random_frozen(cfg.freeze.schedule, cfg.freeze.every, cfg.epochs,
                                cfg.model.pretrained)  # fmt: skip
    pretrained = pretrained_state(cfg)
    with torch_settings(cfg, device):
        feed = Feed.for_device(device, cfg.workers, cfg.amp)
        state = build_state(cfg, feed, pretrained)
        write_text(run_dir / RESOLVED, yaml.safe_dump(cfg.resolved, sort_keys=True))
        targets = Targets.fit(cfg.model.formulation, cfg.K, splits.train)
        run = Run(cfg, run_dir, splits, datasets, feed, targets)
        if ckpt is not None:
            checkpoint.restore_state(state, ckpt)
            log.info("resuming %s at epoch %d step %d", run_dir, state.epoch, state.step)
        else:
            log.info("training into %s (%d epochs)", run_dir, cfg.epochs)
        return _train_epochs(state, run, observers)


def _train_epochs(
    state: TrainState, run: Run, observers: Sequence[TrainingObserver]
) -> dict[str, Any]:
    """Epochs ``state.epoch..`` with a checkpoint after each (and on a stop signal)."""
    cfg, history_path = run.cfg, run.run_dir / HISTORY
    history = _read_history(history_path, state.epoch)
    for obs in observers:
        obs.on_start(cfg.resolved, run.run_dir)
    _replay(observers, history)
    state.started = clock()
    loader = train_loader(cfg, run.feed, run.datasets["train"])
    stop = StopFlag()
    metrics: Metrics = {}
    matrices: Matrices = {}
    with stop.installed():
        while state.epoch < cfg.epochs:
            epoch = state.epoch
            trainable = freezing.trainable_groups(cfg.freeze.schedule, epoch, cfg.freeze.every)
            count = freezing.apply(state.model, trainable)
            groups = sorted(g.value for g in trainable)
            log.info("epoch %d: training %s (%d parameters)", epoch, groups, count)
            if not train_one_epoch(state, loader, run, stop):
                checkpoint.save_state(state, run)
                raise TrainingInterrupted(
                    f"stopped by signal {stop.signal} in epoch {epoch} before step {state.step}; "
                    f"checkpoint {run.checkpoint_path}; rerun with --resume"
                )
            state.scheduler.step()
            metrics, matrices = _evaluate_train_val(state, run)
            metrics["train.running_loss"] = state.running[0] / max(state.running[1], 1)
            state.epoch, state.step, state.running = epoch + 1, 0, [0.0, 0.0]
            checkpoint.save_state(state, run)
            stage = freezing.stage_name(cfg.freeze.schedule, epoch, cfg.freeze.every)
            history.append({"epoch": epoch, "stage": stage, **metrics, "matrices": matrices})
            _write_history(history_path, history)
            log.info(
                "epoch %d: train.loss %.4f val.loss %.4f val.t.kappa %.3f val.r.kappa %.3f",
                *(epoch, metrics["train.loss"], metrics["val.loss"]),
                *(metrics["val.t.kappa"], metrics["val.r.kappa"]),
            )
            for obs in observers:
                obs.on_epoch_end(epoch, metrics, matrices)
            if stop.signal is not None:
                raise TrainingInterrupted(
                    f"stopped by signal {stop.signal} after epoch {epoch}; checkpoint "
                    f"{run.checkpoint_path}; rerun with --resume"
                )
    if not metrics:  # resumed a checkpoint written after the last epoch
        metrics, matrices = _evaluate_train_val(state, run)
    return _finish(state, run, observers, metrics, matrices)


def _finish(
    state: TrainState,
    run: Run,
    observers: Sequence[TrainingObserver],
    metrics: Metrics,
    matrices: Matrices,
) -> dict[str, Any]:
    """Calibration (saved into the checkpoint), baselines, the observers' on_end, then
    result.json (last).

    The test split is not scored here: ``slamperf evaluate`` (slamperf.evaluate.evaluate) owns
    the held-out evaluation, so the final model meets the test frames exactly once.
    """
    cfg = run.cfg
    metrics, matrices = dict(metrics), dict(matrices)
    cpu_s, wall_s = state.elapsed()
    calibration = calibrate(state, run)
    if calibration is not None:
        checkpoint.save_state(state, run, calibration)
    if cfg.baselines:
        m, mats = run_baselines(
            run.splits, cfg.K, cfg.seed, run.datasets, cfg.model.input, cfg.model.range_image
        )
        metrics.update(m)
        matrices.update(mats)
    # flat metric names at the top level (what MLflow logs); config is in config.resolved.yaml
    result = {
        **metrics,
        "matrices": matrices,
        "model": checkpoint.model_identity(cfg),
        "epochs": cfg.epochs,
        "counts": {name: len(frame) for name, frame in run.splits.items()},
        "time": {"cpu_s": cpu_s, "wall_s": wall_s},
        "table": str(cfg.table),
        "run_dir": str(run.run_dir),
    }
    if calibration is not None:  # the feature statistics stay in the checkpoint only
        ood = {k: v for k, v in calibration["ood"].items() if k not in ("mean", "scale")}
        result["calibration"] = {**calibration, "ood": ood}
    first = run.datasets["val"][0][0]
    # a fused model's two inputs have no single example array (MLflow then infers none)
    example = first.unsqueeze(0).numpy() if isinstance(first, torch.Tensor) else None
    for obs in observers:
        obs.on_end(result, state.model, example)
    # Last, so a directory with result.json always has its run finished in every observer
    # too; a kill before this line resumes from the final checkpoint and ends again.
    write_text(run.run_dir / RESULT, json.dumps(result, indent=1, sort_keys=True) + "\n")
    return result
