"""Tiny label tables for the learning tests: grey PNG stereo pairs written with cv2.

Class c of a frame sets its images' texture contrast (noise std 8 + 14c), so the
hand-engineered-feature baseline and the network have something learnable, and the
translational/rotational errors grow with the class as real quantile labels do.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

TEST_SIZE = (64, 192)  # model input (H, W) for tests: tiny, KITTI-like aspect


def make_table(
    root: Path,
    splits: dict[str, int] | None = None,
    K: int = 5,
    image_shape: tuple[int, int] = (48, 160),
    seed: int = 0,
    fmt: str = "csv",
) -> Path:
    """Write images and a label table under ``root``; return the table path.

    ``splits``: rows per split name (default 16 train, 8 val), classes cycling 0..K-1.
    """
    splits = splits or {"train": 16, "val": 8}
    rng = np.random.default_rng(seed)
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    rows = []
    frame = 0
    for split, count in splits.items():
        for _ in range(count):
            c = frame % K
            paths = []
            for side in (0, 1):
                img = 128 + rng.normal(0, 8 + 14 * c, image_shape)
                path = images / f"{frame:06d}_{side}.png"
                cv2.imwrite(str(path), img.clip(0, 255).astype(np.uint8))
                paths.append(str(path))
            rows.append(
                {
                    "sequence": "00" if split == "train" else "01",
                    "frame": frame,
                    "timestamp": frame * 0.1,
                    "image_0": paths[0],
                    "image_1": paths[1],
                    "velodyne": str(root / f"{frame:06d}.bin"),
                    "rpe_t": 0.01 * (c + 1) + 0.001 * rng.random(),
                    "rpe_r": 0.05 * (c + 1) + 0.001 * rng.random(),
                    "class_t": c,
                    "class_r": (c + 1) % K if frame % 3 == 0 else c,
                    "split": split,
                }
            )
            frame += 1
    table = pd.DataFrame(rows)
    path = root / f"labels.{fmt}"
    if fmt == "parquet":
        table.to_parquet(path)
    else:
        table.to_csv(path, index=False)
    return path


def tiny_config(table: Path, **overrides: object) -> dict:
    """A fast train section: no pretrained weights, tiny input, 2 epochs, one thread."""
    config: dict = {
        "table": str(table),
        "model": {"pretrained": False, "input_size": list(TEST_SIZE)},
        "freeze": {"schedule": "new-only"},
        "batch_size": 4,
        "epochs": 2,
        "seed": 3,
        "device": "cpu",
        "threads": 1,
        "baselines": False,
    }
    config.update(overrides)
    return config
