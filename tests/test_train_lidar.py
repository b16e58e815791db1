"""Lidar and stereo+lidar models: the network, the features baseline, training end to end."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torchvision
from lidar_scans import LIDAR_SIZE, add_scans
from train_tables import make_table, tiny_config

from slamperf.cache.cache import LidarParams, build_cache
from slamperf.cache.range_image import RangeImageParams
from slamperf.errors import ConfigError, DatasetError, TrainingError
from slamperf.train.baselines import lidar_features, pair_features, scan_features
from slamperf.train.config import Arch, InputKind, parse_train_config
from slamperf.train.data import LidarDataset, load_splits
from slamperf.train.model import AzimuthConv, FusedNet, LidarNet, _lidar_backbone, build_network
from slamperf.train.train import build_datasets, train

RANGE_IMAGE = {"rows": LIDAR_SIZE[0], "cols": LIDAR_SIZE[1]}


def _config(table: Path, kind: str, **overrides: object) -> dict:
    base = tiny_config(table)
    model = {**base["model"], "input": kind, "range_image": RANGE_IMAGE}
    return tiny_config(table, model=model, **overrides)


def test_azimuth_padding_is_circular() -> None:
    """A 3x3 conv with a 1-pixel padding: column 0 sees the last column, rows see zeros."""
    conv = torch.nn.Conv2d(1, 1, 3, padding=1, bias=False)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0, 1, 0] = 1.0  # output(r, c) = input(r, c - 1)
    wrapped = AzimuthConv(conv)
    x = torch.arange(12.0).view(1, 1, 3, 4)
    assert torch.equal(
        wrapped(x)[0, 0], torch.tensor([[3.0, 0, 1, 2], [7, 4, 5, 6], [11, 8, 9, 10]])
    )
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0, 0, 1] = 1.0  # output(r, c) = input(r - 1, c): zero above row 0
    assert torch.equal(wrapped(x)[0, 0, 0], torch.zeros(4))


def test_lidar_network_shapes_and_groups(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data")
    for kind, cls in (("lidar", LidarNet), ("stereo+lidar", FusedNet)):
        cfg = parse_train_config({"train": _config(table, kind)})
        torch.manual_seed(0)
        net = build_network(cfg.model, 5, None)
        assert type(net) is cls and net.input_kind == InputKind(kind)
        image = torch.rand(2, 3, *LIDAR_SIZE) * 50
        out = net(image) if kind == "lidar" else net(torch.rand(2, 2, 64, 192) * 255, image)
        assert out.shape == (2, 2, 5)
        groups = {net.group_of(n) for n, _ in net.named_parameters()}
        assert {g.value for g in groups} == {"new", "fc_last", "fc_rest", "conv5", "conv"}
        convs = [m for m in net.modules() if isinstance(m, AzimuthConv)]
        assert len(convs) >= 5


def test_augment_is_refused_for_a_lidar_model(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data")
    with pytest.raises(ConfigError, match="train.augment: photometric"):
        parse_train_config({"train": _config(table, "lidar", augment={"brightness": 0.2})})


def test_scan_features_of_a_corridor_and_a_street() -> None:
    """Hand-built range images: walls on both sides only (a corridor: its normals span
    one direction, so both ratios are ~0) vs walls, ground and a front wall (all three)."""
    p = RangeImageParams.from_config({"rows": 32, "cols": 128, "fov_up": 10.0, "fov_down": -10.0})
    elev = np.radians(10.0 - (np.arange(32) + 0.5) * 20.0 / 32)[:, None]
    az = np.pi * (1 - 2 * (np.arange(128) + 0.5) / 128)[None, :]
    side = 3.0 / np.abs(np.sin(az) * np.cos(elev))  # walls at y = +-3 m
    corridor = np.stack([np.minimum(side, 100.0), np.ones_like(side), (side < 100) * 1.0])
    corridor[0][corridor[2] == 0] = 0
    f = scan_features(corridor.astype(np.float32), p.fov_up, p.fov_down)
    assert f[0] == pytest.approx(corridor[2].mean())
    assert f[4] < 1e-6 and f[5] < 1e-6
    front = 8.0 / np.maximum(np.cos(az) * np.cos(elev), 1e-9)  # a wall at x = 8 m
    ground = np.where(elev < 0, 1.5 / np.maximum(-np.sin(elev), 1e-9), np.inf) * np.ones_like(az)
    street = np.minimum(np.minimum(side, np.where(front > 0, front, np.inf)), ground)
    image = np.stack([street, np.ones_like(street), np.ones_like(street)]).astype(np.float32)
    g = scan_features(image, p.fov_up, p.fov_down)
    assert g[4] > 0.01 and g[5] > 0.1  # ground and front wall constrain z and x
    assert g[1] == pytest.approx(street.mean(), rel=1e-5)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


BARS = {
    "lidar": lambda: lidar_features([(np.full((3, 8, 16), 5.0, np.float32),)] * 2, 3.0, -25.0),
    "stereo": lambda: pair_features([(np.full((2, 32, 32), 128, np.uint8),)] * 2),
}


@pytest.mark.parametrize("kind", list(BARS))
def test_features_progress_bar_follows_the_terminal_switch(
    kind: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """As every other bar (tqdm's ``disable=None``): drawn on a terminal, silent in a log."""
    for stream, drawn in ((_Terminal(), True), (io.StringIO(), False)):
        monkeypatch.setattr("sys.stderr", stream)
        assert BARS[kind]().shape == (2, 6)
        assert ("features" in stream.getvalue()) is drawn, stream.getvalue()


@pytest.mark.parametrize("kind", ["lidar", "stereo+lidar"])
def test_lidar_and_fused_models_learn_a_short_study(tmp_path: Path, kind: str) -> None:
    """From scratch (Adam, 16 frames, 4 epochs) on scans whose returns thin out with the
    class: training loss falls;
    the lidar features baseline is reported beside the model; a lidar cache gives the items
    projecting gives."""
    table = add_scans(make_table(tmp_path / "data", {"train": 16, "val": 8}))
    lrs = dict.fromkeys(("new", "classifier", "conv5", "conv"), 1e-3)
    adam = {"name": "adam", "weight_decay": 0.0}
    config = _config(table, kind, epochs=4, freeze={"schedule": "all"}, lrs=lrs, optimizer=adam,
                     baselines=True)  # fmt: skip
    result = train(config, tmp_path / "run")
    history = [json.loads(x) for x in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert history[-1]["train.loss"] < history[0]["train.loss"] - 0.1
    assert result["model"]["input"] == kind and result["model"]["range_image"] == list(LIDAR_SIZE)
    assert result["baseline.features.train.t.accuracy"] > 0.5  # valid share tells the classes
    if kind == "lidar":  # a lidar cache: the same items, or refused when it does not fit
        cache = tmp_path / "lidar-cache"
        build_cache(table, cache, LidarParams(RangeImageParams.from_config(RANGE_IMAGE)), 1)
        cfg = parse_train_config({"train": {**config, "lidar_cache": str(cache)}})
        splits = load_splits(cfg.table, cfg.K, columns=cfg.model.input.columns)
        cached, projected = (
            build_datasets(cfg, splits)["val"],
            LidarDataset(splits.val, cfg.model.range_image),
        )
        assert all(torch.equal(cached[i][0], projected[i][0]) for i in range(len(splits.val)))
        wide = {**config, "lidar_cache": str(cache), "model": {**config["model"],
                "range_image": {"rows": 64, "cols": 512}}}  # fmt: skip
        with pytest.raises(TrainingError, match=r"train.lidar_cache .* does not fit .* 64x512"):
            train(wide, tmp_path / "w")


def test_a_lidar_model_needs_scans(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data")  # velodyne paths that do not exist
    with pytest.raises(DatasetError, match=r"row 0, column velodyne: scan .* does not exist"):
        train(_config(table, "lidar"), tmp_path / "run")


def test_azimuth_padding_of_a_strided_depthwise_conv_matches_numpy_wrap() -> None:
    """A depthwise (groups = channels) 5x5 stride-2 conv, as MobileNet has: the wrapped conv
    equals the unpadded conv of numpy's wrap-padded (width) / zero-padded (height) input."""
    torch.manual_seed(1)
    conv = torch.nn.Conv2d(4, 4, 5, stride=2, padding=2, groups=4, bias=False)
    x = torch.rand(1, 4, 6, 16)
    padded = np.pad(x.numpy(), ((0, 0), (0, 0), (0, 0), (2, 2)), mode="wrap")
    padded = np.pad(padded, ((0, 0), (0, 0), (2, 2), (0, 0)))
    want = torch.nn.functional.conv2d(torch.from_numpy(padded), conv.weight, stride=2, groups=4)
    got = AzimuthConv(conv)(x)
    assert got.shape == (1, 4, 3, 8)
    torch.testing.assert_close(got, want)


def test_mobilenet_lidar_net_is_invariant_to_an_azimuth_roll_by_its_stride() -> None:
    """Every MobileNetV3-Small convolution pads circularly in azimuth and the net pools
    globally, so rolling the range image by a multiple of the total stride (32) leaves the
    output unchanged; conv1 takes the 3 range-image channels."""
    torch.manual_seed(0)
    backbone, width = _lidar_backbone(Arch.MOBILENET_V3_SMALL, None)
    net = LidarNet(Arch.MOBILENET_V3_SMALL, backbone, width, 5, 80.0).eval()
    # the width torchvision's own model feeds its 1000-way layer
    assert width == torchvision.models.mobilenet_v3_small().classifier[3].in_features
    first = next(m for m in net.modules() if isinstance(m, torch.nn.Conv2d))
    assert first.in_channels == 3
    image = torch.rand(2, 3, *LIDAR_SIZE) * 50
    with torch.no_grad():  # the penultimate features (the fresh heads' logits are ~1e-7)
        out = net.features(image)
        rolled = net.features(torch.roll(image, 64, dims=-1))
        shifted = net.features(torch.roll(image, 5, dims=-1))
    scale = float(out.abs().max())
    assert scale > 0
    torch.testing.assert_close(rolled, out, atol=1e-5 * scale, rtol=1e-5)
    assert float((shifted - out).abs().max()) > 1e-3 * scale  # the comparison can fail
    wrapped = [m.conv for m in net.modules() if isinstance(m, AzimuthConv)]
    padded = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size[1] > 1]
    assert len(wrapped) == len(padded) and any(c.groups > 1 for c in wrapped)
