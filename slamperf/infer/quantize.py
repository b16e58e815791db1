"""Dynamic int8 quantisation of the linear layers, and its price in validation metrics.

At batch 1 the two 4096-wide fully connected layers of AlexNet read ~220 MB of fp32
weights per stereo pair, which dominates single-thread latency; int8 weights (activations
quantised on the fly) read a quarter of that. Convolutions stay fp32: dynamically quantised
convolutions were slower under ONNX Runtime here. A quantised model is only a default when
its metric change against fp32 on the same validation frames is negligible:
:data:`NEGLIGIBLE` (absolute change of accuracy, macro-F1 and quadratic kappa, each head).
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
from onnxruntime.quantization import QuantType, quantize_dynamic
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
