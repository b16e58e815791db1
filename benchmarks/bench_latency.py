"""Online latency on one CPU thread: eager, TorchScript and ONNX Runtime side by side,
and what each quantised variant costs in validation metrics, on a really trained model.

End to end as a robot's process sees it: two uint8 frames at camera resolution in (real
KITTI 07 frames, frame i+1 standing in for the right image), (2, K) probabilities out
(:meth:`slamperf.predict.predictor.Predictor.predict`, resize included), one thread
everywhere (torch, ONNX Runtime intra-op, OpenCV). Variants are timed round-robin, one
frame each per round, so load on this shared machine hits them alike; the load average is
recorded before and after. Targets at the default input size: median < 15 ms, p99 < 25 ms.

The model: ``--model RUN --table TABLE`` (a user's run and the table whose val split
judges quantisation), else the default model trained here once on ORB-SLAM3 labels of
synthetic sequences (``_trained_model.py``, cached in ``results/bench/latency_model/``).
Each quantised variant is compared with fp32 of its backend on the val split
(:func:`slamperf.predict.quantize.compare`): per head accuracy, macro-F1 and kappa, argmax
agreement, max |delta prob|, and the verdict of :data:`slamperf.predict.quantize.RULE`;
``auto_choice`` is what ``slamperf export --precision auto`` picks by that rule.

    .venv/bin/python benchmarks/bench_latency.py [--rounds 300] [--also-sizes 96x320]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_size, write_result  # noqa: E402
from _trained_model import ROOT, trained_run  # noqa: E402

from slamperf.cache.cache import PreprocessParams, build_cache, parse_size  # noqa: E402
from slamperf.predict import quantize  # noqa: E402
from slamperf.predict.export import ExportFormat  # noqa: E402
from slamperf.predict.model_io import ModelInfo, load_trained  # noqa: E402
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor  # noqa: E402
from slamperf.predict.release import (  # noqa: E402
    AUTO_ORDER,
    ExportPrecision,
    build_variant,
    choose,
    labelled_splits,
)
from slamperf.train import checkpoint  # noqa: E402
from slamperf.train.config import Arch, Conv1Init, Formulation  # noqa: E402
from slamperf.train.model import build_model  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "sequences" / "07"
VARIANTS = (
    (InferenceBackend.EAGER, Precision.FP32),
    (InferenceBackend.EAGER, Precision.INT8),
    (InferenceBackend.TORCHSCRIPT, Precision.FP32),
    (InferenceBackend.ONNXRUNTIME, Precision.FP32),
    (InferenceBackend.ONNXRUNTIME, Precision.INT8),
    (InferenceBackend.ONNXRUNTIME, Precision.INT8_STATIC),
)
REPORTED = ("frames", "fp32", "delta", "agreement", "max_abs_prob_diff", "failures", "negligible")


def camera_frames(n: int = 20) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """Stereo pairs at camera resolution: real KITTI 07 (frame i+1 as right) or synthetic."""
    real = sorted((REAL / "image_0").glob("*.png"))[: n + 1] if REAL.is_dir() else []
    if len(real) > 1:
        imgs = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in real]
        return [(imgs[i], imgs[i + 1]) for i in range(len(imgs) - 1)], "real KITTI 07 1226x370"
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (376, 1241), dtype=np.uint8) for _ in range(n + 1)]
    return [(imgs[i], imgs[i + 1]) for i in range(n)], "synthetic 1241x376"


def _stats(times: list[float]) -> dict[str, float]:
    return {"median_ms": round(float(np.median(times)), 2),
            "p99_ms": round(float(np.percentile(times, 99)), 2),
            "min_ms": round(float(np.min(times)), 2)}  # fmt: skip


def time_round_robin(calls: dict[str, Callable], frames, rounds: int) -> dict[str, dict]:
    """Median / p99 / min ms of each ``call(left, right)``, interleaved frame by frame."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    for call in calls.values():  # warm-up
        for left, right in frames[:3]:
            call(left, right)
    for r in range(rounds):
        left, right = frames[r % len(frames)]
        for name, call in calls.items():
            start = time.perf_counter()
            call(left, right)
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: _stats(t) for name, t in times.items()}


def resize_only(size: tuple[int, int]):
    """The predictor's preprocessing alone: both frames resized (INTER_AREA) into one batch."""
    batch = np.empty((2, *size), np.uint8)

    def run(left: np.ndarray, right: np.ndarray) -> None:
        for i, image in enumerate((left, right)):
            cv2.resize(image, (size[1], size[0]), dst=batch[i], interpolation=cv2.INTER_AREA)

    return run


def quant_reports(model: Path, val, calibration: tuple[np.ndarray, ...]) -> dict[str, dict]:
    """Each quantised variant against fp32 of the same backend, on the val split."""
    out = {}
    for backend, precision in VARIANTS:
        if precision == Precision.FP32:
            continue
        fp32 = Predictor.load(model, backend, Precision.FP32, threads=1)
        int8 = Predictor.load(model, backend, precision, threads=1, calibration=calibration)
        truth, p32 = quantize.split_probabilities(fp32.score_pairs, val)
        _, p8 = quantize.split_probabilities(int8.score_pairs, val)
        report = quantize.compare(truth, p32, p8, fp32.info.K).as_dict()
        out[f"{backend}_{precision}"] = {k: report[k] for k in REPORTED}
    return out


def noise_floor(model: Path, val, seed: int = 0) -> dict:
    """fp32 against itself on frames with +-1 grey level of noise (below any camera's): how
    many decisions the model changes on its own, the yardstick for int8's flips."""
    fp32 = Predictor.load(model, InferenceBackend.ONNXRUNTIME, Precision.FP32, threads=1)
    rng = np.random.default_rng(seed)

    def noisy(pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shaken = pairs.astype(np.int16) + rng.integers(-1, 2, pairs.shape)
        return fp32.score_pairs(np.clip(shaken, 0, 255).astype(np.uint8))

    truth, p32 = quantize.split_probabilities(fp32.score_pairs, val)
    _, pn = quantize.split_probabilities(noisy, val)
    top2 = np.sort(p32, axis=2)[:, :, -2:]
    report = quantize.compare(truth, p32, pn, fp32.info.K).as_dict()
    return {**{k: report[k] for k in ("agreement", "delta", "max_abs_prob_diff")},
            "fp32_top_prob_median": np.median(top2[:, :, 1], axis=0).round(3).tolist(),
            "fp32_frames_with_top2_margin_below_0.003": (np.diff(top2, axis=2)[..., 0] < 0.003)
            .sum(axis=0).tolist()}  # fmt: skip


def auto_choice(model: Path, train, val) -> str:
    """The precision ``slamperf export --format onnx --precision auto`` writes for ``model``."""
    net, info = load_trained(model)
    calibration = quantize.calibration_inputs(train)
    fp32 = build_variant(net, info, ExportFormat.ONNX, ExportPrecision.FP32, None)
    builds = [partial(build_variant, net, info, ExportFormat.ONNX, p, calibration)
              for p in AUTO_ORDER[ExportFormat.ONNX]]  # fmt: skip
    chosen, _ = choose(fp32, builds, val)
    return chosen.info.precision


def other_size(size: tuple[int, int], tmp: Path, frames, rounds: int) -> dict[str, dict]:
    """ONNX Runtime latency at another input size (random weights: latency only)."""
    torch.manual_seed(0)
    net = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    info = ModelInfo("alexnet", 5, size)
    run = tmp / f"run{size[0]}x{size[1]}"
    checkpoint.save(run / "checkpoint.pt", {"model": net.state_dict(), "identity": {
        **info.as_dict(), "formulation": "classification"}})  # fmt: skip
    rng = np.random.default_rng(0)
    cal = np.stack([np.stack([cv2.resize(f, (size[1], size[0]), interpolation=cv2.INTER_AREA)
                              for f in pair]) for pair in frames])  # fmt: skip
    cal = np.clip(cal.astype(int) + rng.integers(-2, 3, cal.shape), 0, 255).astype(np.uint8)
    preds = {f"onnxruntime_{p}": Predictor.load(run, InferenceBackend.ONNXRUNTIME, p, threads=1,
                                                calibration=cal).predict
             for p in (Precision.FP32, Precision.INT8, Precision.INT8_STATIC)}  # fmt: skip
    return time_round_robin(preds, frames, rounds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--model", help="training run directory (else the cached trained one)")
    parser.add_argument("--table", help="label table whose val split judges int8 (with --model)")
    parser.add_argument("--also-sizes", default="", help="comma-separated HxW, ONNX Runtime only "
                        "(random weights: latency only)")  # fmt: skip
    parser.add_argument("--no-metrics", action="store_true", help="latency only")
    args = parser.parse_args()
    if bool(args.model) != bool(args.table):
        parser.error("--model and --table go together")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    model, table = (Path(args.model), Path(args.table)) if args.model else trained_run()
    _, info = load_trained(model)
    size = info.input_size
    if f"{size[0]}x{size[1]}" != default_size():
        print(f"note: {model} has input size {size}, the default is {default_size()}")
    build_cache(table, ROOT / "cache", PreprocessParams(size))
    train, val = labelled_splits(table, info, ROOT / "cache")
    calibration = quantize.calibration_inputs(train)
    frames, source = camera_frames()
    figures: dict = {"frames": source, "threads": 1, "rounds": args.rounds, "model": str(model),
                     "table": str(table), "val_frames": len(val),
                     "targets_ms": {"median": 15, "p99": 25}}  # fmt: skip
    if not args.no_metrics:
        figures["int8_vs_fp32_on_val"] = quant_reports(model, val, calibration)
        figures["auto_choice"] = auto_choice(model, train, val)
        figures["fp32_under_pm1_noise"] = noise_floor(model, val)
        figures["rule"] = quantize.RULE.as_dict()
    calls = {f"{b}_{p}": Predictor.load(model, b, p, threads=1, calibration=calibration).predict
             for b, p in VARIANTS}  # fmt: skip
    calls["resize_only"] = resize_only(size)
    figures["load_before"] = [round(v, 2) for v in os.getloadavg()]
    figures[f"latency_{size[0]}x{size[1]}"] = time_round_robin(calls, frames, args.rounds)
    figures["load_after"] = [round(v, 2) for v in os.getloadavg()]
    del calls
    for other in filter(None, args.also_sizes.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            figures[f"latency_{other}"] = other_size(parse_size(other), Path(tmp), frames,
                                                     args.rounds)  # fmt: skip
    write_result("latency", figures)


if __name__ == "__main__":
    main()
