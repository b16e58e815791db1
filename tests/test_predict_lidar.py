"""Lidar and stereo+lidar models through the online predictor and every export: the same
calibrated probabilities and out-of-distribution scores as the PyTorch model in eval mode,
on the range images the cache stage makes of synthetic scans and of real KITTI HDL-64E scans.
The exports are checked for both lidar backbones: AlexNet (the default) and MobileNetV3-Small
(depthwise convolutions padded circularly, BatchNorm, squeeze-excitation pooling).

The runs are real (one epoch of ``train`` on scans whose returns thin out with the class,
so the checkpoint holds what training writes: the resolved config with the projection,
temperatures, feature statistics); their heads are then scaled up so that the compared
probabilities are far from uniform.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from lidar_scans import LIDAR_SIZE, add_scans
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf.cache.cache import LidarParams, build_cache
from slamperf.cache.dataset import CachedLidarDataset
from slamperf.cache.range_image import RangeImageParams, project_scan
from slamperf.cli import main
from slamperf.errors import DatasetError, InferenceError
from slamperf.kitti import load_image, load_velodyne
from slamperf.label.table import read_rows
from slamperf.predict.export import FP32_TOLERANCE, ExportFormat, read_info
from slamperf.predict.model_io import load_trained
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor
from slamperf.predict.release import ExportPrecision, export_release
from slamperf.train.data import load_pair
from slamperf.train.train import train

KINDS = ("lidar", "stereo+lidar")
#: the lidar backbone besides AlexNet (the default) whose exports are checked too; a run of
#: it is keyed "kind:arch" in world["runs"]
MOBILENET = "mobilenet_v3_small"
MODELS = (*KINDS, *(f"{kind}:{MOBILENET}" for kind in KINDS))
RANGE_IMAGE = {"rows": LIDAR_SIZE[0], "cols": LIDAR_SIZE[1]}
FORMATS = [
    (ExportFormat.TORCHSCRIPT, InferenceBackend.TORCHSCRIPT, "model.ts"),
    (ExportFormat.ONNX, InferenceBackend.ONNXRUNTIME, "model.onnx"),
]


def _sharpen(world: dict, key: str, spread: float = 4.0) -> None:
    """Scale each head's weights so that its calibrated logits spread by about ``spread``
    over the classes on val (probabilities far from uniform and from one-hot, as after a
    longer training); everything else in the checkpoint is kept as training wrote it."""
    path = world["runs"][key] / "checkpoint.pt"
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    net, info = load_trained(world["runs"][key])
    with torch.no_grad():
        features = net.features(*(torch.from_numpy(x) for x in _inputs(world, key)))
    for h, head in enumerate(("t", "r")):
        weight = ckpt["model"][f"head_{head}.weight"]
        logits = features @ weight.T
        width = float((logits.max(dim=1).values - logits.min(dim=1).values).mean())
        ckpt["model"][f"head_{head}.weight"] = weight * (spread * info.temperature[h] / width)
    torch.save(ckpt, path)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("predict-lidar")
    table = add_scans(make_table(root / "data", {"train": 12, "val": 8}, image_shape=(70, 210)))
    cache = root / "lidar-cache"
    build_cache(table, cache, LidarParams(RangeImageParams.from_config(RANGE_IMAGE)), 1)
    runs = {}
    for key in MODELS:
        kind, _, arch = key.partition(":")
        base = tiny_config(table)
        model = {**base["model"], "input": kind, "range_image": RANGE_IMAGE,
                 "arch": arch or "alexnet"}  # fmt: skip
        run = root / _stem(key)
        # MobileNet's BatchNorm: 1 epoch of 3 steps leaves its eval statistics near their
        # initial 0 / 1, its features near-constant across frames, and the OOD score's
        # standardisation ill-conditioned in float32; 3 epochs of batch 2 (18 steps) do not
        steps = {"epochs": 3, "batch_size": 2} if arch else {"epochs": 1}
        train(tiny_config(table, model=model, **steps), run)
        runs[key] = run
    world = {"root": root, "table": table, "cache": cache, "runs": runs}
    for key in MODELS:
        _sharpen(world, key)
    return world


def _stem(key: str) -> str:
    """A file-name stem for a run key ("stereo+lidar:mobilenet_v3_small" ->
    "stereo-lidar-mobilenet_v3_small")."""
    return key.replace("+", "-").replace(":", "-")


def _inputs(world: dict, key: str, split: str = "val") -> tuple[np.ndarray, ...]:
    """The model's batch inputs for the split's rows: stereo pairs resized as training does,
    range images as the lidar cache holds them."""
    rows = read_rows(world["table"])
    rows = rows[rows["split"] == split].reset_index(drop=True)
    projection = load_trained(world["runs"][key])[1].projection
    kind = key.partition(":")[0]
    images = CachedLidarDataset(rows, world["cache"], projection, 5)
    lidar = np.stack([images[i][0].numpy() for i in range(len(rows))])
    if kind == "lidar":
        return (lidar,)
    pairs = [load_pair(a, b, TEST_SIZE) for a, b in zip(rows.image_0, rows.image_1, strict=True)]
    return np.stack(pairs), lidar


def _reference(run: Path, inputs: tuple[np.ndarray, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The PyTorch model in eval mode, calibrated by hand: softmax(logits / T) per head in
    float64 and the mean squared standardised feature distance."""
    net, info = load_trained(run)
    ckpt = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    ood = ckpt["calibration"]["ood"]
    t = ckpt["calibration"]["temperature"]
    with torch.no_grad():
        tensors = [torch.from_numpy(x) for x in inputs]
        features = net.features(*tensors).double().numpy()
        logits = net(*tensors).double().numpy()
    z = logits / np.array([t["t"], t["r"]]).reshape(1, 2, 1)
    e = np.exp(z - z.max(axis=2, keepdims=True))
    score = (((features - np.asarray(ood["mean"])) / np.asarray(ood["scale"])) ** 2).mean(axis=1)
    return e / e.sum(axis=2, keepdims=True), score


def _real_inputs(kitti_root: Path, kind: str, run: Path) -> tuple[np.ndarray, ...]:
    """The six real HDL-64E scans projected with the run's parameters; for a fused model
    beside real KITTI 07 frames (frame i+1 standing in for the right image), resized."""
    projection = load_trained(run)[1].projection
    scans = sorted((kitti_root / "velodyne_unposed").glob("*.bin"))
    assert len(scans) == 6
    lidar = np.stack([project_scan(p, projection) for p in scans])
    if kind == "lidar":
        return (lidar,)
    frames = sorted((kitti_root / "sequences" / "07" / "image_0").glob("*.png"))[:7]
    size = TEST_SIZE[::-1]
    grey = [cv2.resize(load_image(p), size, interpolation=cv2.INTER_AREA) for p in frames]
    return np.stack([[grey[i], grey[i + 1]] for i in range(6)]), lidar


def _diff(
    got: tuple[np.ndarray, np.ndarray], want: tuple[np.ndarray, np.ndarray], ood_rtol: float = 1e-4
) -> float:
    np.testing.assert_allclose(got[1], want[1], rtol=ood_rtol, atol=1e-5)  # ood, as for stereo
    return float(np.abs(got[0] - want[0]).max())


def _ood_rtol(key: str) -> float:
    """How close a model's float32 OOD score can be to the float64 reference: 1e-4, but
    1e-2 for the briefly trained MobileNet, whose features barely vary across frames, so its
    standardisation (mean / scale up to ~1e5) turns float32 rounding into a relative OOD
    error of ~2e-4 (TorchScript) to ~2e-3 (ONNX Runtime's other summation order) on these
    frames; its probabilities are held to FP32_TOLERANCE all the same."""
    return 1e-2 if key.endswith(MOBILENET) else 1e-4


@pytest.mark.parametrize("kind", KINDS)
def test_eager_scores_a_scan_as_the_model_reads_its_cached_range_image(
    world: dict, kind: str
) -> None:
    """One frame through ``Predictor.score``: the .bin's points in (and the images), the
    probabilities and score of the network on the lidar cache's array out."""
    run = world["runs"][kind]
    eager = Predictor.load(run, InferenceBackend.EAGER)
    assert eager.info.kind.value == kind and eager.info.projection.size == LIDAR_SIZE
    inputs = _inputs(world, kind)
    want_p, want_ood = _reference(run, inputs)
    spread = want_p.max(axis=2) - want_p.min(axis=2)
    assert spread.min() > 0.1 and want_p.max() < 0.999  # the comparison can fail
    rows = read_rows(world["table"])
    rows = rows[rows["split"] == "val"].reset_index(drop=True)
    for i in range(len(rows)):
        scan = load_velodyne(rows["velodyne"][i])
        images = {}
        if kind == "stereo+lidar":
            images = {
                "left": load_image(rows["image_0"][i]),
                "right": load_image(rows["image_1"][i]),
            }
        got = eager.score(**images, scan=scan)
        assert got.probabilities.shape == (2, 5) and got.probabilities.dtype == np.float32
        np.testing.assert_allclose(got.probabilities, want_p[i], atol=1e-6)
        assert got.ood == pytest.approx(want_ood[i], rel=1e-4)
        assert got.out_of_distribution == (got.ood > eager.ood_threshold)
    assert eager.temperature != (1.0, 1.0) and eager.ood_threshold is not None


@pytest.mark.parametrize("key", MODELS)
@pytest.mark.parametrize(("fmt", "backend", "name"), FORMATS)
def test_fp32_exports_match_pytorch_on_synthetic_and_real_scans(
    world: dict, kitti_root: Path, key: str, fmt: ExportFormat, backend: InferenceBackend,
    name: str,
) -> None:  # fmt: skip
    run = world["runs"][key]
    kind = key.partition(":")[0]
    out = world["root"] / f"{_stem(key)}-{name}"
    export_release(run, fmt, out, ExportPrecision.FP32)
    fmt_read, info = read_info(out)
    assert fmt_read == fmt and info == load_trained(run)[1]  # kind, projection, T, threshold
    loaded = Predictor.load(out, backend)
    direct = Predictor.load(run, backend, Precision.FP32)  # exported in memory
    for source, inputs in (
        ("synthetic", _inputs(world, key)),
        ("kitti", _real_inputs(kitti_root, kind, run)),
    ):
        want = _reference(run, inputs)
        spread = want[0].max(axis=2) - want[0].min(axis=2)
        assert spread.min() > 0.05 and want[0].max() < 0.999, source  # neither flat nor one-hot
        file_diff = _diff(loaded.score_batch(*inputs), want, _ood_rtol(key))
        memory_diff = _diff(direct.score_batch(*inputs), want, _ood_rtol(key))
        print(f"{key} {fmt} {source}: max |dp| file {file_diff:.2e}, in memory {memory_diff:.2e}")
        assert file_diff <= FP32_TOLERANCE and memory_diff <= FP32_TOLERANCE
    # one batch equals frame by frame
    inputs = _inputs(world, key)
    single = np.stack([loaded.score_batch(*(x[i : i + 1] for x in inputs))[0][0] for i in range(3)])
    assert np.abs(single - loaded.score_batch(*inputs)[0][:3]).max() <= FP32_TOLERANCE


@pytest.mark.parametrize("key", MODELS)
def test_int8_exports_are_measured_and_stay_close(world: dict, key: str) -> None:
    """Dynamic int8 (TorchScript, ONNX) and calibrated static int8 (ONNX, calibrated on the
    lidar cache's train frames): each file gives the numbers export measured it by, and
    those are near fp32 (quantised: not equal); the file keeps the run's temperatures."""
    run = world["runs"][key]
    inputs = _inputs(world, key)
    want = _reference(run, inputs)
    stem = world["root"] / f"int8-{_stem(key)}"
    for fmt, precision, name in (
        ("torchscript", "int8", "dyn.ts"),
        ("onnx", "int8", "dyn.onnx"),
        ("onnx", "int8-static", "static.onnx"),
    ):
        out = stem.with_name(f"{stem.name}-{name}")
        argv = ["export", "--model", str(run), "--format", fmt, "--out", str(out),
                "--precision", precision, "--table", str(world["table"]),
                "--lidar-cache", str(world["cache"])]  # fmt: skip
        assert main(argv) == 0
        summary = json.loads(out.with_suffix(".json").read_text())
        assert summary["precision"] == precision
        assert summary["calibration_frames"] == 12
        info = read_info(out)[1]
        assert (info.precision, info.temperature) == (precision, load_trained(run)[1].temperature)
        loaded = Predictor.load(out, InferenceBackend.ONNXRUNTIME if fmt == "onnx" else
                                InferenceBackend.TORCHSCRIPT)  # fmt: skip
        probs, _ = loaded.score_batch(*inputs)
        diff = float(np.abs(probs - want[0]).max())
        report = summary["quantization"][precision]
        print(f"{key} {fmt} {precision}: max |dp| vs fp32 {diff:.4f}; agreement "
              f"{report['agreement']}")  # fmt: skip
        assert report["frames"] == 8
        assert report["max_abs_prob_diff"] == pytest.approx(diff, abs=1e-5)
        assert 0 < diff < 0.2  # quantised: close, but not the fp32 numbers


@pytest.mark.parametrize("kind", KINDS)
def test_predict_streams_a_sequence_with_scans(world: dict, kind: str, capsys) -> None:
    """``slamperf predict`` on a KITTI-layout folder: every scan (and pair) through an
    exported ONNX model, each row the eager model's numbers for that frame."""
    rows = read_rows(world["table"])
    rows = rows[rows["split"] == "val"].reset_index(drop=True)
    seq = world["root"] / f"seq-{kind.replace('+', '-')}" / "sequences" / "04"
    for sub, column, ext in (("image_0", "image_0", "png"), ("image_1", "image_1", "png"),
                             ("velodyne", "velodyne", "bin")):  # fmt: skip
        if sub != "velodyne" and kind == "lidar":
            continue  # a lidar sequence needs no cameras
        (seq / sub).mkdir(parents=True)
        for i, path in enumerate(rows[column]):
            shutil.copyfile(path, seq / sub / f"{i:06d}.{ext}")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(len(rows))))
    p = "7.0e+02 0 6.0e+02 0 0 7.0e+02 1.8e+02 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {p}\nP1: {p}\nP2: {p}\nP3: {p}\n")
    model = world["root"] / f"stream-{kind.replace('+', '-')}.onnx"
    export_release(world["runs"][kind], ExportFormat.ONNX, model, ExportPrecision.FP32)
    out = seq.parent.parent / "pred.csv"
    assert main(["predict", "--model", str(model), "--sequence", str(seq), "--out", str(out),
                 "--threads", "1"]) == 0  # fmt: skip
    summary = json.loads(capsys.readouterr().out)
    table = pd.read_csv(out)
    assert summary["frames"] == len(table) == len(rows)
    want_p, want_ood = _reference(world["runs"][kind], _inputs(world, kind))
    got = table[[f"p_{h}_{k}" for h in "tr" for k in range(5)]].to_numpy().reshape(-1, 2, 5)
    np.testing.assert_allclose(got, want_p, atol=1e-5)  # the CSV keeps 6 significant digits
    np.testing.assert_allclose(table["ood"], want_ood, rtol=1e-4)
    assert (table["latency_ms"] > 0).all() and (table["decode_ms"] > 0).all()
    # without the sensor it reads: one line naming the folder, no table
    shutil.rmtree(seq / "velodyne")
    out.unlink()
    assert main(["predict", "--model", str(model), "--sequence", str(seq), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(seq) in err and "velodyne" in err, err
    assert not out.exists()


def test_bad_frames_are_refused_in_one_line(world: dict) -> None:
    lidar = Predictor.load(world["runs"]["lidar"], InferenceBackend.EAGER)
    fused = Predictor.load(world["runs"]["stereo+lidar"], InferenceBackend.EAGER)
    image = np.zeros((70, 210), np.uint8)
    scan = load_velodyne(read_rows(world["table"])["velodyne"][0])
    with pytest.raises(InferenceError, match="a stereo\\+lidar model reads the lidar scan"):
        fused.score(image, image)
    with pytest.raises(InferenceError, match="a stereo\\+lidar model reads the stereo pair"):
        fused.score(scan=scan)
    with pytest.raises(InferenceError, match="a lidar model reads no camera images"):
        lidar.score(image, image, scan=scan)
    bad = scan.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DatasetError, match="scan: point 3 is not finite"):
        lidar.score(scan=bad)
    with pytest.raises(DatasetError, match=r"scan: points of shape \(0, 4\)"):
        lidar.score(scan=scan[:0])
    with pytest.raises(InferenceError, match=r"range_image: expected \(B, 3, 64, 256\) float32"):
        lidar.score_batch(np.zeros((1, 3, 64, 512), np.float32))
    with pytest.raises(InferenceError, match=r"takes 2 input\(s\) \(pair, range_image\), got 1"):
        fused.score_batch(np.zeros((1, 3, 64, 256), np.float32))
