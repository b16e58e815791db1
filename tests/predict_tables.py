"""Tiny label tables with real PNG stereo pairs for the predict tests (cv2-written, in tmp_path).

Frame f of sequence s has images whose texture contrast grows with its class, so a model
can learn something; left and right differ by a horizontal shift, as a stereo pair does.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

SMALL = (32, 96)  # cache / model input (H, W) for tests: tiny, KITTI-like aspect


def write_pair(
    root: Path, seq: str, frame: int, c: int, shape: tuple[int, int], seed: int
) -> tuple[str, str]:
    """Write image_0/image_1 PNGs of one frame; return their absolute paths."""
    rng = np.random.default_rng([seed, int(seq), frame])
    base = 128 + rng.normal(0, 8 + 14 * c, (shape[0], shape[1] + 4))
    paths = []
    for side, shift in (("image_0", 0), ("image_1", 4)):
        path = root / "sequences" / seq / side / f"{frame:06d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        img = base[:, shift : shift + shape[1]]
        cv2.imwrite(str(path), img.clip(0, 255).astype(np.uint8))
        paths.append(str(path))
    return paths[0], paths[1]


def make_table(
    root: Path,
    frames: dict[str, int] | None = None,
    K: int = 5,
    shape: tuple[int, int] = (40, 120),
    seed: int = 0,
) -> Path:
    """Sequences -> frame counts (default 00: 12 train, 01: 6 val); returns labels.csv."""
    frames = frames or {"00": 12, "01": 6}
    rows = []
    for n_seq, (seq, count) in enumerate(frames.items()):
        for frame in range(count):
            c = (frame + n_seq) % K
            left, right = write_pair(root, seq, frame, c, shape, seed)
            rows.append(
                {
                    "sequence": seq,
                    "frame": frame,
                    "timestamp": frame * 0.1,
                    "image_0": left,
                    "image_1": right,
                    "velodyne": str(root / f"{frame:06d}.bin"),
                    "rpe_t": 0.01 * (c + 1),
                    "rpe_r": 0.05 * (c + 1),
                    "class_t": c,
                    "class_r": c,
                    "split": "train" if n_seq == 0 else "val",
                }
            )
    path = root / "labels.csv"
    pd.DataFrame(rows).to_csv(path, index=False)
    return path
