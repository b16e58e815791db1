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

Lidar (``train.model.input: lidar``, :class:`LidarNet`): the scan's range image
``(B, 3, rows, cols)`` float32 (range in metres, reflectance, valid mask; see
:mod:`slamperf.cache.range_image`) through the same backbone, its first conv taking those 3
channels (always randomly initialised: no ImageNet filter fits a range image). The model
scales the range as ``log1p(r) / log1p(max_range)`` (near structure keeps its resolution),
so every channel is in [0, 1] and an empty pixel is 0. A range image wraps around in azimuth: every
convolution pads its width circularly (:class:`AzimuthConv`; its height with zeros), so the
first and last columns are neighbours and a wide image (64x1024) is read without squashing.
``stereo+lidar`` (:class:`FusedNet`): both backbones side by side, their features
concatenated into the two heads (late fusion); ``forward(pair, image)``.

Backbones are registered in :data:`BACKBONES` (name -> :class:`Backbone`). Each names the
parameter groups that freezing schedules and per-group learning rates refer to:
``new`` (the modified conv1 and the heads), ``fc_last``/``fc_rest`` (pretrained classifier
layers, last and the others), ``conv5`` (last conv block) and ``conv`` (earlier convs).
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Mapping
from typing import Protocol, TypeVar

import torch
import torchvision
from torch import nn

from slamperf.errors import TrainingError
from slamperf.train.config import Arch, Conv1Init, Formulation, InputKind, ModelConfig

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

    def adapt(self, net: nn.Module, conv1_from_rgb: bool, channels: int = 6) -> int:
        """Swap conv1 for a ``channels``-channel one (6: a stereo pair's two RGB copies) and
        drop the 1000-way layer; return the feature width."""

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


def _first_conv(conv: nn.Conv2d, from_rgb: bool, channels: int = 6) -> nn.Conv2d:
    """A copy of ``conv`` taking ``channels`` channels; optionally (6 channels only) its RGB
    filters on both images, halved.

    Halving keeps the response to a stereo pair of identical images equal to the original
    filter's response to one image, so the pretrained activations' scale is kept.
    """
    if from_rgb and channels != 6:
        raise TrainingError(f"conv1 from RGB filters needs 6 input channels, not {channels}")
    new = nn.Conv2d(
        channels,
        conv.out_channels,
        kernel_size=_pair(conv.kernel_size),
        stride=_pair(conv.stride),
        padding=conv.padding if isinstance(conv.padding, str) else _pair(conv.padding),
        bias=conv.bias is not None,
    )
    init_layer(new)
    if from_rgb:
        with torch.no_grad():
            new.weight.copy_(torch.cat([conv.weight, conv.weight], dim=1) / 2)
            if conv.bias is not None and new.bias is not None:  # both or neither
                new.bias.copy_(conv.bias)
    return new


def _pair(value: tuple[int, ...]) -> tuple[int, int]:
    """A Conv2d's (height, width) setting: torch types it as a tuple of any length."""
    height, width = value
    return height, width


M = TypeVar("M", bound=nn.Module)


def _layer(net: nn.Module, name: str, kind: type[M]) -> M:
    """Submodule ``name`` of a torchvision model, checked to be the ``kind`` its layout has."""
    layer = net.get_submodule(name)
    if not isinstance(layer, kind):
        raise TrainingError(
            f"{name} of the torchvision model: {type(layer).__name__}, expected "
            f"{kind.__name__} (a torchvision version with another layout?)"
        )
    return layer


def _adapt(net: nn.Module, conv1: str, last: str, from_rgb: bool, channels: int) -> int:
    """:meth:`Backbone.adapt` for a layout whose first conv is ``conv1`` and whose 1000-way
    layer is ``last``: swap the one (:func:`_first_conv`), drop the other, return its width."""
    net.set_submodule(conv1, _first_conv(_layer(net, conv1, nn.Conv2d), from_rgb, channels))
    width = _layer(net, last, nn.Linear).in_features
    net.set_submodule(last, nn.Identity())
    return width


class AlexNetBackbone:
    weights_enum = torchvision.models.AlexNet_Weights

    def build(self) -> nn.Module:
        return torchvision.models.alexnet(weights=None)

    def adapt(self, net: nn.Module, conv1_from_rgb: bool, channels: int = 6) -> int:
        return _adapt(net, "features.0", "classifier.6", conv1_from_rgb, channels)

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

    def adapt(self, net: nn.Module, conv1_from_rgb: bool, channels: int = 6) -> int:
        return _adapt(net, "conv1", "fc", conv1_from_rgb, channels)

    def groups(self) -> Mapping[str, Group]:
        return {
            "conv1.": Group.NEW,
            "bn1.": Group.CONV,
            "layer1.": Group.CONV,
            "layer2.": Group.CONV,
            "layer3.": Group.CONV,
            "layer4.": Group.CONV5,
        }


class MobileNetV3SmallBackbone:
    """MobileNetV3-Small: depthwise-separable blocks, 1.5 M parameters, a 576 -> 1024 -> 1000
    classifier (its last layer dropped).

    For the online lidar predictor: on one CPU thread at the default 64x1024 range image
    it runs in a fraction of AlexNet's time (whose batch-1 cost is its 9216 -> 4096 -> 4096
    classifier, memory-bound, and wide convolutions), so fp32 meets issue 16's latency
    target without a quantisation the negligible-change rule must admit
    (docs/benchmarks.md). conv1 comes with its BatchNorm in block ``features.0``; both are
    ``new`` (the norm's statistics describe the replaced filters' outputs). ``conv5`` is the
    last resolution stage (blocks 9-12, stride 32), ``fc_last`` the one pretrained
    classifier layer kept. Its convolutions pad, so any input size works (no ``MIN_SIDE``).
    """

    weights_enum = torchvision.models.MobileNet_V3_Small_Weights

    def build(self) -> nn.Module:
        # BatchNorm momentum: torchvision's 0.01 suits ImageNet's long training; after the
        # ~100 steps of a short study on a few hundred frames it would leave eval's running
        # statistics two-thirds of the way from their initial 0 / 1. PyTorch's default 0.1
        # (the layout, hence every state dict, is the same).
        norm = functools.partial(nn.BatchNorm2d, eps=0.001, momentum=0.1)
        return torchvision.models.mobilenet_v3_small(weights=None, norm_layer=norm)

    def adapt(self, net: nn.Module, conv1_from_rgb: bool, channels: int = 6) -> int:
        return _adapt(net, "features.0.0", "classifier.3", conv1_from_rgb, channels)

    def groups(self) -> Mapping[str, Group]:
        return {
            "features.0.": Group.NEW,
            **{f"features.{i}.": Group.CONV for i in range(1, 9)},
            **{f"features.{i}.": Group.CONV5 for i in range(9, 13)},
            "classifier.0.": Group.FC_LAST,
        }


BACKBONES: dict[Arch, Backbone] = {
    Arch.ALEXNET: AlexNetBackbone(),
    Arch.RESNET18: ResNet18Backbone(),
    Arch.MOBILENET_V3_SMALL: MobileNetV3SmallBackbone(),
}


class AzimuthConv(nn.Module):
    """``conv`` with its width padded circularly (azimuth wraps) and its height with zeros.

    Slices and a concatenation rather than ``F.pad(mode="circular")``: the same arithmetic,
    and every exporter (TorchScript, ONNX) takes it.
    """

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        assert not isinstance(conv.padding, str)  # _circular_in_azimuth wraps numeric padding
        pad_h, self.pad_w = _pair(conv.padding)
        conv.padding = (pad_h, 0)
        self.conv = conv

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.pad_w
        if p:
            x = torch.cat([x[..., -p:], x, x[..., :p]], dim=-1)
        return self.conv(x)


def _circular_in_azimuth(net: nn.Module) -> None:
    """Wrap every convolution of ``net`` that pads its width in :class:`AzimuthConv`.

    Parameter names gain ``.conv`` (``features.3.conv.weight``), so the backbones' group
    prefixes still match.
    """
    for name, child in list(net.named_children()):
        if isinstance(child, nn.Conv2d) and not isinstance(child.padding, str) and child.padding[1]:
            setattr(net, name, AzimuthConv(child))
        else:
            _circular_in_azimuth(child)


def _stereo_input(pair: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """(B, 2, H, W) grey in [0, 255] -> (B, 6, H, W) ImageNet-normalised, L L L R R R."""
    x = pair.to(mean.dtype).repeat_interleave(3, dim=1)
    return (x - mean) / std


def lidar_input(image: torch.Tensor, log_max: float) -> torch.Tensor:
    """(B, 3, rows, cols) range (m), reflectance, valid -> each channel in [0, 1], and 0 in
    every channel where no point landed (an empty pixel adds nothing to a convolution)."""
    image = image.float()
    return torch.cat([torch.log1p(image[:, :1]) / log_max, image[:, 1:]], dim=1)


class StereoNet(nn.Module):
    """Backbone + two heads; see the module docstring for input/output shapes."""

    # buffers (register_buffer): mean, std (1, 6, 1, 1) in pixel units; feature_mean,
    # feature_scale (width,)
    mean: torch.Tensor
    std: torch.Tensor
    feature_mean: torch.Tensor
    feature_scale: torch.Tensor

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
        return self.backbone(_stereo_input(pair, self.mean, self.std))

    def heads(self, features: torch.Tensor) -> torch.Tensor:
        """(B, width) features -> (B, 2, outputs)."""
        return torch.stack([self.head_t(features), self.head_r(features)], dim=1)

    #: the input the network reads (export and the predictor dispatch on it)
    input_kind = InputKind.STEREO
    #: module attributes holding a backbone (parameter-name prefixes)
    branches: tuple[str, ...] = ("backbone",)

    def forward(self, pair: torch.Tensor) -> torch.Tensor:
        """pair: (B, 2, H, W) grey in [0, 255] -> (B, 2, outputs)."""
        return self.heads(self.features(pair))

    def group_of(self, name: str) -> Group:
        """Group of the parameter called ``name`` in ``self.named_parameters()``."""
        if name.startswith(("head_t.", "head_r.")):
            return Group.NEW
        branch, _, inner = name.partition(".")
        if branch in self.branches:
            for prefix, group in BACKBONES[self.arch].groups().items():
                if inner.startswith(prefix):
                    return group
        raise TrainingError(f"parameter {name!r} of {self.arch} belongs to no group (a bug)")


class LidarNet(StereoNet):
    """Backbone on the range image + two heads; see the module docstring."""

    input_kind = InputKind.LIDAR

    def __init__(
        self, arch: Arch, backbone: nn.Module, width: int, outputs: int, max_range: float
    ) -> None:
        super().__init__(arch, backbone, width, outputs)
        self.log_max = float(torch.log1p(torch.tensor(max_range)))

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """image: (B, 3, rows, cols) range image -> (B, width) penultimate features."""
        return self.backbone(lidar_input(image, self.log_max))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image: (B, 3, rows, cols) range image -> (B, 2, outputs)."""
        return self.heads(self.features(image))


class FusedNet(StereoNet):
    """A stereo and a lidar backbone, features concatenated into the two heads."""

    input_kind = InputKind.FUSED
    branches = ("backbone", "lidar_backbone")

    def __init__(
        self,
        arch: Arch,
        backbone: nn.Module,
        lidar_backbone: nn.Module,
        width: int,
        outputs: int,
        max_range: float,
    ) -> None:
        super().__init__(arch, backbone, 2 * width, outputs)
        self.lidar_backbone = lidar_backbone
        self.log_max = float(torch.log1p(torch.tensor(max_range)))

    def features(self, pair: torch.Tensor, image: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """pair (B, 2, H, W) grey, image (B, 3, rows, cols) -> (B, 2 * width): both branches'
        penultimate features, stereo first."""
        stereo = self.backbone(_stereo_input(pair, self.mean, self.std))
        lidar = self.lidar_backbone(lidar_input(image, self.log_max))
        return torch.cat([stereo, lidar], dim=1)

    def forward(self, pair: torch.Tensor, image: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """pair (B, 2, H, W) grey, image (B, 3, rows, cols) range image -> (B, 2, outputs)."""
        return self.heads(self.features(pair, image))


def _backbone(arch: Arch, pretrained_state: Mapping[str, torch.Tensor] | None) -> nn.Module:
    """The torchvision model, ImageNet weights loaded (else He-initialised)."""
    net = BACKBONES[arch].build()
    if pretrained_state is None:
        net.apply(init_layer)
    else:
        try:
            net.load_state_dict(pretrained_state)
        except RuntimeError as err:
            raise TrainingError(
                f"pretrained weights do not fit torchvision's {arch}: {str(err).splitlines()[0]}"
            ) from err
    return net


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
    spec, net = BACKBONES[arch], _backbone(arch, pretrained_state)
    from_rgb = conv1_init == Conv1Init.PRETRAINED
    if from_rgb and pretrained_state is None:
        raise TrainingError("conv1_init 'pretrained' needs pretrained weights")
    width = spec.adapt(net, from_rgb)
    outputs = K if formulation == Formulation.CLASSIFICATION else 1
    return StereoNet(arch, net, width, outputs)


def _lidar_backbone(
    arch: Arch, pretrained_state: Mapping[str, torch.Tensor] | None
) -> tuple[nn.Module, int]:
    """A backbone whose conv1 takes the range image's channels, padded circularly in width."""
    net = _backbone(arch, pretrained_state)
    width = BACKBONES[arch].adapt(net, False, channels=3)
    _circular_in_azimuth(net)
    return net, width


def build_network(
    model: ModelConfig, K: int, pretrained_state: Mapping[str, torch.Tensor] | None
) -> StereoNet:
    """The network ``train.model.input`` asks for (stereo, lidar or both); seed torch first.

    The lidar branch's conv1 is random whatever ``conv1_init`` says (it sees no RGB); its
    other layers take ``pretrained_state`` like the stereo backbone.
    """
    outputs = K if model.formulation == Formulation.CLASSIFICATION else 1
    stereo = build_model(model.arch, K, model.formulation, model.conv1_init, pretrained_state)
    if model.input == InputKind.STEREO:
        return stereo
    if model.range_image is None:
        raise TrainingError(f"model.input {model.input.value!r} needs model.range_image")
    lidar, width = _lidar_backbone(model.arch, pretrained_state)
    max_range = model.range_image.max_range
    if model.input == InputKind.LIDAR:
        return LidarNet(model.arch, lidar, width, outputs, max_range)
    return FusedNet(model.arch, stereo.backbone, lidar, width, outputs, max_range)
