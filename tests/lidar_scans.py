"""Tiny synthetic velodyne scans for the lidar tests, written beside a label table.

Frame of class c: 32 rings (elevation +2° .. -24°) x 180 azimuths of a street: ground
1.73 m below the sensor, walls 6 m to either side; a class drops a larger share of the
returns (c / 6) and adds range noise growing with c, so the valid-point count and the
range statistics (the hand-feature baseline) and a network have something to learn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from slamperf.kitti import write_velodyne

LIDAR_SIZE = (64, 256)  # range image (rows, cols) for tests: the real 64 rows, few columns


def scan(c: int, seed: int) -> np.ndarray:
    """(N, 4) float32 points of a class-``c`` street scan."""
    rng = np.random.default_rng(seed)
    elev = np.radians(np.linspace(2.0, -24.0, 32))[:, None]
    az = np.radians(np.linspace(-180.0, 180.0, 180, endpoint=False))[None, :]
    down = np.where(np.sin(elev) < 0, 1.73 / -np.minimum(np.sin(elev), -1e-6), np.inf)
    side = 6.0 / np.maximum(np.abs(np.sin(az)) * np.cos(elev), 1e-6)
    r = np.minimum(np.minimum(down, side), 80.0) * (1 + 0.02 * c * rng.standard_normal((32, 180)))
    keep = rng.random((32, 180)) >= c / 6
    x = r * np.cos(elev) * np.cos(az)
    y = r * np.cos(elev) * np.sin(az)
    z = r * np.sin(elev) * np.ones_like(az)
    refl = np.clip(0.2 + 0.1 * c + 0.05 * rng.standard_normal((32, 180)), 0, 1)
    return np.stack([x, y, z, refl], axis=-1)[keep].astype(np.float32)


def add_scans(table: Path, seed: int = 0) -> Path:
    """Write a scan per row of the CSV ``table`` (class from ``class_t``) and point its
    ``velodyne`` column at them (``velodyne/<sequence>/<frame>.bin`` beside it)."""
    frame = pd.read_csv(table, dtype={"sequence": str})
    paths = []
    rows = zip(frame["sequence"], frame["frame"], frame["class_t"], strict=True)
    for i, (seq, fr, c) in enumerate(rows):
        path = table.parent / "velodyne" / seq / f"{int(fr):06d}.bin"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_velodyne(path, scan(int(c), seed * 100_000 + i))
        paths.append(str(path))
    frame["velodyne"] = paths
    frame.to_csv(table, index=False)
    return table
