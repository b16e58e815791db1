"""Training input path: uint8 to the device, loader options, data-wait vs compute profile."""

from __future__ import annotations

import time

import pytest
import torch
from infer_tables import make_table
from torch.utils.data import Dataset

from slamperf.infer.cache import PreprocessParams, build_cache
from slamperf.infer.dataset import CachedStereoDataset
from slamperf.infer.pipeline import PipelineOptions, device_batch, make_loader, profile_steps
from slamperf.learn.config import Arch, Conv1Init, Formulation
from slamperf.learn.data import read_table
from slamperf.learn.model import build_model

SIZE = (64, 192)
CPU = torch.device("cpu")
OPTIONS = PipelineOptions(workers=0, channels_last=False)


class Slow(Dataset):
    """Wraps a dataset and sleeps per item: a loader that cannot keep up."""

    def __init__(self, inner: Dataset, seconds: float) -> None:
        self.inner, self.seconds = inner, seconds

    def __len__(self) -> int:
        return len(self.inner)

    def __getitem__(self, i: int):
        time.sleep(self.seconds)
        return self.inner[i]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> CachedStereoDataset:
    root = tmp_path_factory.mktemp("pipeline")
    table = make_table(root / "data", {"00": 12}, shape=(70, 210))
    build_cache(table, root / "cache", PreprocessParams(SIZE))
    return CachedStereoDataset(read_table(table), root / "cache", SIZE, K=5)


def _model() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)


def test_profile_trains_and_splits_wait_from_compute(dataset: CachedStereoDataset) -> None:
    torch.set_num_threads(1)
    model = _model()
    before = model.head_t.weight.detach().clone()
    opt = torch.optim.SGD(model.parameters(), lr=0.01)
    loader = make_loader(dataset, 4, OPTIONS, CPU)
    fast = profile_steps(model, loader, opt, CPU, OPTIONS, steps=2)
    assert not torch.equal(model.head_t.weight, before)  # it really trained
    assert fast.steps == 2 and fast.batch_size == 4 and fast.gpu_peak_memory_mb is None
    assert fast.compute_s > 0 and 0 < fast.data_wait_share < 1
    assert fast.samples_per_s == pytest.approx(8 / (fast.data_wait_s + fast.compute_s))
    slow_loader = make_loader(Slow(dataset, 0.05), 4, OPTIONS, CPU)
    slow = profile_steps(model, slow_loader, opt, CPU, OPTIONS, steps=2)
    assert slow.data_wait_s >= 2 * 4 * 0.05  # every item's sleep is counted as waiting
    assert slow.data_wait_s > fast.data_wait_s + 0.3


def test_batches_stay_uint8_until_the_device(dataset: CachedStereoDataset) -> None:
    loader = make_loader(dataset, 4, OPTIONS, CPU)
    assert len(loader) == 3 and loader.drop_last
    pair, classes, _ = next(iter(loader))
    assert pair.dtype == torch.uint8 and pair.shape == (4, 2, *SIZE)
    moved = device_batch(pair, CPU, PipelineOptions(channels_last=True))
    assert moved.dtype == torch.float32 and torch.equal(moved, pair.float())
    assert moved.is_contiguous(memory_format=torch.channels_last)
    workers = make_loader(dataset, 4, PipelineOptions(workers=1), CPU)
    assert workers.persistent_workers and not workers.pin_memory  # pinning is for CUDA only
    got = torch.cat([p for p, _, _ in workers])  # shuffled: compare as sets of frame sums
    assert got.shape == (12, 2, *SIZE)
    sums = sorted(int(dataset[i][0].sum()) for i in range(12))
    assert sorted(int(p.sum()) for p in got) == sums
