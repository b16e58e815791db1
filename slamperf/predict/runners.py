"""Runners: one callable per backend, ``(B, 2, H, W) uint8 -> (B, 2, K) float32``.

Shared by the predictor (which adds resizing and checks) and by export's validation of
quantised variants, so both measure exactly the code that serves a robot.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

Runner = Callable[[np.ndarray], np.ndarray]  # (B, 2, H, W) uint8 -> (B, 2, K) float32


def torch_runner(module: torch.nn.Module) -> Runner:
    def run(pairs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return module(torch.from_numpy(pairs)).numpy()

    return run


def ort_session(model: onnx.ModelProto | Path, threads: int | None) -> ort.InferenceSession:
    """CPU session with every graph optimisation; ``threads`` intra-op threads (None: ORT's)."""
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.intra_op_num_threads = threads or 0
    opts.inter_op_num_threads = 1
    source = str(model) if isinstance(model, Path) else model.SerializeToString()
    return ort.InferenceSession(source, opts, providers=["CPUExecutionProvider"])


def ort_runner(session: ort.InferenceSession) -> Runner:
    def run(pairs: np.ndarray) -> np.ndarray:
        return session.run(None, {"pair": pairs})[0]

    return run
