"""Online latency of a lidar model on one CPU thread, scan in, probabilities out.

Issue 16's targets: median under 15 ms and p99 under 25 ms per scan at the default
range-image size, on one thread, with quantisation chosen by the same rule as the camera
model. End to end as a robot's process sees it: a raw (N, 4) Velodyne scan in (the six
real KITTI HDL-64E scans, ~120k points each, or synthetic ones when ../shared is absent),
projected by the predictor (:func:`slamperf.cache.range_image.project`), then the network
(:meth:`slamperf.predict.predictor.Predictor.score`). Variants are timed round-robin, one
scan each per round, so load on this shared machine hits them alike; ``projection_only``
times the projection alone (into a reused buffer, as the predictor does). ``auto_choice`` is
the precision ``Precision.AUTO`` (what ``slamperf export --precision auto`` writes) picks on
the run's val split by :data:`slamperf.predict.quantize.RULE`, ``auto_measured`` what it
measured for each variant it tried (static int8 first, then dynamic), and
``fp32_val_margins`` how close fp32's own decisions on those frames are (the top two
probabilities of each head): a decision with a margin of 1e-4 flips under any quantisation,
so their number says how much the rule can tell on this model.

The model: ``--model RUN --table TABLE`` (a lidar run and the table whose val split judges
quantisation), else the default lidar model trained here once (AlexNet at the default
range-image size, from scratch) on KISS-ICP labels of a synthetic world with a lidar
corridor in each sequence (``_trained_model.trained_lidar_run``), cached in
``results/bench/latency_model/kiss-icp/``. The earlier model, trained on the camera world's
ORB-SLAM3 labels, learned next to nothing (val kappa 0.04): its near-uniform outputs made
every quantised variant's verdict a matter of near-ties.

``--arch mobilenet_v3_small`` times the same world's model with that backbone instead
(``train-mobilenet_v3_small/``, the same recipe; results in
``latency_lidar_mobilenet_v3_small.json``), the backbone meant to meet the target in fp32.

    .venv/bin/python benchmarks/bench_latency_lidar.py [--rounds 300] [--arch ARCH]
        [--model RUN --table TABLE]
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from _trained_model import LIDAR_ROOT, trained_lidar_run  # noqa: E402
from bench_latency import REPORTED, time_round_robin  # noqa: E402

from slamperf.cache.range_image import RangeImageParams, project  # noqa: E402
from slamperf.kitti import load_velodyne  # noqa: E402
from slamperf.predict import quantize  # noqa: E402
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor  # noqa: E402
from slamperf.predict.release import labelled_splits  # noqa: E402
from slamperf.train.config import Arch  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "velodyne_unposed"
VARIANTS = (
    (InferenceBackend.EAGER, Precision.FP32),
    (InferenceBackend.TORCHSCRIPT, Precision.FP32),
    (InferenceBackend.ONNXRUNTIME, Precision.FP32),
    (InferenceBackend.ONNXRUNTIME, Precision.INT8),
    (InferenceBackend.ONNXRUNTIME, Precision.INT8_STATIC),
)
MARGINS = (1e-4, 1e-3, 1e-2)


def scans() -> tuple[list[np.ndarray], str]:
    """The real KITTI scans, else the synthetic world's (same (N, 4) float32 layout)."""
    real = sorted(REAL.glob("*.bin")) if REAL.is_dir() else []
    if real:
        return [load_velodyne(p) for p in real], f"real KITTI HDL-64E, {len(real)} scans"
    synthetic = sorted((LIDAR_ROOT / "world" / "sequences" / "00" / "velodyne").glob("*.bin"))[:6]
    return [load_velodyne(p) for p in synthetic], f"synthetic, {len(synthetic)} scans"


def _scorer(predictor: Predictor) -> Callable[[np.ndarray, None], object]:
    return lambda scan, _: predictor.score(scan=scan)


def fp32_margins(predictor: Predictor, val) -> dict:
    """Per head: the median top-two probability gap of fp32 on the val frames and how many
    frames have a gap below each of :data:`MARGINS`."""
    _, probs = quantize.split_probabilities(predictor.runner, val)
    top2 = np.sort(probs, axis=2)[:, :, -2:]
    gap = top2[:, :, 1] - top2[:, :, 0]  # (N, 2)
    return {
        head: {
            "top_prob_median": round(float(np.median(top2[:, h, 1])), 4),
            "gap_median": round(float(np.median(gap[:, h])), 5),
            **{f"frames_below_{m:g}": int((gap[:, h] < m).sum()) for m in MARGINS},
        }
        for h, head in enumerate(quantize.HEADS)
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=300)
    parser.add_argument("--model", help="lidar training run directory (else the cached one)")
    parser.add_argument("--table", help="label table whose val split judges int8 (with --model)")
    parser.add_argument(
        "--arch", default="alexnet", choices=[a.value for a in Arch],
        help="backbone of the cached model trained here (without --model)",
    )  # fmt: skip
    args = parser.parse_args()
    if bool(args.model) != bool(args.table):
        parser.error("--model and --table go together")
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    run, table = (
        (Path(args.model), Path(args.table)) if args.model else trained_lidar_run(arch=args.arch)
    )
    points, source = scans()
    params = RangeImageParams.from_config()
    fp32 = Predictor.load(run, InferenceBackend.ONNXRUNTIME, Precision.FP32, threads=1)
    train_split, val = labelled_splits(table, fp32.info, None)
    calibration = quantize.calibration_inputs(train_split)
    # time_round_robin calls ``call(left, right)``: a scan stands in as ``left``
    calls = {
        f"{b}_{p}": _scorer(Predictor.load(run, b, p, threads=1, calibration=calibration))
        for b, p in VARIANTS
    }
    auto = Predictor.load(run, InferenceBackend.ONNXRUNTIME, Precision.AUTO, threads=1, table=table)
    calls[f"onnxruntime_auto_{auto.info.precision}"] = _scorer(auto)
    image = np.empty((3, *params.size), np.float32)
    calls["projection_only"] = lambda scan, _: project(scan, params, out=image)
    figures: dict = {
        "scans": source,
        "points_per_scan": [len(s) for s in points],
        "range_image": [params.rows, params.cols],
        "threads": 1,
        "rounds": args.rounds,
        "model": str(run),
        "arch": fp32.info.arch,
        "targets_ms": {"median": 15, "p99": 25},
        "auto_choice": auto.info.precision,
        "auto_measured": {
            precision: {k: report.get(k) for k in REPORTED}
            for precision, report in (auto.validation or {}).get("quantization", {}).items()
        },
        "fp32_val_margins": fp32_margins(fp32, val),
        "rule": quantize.RULE.as_dict(),
    }
    figures["load_before"] = [round(v, 2) for v in os.getloadavg()]
    figures["latency"] = time_round_robin(calls, [(scan, None) for scan in points], args.rounds)
    figures["load_after"] = [round(v, 2) for v in os.getloadavg()]
    arch = fp32.info.arch  # AlexNet's file keeps its name; another backbone's gets its own
    write_result("latency_lidar" if arch == Arch.ALEXNET else f"latency_lidar_{arch}", figures)


if __name__ == "__main__":
    main()
