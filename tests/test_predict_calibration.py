"""The temperatures training fitted reach every export: same calibrated probabilities as the
PyTorch model (TorchScript, ONNX, int8), and the metadata says which temperatures."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from predict_tables import make_table

from slamperf.kitti import load_image
from slamperf.label.table import read_rows
from slamperf.predict.export import FP32_TOLERANCE, ExportFormat, read_info
from slamperf.predict.model_io import load_trained
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor
from slamperf.predict.release import ExportPrecision, export_release
from slamperf.train import checkpoint
from slamperf.train.config import Arch, Conv1Init, Formulation
from slamperf.train.model import build_model

SIZE = (64, 192)
TEMPERATURE = {"t": 2.5, "r": 0.6}  # far from 1, one softer and one sharper


def _save_run(run: Path, temperature: dict[str, float] | None) -> Path:
    torch.manual_seed(4)
    net = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    with torch.no_grad():  # distinct but unsaturated probabilities (log p stays finite)
        net.head_t.weight.mul_(40)
        net.head_r.weight.mul_(40)
    identity = {"arch": "alexnet", "K": 5, "formulation": "classification",
                "input_size": list(SIZE)}  # fmt: skip
    payload = {"model": net.state_dict(), "identity": identity}
    if temperature is not None:
        payload["calibration"] = {"temperature": temperature}
    checkpoint.save(run / "checkpoint.pt", payload)
    return run


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("calib")
    table = make_table(root / "data", {"00": 4, "01": 4}, shape=(70, 210))
    return {"root": root, "table": table, "hot": _save_run(root / "hot", TEMPERATURE),
            "plain": _save_run(root / "plain", None)}  # fmt: skip


def _pairs(world: dict[str, Path]) -> np.ndarray:
    rows = read_rows(world["table"])
    return np.stack(
        [
            [
                cv2.resize(load_image(rows[side][i]), SIZE[::-1], interpolation=cv2.INTER_AREA)
                for side in ("image_0", "image_1")
            ]  # fmt: skip
            for i in range(len(rows))
        ]
    )


def _scaled(probs: np.ndarray) -> np.ndarray:
    """Temperature applied by hand to uncalibrated probabilities: log p = z - logsumexp(z),
    so softmax(log p / T) = softmax(z / T)."""
    t = np.array([TEMPERATURE["t"], TEMPERATURE["r"]]).reshape(1, 2, 1)
    z = np.log(probs.astype(np.float64)) / t
    e = np.exp(z - z.max(axis=2, keepdims=True))
    return e / e.sum(axis=2, keepdims=True)


def test_eager_applies_the_checkpoints_temperature_per_head(world: dict[str, Path]) -> None:
    net, info = load_trained(world["hot"])
    assert info.temperature == (2.5, 0.6)
    assert load_trained(world["plain"])[1].temperature == (1.0, 1.0)
    pairs = _pairs(world)
    with torch.no_grad():
        logits = net(torch.from_numpy(pairs)).double().numpy()
    want = np.stack(
        [torch.softmax(torch.from_numpy(logits[:, h] / T), 1).numpy()
         for h, T in enumerate((2.5, 0.6))], axis=1)  # fmt: skip
    got = Predictor.load(world["hot"], InferenceBackend.EAGER).predict_pairs(pairs)
    np.testing.assert_allclose(got, want, atol=1e-6)
    plain = Predictor.load(world["plain"], InferenceBackend.EAGER).predict_pairs(pairs)
    assert np.abs(got - plain).max() > 0.05  # the temperature changed something visible
    np.testing.assert_allclose(got, _scaled(plain), atol=1e-6)


@pytest.mark.parametrize(
    ("fmt", "backend", "name"),
    [
        (ExportFormat.TORCHSCRIPT, InferenceBackend.TORCHSCRIPT, "model.ts"),
        (ExportFormat.ONNX, InferenceBackend.ONNXRUNTIME, "model.onnx"),
    ],
)
def test_exports_carry_the_temperature(
    world: dict[str, Path], fmt: ExportFormat, backend: InferenceBackend, name: str
) -> None:
    pairs = _pairs(world)
    want = Predictor.load(world["hot"], InferenceBackend.EAGER).predict_pairs(pairs)
    # fp32: the PyTorch model's calibrated probabilities
    out = world["root"] / f"fp32-{name}"
    export_release(world["hot"], fmt, out, ExportPrecision.FP32)
    assert read_info(out)[1].temperature == (2.5, 0.6)
    got = Predictor.load(out, backend).predict_pairs(pairs)
    assert np.abs(got - want).max() <= FP32_TOLERANCE
    # int8: the same int8 logits as the uncalibrated int8 export, then the temperature
    hot, plain = world["root"] / f"int8-{name}", world["root"] / f"int8-plain-{name}"
    export_release(world["hot"], fmt, hot, ExportPrecision.INT8)
    export_release(world["plain"], fmt, plain, ExportPrecision.INT8)
    info = read_info(hot)[1]
    assert (info.precision, info.temperature) == ("int8", (2.5, 0.6))
    got8 = Predictor.load(hot, backend).predict_pairs(pairs)
    ref8 = Predictor.load(plain, backend).predict_pairs(pairs)
    assert np.abs(got8 - _scaled(ref8)).max() <= FP32_TOLERANCE
    # a run loaded straight into a backend applies it too (exported in memory)
    direct = Predictor.load(world["hot"], backend, Precision.FP32).predict_pairs(pairs)
    assert np.abs(direct - want).max() <= FP32_TOLERANCE
