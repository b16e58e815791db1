"""Feeding the training loop: the CUDA path's switches, batch order, and the step profile."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from torch.utils.data import Dataset
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf.cache.cache import PreprocessParams, build_cache
from slamperf.cli import main
from slamperf.errors import TrainingError
from slamperf.train import freezing
from slamperf.train.config import parse_train_config
from slamperf.train.data import load_splits
from slamperf.train.feed import EpochBatches, Feed, StepMeter, epoch_batches
from slamperf.train.profile import profile_training
from slamperf.train.state import Run
from slamperf.train.targets import Targets
from slamperf.train.train import (
    REQUEUE_EXIT_CODE,
    StopFlag,
    build_datasets,
    build_state,
    torch_settings,
    train_loader,
    train_one_epoch,
)

CPU = torch.device("cpu")
REPO = Path(__file__).resolve().parents[1]


class Slow(Dataset):
    """Wraps a dataset and sleeps per item: a loader that cannot keep up."""

    def __init__(self, inner: Dataset, seconds: float) -> None:
        self.inner, self.seconds = inner, seconds

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int):
        time.sleep(self.seconds)
        return self.inner[i]


class Index(Dataset):
    """Item i is i: shows which indices a loader delivered."""

    def __len__(self) -> int:
        return 10

    def __getitem__(self, i: int) -> int:
        return i


@pytest.fixture(scope="module")
def cached(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("feed")
    table = make_table(root / "data")
    build_cache(table, root / "cache", PreprocessParams(TEST_SIZE), workers=1)
    return table, root / "cache"


def test_cuda_gets_pinned_memory_non_blocking_channels_last_amp_persistent_workers() -> None:
    cuda = Feed.for_device(torch.device("cuda"), workers=2, amp=True)
    assert (cuda.pin_memory, cuda.non_blocking, cuda.channels_last, cuda.amp) == (True,) * 4
    loader = cuda.loader(Index(), EpochBatches(10, 4, seed=0), seed=0)
    assert loader.pin_memory and loader.persistent_workers and loader.num_workers == 2
    once = cuda.loader(Index(), EpochBatches(10, 4, seed=0), seed=0, persistent=False)
    assert not once.persistent_workers
    assert not Feed.for_device(torch.device("cuda"), workers=2, amp=False).amp
    cpu = Feed.for_device(CPU, workers=0, amp=True)
    assert (cpu.pin_memory, cpu.non_blocking, cpu.channels_last, cpu.amp) == (False,) * 4
    loader = cpu.loader(Index(), EpochBatches(10, 4, seed=0), seed=0)
    assert not loader.pin_memory and not loader.persistent_workers


def test_batches_stay_uint8_until_the_device_then_channels_last() -> None:
    pair = torch.randint(0, 256, (3, 2, 8, 12), dtype=torch.uint8)
    feed = Feed(CPU, 0, pin_memory=False, non_blocking=False, channels_last=True, amp=False)
    out = feed.batch(pair)
    assert out.dtype == torch.float32 and torch.equal(out, pair.float())
    assert out.is_contiguous(memory_format=torch.channels_last)
    model = feed.model(torch.nn.Conv2d(2, 4, 3))
    assert model.weight.is_contiguous(memory_format=torch.channels_last)


def test_a_persistent_loader_follows_the_epoch_and_start_step() -> None:
    batches = EpochBatches(10, 4, seed=5)
    loader = Feed(CPU, 1, False, False, False, False).loader(Index(), batches, seed=0)
    assert loader.persistent_workers
    seen = {}
    for epoch in (0, 1):
        batches.set_epoch(epoch)
        seen[epoch] = [b.tolist() for b in loader]
        assert seen[epoch] == epoch_batches(10, 4, 5, epoch)
    assert seen[0] != seen[1]
    batches.set_epoch(1, start=2)
    assert len(loader) == 1 and [b.tolist() for b in loader] == seen[1][2:]
    in_order = EpochBatches(10, 4, seed=5, shuffle=False)
    assert list(in_order) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]] and in_order.total == 3


def _profile_epoch(table: Path, dataset_wrapper, steps: int = 2) -> dict:
    """Run the real training epoch with a StepMeter over (possibly wrapped) PNG data."""
    cfg = parse_train_config(tiny_config(table))  # new-only: the heads train, a short step
    splits = load_splits(cfg.table, cfg.K)
    feed = Feed.for_device(CPU, 0, amp=False)
    state = build_state(cfg, feed, None)
    freezing.apply(state.model, freezing.trainable_groups(cfg.freeze.schedule, 0, cfg.freeze.every))
    targets = Targets.fit(cfg.model.formulation, cfg.K, splits.train)
    dataset = dataset_wrapper(build_datasets(cfg, splits)["train"])
    run = Run(cfg, Path("unused"), splits, {"train": dataset}, feed, targets)
    meter = StepMeter(CPU, steps, warmup=1)
    with torch_settings(cfg, CPU):  # one thread, as the config says
        done = train_one_epoch(state, train_loader(cfg, feed, dataset), run, StopFlag(), meter)
    assert not done and state.step == 1 + steps  # the meter stops the epoch (4 batches) when full
    assert state.running[1] == 4 * (1 + steps)
    return meter.profile().as_dict()


def test_a_slow_dataset_shows_as_data_wait(cached) -> None:
    table, _ = cached
    fast = _profile_epoch(table, lambda d: d)
    slow = _profile_epoch(table, lambda d: Slow(d, 0.3))  # 1.2 s per batch of 4
    for p in (fast, slow):
        assert p["steps"] == 2 and p["samples"] == 8 and p["warmup"] == 1
        assert p["data_wait_share"] + p["compute_share"] == pytest.approx(1.0)
        assert p["step_s"] == pytest.approx((p["data_wait_s"] + p["compute_s"]) / 2)
        assert p["samples_per_s"] == pytest.approx(8 / (p["data_wait_s"] + p["compute_s"]))
        assert p["gpu_peak_memory_mb"] is None
    assert slow["data_wait_s"] >= 2 * 1.2  # two timed batches, each slept 1.2 s
    assert slow["data_wait_share"] > 0.5 and slow["data_wait_share"] > fast["data_wait_share"]


def test_profile_steps_cli_times_the_configured_training(cached, tmp_path, capsys) -> None:
    table, cache = cached
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"train": tiny_config(table, cache=str(cache))}))
    run = tmp_path / "run"
    assert main(["train", "--config", str(config), "--out", str(run), "--profile-steps", "5"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert json.loads((run / "profile.json").read_text()) == printed
    # 16 training rows in batches of 4: warm-up + 5 steps run on into epoch 1
    assert printed["steps"] == 5 and printed["samples"] == 20 and printed["source"] == "cache"
    assert printed["data_wait_share"] + printed["compute_share"] == pytest.approx(1.0)
    assert printed["feed"]["pin_memory"] is False and printed["batch_size"] == 4
    assert sorted(p.name for p in run.iterdir()) == ["profile.json"]  # nothing else written


def test_profile_steps_must_be_positive(cached, tmp_path) -> None:
    table, _ = cached
    with pytest.raises(TrainingError, match=r"--profile-steps 0: expected >= 1"):
        profile_training(tiny_config(table), tmp_path / "run", 0)


@pytest.mark.gpu
def test_profile_on_cuda_runs_the_whole_gpu_path(cached, tmp_path) -> None:
    table, cache = cached
    config = tiny_config(table, cache=str(cache), device="cuda", workers=1, amp=True)
    profile = profile_training(config, tmp_path / "run", 3)
    assert all(profile["feed"].values())  # pinned, non-blocking, channels_last, amp, persistent
    assert profile["gpu_peak_memory_mb"] > 0 and profile["device"] != "cpu"
    assert profile["data_wait_share"] + profile["compute_share"] == pytest.approx(1.0)


def test_sigterm_to_the_whole_job_step_still_checkpoints_with_loader_workers(tmp_path) -> None:
    """SLURM signals every process of the step: the loader workers must leave it to training."""
    table = make_table(tmp_path / "data", {"train": 32, "val": 4})
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"train": tiny_config(table, workers=1, epochs=20)}))
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf", "train", "--config", str(config), "--out", str(run)],
        cwd=REPO, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 240
    while not (run / "history.jsonl").exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "first epoch did not finish in time"
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == REQUEUE_EXIT_CODE, err
    assert "rerun with --resume" in err and "killed by signal" not in err
    assert (run / "checkpoint.pt").is_file() and not (run / "result.json").exists()


def test_cudnn_autotuning_only_for_cuda_runs_and_settings_come_back(cached) -> None:
    table, _ = cached
    cfg = parse_train_config(tiny_config(table))
    before = torch.backends.cudnn.benchmark, torch.are_deterministic_algorithms_enabled()
    with torch_settings(cfg, torch.device("cuda")):
        assert torch.backends.cudnn.benchmark and not torch.are_deterministic_algorithms_enabled()
    with torch_settings(cfg, CPU):
        assert not torch.backends.cudnn.benchmark and torch.are_deterministic_algorithms_enabled()
    assert (torch.backends.cudnn.benchmark, torch.are_deterministic_algorithms_enabled()) == before
