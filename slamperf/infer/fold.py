"""Fold StereoNet's input normalisation into its first convolution, for export.

:class:`~slamperf.learn.model.StereoNet` turns each grey image into three identical
channels (L L L R R R) and normalises them per channel before conv1. Both steps are linear,
so conv1 can read the two raw [0, 255] planes directly:

- weights ``W2[o, s] = sum_j W[o, 3s + j] / std[3s + j]`` (2 instead of 6 input channels:
  a third of conv1's multiply-adds, and no Cast/Tile/Sub/Div over six full-size planes);
- the constant part ``b - W * pad0(mean / std)`` becomes a per-position offset map. It is
  not a per-channel bias because conv1 zero-pads in normalised space, where zero is raw
  value ``mean``: the border outputs see a different constant than the interior ones.

The result equals the original network to float rounding (tested), and an int8 graph
quantises its input, raw uint8 values, without loss.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from slamperf.learn.model import StereoNet


class RawConv(nn.Module):
    """conv1 on raw (B, 2, H, W) float pixel values, plus a fixed (1, O, H', W') offset."""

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
    """(B, 2, H, W) uint8 -> (B, 2, outputs), the same function as ``net`` at one input size."""

    def __init__(self, net: StereoNet, size: tuple[int, int]) -> None:
        super().__init__()
        self.backbone = copy.deepcopy(net.backbone).eval()
        self.head_t, self.head_r = copy.deepcopy(net.head_t), copy.deepcopy(net.head_r)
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

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        features = self.backbone(pair.float())
        return torch.stack([self.head_t(features), self.head_r(features)], dim=1)
