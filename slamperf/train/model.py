"""The stereo network: a torchvision backbone with a 6-channel first conv and two heads.

Input: a stereo pair as ``(B, 2, H, W)`` grey values in [0, 255] (uint8 or float; channel 0
= left camera image_0, channel 1 = right camera image_1), already resized to the model's
input size. The model itself replicates each grey image to 3 channels, normalises them
with the ImageNet statistics the pretrained filters expect, and stacks them into 6
channels, so training, the online predictor and exported models share one preprocessing.
Output: ``(B, 2, n)`` with ``[:, 0]`` the translational head and ``[:, 1]`` the rotational
head; ``n = K`` logits for classification, ``n = 1`` for regression.

Input size (``train.model.input_size``, default 64x208): KITTI frames are 1241x376
(aspect 3.3); 64x208 scales both axes by about 0.17 (aspect kept within 2 %). It is the
default because the model is meant to run online beside SLAM on the robot's CPU: on one
2 GHz AVX2 core the exported model at 64x208 (convolutions ~4x cheaper than at 128x416,
the pooling folded into the first fully connected layer, int8 linear layers) fits the
15 ms budget, and at 128x416 it does not (README, "Online latency"). 128x416 holds about
as many pixels as the classic 224x224 and leaves AlexNet a 3x12 conv5 map (64x208: 1x5),
which suits fine-tuning ImageNet filters on a GPU when latency does not matter; adaptive
pooling turns either into the 6x6 the classifier expects.

Backbones are registered in :data:`BACKBONES` (name -> :class:`Backbone`). Each names the
parameter groups that freezing schedules and per-group learning rates refer to:
``new`` (the modified conv1 and the heads), ``fc_last``/``fc_rest`` (pretrained classifier
layers, last and the others), ``conv5`` (last conv block) and ``conv`` (earlier convs).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Protocol

import torch
import torchvision
from torch import nn

from slamperf.errors import TrainingError
from slamperf.train.config import Arch, Conv1Init, Formulation

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Group(enum.StrEnum):
    """Parameter groups; the value is the key of ``train.lrs`` that sets its learning rate."""

    NEW = "new"
    FC_LAST = "fc_last"
    FC_REST = "fc_rest"
    CONV5 = "conv5"
    CONV = "conv"

    @property
    def lr_key(self) -> str:
        return {"fc_last": "classifier", "fc_rest": "classifier"}.get(self.value, self.value)


class Backbone(Protocol):
    """How one torchvision architecture becomes a stereo feature extractor."""

    weights_enum: type[torchvision.models.WeightsEnum]

    def build(self) -> nn.Module:
        """The torchvision model with ImageNet's layout (so pretrained state dicts load)."""

    def adapt(self, net: nn.Module, conv1_from_rgb: bool) -> int:
        """Swap conv1 for a 6-channel one and drop the 1000-way layer; return feature width."""

    def groups(self) -> Mapping[str, Group]:
        """Parameter-name prefix (within the backbone) -> group; conv1 is always ``new``."""


def init_layer(module: nn.Module) -> None:
    """He initialisation for conv/hidden linear layers (ReLU follows), bias 0.

    torchvision's AlexNet keeps PyTorch's default init, which shrinks the activation
    variance several-fold per layer: trained from scratch, its logits start (and stay for
    many epochs) at zero. Used for every layer that does not come from pretrained weights.
    """
    if isinstance(module, nn.Conv2d):
        nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
    elif isinstance(module, nn.Linear):
        nn.init.kaiming_normal_(module.weight, mode="fan_in", nonlinearity="relu")
    else:
        return
    if module.bias is not None:
        nn.init.zeros_(module.bias)


def _init_head(head: nn.Linear) -> None:
    """Small logits at the start: every class equally likely, no head dominates the loss."""
    nn.init.normal_(head.weight, std=0.01)
    nn.init.zeros_(head.bias)


def _six_channel(conv: nn.Conv2d, from_rgb: bool) -> nn.Conv2d:
    """A copy of ``conv`` taking 6 channels; optionally its RGB filters on both images, halved.

    Halving keeps the response to a stereo pair of identical images equal to the original
    filter's response to one image, so the pretrained activations' scale is kept.
    """
    new = nn.Conv2d(
        6,
        conv.out_channels,
        kernel_size=conv.kernel_size,
        stride=conv.stride,
        padding=conv.padding,
        bias=conv.bias is not None,
    )
    init_layer(new)
    if from_rgb:
        with torch.no_grad():
            new.weight.copy_(torch.cat([conv.weight, conv.weight], dim=1) / 2)
            if conv.bias is not None:
                new.bias.copy_(conv.bias)
    return new


class AlexNetBackbone:
    weights_enum = torchvision.models.AlexNet_Weights

    def build(self) -> nn.Module:
        return torchvision.models.alexnet(weights=None)

    def adapt(self, net: nn.Module, conv1_from_rgb: bool) -> int:
        net.features[0] = _six_channel(net.features[0], conv1_from_rgb)
        width = net.classifier[6].in_features
        net.classifier[6] = nn.Identity()
        return width

    def groups(self) -> Mapping[str, Group]:
        return {
            "features.0.": Group.NEW,
            "features.3.": Group.CONV,
            "features.6.": Group.CONV,
            "features.8.": Group.CONV,
            "features.10.": Group.CONV5,
            "classifier.1.": Group.FC_REST,
            "classifier.4.": Group.FC_LAST,
        }


class ResNet18Backbone:
    """ResNet-18: a single fc layer (replaced), so the classifier groups are empty."""

    weights_enum = torchvision.models.ResNet18_Weights

    def build(self) -> nn.Module:
        return torchvision.models.resnet18(weights=None)

    def adapt(self, net: nn.Module, conv1_from_rgb: bool) -> int:
        net.conv1 = _six_channel(net.conv1, conv1_from_rgb)
        width = net.fc.in_features
        net.fc = nn.Identity()
        return width

    def groups(self) -> Mapping[str, Group]:
        return {
            "conv1.": Group.NEW,
            "bn1.": Group.CONV,
            "layer1.": Group.CONV,
            "layer2.": Group.CONV,
            "layer3.": Group.CONV,
            "layer4.": Group.CONV5,
        }


BACKBONES: dict[Arch, Backbone] = {
    Arch.ALEXNET: AlexNetBackbone(),
    Arch.RESNET18: ResNet18Backbone(),
}


class StereoNet(nn.Module):
    """Backbone + two heads; see the module docstring for input/output shapes."""

    def __init__(self, arch: Arch, backbone: nn.Module, width: int, outputs: int) -> None:
        super().__init__()
        self.arch = arch
        self.outputs = outputs
        self.backbone = backbone
        self.head_t = nn.Linear(width, outputs)
        self.head_r = nn.Linear(width, outputs)
        _init_head(self.head_t)
        _init_head(self.head_r)
        mean = torch.tensor(IMAGENET_MEAN * 2).view(1, 6, 1, 1) * 255.0
        std = torch.tensor(IMAGENET_STD * 2).view(1, 6, 1, 1) * 255.0
        self.register_buffer("mean", mean, persistent=False)
        self.register_buffer("std", std, persistent=False)
        # the training split's penultimate features, per feature (mean, spread), for the
        # out-of-distribution score; set after training (slamperf.train.calibration), not
        # part of the state dict (the checkpoint's ``calibration`` holds them)
        self.register_buffer("feature_mean", torch.zeros(width), persistent=False)
        self.register_buffer("feature_scale", torch.ones(width), persistent=False)

    def features(self, pair: torch.Tensor) -> torch.Tensor:
        """pair: (B, 2, H, W) grey in [0, 255] -> (B, width) penultimate features."""
        x = pair.to(self.mean.dtype).repeat_interleave(3, dim=1)  # (B, 6, H, W): L L L R R R
        x = (x - self.mean) / self.std
        return self.backbone(x)

    def heads(self, features: torch.Tensor) -> torch.Tensor:
        """(B, width) features -> (B, 2, outputs)."""
        return torch.stack([self.head_t(features), self.head_r(features)], dim=1)

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        """pair: (B, 2, H, W) grey in [0, 255] -> (B, 2, outputs)."""
        return self.heads(self.features(pair))

    def group_of(self, name: str) -> Group:
        """Group of the parameter called ``name`` in ``self.named_parameters()``."""
        if name.startswith(("head_t.", "head_r.")):
            return Group.NEW
        inner = name.removeprefix("backbone.")
        for prefix, group in BACKBONES[self.arch].groups().items():
            if inner.startswith(prefix):
                return group
        raise TrainingError(f"parameter {name!r} of {self.arch} belongs to no group (a bug)")


def build_model(
    arch: Arch,
    K: int,
    formulation: Formulation,
    conv1_init: Conv1Init,
    pretrained_state: Mapping[str, torch.Tensor] | None,
) -> StereoNet:
    """Build the stereo network; load ``pretrained_state`` (ImageNet layout) into the backbone.

    Uses the global torch RNG for the random initialisation, so seed it first.
    """
    spec = BACKBONES[arch]
    net = spec.build()
    if pretrained_state is None:
        net.apply(init_layer)
    else:
        try:
            net.load_state_dict(pretrained_state)
        except RuntimeError as err:
            raise TrainingError(
                f"pretrained weights do not fit torchvision's {arch}: {str(err).splitlines()[0]}"
            ) from err
    from_rgb = conv1_init == Conv1Init.PRETRAINED
    if from_rgb and pretrained_state is None:
        raise TrainingError("conv1_init 'pretrained' needs pretrained weights")
    width = spec.adapt(net, from_rgb)
    outputs = K if formulation == Formulation.CLASSIFICATION else 1
    return StereoNet(arch, net, width, outputs)
