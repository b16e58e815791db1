"""Trained models for inference: load a run's checkpoint, wrap it to output probabilities.

A training run directory holds ``checkpoint.pt`` (docs/design.md); its ``identity`` (arch,
K, formulation, input size, input kind) says how to rebuild the network. Inference works
on the model's inputs (:attr:`ModelInfo.inputs`, batch first): a stereo model's ``pair``
``(B, 2, H, W)`` uint8 already resized to its input size, a lidar model's ``range_image``
``(B, 3, rows, cols)`` float32 as :func:`slamperf.cache.range_image.project` makes it from
a scan (with the run's own projection parameters, :attr:`ModelInfo.range_image`), a
``stereo+lidar`` model's both, in that order. It returns ``(B, 2, K)`` float32 class
probabilities (softmax over K of the logits divided by the
head's temperature; row 0 translational head, row 1 rotational head) and ``(B,)`` float32
out-of-distribution scores (the distance of the penultimate features to the training
split's, :class:`slamperf.train.calibration.FeatureStats`; above
:attr:`ModelInfo.ood_threshold` a frame is flagged), so every backend and exported file has
that one signature: inputs ``pair`` and/or ``range_image``, outputs ``probabilities`` and
``ood``. The temperatures (:mod:`slamperf.train.calibration`,
fitted on val after training; 1.0 for a checkpoint without them) travel in
:class:`ModelInfo`, so an export made from the run applies the same ones and says so in its
metadata.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from slamperf.cache.range_image import CHANNELS, RangeImageParams
from slamperf.errors import InferenceError, SlamperfError
from slamperf.train.config import Arch, Conv1Init, Formulation, InputKind, ModelConfig
from slamperf.train.model import StereoNet, build_network

if TYPE_CHECKING:  # fold imports this module (MatrixPool)
    from slamperf.predict.fold import RawInputNet


@dataclass(frozen=True)
class InputSpec:
    """One input of a model: its name in every exported file, shape of one item, dtype."""

    name: str
    shape: tuple[int, int, int]
    dtype: type[np.generic]

    def describe(self) -> str:
        return f"(B, {', '.join(map(str, self.shape))}) {np.dtype(self.dtype).name}"


@dataclass(frozen=True)
class ModelInfo:
    """What a consumer of a model must know: its classes, its inputs and their sizes."""

    arch: str
    K: int
    input_size: tuple[int, int]  # (height, width) of the stereo images
    precision: str = "fp32"  # "int8" after quantisation of the linear layers
    temperature: tuple[float, float] = (1.0, 1.0)  # (T_t, T_r) the logits are divided by
    ood_threshold: float | None = None  # flag above it; None: no feature statistics fitted
    input: str = InputKind.STEREO.value  # an InputKind value: the sensors the model reads
    # a lidar model's projection (scan -> range image), exactly as in training
    range_image: RangeImageParams | None = None

    @property
    def kind(self) -> InputKind:
        return InputKind(self.input)

    @property
    def projection(self) -> RangeImageParams:
        """The range-image parameters of a model that reads scans (a bug to ask otherwise)."""
        assert self.range_image is not None, f"a {self.input} model has no range image"
        return self.range_image

    @property
    def inputs(self) -> tuple[InputSpec, ...]:
        """The model's positional inputs, in order: ``pair`` (stereo), ``range_image`` (lidar)."""
        out = []
        if self.kind.stereo:
            out.append(InputSpec("pair", (2, *self.input_size), np.uint8))
        if self.kind.lidar:
            out.append(InputSpec("range_image", (len(CHANNELS), *self.projection.size), np.float32))
        return tuple(out)

    def examples(self, batch: int = 1) -> tuple[torch.Tensor, ...]:
        """Zero inputs of every :attr:`inputs` (tracing, shape inference)."""
        return tuple(
            torch.from_numpy(np.zeros((batch, *spec.shape), spec.dtype)) for spec in self.inputs
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "arch": self.arch,
            "K": self.K,
            "input_size": list(self.input_size),
            "precision": self.precision,
            "temperature": list(self.temperature),
            "ood_threshold": self.ood_threshold,
            "input": self.input,
            "range_image": None if self.range_image is None else self.range_image.as_dict(),
        }

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str) -> ModelInfo:
        try:
            height, width = (int(v) for v in data["input_size"])
            precision = str(data.get("precision", "fp32"))
            t, r = (float(v) for v in data.get("temperature", (1.0, 1.0)))
            if not (t > 0 and r > 0):
                raise ValueError("temperatures must be positive")
            threshold = data.get("ood_threshold")
            threshold = None if threshold is None else float(threshold)
            kind = InputKind(data.get("input", InputKind.STEREO.value))
        except (KeyError, TypeError, ValueError) as err:
            raise InferenceError(
                f"{where}: model metadata {dict(data)!r} lacks arch, K or input_size [H, W] "
                "(or has a temperature that is not two positive numbers, or an input that is "
                f"not one of {[k.value for k in InputKind]})"
            ) from err
        projection = None
        if kind.lidar:
            section = data.get("range_image")
            if not isinstance(section, Mapping):
                raise InferenceError(
                    f"{where}: a {kind.value} model without its range_image parameters "
                    "(rows, cols, fov_up, fov_down, min_range, max_range)"
                )
            try:
                projection = RangeImageParams.from_config(
                    {k: v for k, v in section.items() if k != "channels"}
                )
            except SlamperfError as err:
                raise InferenceError(f"{where}: range_image: {err}") from err
        return cls(
            str(data["arch"]),
            int(data["K"]),
            (height, width),
            precision,
            (t, r),
            threshold,
            kind.value,
            projection,
        )

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), sort_keys=True)


def checkpoint_path(model: str | Path) -> Path:
    """A run directory (its checkpoint.pt) or a checkpoint file."""
    path = Path(model)
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.is_file():
        raise InferenceError(f"{path}: no checkpoint (give a training run directory or a .pt file)")
    return path


def _read_checkpoint(path: Path, mmap: bool = False) -> dict[str, Any]:
    """The checkpoint's payload (``mmap``: tensors mapped, not read: for its identity)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except Exception as err:  # torch raises several types for unreadable files
        raise InferenceError(f"{path}: not a readable checkpoint: {err}") from err
    if not isinstance(ckpt, dict) or "identity" not in ckpt or "model" not in ckpt:
        raise InferenceError(f"{path}: not a slamperf training checkpoint (identity, model)")
    return ckpt


def trained_input(model: str | Path) -> InputKind:
    """The sensors a run directory's / checkpoint's model reads, without building it."""
    path = checkpoint_path(model)
    value = _read_checkpoint(path, mmap=True)["identity"].get("input", InputKind.STEREO.value)
    try:
        return InputKind(value)
    except ValueError as err:
        raise InferenceError(f"{path}: identity input {value!r} is not a model input") from err


def load_trained(model: str | Path) -> tuple[StereoNet, ModelInfo]:
    """Rebuild the network of a run directory / checkpoint in eval mode on the CPU."""
    path = checkpoint_path(model)
    ckpt = _read_checkpoint(path)
    identity = ckpt["identity"]
    if identity.get("formulation") != Formulation.CLASSIFICATION.value:
        raise InferenceError(
            f"{path}: formulation {identity.get('formulation')!r}: the predictor needs a "
            "classification model (class probabilities per head)"
        )
    calibration = ckpt.get("calibration") or {}
    temperature = calibration.get("temperature", {"t": 1.0, "r": 1.0})
    ood = calibration.get("ood") or {}
    info = ModelInfo.from_mapping(
        {
            **identity,
            "temperature": [temperature.get("t"), temperature.get("r")],
            "ood_threshold": ood.get("threshold"),
            "range_image": _trained_projection(path, ckpt),
        },
        str(path),
    )
    config = ModelConfig(
        Arch(info.arch),
        Formulation.CLASSIFICATION,
        pretrained=False,
        weights=None,
        conv1_init=Conv1Init.RANDOM,
        input_size=info.input_size,
        input=info.kind,
        range_image=info.range_image,
    )
    net = build_network(config, info.K, None)
    try:
        net.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise InferenceError(
            f"{path}: weights do not fit {info.arch} with K={info.K}: {str(err).splitlines()[0]}"
        ) from err
    if ood:
        try:
            net.feature_mean.copy_(torch.as_tensor(ood["mean"]))
            net.feature_scale.copy_(torch.as_tensor(ood["scale"]))
        except (KeyError, RuntimeError) as err:
            raise InferenceError(
                f"{path}: calibration.ood has no feature mean/scale of the backbone's width "
                f"({net.feature_mean.numel()}): {err}"
            ) from err
    return net.eval(), info


def _trained_projection(path: Path, ckpt: Mapping[str, Any]) -> Mapping[str, Any] | None:
    """The range-image parameters a lidar model was trained with (its resolved config's
    ``train.model.range_image``), checked against the identity's rows x cols; None for a
    stereo model."""
    identity = ckpt["identity"]
    if not InputKind(identity.get("input", InputKind.STEREO.value)).lidar:
        return None
    config = ckpt.get("config") or {}
    section = ((config.get("train") or {}).get("model") or {}).get("range_image")
    if not isinstance(section, Mapping):
        raise InferenceError(
            f"{path}: a model.input {identity['input']!r} checkpoint without "
            "config.train.model.range_image: the scans cannot be projected as in training"
        )
    size = [section.get("rows"), section.get("cols")]
    if identity.get("range_image") not in (None, size):
        raise InferenceError(
            f"{path}: identity range_image {identity['range_image']} but its config "
            f"projects to {size} (rows, cols)"
        )
    return section


class ProbabilityNet(nn.Module):
    """The model's inputs (:attr:`ModelInfo.inputs`) -> ((B, 2, K) float32 calibrated
    probabilities, (B,) float32 out-of-distribution scores); the exported signature.
    ``net``: a StereoNet (or LidarNet, FusedNet) or a
    :class:`~slamperf.predict.fold.RawInputNet` (``features``, ``heads``, the buffers
    ``feature_mean``/``feature_scale``); ``temperature``: (T_t, T_r), each head's logits
    are divided by its own."""

    net: StereoNet | RawInputNet
    temperature: torch.Tensor  # a buffer, (1, 2, 1)

    def __init__(
        self, net: StereoNet | RawInputNet, temperature: tuple[float, float] = (1.0, 1.0)
    ) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("temperature", torch.tensor(temperature).view(1, 2, 1))

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.net.features(*inputs)
        probs = torch.softmax(self.net.heads(features).float() / self.temperature, dim=2)
        z = (features.float() - self.net.feature_mean) / self.net.feature_scale
        return probs, (z * z).mean(dim=1)


def _pool_matrix(n_in: int, n_out: int) -> torch.Tensor:
    """(n_out, n_in) averaging matrix with AdaptiveAvgPool's bins: [floor(i n/m), ceil((i+1) n/m))."""
    matrix = torch.zeros(n_out, n_in)
    for i in range(n_out):
        start, end = (i * n_in) // n_out, -(-((i + 1) * n_in) // n_out)
        matrix[i, start:end] = 1.0 / (end - start)
    return matrix


class MatrixPool(nn.Module):
    """AdaptiveAvgPool2d for one fixed input size, as two matrix products.

    ONNX's exporter refuses adaptive pooling whose output size does not divide the input
    (AlexNet at 128x416 pools 3x12 features to 6x6); the same averages written as
    ``P_h @ x @ P_w^T`` export everywhere and agree with PyTorch to float rounding.
    """

    rows: torch.Tensor  # buffers: (out_h, in_h) and (in_w, out_w)
    cols: torch.Tensor

    def __init__(self, in_hw: tuple[int, int], out_hw: tuple[int, int]) -> None:
        super().__init__()
        self.register_buffer("rows", _pool_matrix(in_hw[0], out_hw[0]))
        self.register_buffer("cols", _pool_matrix(in_hw[1], out_hw[1]).T.contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.rows @ x @ self.cols


def _output_size(pool: nn.AdaptiveAvgPool2d, in_hw: tuple[int, int]) -> tuple[int, int]:
    """The pool's (height, width) output for input ``in_hw``: None keeps the input's size."""
    size = pool.output_size
    height, width = (size, size) if size is None or isinstance(size, int) else size
    return (in_hw[0] if height is None else height, in_hw[1] if width is None else width)


def fixed_size(
    net: StereoNet, size: tuple[int, int], range_size: tuple[int, int] | None = None
) -> StereoNet:
    """A copy of ``net`` with every AdaptiveAvgPool2d replaced by a :class:`MatrixPool`, for
    stereo input ``size`` (H, W) and, for a model that reads scans, range images of
    ``range_size`` (rows, cols)."""
    out = copy.deepcopy(net).eval()
    info = ModelInfo(
        net.arch.value,
        net.outputs,
        size,
        input=net.input_kind.value,
        range_image=None if range_size is None else _sized(range_size),
    )
    shapes: dict[str, tuple[int, int]] = {}
    pools = {n: m for n, m in out.named_modules() if isinstance(m, nn.AdaptiveAvgPool2d)}
    hooks = [
        m.register_forward_hook(lambda _m, inp, _o, n=n: shapes.__setitem__(n, inp[0].shape[2:]))
        for n, m in pools.items()
    ]
    with torch.no_grad():
        out(*info.examples())
    for h in hooks:
        h.remove()
    for name, module in pools.items():
        in_hw = (int(shapes[name][0]), int(shapes[name][1]))
        parent = out.get_submodule(name.rsplit(".", 1)[0]) if "." in name else out
        setattr(parent, name.rsplit(".", 1)[-1], MatrixPool(in_hw, _output_size(module, in_hw)))
    return out


def _sized(range_size: tuple[int, int]) -> RangeImageParams:
    """Projection parameters of ``range_size`` (only the size matters to shapes)."""
    return RangeImageParams.from_config({"rows": range_size[0], "cols": range_size[1]})
