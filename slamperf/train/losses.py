"""Per-head losses and their weighted sum over the two heads.

Classification heads give logits ``(B, K)`` and integer targets ``(B,)`` in 0..K-1.
The squared earth mover's distance (Hou et al. 2016) compares cumulative distributions,
L = sum_i (CDF_i(softmax(z)) - CDF_i(onehot(t)))^2, so putting mass on a class far from the
true one costs more than on a neighbouring class; cross-entropy ignores the class order.
Regression heads give ``(B, 1)`` and float targets ``(B,)``. Every loss is a batch mean.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from slamperf.train.config import LossKind


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """logits (B, K), target (B,) int64 -> scalar batch mean."""
    return F.cross_entropy(logits, target)


def emd2(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared EMD between softmax(logits) (B, K) and one-hot(target) -> scalar batch mean."""
    # at least float32 (AMP hands in float16), float64 kept for exact checks
    probs = torch.softmax(logits, dim=1, dtype=torch.promote_types(logits.dtype, torch.float32))
    onehot = F.one_hot(target, num_classes=logits.shape[1]).to(probs.dtype)
    diff = torch.cumsum(probs, dim=1) - torch.cumsum(onehot, dim=1)
    return (diff**2).sum(dim=1).mean()


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """pred (B, 1), target (B,) float -> scalar batch mean of squared errors."""
    dtype = torch.promote_types(pred.dtype, torch.float32)
    return F.mse_loss(pred.squeeze(1).to(dtype), target.to(dtype))


HEAD_LOSSES: dict[LossKind, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    LossKind.CE: cross_entropy,
    LossKind.EMD2: emd2,
    LossKind.MSE: mse,
}


def total_loss(
    kind: LossKind,
    outputs: torch.Tensor,
    targets: torch.Tensor,
    weights: tuple[float, float],
) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """Weighted sum over heads; outputs (B, 2, n), targets (B, 2) -> (total, (loss_t, loss_r))."""
    head = HEAD_LOSSES[kind]
    loss_t = head(outputs[:, 0], targets[:, 0])
    loss_r = head(outputs[:, 1], targets[:, 1])
    return weights[0] * loss_t + weights[1] * loss_r, (loss_t, loss_r)
