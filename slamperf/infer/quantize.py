"""int8 quantisation, and its price in validation metrics.

At batch 1 the two 4096-wide fully connected layers of AlexNet read ~220 MB of fp32
weights per stereo pair, and the convolutions do the rest of the work. Two variants:

- ``int8`` (dynamic): int8 weights of the linear layers (MatMul/Gemm), activations
  quantised on the fly; convolutions stay fp32. Needs no data.
- ``int8-static`` (ONNX Runtime only): QDQ int8 for convolutions and linear layers with
  per-channel weights and activation ranges calibrated on training frames (min/max), which
  lets ONNX Runtime run the convolutions on the CPU's int8 units (VNNI/AMX).

A quantised model is only a default when its metric change against fp32 on the same
validation frames is negligible: :data:`NEGLIGIBLE` (absolute change of accuracy, macro-F1
and quadratic kappa, each head).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Mapping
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
from torch import nn
from torch.utils.data import DataLoader, Dataset

from slamperf.learn.metrics import class_metrics

NEGLIGIBLE = 0.005
COMPARED = ("accuracy", "macro_f1", "kappa")
HEADS = ("t", "r")


def quantize_onnx(model: onnx.ModelProto) -> onnx.ModelProto:
    """int8 weights for MatMul/Gemm (the linear layers); metadata kept."""
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(model, str(src))
        quantize_dynamic(
            str(src), str(dst), weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"]
        )
        out = onnx.load(str(dst))
    del out.metadata_props[:]
    out.metadata_props.extend(model.metadata_props)
    return out


class _Frames(CalibrationDataReader):
    """Feeds calibration pairs one at a time, as the deployed model sees them (batch 1)."""

    def __init__(self, pairs: np.ndarray) -> None:
        self._it = iter(pairs)

    def get_next(self) -> dict[str, np.ndarray] | None:
        pair = next(self._it, None)
        return None if pair is None else {"pair": np.ascontiguousarray(pair[None])}


def quantize_onnx_static(model: onnx.ModelProto, calibration: np.ndarray) -> onnx.ModelProto:
    """QDQ int8 convolutions and backbone linear layers; ``calibration`` (N, 2, H, W) uint8.

    The two heads and the softmax stay fp32: quantising them would round the logits and
    the probabilities themselves to 256 levels.
    """
    if calibration.ndim != 4 or calibration.dtype != np.uint8 or len(calibration) == 0:
        raise ValueError(f"calibration: expected (N, 2, H, W) uint8, got {calibration.shape}")
    heads = [
        n.name for n in model.graph.node if n.name.startswith(("/net/head_t/", "/net/head_r/"))
    ]
    if len(heads) != 2:
        raise ValueError(f"expected the two head nodes /net/head_[tr]/..., found {heads}")
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(model, str(src))
        quantize_static(
            str(src),
            str(dst),
            _Frames(calibration),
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


def calibration_pairs(dataset: Dataset, count: int = 32) -> np.ndarray:
    """``count`` evenly spaced pairs of ``dataset`` -> (count, 2, H, W) uint8."""
    n = len(dataset)
    index = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(int))
    return np.stack([dataset[int(i)][0].numpy() for i in index])


def quantize_torch(net: nn.Module) -> nn.Module:
    """PyTorch's own dynamic int8 quantisation of ``nn.Linear`` (eager backend)."""
    return torch.ao.quantization.quantize_dynamic(net, {nn.Linear}, dtype=torch.qint8)


@dataclass(frozen=True)
class QuantReport:
    """fp32 vs int8 on one labelled split; ``negligible`` decides whether int8 may be default."""

    frames: int
    fp32: Mapping[str, float]  # "{head}.{metric}"
    int8: Mapping[str, float]
    max_abs_prob_diff: float
    argmax_agreement: float  # fraction of (frame, head) with the same predicted class
    threshold: float = NEGLIGIBLE

    @property
    def deltas(self) -> dict[str, float]:
        return {k: self.int8[k] - self.fp32[k] for k in self.fp32}

    @property
    def negligible(self) -> bool:
        return all(abs(v) <= self.threshold for v in self.deltas.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "fp32": dict(self.fp32),
            "int8": dict(self.int8),
            "delta": self.deltas,
            "max_abs_prob_diff": self.max_abs_prob_diff,
            "argmax_agreement": self.argmax_agreement,
            "threshold_abs_delta": self.threshold,
            "compared": list(COMPARED),
            "negligible": self.negligible,
        }


def _scores(truth: np.ndarray, probs: np.ndarray, K: int) -> dict[str, float]:
    out = {}
    for h, head in enumerate(HEADS):
        values, _ = class_metrics(truth[:, h], probs[:, h], K)
        out.update({f"{head}.{m}": values[m] for m in COMPARED})
    return out


def compare(truth: np.ndarray, fp32: np.ndarray, int8: np.ndarray, K: int) -> QuantReport:
    """truth (N, 2) classes; fp32/int8 (N, 2, K) probabilities of the same frames."""
    agree = float((fp32.argmax(axis=2) == int8.argmax(axis=2)).mean())
    return QuantReport(
        frames=len(truth),
        fp32=_scores(truth, fp32, K),
        int8=_scores(truth, int8, K),
        max_abs_prob_diff=float(np.abs(fp32 - int8).max()),
        argmax_agreement=agree,
    )


def split_probabilities(
    runner: Callable[[np.ndarray], np.ndarray], dataset: Dataset, batch_size: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``runner`` ((B, 2, H, W) uint8 -> (B, 2, K)) over ``dataset`` in order.

    Returns (truth (N, 2) int64 classes, probabilities (N, 2, K) float32).
    """
    truth, probs = [], []
    for pairs, classes, _ in DataLoader(dataset, batch_size=batch_size):
        probs.append(runner(pairs.numpy()))
        truth.append(classes.numpy())
    return np.concatenate(truth), np.concatenate(probs)
