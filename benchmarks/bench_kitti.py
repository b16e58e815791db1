"""Pose-file parsing speed: slamperf.kitti.read_poses against plain ``np.loadtxt``.

Labelling reads every trajectory of a study (KITTI 00–10: 23,201 ground-truth poses plus one
estimate per backend), so the validating parser must stay close to numpy's unvalidated one
and well under a second for all eleven files. Uses the real ground truth in
../shared/data/kitti/poses when present, otherwise eleven synthetic files of the same sizes.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from slamperf import kitti  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "poses"
SIZES = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)
REPEATS = 5


def synthetic(folder: Path) -> list[Path]:
    files = []
    for i, n in enumerate(SIZES):
        poses = np.tile(np.eye(4), (n, 1, 1))
        poses[:, :3, :3] = Rotation.random(n, random_state=i).as_matrix()
        poses[:, :3, 3] = np.cumsum(np.full((n, 3), 0.7), axis=0)
        files.append(folder / f"{i:02d}.txt")
        kitti.write_poses(files[-1], poses)
    return files


def best_of(fn, files: list[Path]) -> float:
    """Fastest of REPEATS passes over all files, in seconds."""
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for path in files:
            fn(path)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        files = sorted(REAL.glob("*.txt")) if REAL.is_dir() else synthetic(Path(tmp))
        poses = sum(len(kitti.read_poses(p)) for p in files)
        ours = best_of(kitti.read_poses, files)
        baseline = best_of(np.loadtxt, files)
        out = Path(tmp) / "out.txt"
        all_poses = np.concatenate([kitti.read_poses(p) for p in files])
        start = time.perf_counter()
        kitti.write_poses(out, all_poses)
        write_s = time.perf_counter() - start
    write_result(
        "kitti",
        {
            "source": "real KITTI 00-10 ground truth" if REAL.is_dir() else "synthetic",
            "poses": poses,
            "read_poses_s": round(ours, 4),
            "np_loadtxt_s": round(baseline, 4),
            "ratio_vs_loadtxt": round(ours / baseline, 2),
            "write_poses_all_s": round(write_s, 4),
        },
    )


if __name__ == "__main__":
    main()
