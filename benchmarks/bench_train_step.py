"""Training step time at the default input size, and the share of it spent waiting for data.

Runs the real training loop (:func:`slamperf.train.profile.profile_training`, what
``slamperf train --profile-steps N`` runs) on the train section's defaults (AlexNet, K=5,
``+conv5`` freezing stage of epoch 0, SGD, batch 32, ``model.input_size``) except
``pretrained: false`` (offline; weights do not change the timing). Twice in this one
process: fed from the preprocessing cache (``train.cache``), and as the baseline from the
label table's PNGs (decoded and resized per item). Target: data-wait share < 10% with the
cache. On CUDA the profile also holds peak GPU memory (``benchmarks/gpu_check.sh``).

    .venv/bin/python benchmarks/bench_train_step.py [--profile-steps 5] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_size, write_result  # noqa: E402
from bench_input_pipeline import kitti_like_table  # noqa: E402

from slamperf.cache.cache import PreprocessParams, build_cache, parse_size  # noqa: E402
from slamperf.train.profile import profile_training  # noqa: E402

KEPT = ("step_s", "samples_per_s", "data_wait_s", "compute_s", "data_wait_share",
        "gpu_peak_memory_mb", "steps", "samples")  # fmt: skip


def profile(section: dict[str, Any], run_dir: Path, steps: int) -> dict[str, Any]:
    figures = profile_training(section, run_dir, steps)
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items() if k in KEPT}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile-steps", type=int, default=5, help="timed steps (N)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--size", default=default_size(), help="input HxW")
    parser.add_argument("--frames", type=int, default=160, help="label-table rows (4/5 train)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--workers", type=int, default=0, help="train.workers (default 0)")
    parser.add_argument("--threads", type=int, default=2, help="train.threads")
    parser.add_argument("--no-png", action="store_true", help="skip the PNG baseline")
    parser.add_argument("--no-amp", action="store_true")
    parser.add_argument("--name", default="train_step", help="results/bench/<name>.json")
    args = parser.parse_args()
    size = parse_size(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        table, source = kitti_like_table(Path(tmp) / "data", args.frames)
        start = time.perf_counter()
        build_cache(table, Path(tmp) / "cache", PreprocessParams(size))
        build_s = time.perf_counter() - start
        section = {
            "table": str(table), "device": args.device, "batch_size": args.batch_size,
            "workers": args.workers, "threads": args.threads, "amp": not args.no_amp,
            "model": {"pretrained": False, "input_size": list(size)}, "baselines": False,
        }  # fmt: skip
        figures: dict[str, Any] = {
            "device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
            "images": source, "size": list(size), "batch_size": args.batch_size,
            "threads": args.threads, "workers": args.workers, "cache_build_s": round(build_s, 2),
            "load_average_1m": round(os.getloadavg()[0], 2),
        }  # fmt: skip
        cache = {**section, "cache": str(Path(tmp) / "cache")}
        figures["cached"] = profile(cache, Path(tmp) / "cached", args.profile_steps)
        if not args.no_png:
            figures["png"] = profile(section, Path(tmp) / "png", args.profile_steps)
            figures["step_speedup_cached_over_png"] = round(
                figures["png"]["step_s"] / figures["cached"]["step_s"], 2
            )
        figures["target_data_wait_share"] = 0.10
        figures["target_met"] = figures["cached"]["data_wait_share"] < 0.10
        figures["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    write_result(args.name, figures)


if __name__ == "__main__":
    main()
