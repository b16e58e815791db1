"""Pretrained ImageNet weights: where they live, how to fetch them, how to load them offline.

Compute nodes of a cluster usually have no internet, so training never downloads: it reads
a local state-dict file (``train.model.weights``) or the file torchvision's weights API
would have put in the torch hub cache (``$TORCH_HOME/hub/checkpoints/<file>``, default
``~/.cache/torch``). ``slamperf weights fetch`` fills that cache on a login node.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torchvision

from slamperf.errors import TrainingError
from slamperf.train.config import Arch
from slamperf.train.model import BACKBONES

log = logging.getLogger(__name__)


def _default_weights(arch: Arch) -> torchvision.models.WeightsEnum:
    return BACKBONES[arch].weights_enum.DEFAULT


def cache_path(arch: Arch) -> Path:
    """Where torchvision's download of ``arch``'s default ImageNet weights is (or would be)."""
    url = _default_weights(arch).url
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(url).name


def fetch(arch: Arch) -> Path:
    """Download ``arch``'s default ImageNet weights into the hub cache (needs internet)."""
    weights = _default_weights(arch)
    try:
        weights.get_state_dict(progress=True, check_hash=True)
    except OSError as err:
        raise TrainingError(f"could not download {weights.url}: {err}") from err
    path = cache_path(arch)
    log.info("weights for %s at %s", arch, path)
    return path


def load_state(arch: Arch, path: Path | None) -> dict[str, torch.Tensor]:
    """Load a state dict from ``path`` or, when None, from the hub cache; never downloads.

    Raises TrainingError saying how to get the weights when the file is missing.
    """
    source = path if path is not None else cache_path(arch)
    if not source.is_file():
        where = "train.model.weights" if path is not None else "the torch hub cache"
        raise TrainingError(
            f"pretrained weights for {arch} not found at {source} ({where}); run "
            f"`slamperf weights fetch --arch {arch}` on a machine with internet (it honours "
            "TORCH_HOME; copy the file over if the compute node's cache differs), or set "
            "train.model.weights to a local state-dict file, or set train.model.pretrained: false"
        )
    try:
        state = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for unreadable files
        raise TrainingError(f"{source}: not a readable torch state dict: {err}") from err
    if not isinstance(state, dict):
        raise TrainingError(f"{source}: expected a state dict, got {type(state).__name__}")
    return state
