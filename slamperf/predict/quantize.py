"""int8 quantisation, and its price in validation metrics.

At batch 1 the two 4096-wide fully connected layers of AlexNet read ~220 MB of fp32
weights per stereo pair (~88 MB below 128x416 input, where export folds the pooling into
the first of them: :mod:`slamperf.predict.fold`), and the convolutions do the rest. Two variants:

- ``int8`` (dynamic): int8 weights of the backbone's linear layers (MatMul/Gemm),
  activations quantised on the fly; convolutions and the two heads stay fp32. Needs no data.
- ``int8-static`` (ONNX Runtime only): QDQ int8 for convolutions and linear layers with
  per-channel weights and activation ranges calibrated on 128 training frames (min/max),
  which lets ONNX Runtime run the convolutions on the CPU's int8 units (VNNI/AMX). On the
  benchmark's trained model min/max on 128 frames changed the fewest decisions of the
  recipes tried (32 frames; percentile 99.99 / 99.999; entropy, equal to min/max; conv1,
  fc1 or fc2 left fp32), see the README.

A quantised model is only a default when its change against fp32 on the same validation
frames is negligible by :data:`RULE` (:class:`NegligibleRule`: per head, argmax agreement
and the change of accuracy, macro-F1 and quadratic kappa).
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnxruntime.quantization import (
    CalibrationDataReader,
    QuantFormat,
    QuantType,
    quantize_dynamic,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process
from torch import nn
from torch.utils.data import DataLoader

from slamperf.errors import InferenceError
from slamperf.predict.runners import Runner
from slamperf.train.data import TrainDataset
from slamperf.train.metrics import class_metrics
from slamperf.train.model import StereoNet

COMPARED = ("accuracy", "macro_f1", "kappa")
_EPS = 1e-9  # 0.99 - 1.0 is -0.01000000000000001 in floats: a bound hit exactly passes
HEADS = ("t", "r")


def _head_nodes(model: onnx.ModelProto) -> list[str]:
    # "/head_t/Gemm" (ProbabilityNet calls the heads through a method, so no "/net" scope)
    heads = [n.name for n in model.graph.node if n.name.startswith(("/head_t/", "/head_r/"))]
    if len(heads) != 2:
        raise ValueError(f"expected the two head nodes /head_[tr]/..., found {heads}")
    return heads


def quantize_onnx(model: onnx.ModelProto) -> onnx.ModelProto:
    """int8 weights for the backbone's linear layers (MatMul/Gemm); metadata kept.

    The heads stay fp32 (as in :func:`quantize_onnx_static`: they cost nothing and
    quantising them rounds the logits), and so do the pooling matrix products, which are
    averages, not weights.
    """
    keep = _head_nodes(model) + [n.name for n in model.graph.node if "/avgpool/" in n.name]
    linear = [n.name for n in model.graph.node if n.op_type in ("MatMul", "Gemm")]
    if not set(linear) - set(keep):
        raise InferenceError(
            "int8 (dynamic) quantises the backbone's fully connected layers and this model "
            "has none besides its heads (e.g. ResNet); use int8-static or fp32"
        )
    keep += [f"{name}_MatMul" for name in keep]  # the quantiser turns Gemm into MatMul first
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(model, str(src))
        quantize_dynamic(
            str(src),
            str(dst),
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["MatMul", "Gemm"],
            nodes_to_exclude=keep,
        )
        out = onnx.load(str(dst))
    del out.metadata_props[:]
    out.metadata_props.extend(model.metadata_props)
    return out


class _Frames(CalibrationDataReader):
    """Feeds calibration frames one at a time, as the deployed model sees them (batch 1):
    each of the graph's inputs ``names`` from its array in ``inputs``."""

    def __init__(self, names: Sequence[str], inputs: Sequence[np.ndarray]) -> None:
        self._names = list(names)
        self._it = zip(*inputs, strict=True)

    def get_next(self) -> dict[str, np.ndarray] | None:
        frame = next(self._it, None)
        if frame is None:
            return None
        return {n: np.ascontiguousarray(x[None]) for n, x in zip(self._names, frame, strict=True)}


def _inputs(calibration: np.ndarray | Sequence[np.ndarray]) -> tuple[np.ndarray, ...]:
    """One array per model input (a bare array: a one-input model's)."""
    return (calibration,) if isinstance(calibration, np.ndarray) else tuple(calibration)


def quantize_onnx_static(
    model: onnx.ModelProto, calibration: np.ndarray | Sequence[np.ndarray]
) -> onnx.ModelProto:
    """QDQ int8 convolutions and backbone linear layers; ``calibration``: per model input
    (in order) N frames, e.g. (N, 2, H, W) uint8 pairs, (N, 3, rows, cols) range images.

    The two heads and the softmax stay fp32: quantising them would round the logits and
    the probabilities themselves to 256 levels.
    """
    arrays = _inputs(calibration)
    names = [i.name for i in model.graph.input]
    if (
        len(arrays) != len(names)
        or any(a.ndim != 4 or len(a) != len(arrays[0]) for a in arrays)
        or len(arrays[0]) == 0
    ):
        shapes = [a.shape for a in arrays]
        raise ValueError(f"calibration: expected N > 0 frames of each of {names}, got {shapes}")
    heads = _head_nodes(model)
    with tempfile.TemporaryDirectory() as tmp:
        src, pre, dst = (Path(tmp) / f"{n}.onnx" for n in ("fp32", "pre", "int8"))
        onnx.save(model, str(src))
        # shape inference + constant folding first, as ORT's quantiser asks: the exporter
        # shares equal initialisers through Identity nodes, whose consumers it would skip
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(
            str(pre),
            str(dst),
            _Frames(names, arrays),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv", "Gemm"],
            nodes_to_exclude=heads,
        )
        out = onnx.load(str(dst))
    del out.metadata_props[:]
    out.metadata_props.extend(model.metadata_props)
    return out


def _arrays(inputs: torch.Tensor | Sequence[torch.Tensor]) -> tuple[np.ndarray, ...]:
    """A Dataset item's or loader batch's input (a tensor, or a fused model's pair and range
    image) as the runners' positional arrays."""
    parts = (inputs,) if isinstance(inputs, torch.Tensor) else tuple(inputs)
    return tuple(part.numpy() for part in parts)


def calibration_inputs(dataset: TrainDataset, count: int = 128) -> tuple[np.ndarray, ...]:
    """``count`` evenly spaced frames of ``dataset``, one array per model input: e.g.
    ((count, 2, H, W) uint8,) for stereo pairs."""
    n = len(dataset)
    index = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    frames = [_arrays(dataset[int(i)][0]) for i in index]
    return tuple(np.stack(part) for part in zip(*frames, strict=True))


def quantize_torch(net: StereoNet) -> StereoNet:
    """PyTorch's own dynamic int8 quantisation of ``nn.Linear`` (eager backend): a copy of
    ``net``, still a StereoNet (only its Linear submodules are swapped)."""
    return torch.ao.quantization.quantize_dynamic(net, {nn.Linear}, dtype=torch.qint8)


@dataclass(frozen=True)
class NegligibleRule:
    """When a quantised model may replace fp32: it hardly ever changes a decision, and its
    metric change is below what the validation frames can tell apart.

    Per head: at least ``min_agreement`` of the frames keep the fp32 argmax (so accuracy
    moves by at most 1 - min_agreement), accuracy and quadratic kappa move by at most
    ``max_delta`` and macro-F1 by at most ``max_delta_macro_f1``. With n validation frames
    one flipped frame moves accuracy by 1/n (and macro-F1 by about 1/n, more when it
    involves a rare class), so a bound below 1/n would only mean "nothing flipped": on the
    benchmark's 198 validation frames 0.01 admits one or two flips, far below the sampling
    error of accuracy on that set (sqrt(p(1-p)/n) ~ 0.035); on fewer than 100 frames the
    agreement bound demands that no frame flips at all.
    """

    min_agreement: float = 0.99
    max_delta: float = 0.01  # accuracy and kappa
    max_delta_macro_f1: float = 0.02

    def bound(self, metric: str) -> float:
        return self.max_delta_macro_f1 if metric == "macro_f1" else self.max_delta

    def failures(self, report: QuantReport) -> list[str]:
        """Why ``report`` is not negligible (empty when it is)."""
        out = [
            f"{head} agreement {report.agreement[head]:.4f} < {self.min_agreement}"
            for head in HEADS
            if report.agreement[head] < self.min_agreement - _EPS
        ]
        for key, value in report.deltas.items():
            bound = self.bound(key.split(".")[1])
            if abs(value) > bound + _EPS:
                out.append(f"|delta {key}| {abs(value):.4f} > {bound}")
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "min_agreement": self.min_agreement,
            "max_abs_delta": {m: self.bound(m) for m in COMPARED},
        }


RULE = NegligibleRule()


@dataclass(frozen=True)
class QuantReport:
    """A quantised model vs fp32 on the same labelled frames."""

    frames: int
    fp32: Mapping[str, float]  # "{head}.{metric}"
    int8: Mapping[str, float]
    agreement: Mapping[str, float]  # head -> share of frames with the fp32 argmax
    max_abs_prob_diff: float

    @property
    def deltas(self) -> dict[str, float]:
        return {k: self.int8[k] - self.fp32[k] for k in self.fp32}

    def negligible(self, rule: NegligibleRule = RULE) -> bool:
        return not rule.failures(self)

    def as_dict(self, rule: NegligibleRule = RULE) -> dict[str, Any]:
        failures = rule.failures(self)
        return {
            "frames": self.frames,
            "fp32": dict(self.fp32),
            "int8": dict(self.int8),
            "delta": self.deltas,
            "agreement": dict(self.agreement),
            "max_abs_prob_diff": self.max_abs_prob_diff,
            "rule": rule.as_dict(),
            "failures": failures,
            "negligible": not failures,
        }


def _scores(truth: np.ndarray, probs: np.ndarray, K: int) -> dict[str, float]:
    out = {}
    for h, head in enumerate(HEADS):
        values, _ = class_metrics(truth[:, h], probs[:, h], K)
        out.update({f"{head}.{m}": values[m] for m in COMPARED})
    return out


def compare(truth: np.ndarray, fp32: np.ndarray, int8: np.ndarray, K: int) -> QuantReport:
    """truth (N, 2) classes; fp32/int8 (N, 2, K) probabilities of the same frames."""
    same = fp32.argmax(axis=2) == int8.argmax(axis=2)  # (N, 2)
    return QuantReport(
        frames=len(truth),
        fp32=_scores(truth, fp32, K),
        int8=_scores(truth, int8, K),
        agreement={head: float(same[:, h].mean()) for h, head in enumerate(HEADS)},
        max_abs_prob_diff=float(np.abs(fp32 - int8).max()),
    )


def split_probabilities(
    runner: Runner, dataset: TrainDataset, batch_size: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``runner`` (:mod:`slamperf.predict.runners`) over ``dataset`` in order.

    Returns (truth (N, 2) int64 classes, probabilities (N, 2, K) float32).
    """
    truth, probs = [], []
    for inputs, classes, _ in DataLoader(dataset, batch_size=batch_size):
        probs.append(runner(*_arrays(inputs))[0])
        truth.append(classes.numpy())
    return np.concatenate(truth), np.concatenate(probs)
