"""Runners: one callable per backend, ``*inputs -> (probabilities (B, 2, K),
out-of-distribution scores (B,))``, both float32; the inputs are the model's
(:attr:`slamperf.predict.model_io.ModelInfo.inputs`, in order: a stereo model's
``(B, 2, H, W)`` uint8 pairs, a lidar model's ``(B, 3, rows, cols)`` float32 range images).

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

Outputs = tuple[np.ndarray, np.ndarray]  # probabilities (B, 2, K), ood scores (B,)
Runner = Callable[..., Outputs]  # (*inputs: np.ndarray) -> Outputs


def torch_runner(module: torch.nn.Module) -> Runner:
    def run(*inputs: np.ndarray) -> Outputs:
        with torch.inference_mode():
            probs, ood = module(*(torch.from_numpy(x) for x in inputs))
            return probs.numpy(), ood.numpy()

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
    names = [i.name for i in session.get_inputs()]

    def run(*inputs: np.ndarray) -> Outputs:
        probs, ood = session.run(["probabilities", "ood"], dict(zip(names, inputs, strict=True)))
        return probs, ood

    return run
