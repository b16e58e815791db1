"""``slamperf train --profile-steps N``: where a training step's time goes.

Runs N steps (after untimed warm-up ones) of the configured training, with the same
loader, device path (:class:`slamperf.train.feed.Feed`) and epoch-0 freezing stage as
:func:`slamperf.train.train.train`, through the same :func:`slamperf.train.train.train_one_epoch`
with a :class:`slamperf.train.feed.StepMeter` splitting each step into data wait and
compute. Nothing is checkpointed: the run directory gets ``profile.json`` only, so a data
pipeline or device change can be judged in seconds instead of a whole epoch.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from slamperf.atomic import write_text
from slamperf.errors import TrainingError
from slamperf.train import freezing
from slamperf.train.config import parse_train_config
from slamperf.train.data import load_splits
from slamperf.train.feed import Feed, StepMeter
from slamperf.train.targets import Targets
from slamperf.train.train import (
    Run,
    StopFlag,
    build_datasets,
    build_state,
    device_for,
    pretrained_state,
    torch_settings,
    train_loader,
    train_one_epoch,
)

PROFILE = "profile.json"
#: the Feed switches reported, so a profile says which transfer path it measured
FEED_SWITCHES = ("pin_memory", "non_blocking", "channels_last", "amp", "persistent_workers")


def profile_training(
    config: Mapping[str, Any], run_dir: str | Path, steps: int, warmup: int = 1
) -> dict[str, Any]:
    """Time ``steps`` steps of the configured training (after ``warmup``): data wait vs compute.

    Writes ``run_dir/profile.json`` and returns it. Steps run on into later epochs when one
    epoch has fewer batches.
    """
    if steps < 1 or warmup < 0:
        raise TrainingError(f"--profile-steps {steps}: expected >= 1 (warm-up {warmup} >= 0)")
    cfg = parse_train_config(config)
    splits = load_splits(cfg.table, cfg.K, cfg.fold, cfg.model.input.columns)
    datasets = build_datasets(cfg, splits)
    device = device_for(cfg)
    pretrained = pretrained_state(cfg)
    with torch_settings(cfg, device):
        feed = Feed.for_device(device, cfg.workers, cfg.amp)
        state = build_state(cfg, feed, pretrained)
        targets = Targets.fit(cfg.model.formulation, cfg.K, splits.train)
        run = Run(cfg, Path(run_dir), splits, datasets, feed, targets)
        groups = freezing.trainable_groups(cfg.freeze.schedule, 0, cfg.freeze.every)
        freezing.apply(state.model, groups)
        loader = train_loader(cfg, feed, datasets["train"])
        meter = StepMeter(device, steps, warmup)
        while not meter.full:
            train_one_epoch(state, loader, run, StopFlag(), meter)
            state.epoch, state.step = state.epoch + 1, 0
    profile = {
        **meter.profile().as_dict(),
        "batch_size": cfg.batch_size,
        "input_size": list(cfg.model.input_size),
        "workers": cfg.workers,
        "source": "cache" if cfg.cache else "png",
        "feed": {k: getattr(feed, k) for k in FEED_SWITCHES},
    }
    write_text(Path(run_dir) / PROFILE, json.dumps(profile, indent=1, sort_keys=True) + "\n")
    return profile
