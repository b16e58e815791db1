"""Freezing schedules: which parameter groups train in which epoch.

The named schedules follow the paper's Experiment 2 (each adds layers to the previous):
``new-only`` (conv1 and the heads), ``+fc-last`` (and the last pretrained fc layer),
``+fc-all`` (all pretrained fc layers), ``+conv5`` (and the last conv block: the paper's
final model); ``all`` trains everything. ``gradual`` walks through the first four stages,
``every`` epochs per stage, then stays at ``+conv5``.

Frozen parameters keep ``requires_grad=False``; they stay in the optimiser (their
gradients are None, so SGD and Adam skip them), which keeps optimiser state and resume
identical whatever the stage.

The schedules assume ImageNet weights: without them (``model.pretrained: false``) every
layer starts random, and a frozen random layer is a fixed random filter bank that never
learns (the demo's ``+conv5`` once froze conv1-conv4 that way and learned next to nothing).
Such a schedule is allowed, since a frozen random projection is a legitimate control, but
training warns once (:func:`warn_random_frozen`), naming the groups that stay random.
"""

from __future__ import annotations

import logging

from slamperf.errors import ConfigError
from slamperf.train.model import Group, StereoNet

log = logging.getLogger(__name__)

SCHEDULES: dict[str, frozenset[Group]] = {
    "new-only": frozenset({Group.NEW}),
    "+fc-last": frozenset({Group.NEW, Group.FC_LAST}),
    "+fc-all": frozenset({Group.NEW, Group.FC_LAST, Group.FC_REST}),
    "+conv5": frozenset({Group.NEW, Group.FC_LAST, Group.FC_REST, Group.CONV5}),
    "all": frozenset(Group),
}
GRADUAL_STAGES: tuple[str, ...] = ("new-only", "+fc-last", "+fc-all", "+conv5")


def stage_name(schedule: str, epoch: int, every: int = 1) -> str:
    """Name of the fixed schedule in force at ``epoch`` (0-based)."""
    if schedule == "gradual":
        return GRADUAL_STAGES[min(epoch // every, len(GRADUAL_STAGES) - 1)]
    if schedule not in SCHEDULES:
        raise ConfigError(
            f"train.freeze.schedule: unknown {schedule!r}; expected one of "
            f"{sorted(SCHEDULES) + ['gradual']}"
        )
    return schedule


def trainable_groups(schedule: str, epoch: int, every: int = 1) -> frozenset[Group]:
    """Groups that train at ``epoch`` under ``schedule``."""
    return SCHEDULES[stage_name(schedule, epoch, every)]


def random_frozen(schedule: str, every: int, epochs: int, pretrained: bool) -> list[Group]:
    """Groups that stay frozen in some epoch although nothing pretrained is loaded into them.

    Every group is randomly initialised when ``pretrained`` is false (the new layers always
    are, but they train under every schedule). Ordered as :class:`Group`.
    """
    if pretrained:
        return []
    frozen: set[Group] = set()
    for epoch in range(max(epochs, 1)):
        frozen |= set(Group) - trainable_groups(schedule, epoch, every)
    return [g for g in Group if g in frozen]


def warn_random_frozen(schedule: str, every: int, epochs: int, pretrained: bool) -> list[Group]:
    """Log one warning when ``schedule`` freezes randomly initialised groups; return them."""
    groups = random_frozen(schedule, every, epochs, pretrained)
    if groups:
        log.warning(
            "train.freeze.schedule %r freezes %s while model.pretrained is false: those layers "
            "keep their random initial weights; use schedule 'all' to train every layer",
            schedule,
            ", ".join(g.value for g in groups),
        )
    return groups


def apply(model: StereoNet, groups: frozenset[Group]) -> int:
    """Set ``requires_grad`` by group; return the number of trainable parameters (scalars)."""
    count = 0
    for name, param in model.named_parameters():
        param.requires_grad_(model.group_of(name) in groups)
        count += param.numel() if param.requires_grad else 0
    return count
