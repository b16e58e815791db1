"""Training input: samples/s of the preprocessing cache vs a Dataset that decodes per item.

Both sides run in this one process at the same input size and batch size through the same
DataLoader settings: the naive side is :class:`slamperf.train.data.StereoDataset` (decode
both PNGs and resize per item), the cached side
:class:`slamperf.cache.dataset.CachedStereoDataset` (memory-mapped uint8 rows). Images are
the real KITTI frames of ../shared/data/kitti/sequences/07 (1226x370, read in place; frame
i+1 stands in for the right image of frame i) when present, otherwise synthetic 1241x376
frames. Target: cached >= 10x naive.

    .venv/bin/python benchmarks/bench_input_pipeline.py [--frames 256] [--batch-size 32]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from torch.utils.data import DataLoader, Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_size, write_result  # noqa: E402

from slamperf.cache.cache import PreprocessParams, build_cache, parse_size  # noqa: E402
from slamperf.cache.dataset import CachedStereoDataset  # noqa: E402
from slamperf.label.table import read_rows  # noqa: E402
from slamperf.train.data import StereoDataset  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "sequences" / "07"


def _source_images(folder: Path) -> tuple[list[str], str]:
    """Paths of the frames to use, and where they came from."""
    real = sorted((REAL / "image_0").glob("*.png")) if REAL.is_dir() else []
    if len(real) >= 2:
        return [str(p) for p in real], f"real KITTI 07 ({len(real)} frames, {REAL})"
    rng = np.random.default_rng(0)
    paths = []
    for i in range(40):  # smooth texture: compresses like a photo, not like noise
        img = cv2.GaussianBlur(rng.integers(0, 256, (376, 1241), dtype=np.uint8), (0, 0), 3)
        paths.append(str(folder / f"{i:06d}.png"))
        cv2.imwrite(paths[-1], img)
    return paths, "synthetic 1241x376"


def kitti_like_table(folder: Path, frames: int, K: int = 5, seed: int = 0) -> tuple[Path, str]:
    """A label table of ``frames`` rows over KITTI-sized stereo PNGs; returns (path, source)."""
    folder.mkdir(parents=True, exist_ok=True)
    images, source = _source_images(folder)
    rng = np.random.default_rng(seed)
    n = len(images)
    rows = []
    for i in range(frames):
        seq, frame = f"{i // n:02d}", i % n
        c_t, c_r = rng.integers(0, K, 2)
        rows.append({
            "sequence": seq, "frame": frame, "timestamp": 0.1 * frame,
            "image_0": images[frame], "image_1": images[(frame + 1) % n], "velodyne": "",
            "rpe_t": 0.01 * (c_t + 1), "rpe_r": 0.05 * (c_r + 1),
            "class_t": int(c_t), "class_r": int(c_r), "split": "train" if i % 5 else "val",
        })  # fmt: skip
    path = folder / "labels.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path, source


def samples_per_s(dataset: Dataset, batch_size: int, workers: int, epochs: int) -> float:
    """Samples/s over ``epochs`` passes after the first batch (worker start-up excluded)."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True,
                        num_workers=workers, persistent_workers=workers > 0,
                        generator=torch.Generator().manual_seed(0))  # fmt: skip
    it = iter(loader)
    next(it)
    count, start = 0, time.perf_counter()
    for pair, _, _ in it:
        count += len(pair)
    for _ in range(epochs - 1):
        for pair, _, _ in loader:
            count += len(pair)
    return count / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--size", default=default_size(), help="model input HxW (train default)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=2)
    args = parser.parse_args()
    size = parse_size(args.size)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        table, source = kitti_like_table(Path(tmp) / "data", args.frames)
        start = time.perf_counter()
        build_cache(table, Path(tmp) / "cache", PreprocessParams(size))
        build_s = time.perf_counter() - start
        frame = read_rows(table)
        naive = StereoDataset(frame, size)
        cached = CachedStereoDataset(frame, Path(tmp) / "cache", size, K=5)
        figures = {"images": source, "frames": args.frames, "batch_size": args.batch_size,
                   "size": list(size), "workers": args.workers,
                   "cache_build_s": round(build_s, 2)}  # fmt: skip
        naive_rate = samples_per_s(naive, args.batch_size, args.workers, 1)
        cached_rate = samples_per_s(cached, args.batch_size, args.workers, args.epochs)
        cached_rate0 = samples_per_s(cached, args.batch_size, 0, args.epochs)
        figures.update({
            "naive_samples_per_s": round(naive_rate, 1),
            "cached_samples_per_s": round(cached_rate, 1),
            "cached_samples_per_s_no_workers": round(cached_rate0, 1),
            "ratio_cached_over_naive": round(cached_rate / naive_rate, 1),
            "target_ratio": 10,
        })  # fmt: skip
    write_result("input_pipeline", figures)


if __name__ == "__main__":
    main()
