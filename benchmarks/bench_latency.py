"""Online latency on one CPU thread: eager, TorchScript and ONNX Runtime side by side.

End to end as a robot's process sees it: two uint8 frames at camera resolution in,
(2, K) probabilities out (:meth:`slamperf.infer.predictor.Predictor.predict`, resize
included), one intra-op thread everywhere (``torch.set_num_threads(1)``, ONNX Runtime
``intra_op_num_threads=1``). Backends are timed round-robin, one frame each per round, so
load on this shared machine hits them alike; the minimum is reported too, as the figure
least inflated by other processes on a loaded machine. Targets at the default input size: median
< 15 ms, p99 < 25 ms.

int8 (dynamic, linear layers only) is reported with its validation metric change against
fp32 (:func:`slamperf.infer.quantize.compare`, threshold ``NEGLIGIBLE``). With ``--model RUN
--table TABLE`` that is the run's model on the table's val split. Without, the model is
AlexNet with random convolutions whose fully connected layers and heads are fitted here on
a synthetic learnable table (class = texture contrast): no ImageNet weights are available
offline, and a model with unfitted heads would give near-uniform outputs that hide any
quantisation effect.

    .venv/bin/python benchmarks/bench_latency.py [--rounds 200] [--also-sizes 96x320]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _common import write_result  # noqa: E402
from bench_train_step import default_size  # noqa: E402
from infer_tables import make_table  # noqa: E402

from slamperf.infer import quantize  # noqa: E402
from slamperf.infer.cache import PreprocessParams, build_cache, parse_size  # noqa: E402
from slamperf.infer.dataset import CachedStereoDataset  # noqa: E402
from slamperf.infer.predictor import Backend, Precision, Predictor  # noqa: E402
from slamperf.learn import checkpoint  # noqa: E402
from slamperf.learn.config import Arch, Conv1Init, Formulation  # noqa: E402
from slamperf.learn.data import load_splits  # noqa: E402
from slamperf.learn.model import StereoNet, build_model  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "sequences" / "07"
VARIANTS = (
    (Backend.EAGER, Precision.FP32),
    (Backend.EAGER, Precision.INT8),
    (Backend.TORCHSCRIPT, Precision.FP32),
    (Backend.ONNXRUNTIME, Precision.FP32),
    (Backend.ONNXRUNTIME, Precision.INT8),
    (Backend.ONNXRUNTIME, Precision.INT8_STATIC),  # needs calibration frames (a table)
)


def camera_frames(n: int = 20) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Stereo pairs at camera resolution: real KITTI 07 (frame i+1 as right) or synthetic."""
    real = sorted((REAL / "image_0").glob("*.png"))[: n + 1] if REAL.is_dir() else []
    if len(real) > 1:
        imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in real]
        return [(imgs[i], imgs[i + 1]) for i in range(len(imgs) - 1)], "real KITTI 07 1226x370"
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (376, 1241), dtype=np.uint8) for _ in range(n + 1)]
    return [(imgs[i], imgs[i + 1]) for i in range(n)], "synthetic 1241x376"


def _features(net: StereoNet, pairs: torch.Tensor) -> torch.Tensor:
    """(N, 2, H, W) uint8 -> (N, 9216) inputs of AlexNet's classifier (eval mode)."""
    with torch.no_grad():
        x = pairs.float().repeat_interleave(3, dim=1)
        x = (x - net.mean) / net.std
        return torch.flatten(net.backbone.avgpool(net.backbone.features(x)), 1)


def fitted_model(train: CachedStereoDataset, epochs: int = 12) -> StereoNet:
    """AlexNet, random convolutions, classifier and heads fitted on ``train`` (see docstring)."""
    torch.manual_seed(0)
    net = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None).eval()
    pairs = torch.stack([train[i][0] for i in range(len(train))])
    feats, classes = _features(net, pairs), train.classes
    feats = feats / feats.std()  # random convolutions give tiny activations; rescale once
    params = [*net.backbone.classifier.parameters(), *net.head_t.parameters(),
              *net.head_r.parameters()]  # fmt: skip
    opt = torch.optim.Adam(params, lr=1e-4)
    for _ in range(epochs):
        for idx in torch.randperm(len(feats)).split(16):
            hidden = net.backbone.classifier(feats[idx])
            loss = F.cross_entropy(net.head_t(hidden), classes[idx, 0]) + F.cross_entropy(
                net.head_r(hidden), classes[idx, 1]
            )
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():  # fold the rescaling into fc1 so the saved model needs no extra step
        scale = _features(net, pairs).std()
        net.backbone.classifier[1].weight.div_(scale)
    return net.eval()


def time_round_robin(predictors: dict[str, Predictor], frames, rounds: int) -> dict[str, dict]:
    times = {name: [] for name in predictors}
    for p in predictors.values():  # warm-up
        for left, right in frames[:3]:
            p.predict(left, right)
    for r in range(rounds):
        left, right = frames[r % len(frames)]
        for name, p in predictors.items():
            start = time.perf_counter()
            p.predict(left, right)
            times[name].append((time.perf_counter() - start) * 1e3)
    return {
        name: {
            "median_ms": round(float(np.median(t)), 2),
            "p99_ms": round(float(np.percentile(t, 99)), 2),
            "min_ms": round(float(np.min(t)), 2),
        }  # fmt: skip
        for name, t in times.items()
    }


def quant_reports(
    model: Path, val: CachedStereoDataset, calibration: np.ndarray
) -> dict[str, dict]:
    out = {}
    for backend, precision in VARIANTS:
        if precision == Precision.FP32:
            continue
        fp32 = Predictor.load(model, backend, Precision.FP32)
        int8 = Predictor.load(model, backend, precision, calibration=calibration)
        truth, p32 = quantize.split_probabilities(fp32.predict_pairs, val)
        _, p8 = quantize.split_probabilities(int8.predict_pairs, val)
        report = quantize.compare(truth, p32, p8, fp32.info.K).as_dict()
        out[f"{backend}_{precision}"] = {k: report[k] for k in ("frames", "fp32", "delta",
            "negligible", "argmax_agreement", "max_abs_prob_diff")}  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default=default_size(), help="model input HxW")
    parser.add_argument("--rounds", type=int, default=200)
    parser.add_argument("--model", help="training run directory (else a fitted stand-in)")
    parser.add_argument("--table", help="label table whose val split measures int8 (with --model)")
    parser.add_argument("--also-sizes", default="", help="comma-separated HxW, ONNX Runtime only "
                        "(random weights: latency only)")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(1)
    size = parse_size(args.size)
    frames, source = camera_frames()
    figures: dict = {"frames": source, "threads": 1, "rounds": args.rounds,
                     "targets_ms": {"median": 15, "p99": 25}}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if args.model:
            model, table = Path(args.model), Path(args.table) if args.table else None
            figures["model"] = str(model)
        else:
            table = make_table(tmp / "data", {"00": 150, "01": 60}, shape=(150, 480))
            model = None
            figures["model"] = (
                "AlexNet, random convs, classifier+heads fitted on 150 synthetic frames"
            )
        val = calibration = None
        if table is not None:
            build_cache(table, tmp / "cache", PreprocessParams(size))
            splits = load_splits(table, 5)
            val = CachedStereoDataset(splits.val, tmp / "cache", size, 5)
            train = CachedStereoDataset(splits.train, tmp / "cache", size, 5)
            calibration = quantize.calibration_pairs(train)
            if model is None:
                net = fitted_model(train)
                identity = {"arch": "alexnet", "K": 5, "formulation": "classification",
                            "input_size": list(size)}  # fmt: skip
                checkpoint.save(tmp / "run" / "checkpoint.pt",
                                {"model": net.state_dict(), "identity": identity})  # fmt: skip
                model = tmp / "run"
        predictors = {
            f"{b}_{p}": Predictor.load(model, b, p, threads=1, calibration=calibration)
            for b, p in VARIANTS
            if calibration is not None or p != Precision.INT8_STATIC
        }
        figures[f"latency_{size[0]}x{size[1]}"] = time_round_robin(predictors, frames, args.rounds)
        del predictors
        if val is not None:
            figures["int8_vs_fp32_on_val"] = quant_reports(model, val, calibration)
            figures["negligible_threshold_abs"] = quantize.NEGLIGIBLE
        for other in filter(None, args.also_sizes.split(",")):
            osize = parse_size(other)
            torch.manual_seed(0)
            net = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
            identity = {"arch": "alexnet", "K": 5, "formulation": "classification",
                        "input_size": list(osize)}  # fmt: skip
            run = tmp / f"run{other}"
            checkpoint.save(
                run / "checkpoint.pt", {"model": net.state_dict(), "identity": identity}
            )
            cal = None
            if table is not None:
                build_cache(table, tmp / f"cache{other}", PreprocessParams(osize))
                train = CachedStereoDataset(load_splits(table, 5).train, tmp / f"cache{other}",
                                            osize, 5)  # fmt: skip
                cal = quantize.calibration_pairs(train)
            preds = {f"onnxruntime_{p}": Predictor.load(run, Backend.ONNXRUNTIME, p, threads=1,
                                                        calibration=cal)
                     for p in Precision if cal is not None or p != Precision.INT8_STATIC}  # fmt: skip
            figures[f"latency_{other}"] = time_round_robin(preds, frames, args.rounds)
    write_result("latency", figures)


if __name__ == "__main__":
    main()
