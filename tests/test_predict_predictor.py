"""Online predictor and export: same numbers as the PyTorch model, clear refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pandas as pd
import pytest
import torch
from predict_tables import make_table
from torch import nn

from slamperf.cli import main
from slamperf.errors import InferenceError
from slamperf.kitti import load_image
from slamperf.label.table import read_rows
from slamperf.predict.export import FP32_TOLERANCE, ExportFormat, export_model, read_info
from slamperf.predict.fold import RawConv, RawInputNet, fold_pool_into_classifier
from slamperf.predict.model_io import MatrixPool, fixed_size, load_trained
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor, expected_class
from slamperf.train import checkpoint
from slamperf.train.config import Arch, Conv1Init, Formulation
from slamperf.train.data import load_pair
from slamperf.train.model import build_model

SIZE = (64, 192)  # smallest KITTI-like size AlexNet's pooling accepts comfortably


def _save_run(run: Path, K: int = 5, formulation: str = "classification") -> Path:
    torch.manual_seed(1)
    net = build_model(Arch.ALEXNET, K, Formulation(formulation), Conv1Init.RANDOM, None)
    with torch.no_grad():  # confident heads, as after training: probabilities far from 1/K
        net.head_t.weight.mul_(400)
        net.head_r.weight.mul_(400)
    identity = {"arch": "alexnet", "K": K, "formulation": formulation, "input_size": list(SIZE)}
    checkpoint.save(run / "checkpoint.pt", {"model": net.state_dict(), "identity": identity})
    return run


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("predict")
    table = make_table(root / "data", {"00": 6, "01": 8}, shape=(90, 280))
    seq = root / "data" / "sequences" / "01"
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(8)))
    p = "7.0e+02 0 6.0e+02 0 0 7.0e+02 1.8e+02 0 0 0 1 0"
    p1 = "7.0e+02 0 6.0e+02 -3.8e+02 0 7.0e+02 1.8e+02 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {p}\nP1: {p1}\nP2: {p}\nP3: {p1}\n")
    return {"root": root, "table": table, "seq": seq, "run": _save_run(root / "run")}


@pytest.fixture(scope="module")
def eager(world: dict[str, Path]) -> Predictor:
    return Predictor.load(world["run"], InferenceBackend.EAGER)


def _frames(world: dict[str, Path], n: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    seq = world["seq"]
    return [
        (load_image(seq / "image_0" / f"{i:06d}.png"), load_image(seq / "image_1" / f"{i:06d}.png"))
        for i in range(n)
    ]


def test_predict_equals_the_model_on_training_preprocessing(
    world: dict[str, Path], eager: Predictor
) -> None:
    net, info = load_trained(world["run"])
    assert info.K == 5 and info.input_size == SIZE
    frame = read_rows(world["table"])
    spread = []
    for i in (6, 9):
        left, right = load_image(frame["image_0"][i]), load_image(frame["image_1"][i])
        got = eager.predict(left, right)
        pair = torch.from_numpy(load_pair(frame["image_0"][i], frame["image_1"][i], SIZE))
        with torch.no_grad():
            want = torch.softmax(net(pair[None]), dim=2)[0].numpy()
        assert got.shape == (2, 5) and got.dtype == np.float32
        np.testing.assert_allclose(got, want, atol=1e-6)
        np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-5)
        spread.append(got.max() - got.min())
    assert min(spread) > 0.1  # the check above is not between two near-uniform outputs
    np.testing.assert_allclose(expected_class(got), got @ np.arange(5), rtol=1e-6)


def test_backends_give_the_eager_numbers(world: dict[str, Path], eager: Predictor) -> None:
    others = {b: Predictor.load(world["run"], b, threads=1) for b in (InferenceBackend.TORCHSCRIPT,
                                                                     InferenceBackend.ONNXRUNTIME)}  # fmt: skip
    for left, right in _frames(world):
        want = eager.predict(left, right)
        for backend, predictor in others.items():
            diff = np.abs(predictor.predict(left, right) - want).max()
            assert diff <= FP32_TOLERANCE, (backend, diff)


def test_exported_files_match_pytorch(world: dict[str, Path], eager: Predictor) -> None:
    net, info = load_trained(world["run"])
    frames = _frames(world, 4)
    pairs = np.stack([[eager_resize(left), eager_resize(right)] for left, right in frames])
    want = np.stack([eager.predict(left, right) for left, right in frames])
    for fmt, backend, name in (
        (ExportFormat.TORCHSCRIPT, InferenceBackend.TORCHSCRIPT, "model.ts"),
        (ExportFormat.ONNX, InferenceBackend.ONNXRUNTIME, "model.onnx"),
    ):
        out = export_model(net, info, fmt, world["root"] / name)
        assert read_info(out) == (fmt, info)
        loaded = Predictor.load(out, backend)
        got = np.stack([loaded.predict(left, right) for left, right in frames])
        assert np.abs(got - want).max() <= FP32_TOLERANCE
        batched = loaded.predict_pairs(pairs)  # one batch of 4, not 4 calls
        assert np.abs(batched - want).max() <= FP32_TOLERANCE
    with pytest.raises(InferenceError, match="runs on backend onnxruntime, not eager"):
        Predictor.load(world["root"] / "model.onnx", InferenceBackend.EAGER)
    with pytest.raises(InferenceError, match="exported as fp32; precision int8"):
        Predictor.load(world["root"] / "model.onnx", InferenceBackend.ONNXRUNTIME, Precision.INT8)
    plain = onnx.load(str(world["root"] / "model.onnx"))
    del plain.metadata_props[:]
    onnx.save(plain, str(world["root"] / "plain.onnx"))
    with pytest.raises(InferenceError, match="without slamperf metadata"):
        Predictor.load(world["root"] / "plain.onnx")


def eager_resize(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.resize(image, (SIZE[1], SIZE[0]), interpolation=cv2.INTER_AREA)


def test_bad_pairs_are_refused(eager: Predictor) -> None:
    left = np.zeros((90, 280), np.uint8)
    with pytest.raises(InferenceError, match=r"left image is 280x90 but right is 279x90"):
        eager.predict(left, np.zeros((90, 279), np.uint8))
    with pytest.raises(InferenceError, match=r"right: expected a grey \(H, W\) uint8 image"):
        eager.predict(left, np.zeros((90, 280), np.float32))
    with pytest.raises(InferenceError, match=r"left: expected a grey .* uint8 \(90, 280, 3\)"):
        eager.predict(np.zeros((90, 280, 3), np.uint8), left)
    with pytest.raises(InferenceError, match=r"expected \(B, 2, 64, 192\) uint8"):
        eager.predict_pairs(np.zeros((1, 2, 32, 96), np.uint8))
    assert eager.predict(left[:, :, None], left).shape == (2, 5)


def test_unusable_checkpoints_are_refused(tmp_path: Path) -> None:
    with pytest.raises(InferenceError, match="no checkpoint"):
        Predictor.load(tmp_path / "nothing")
    identity = {"arch": "alexnet", "K": 3, "formulation": "regression", "input_size": [64, 192]}
    checkpoint.save(tmp_path / "reg.pt", {"model": {}, "identity": identity})
    with pytest.raises(InferenceError, match="formulation 'regression': .* classification model"):
        Predictor.load(tmp_path / "reg.pt", InferenceBackend.EAGER)
    # weights of a K=5 head under an identity that says K=3
    state = {"head_t.weight": torch.zeros(5, 4096)}
    checkpoint.save(tmp_path / "k.pt", {"model": state, "identity": {**identity, "formulation":
                                                                       "classification"}})  # fmt: skip
    with pytest.raises(InferenceError, match="weights do not fit alexnet with K=3"):
        Predictor.load(tmp_path / "k.pt", InferenceBackend.EAGER)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InferenceError, match="not a readable checkpoint"):
        Predictor.load(tmp_path / "junk.pt")


@pytest.mark.parametrize("in_hw", [(3, 12), (5, 7), (6, 6), (13, 13), (2, 9)])
def test_matrix_pool_equals_adaptive_pool(in_hw: tuple[int, int]) -> None:
    x = torch.randn(2, 4, *in_hw)
    want = nn.AdaptiveAvgPool2d((6, 6))(x)
    torch.testing.assert_close(MatrixPool(in_hw, (6, 6))(x), want)  # float32 rounding only


def test_predict_cli_streams_a_sequence(world: dict[str, Path], eager: Predictor, capsys) -> None:
    out = world["root"] / "pred.csv"
    code = main(["predict", "--model", str(world["run"]), "--sequence", str(world["seq"]),
                 "--out", str(out), "--backend", "eager"])  # fmt: skip
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    table = pd.read_csv(out)
    assert summary["frames"] == len(table) == 8
    assert table["frame"].tolist() == list(range(8))
    np.testing.assert_allclose(table["timestamp"], 0.1 * np.arange(8), atol=1e-9)
    for i, (left, right) in enumerate(_frames(world, 8)):
        want = eager.predict(left, right)
        got = table.loc[i, [f"p_{h}_{k}" for h in "tr" for k in range(5)]].to_numpy(float)
        np.testing.assert_allclose(got.reshape(2, 5), want, atol=1e-5)
        np.testing.assert_allclose(table.loc[i, ["expected_t", "expected_r"]],
                                   want @ np.arange(5), atol=1e-4)  # fmt: skip
        assert table.loc[i, "class_t"] == want[0].argmax()
    assert (table["latency_ms"] > 0).all()
    assert summary["latency_ms_median"] == pytest.approx(np.median(table["latency_ms"]), rel=1e-3)
    assert main(["predict", "--model", str(world["root"] / "missing"), "--sequence",
                 str(world["seq"]), "--out", str(out)]) == 2  # fmt: skip


def test_predict_refuses_an_incomplete_real_sequence(
    world: dict[str, Path], kitti_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """KITTI 07's sample: 60 of 1101 frames, left images only; a clear error, no output."""
    out = world["root"] / "mono.csv"
    code = main(["predict", "--model", str(world["run"]), "--sequence",
                 str(kitti_root / "sequences" / "07"), "--out", str(out), "--backend", "eager"])  # fmt: skip
    assert code == 2
    assert "image_0: 60 entries but" in capsys.readouterr().err
    assert not out.exists()


def test_predict_on_real_kitti_frames(eager: Predictor, kitti_root: Path) -> None:
    """Real 1226x370 frames (frame i+1 standing in for the right image) give distributions."""
    frames = sorted((kitti_root / "sequences" / "07" / "image_0").glob("*.png"))[:3]
    left, right = load_image(frames[0]), load_image(frames[1])
    assert left.shape == (370, 1226)
    probs = eager.predict(left, right)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    assert not np.allclose(probs, eager.predict(right, load_image(frames[2])))


@pytest.mark.parametrize(
    ("size", "inputs"), [((64, 208), 256 * 1 * 5), ((96, 320), 256 * 2 * 9), ((128, 416), 9216)]
)
def test_pooling_folded_into_the_first_fc_layer_is_the_same_function(
    size: tuple[int, int], inputs: int
) -> None:
    """Below 128x416 AlexNet's conv5 map is smaller than 6x6: the folded layer reads the
    map itself (64x208: 1280 weights per unit instead of 9216) and computes the same."""
    torch.manual_seed(4)
    net = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None).eval()
    fixed = fixed_size(net, size)
    folded = fold_pool_into_classifier(fixed)
    first = next(m for m in folded.backbone.classifier if isinstance(m, nn.Linear))
    assert first.in_features == inputs
    if inputs == 9216:  # the map is already 6x6 or larger: nothing to gain, left alone
        assert folded is fixed
    pairs = torch.randint(0, 256, (3, 2, *size), dtype=torch.uint8)
    with torch.no_grad():
        want, got = net(pairs), folded(pairs)
    assert want.abs().max() > 0.1
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    resnet = build_model(Arch.RESNET18, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    fixed = fixed_size(resnet, size)
    assert fold_pool_into_classifier(fixed) is fixed  # pools to 1x1: folding would grow fc


@pytest.mark.parametrize("arch", [Arch.ALEXNET, Arch.RESNET18])
def test_folded_input_normalisation_is_the_same_function(arch: Arch) -> None:
    """conv1 on raw pixels + offset map == repeat, normalise, conv1 (zero padding included)."""
    torch.manual_seed(3)
    net = build_model(arch, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None).eval()
    with torch.no_grad():  # a non-zero conv1 bias and weights unlike the init's
        conv = next(m for m in net.backbone.modules() if isinstance(m, nn.Conv2d))
        conv.weight.add_(0.05 * torch.randn_like(conv.weight))
        if conv.bias is not None:
            conv.bias.normal_()
    folded = RawInputNet(net, SIZE).eval()
    first = next(m for m in folded.backbone.modules() if isinstance(m, nn.Conv2d | RawConv))
    assert isinstance(first, RawConv) and first.weight.shape[1] == 2
    pairs = torch.randint(0, 256, (3, 2, *SIZE), dtype=torch.uint8)
    pairs[0] = 0  # the border offsets matter most where raw zero is far from the mean
    with torch.no_grad():
        want, got = net(pairs), folded(pairs)
    assert want.abs().max() > 1
    torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-5)
