"""Optimiser with one parameter group per model group (own learning rate), and the scheduler.

The paper's final model: 1e-3 for new/modified layers (conv1, heads), 1e-4 for the
pretrained classifier, 1e-5 for the last conv layer (``train.lrs``: new, classifier,
conv5; ``conv`` for earlier convs when they train). Every model group gets an optimiser
group even while frozen, so the optimiser's layout never changes during a run.
"""

from __future__ import annotations

import torch

from slamperf.train.config import OptimConfig, OptimizerName, SchedulerName
from slamperf.train.model import Group, StereoNet


def param_groups(model: StereoNet, lrs: dict[str, float]) -> list[dict]:
    """One dict per non-empty Group: ``params``, ``lr`` and ``name`` (the Group's value)."""
    by_group: dict[Group, list[torch.nn.Parameter]] = {g: [] for g in Group}
    for name, param in model.named_parameters():
        by_group[model.group_of(name)].append(param)
    return [
        {"params": params, "lr": lrs[group.lr_key], "name": group.value}
        for group, params in by_group.items()
        if params
    ]


def build_optimizer(model: StereoNet, cfg: OptimConfig) -> torch.optim.Optimizer:
    groups = param_groups(model, dict(cfg.lrs))
    if cfg.name == OptimizerName.SGD:
        return torch.optim.SGD(groups, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if cfg.name == OptimizerName.ADAM:
        return torch.optim.Adam(groups, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(groups, weight_decay=cfg.weight_decay)


def build_scheduler(
    optimizer: torch.optim.Optimizer, cfg: OptimConfig, epochs: int
) -> torch.optim.lr_scheduler.LRScheduler:
    """Stepped once per epoch; ``none`` is a constant-factor scheduler so state saves alike."""
    if cfg.scheduler == SchedulerName.STEP:
        return torch.optim.lr_scheduler.StepLR(optimizer, cfg.step_size, gamma=cfg.gamma)
    if cfg.scheduler == SchedulerName.COSINE:
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs)
    return torch.optim.lr_scheduler.ConstantLR(optimizer, factor=1.0, total_iters=0)
