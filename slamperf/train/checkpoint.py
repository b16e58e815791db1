"""Checkpoints: everything needed to continue a run bit for bit, written atomically.

A checkpoint holds the model, optimiser, scheduler and AMP scaler states, the RNG states
(torch CPU/CUDA, numpy, random), the position (``epoch`` in progress and ``step`` = batches
of it already done; ``step == 0`` means the epoch has not started), the resolved config
and the model identity (arch, K, formulation, input size) checked on load; the final
checkpoint of a classification run also holds ``calibration`` (``{"temperature": {"t": T_t,
"r": T_r}, ...}``, :mod:`slamperf.train.calibration`, fitted on val after the last epoch), which the
predictor and every export apply.
:func:`save_state` and :func:`restore_state` map a training's
:class:`~slamperf.train.state.TrainState` to and from it; :func:`save` and :func:`load` are
the file format itself (the online predictor and export read it too).
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from slamperf.atomic import atomic_path
from slamperf.errors import TrainingError
from slamperf.train.config import TrainConfig
from slamperf.train.state import Run, TrainState

IDENTITY_KEYS = ("arch", "K", "formulation", "input_size", "input", "range_image")
#: what a checkpoint written before a key existed had (every model was stereo then)
IDENTITY_BEFORE = {"input": "stereo", "range_image": None}


def model_identity(cfg: TrainConfig) -> dict[str, Any]:
    """What a checkpoint must match to be loaded for ``cfg`` (architecture, heads, input)."""
    m = cfg.model
    return {
        "arch": m.arch.value,
        "K": cfg.K,
        "formulation": m.formulation.value,
        "input_size": list(m.input_size),
        "input": m.input.value,
        # rows x cols of the range image, for a model that reads one
        "range_image": list(m.range_image.size) if m.input.lidar and m.range_image else None,
    }


def rng_state() -> dict[str, Any]:
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save(path: Path, payload: Mapping[str, Any]) -> None:
    """Write ``payload`` (plus the current RNG states) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        torch.save({**payload, "rng": rng_state()}, tmp)


def load(path: Path, identity: Mapping[str, Any]) -> dict[str, Any]:
    """Read a checkpoint and check it was written for the same model ``identity``."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for unreadable files
        raise TrainingError(f"{path}: not a readable checkpoint: {err}") from err
    if not isinstance(ckpt, dict) or "identity" not in ckpt:
        raise TrainingError(f"{path}: not a slamperf training checkpoint")
    for key in IDENTITY_KEYS:
        theirs = ckpt["identity"].get(key, IDENTITY_BEFORE.get(key))
        ours = identity.get(key, IDENTITY_BEFORE.get(key))
        if theirs != ours:
            raise TrainingError(
                f"{path}: checkpoint has {key}={theirs!r} but the config asks for {ours!r}; "
                "resume only with the configuration that wrote it, or use a new run directory"
            )
    return ckpt


def save_state(state: TrainState, run: Run, calibration: Mapping[str, Any] | None = None) -> None:
    """Write ``state`` (plus the RNG states, config, identity, targets and, after training,
    ``calibration``) to the run's checkpoint."""
    payload: dict[str, Any] = {
        "model": state.model.state_dict(),
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "scaler": state.scaler.state_dict(),
        "epoch": state.epoch,
        "step": state.step,
        "running": list(state.running),
        "spent": state.elapsed(),
        "config": run.cfg.resolved,
        "identity": model_identity(run.cfg),
        "targets": run.targets.as_dict(),
    }
    if calibration is not None:
        payload["calibration"] = dict(calibration)
    save(run.checkpoint_path, payload)


def restore_state(state: TrainState, ckpt: Mapping[str, Any]) -> None:
    """Put a checkpoint read by :func:`load` back into ``state``, RNG states included (the
    next draw is then the one the interrupted run would have made)."""
    state.model.load_state_dict(ckpt["model"])
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    state.scaler.load_state_dict(ckpt["scaler"])
    state.epoch, state.step = ckpt["epoch"], ckpt["step"]
    state.running, state.spent = list(ckpt["running"]), list(ckpt["spent"])
    set_rng_state(ckpt["rng"])
