"""Training step time at the default input size, and the share of it spent waiting for data.

Runs ``--profile-steps N`` steps (after one warm-up step) of the default model (AlexNet,
K=5, all layers trainable, SGD) at ``train.model.input_size``'s default and batch 32, once
fed from the preprocessing cache and once from the naive per-item-decoding Dataset, in the
same process with the same loader settings. Reports seconds per step, samples/s and data-wait
share (:func:`slamperf.infer.pipeline.profile_steps`); target: wait share < 10% with the
cache. On CUDA it also reports peak GPU memory (``benchmarks/gpu_check.sh`` runs it there).

    .venv/bin/python benchmarks/bench_train_step.py [--profile-steps 3] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from bench_input_pipeline import kitti_like_table  # noqa: E402

from slamperf.infer.cache import PreprocessParams, build_cache, parse_size  # noqa: E402
from slamperf.infer.dataset import CachedStereoDataset  # noqa: E402
from slamperf.infer.pipeline import (  # noqa: E402
    PipelineOptions,
    make_loader,
    prepare_model,
    profile_steps,
)
from slamperf.learn.config import Arch, Conv1Init, Formulation  # noqa: E402
from slamperf.learn.data import StereoDataset, read_table  # noqa: E402
from slamperf.learn.model import build_model  # noqa: E402

SCHEMA = Path(__file__).resolve().parents[1] / "slamperf" / "schemas" / "train.schema.json"


def default_size() -> str:
    """The train section's default input size, read from its schema (e.g. '128x416')."""
    schema = json.loads(SCHEMA.read_text())
    height, width = schema["properties"]["model"]["properties"]["input_size"]["default"]
    return f"{height}x{width}"


def run(dataset, args, device: torch.device, options: PipelineOptions) -> dict:
    torch.manual_seed(0)
    model = build_model(Arch.ALEXNET, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    model = prepare_model(model, device, options)
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    loader = make_loader(dataset, args.batch_size, options, device)
    profile = profile_steps(model, loader, optimizer, device, options, args.profile_steps)
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in profile.as_dict().items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile-steps", type=int, default=3, help="timed steps (N)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--size", default=default_size(), help="input HxW")
    parser.add_argument("--frames", type=int, default=128)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--no-naive", action="store_true", help="skip the naive Dataset run")
    parser.add_argument(
        "--no-channels-last", action="store_true", help="(channels_last: CUDA only)"
    )
    parser.add_argument("--no-amp", action="store_true")
    parser.add_argument("--name", default="train_step", help="results/bench/<name>.json")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    size = parse_size(args.size)
    channels_last = device.type == "cuda" and not args.no_channels_last
    options = PipelineOptions(workers=args.workers, channels_last=channels_last,
                              amp=not args.no_amp)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        table, source = kitti_like_table(Path(tmp) / "data", args.frames)
        start = time.perf_counter()
        build_cache(table, Path(tmp) / "cache", PreprocessParams(size))
        build_s = time.perf_counter() - start
        frame = read_table(table)
        figures = {
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "images": source, "size": list(size), "batch_size": args.batch_size,
            "threads": args.threads, "workers": args.workers, "cache_build_s": round(build_s, 2),
            "options": dataclasses.asdict(options),
        }  # fmt: skip
        cached = CachedStereoDataset(frame, Path(tmp) / "cache", size, K=5)
        figures["cached"] = run(cached, args, device, options)
        if not args.no_naive:
            figures["naive"] = run(StereoDataset(frame, size), args, device, options)
            figures["speedup_cached_over_naive"] = round(
                figures["cached"]["samples_per_s"] / figures["naive"]["samples_per_s"], 2
            )
        figures["target_data_wait_share"] = 0.10
    write_result(args.name, figures)


if __name__ == "__main__":
    main()
