"""Checkpoints: everything needed to continue a run bit for bit, written atomically.

A checkpoint holds the model, optimiser, scheduler and AMP scaler states, the RNG states
(torch CPU/CUDA, numpy, random), the position (``epoch`` in progress and ``step`` = batches
of it already done; ``step == 0`` means the epoch has not started), the resolved config
and the model identity (arch, K, formulation, input size) checked on load.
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

IDENTITY_KEYS = ("arch", "K", "formulation", "input_size")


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
        theirs, ours = ckpt["identity"].get(key), identity[key]
        if theirs != ours:
            raise TrainingError(
                f"{path}: checkpoint has {key}={theirs!r} but the config asks for {ours!r}; "
                "resume only with the configuration that wrote it, or use a new run directory"
            )
    return ckpt
