"""Photometric augmentation that respects the stereo pair, applied per batch on the device.

One change is drawn per sample and applied to both of its images, so left and right
still look like one exposure of one scene (the stereo matching SLAM relies on is
unchanged). Mirroring flips both images horizontally *and* swaps them, because the
mirror image of a right view is what a left camera of the mirrored world would see;
flipping without the swap would hand the model a geometrically impossible pair.

Randomness comes from a ``torch.Generator`` the caller seeds per (seed, epoch, step), so
a resumed run draws exactly what the uninterrupted run drew.
"""

from __future__ import annotations

import torch

from slamperf.train.config import AugmentConfig


def _uniform(n: int, bound: float, gen: torch.Generator) -> torch.Tensor:
    return (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * bound


def augment(pair: torch.Tensor, cfg: AugmentConfig, gen: torch.Generator) -> torch.Tensor:
    """pair: (B, 2, H, W) float in [0, 255] -> augmented copy, same shape, clamped to [0, 255].

    Per sample: gamma in exp(±gamma), contrast (1 ± contrast) about the pair's mean,
    brightness ± brightness·255, then optional mirror-and-swap with probability 1/2.
    """
    n = pair.shape[0]
    draws = {
        "gamma": torch.exp(_uniform(n, cfg.gamma, gen)),
        "contrast": 1 + _uniform(n, cfg.contrast, gen),
        "brightness": _uniform(n, cfg.brightness, gen) * 255,
        "mirror": torch.rand(n, generator=gen) < 0.5,
    }
    shape = (n, 1, 1, 1)  # broadcast one value over both images of a sample
    gamma = draws["gamma"].to(pair.device, pair.dtype).view(shape)
    contrast = draws["contrast"].to(pair.device, pair.dtype).view(shape)
    brightness = draws["brightness"].to(pair.device, pair.dtype).view(shape)
    out = 255 * (pair.clamp(0, 255) / 255) ** gamma
    mean = out.mean(dim=(1, 2, 3), keepdim=True)
    out = (out - mean) * contrast + mean + brightness
    if cfg.mirror:
        flip = draws["mirror"].to(pair.device)
        mirrored = out.flip(dims=(3,))[:, [1, 0]]  # mirror both, then right -> left
        out = torch.where(flip.view(shape), mirrored, out)
    return out.clamp(0, 255)
