"""Fold linear steps of StereoNet into neighbouring layers, for export (exact algebra).

Input normalisation into the first convolution (:class:`RawInputNet`):

:class:`~slamperf.train.model.StereoNet` turns each grey image into three identical
channels (L L L R R R) and normalises them per channel before conv1. Both steps are linear,
so conv1 can read the two raw [0, 255] planes directly:

- weights ``W2[o, s] = sum_j W[o, 3s + j] / std[3s + j]`` (2 instead of 6 input channels:
  a third of conv1's multiply-adds, and no Cast/Tile/Sub/Div over six full-size planes);
- the constant part ``b - W * pad0(mean / std)`` becomes a per-position offset map. It is
  not a per-channel bias because conv1 zero-pads in normalised space, where zero is raw
  value ``mean``: the border outputs see a different constant than the interior ones.

The result equals the original network to float rounding (tested), and an int8 graph
quantises its input, raw uint8 values, without loss. A ``stereo+lidar`` model's stereo branch
is folded the same way; its lidar branch (and a lidar model) keeps the range scaling of
:func:`slamperf.train.model.lidar_input`, which is not linear (``log1p``), inside the graph.

Adaptive pooling into the first fully connected layer (:func:`fold_pool_into_classifier`):
AlexNet pools its conv5 map to 6x6 before a 9216 -> 4096 layer. Below 128x416 input that
map is smaller than 6x6 (64x208: 1x5; a 64x1024 range image: 1x31), so the pooling only copies and averages it up to
9216 values; pooling and layer are both linear, so one layer reading the 1280 values of
the map itself does the same with 7.2x fewer weights: that layer's ~150 MB of fp32 weights,
most of a frame's time on one CPU thread, shrink to ~21 MB.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from slamperf.predict.model_io import MatrixPool
from slamperf.train.model import FusedNet, StereoNet, lidar_input


class RawConv(nn.Module):
    """conv1 on raw (B, 2, H, W) float pixel values, plus a fixed (1, O, H', W') offset."""

    offset: torch.Tensor  # a buffer

    def __init__(self, conv: nn.Conv2d, weight: torch.Tensor, offset: torch.Tensor) -> None:
        super().__init__()
        self.stride, self.padding, self.dilation = conv.stride, conv.padding, conv.dilation
        self.weight = nn.Parameter(weight, requires_grad=False)
        self.register_buffer("offset", offset)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (
            F.conv2d(x, self.weight, None, self.stride, self.padding, self.dilation) + self.offset
        )


class RawInputNet(nn.Module):
    """(B, 2, H, W) uint8 [, (B, 3, rows, cols) range image] -> (B, 2, outputs), the same
    function as ``net`` (a StereoNet or FusedNet) at one input size."""

    feature_mean: torch.Tensor  # buffers, copied from ``net``
    feature_scale: torch.Tensor

    def __init__(self, net: StereoNet, size: tuple[int, int]) -> None:
        super().__init__()
        self.backbone = copy.deepcopy(net.backbone).eval()
        self.head_t, self.head_r = copy.deepcopy(net.head_t), copy.deepcopy(net.head_r)
        # a fused model's lidar branch, unchanged
        self.lidar_backbone: nn.Module | None = None
        self.log_max = 1.0
        if isinstance(net, FusedNet):
            self.lidar_backbone = copy.deepcopy(net.lidar_backbone).eval()
            self.log_max = net.log_max
        name, conv = next(
            (n, m) for n, m in self.backbone.named_modules() if isinstance(m, nn.Conv2d)
        )
        if conv.in_channels != 6 or conv.groups != 1:
            raise ValueError(f"{name}: expected the 6-channel stereo conv1, got {conv}")
        mean, std = net.mean.view(6), net.std.view(6)
        with torch.no_grad():
            scaled = conv.weight / std.view(1, 6, 1, 1)
            weight = scaled.view(conv.out_channels, 2, 3, *conv.kernel_size).sum(dim=2)
            plane = (mean / std).view(1, 6, 1, 1).expand(1, 6, *size)
            offset = -F.conv2d(plane, conv.weight, None, conv.stride, conv.padding, conv.dilation)
            if conv.bias is not None:
                offset = offset + conv.bias.view(1, -1, 1, 1)
        parent = self.backbone.get_submodule(name.rpartition(".")[0])
        setattr(parent, name.rpartition(".")[2], RawConv(conv, weight, offset.contiguous()))
        self.register_buffer("feature_mean", net.feature_mean.clone())
        self.register_buffer("feature_scale", net.feature_scale.clone())

    def features(self, pair: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 2, H, W) uint8 [, range image] -> (B, width), as :meth:`StereoNet.features`
        (:meth:`FusedNet.features`)."""
        stereo = self.backbone(pair.float())
        if self.lidar_backbone is None:
            return stereo
        assert image is not None, "a stereo+lidar model reads a range image too"
        return torch.cat([stereo, self.lidar_backbone(lidar_input(image, self.log_max))], dim=1)

    def heads(self, features: torch.Tensor) -> torch.Tensor:
        return torch.stack([self.head_t(features), self.head_r(features)], dim=1)

    def forward(self, pair: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        return self.heads(self.features(pair, image))


def fold_pool_into_classifier(net: StereoNet) -> StereoNet:
    """A copy of ``net`` whose classifiers' first layers read the pooling's input directly.

    ``net`` must come from :func:`slamperf.predict.model_io.fixed_size` (its adaptive
    pooling a :class:`~slamperf.predict.model_io.MatrixPool`). With pooled ``y = P_h x P_w^T``
    and ``fc(y) = W y + b``: ``W'[o, c, a, b] = sum_ij W[o, c, i, j] P_h[i, a] P_w[j, b]``.
    Each backbone (``net.branches``: a fused model has two) is folded where that shrinks
    its layer; ``net`` is returned unchanged where none would (the pooling's input is at
    least as large as its output, e.g. AlexNet at 128x416) or the backbone has no
    pooling -> Dropout -> Linear classifier (ResNets pool to 1x1 and stay as they are).
    """
    folds = {b: _pool_fold(getattr(net, b)) for b in net.branches}
    if not any(folds.values()):
        return net
    out = copy.deepcopy(net).eval()
    for branch, fold in folds.items():
        if fold is not None:
            index, layer = fold
            backbone = getattr(out, branch)
            backbone.avgpool = nn.Identity()
            backbone.set_submodule(f"classifier.{index}", layer)
    return out


def _pool_fold(backbone: nn.Module) -> tuple[int, nn.Linear] | None:
    """(index in the classifier, the folded first layer) of one backbone, or None."""
    pool = getattr(backbone, "avgpool", None)
    classifier = getattr(backbone, "classifier", None)
    if not isinstance(pool, MatrixPool) or not isinstance(classifier, nn.Sequential):
        return None
    index = next((i for i, m in enumerate(classifier) if not isinstance(m, nn.Dropout)), None)
    fc = classifier[index] if index is not None else None
    (out_h, in_h), (in_w, out_w) = pool.rows.shape, pool.cols.shape
    if index is None or not isinstance(fc, nn.Linear) or in_h * in_w >= out_h * out_w:
        return None
    channels = fc.in_features // (out_h * out_w)
    if channels * out_h * out_w != fc.in_features:
        raise ValueError(f"{fc}: in_features is not channels x {out_h} x {out_w}")
    with torch.no_grad():
        weight = fc.weight.view(fc.out_features, channels, out_h, out_w)
        folded = torch.einsum("ocij,ia,bj->ocab", weight, pool.rows, pool.cols)
        layer = nn.Linear(channels * in_h * in_w, fc.out_features, bias=fc.bias is not None)
        layer.weight.copy_(folded.reshape(fc.out_features, -1))
        if fc.bias is not None:
            layer.bias.copy_(fc.bias)
    return index, layer
