"""Small KITTI roots and replayed SLAM runs for the label tests (label table, label noise).

A root: ``write_sequence`` (tiny black stereo images, optional velodyne, ground truth); a run:
``write_replay`` (trajectory, status.csv, run.json as the run contract has them).
"""

from __future__ import annotations

import json

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from slamperf import kitti
from slamperf.label.table import RunInput

P0 = np.array([[700.0, 0, 600, 0], [0, 700, 180, 0], [0, 0, 1, 0]])
P1 = P0.copy()
P1[0, 3] = -0.54 * 700


def drive(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("y", yaw[:, None]).as_matrix()
    poses[:, :3, 3] = np.cumsum(np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], 1), axis=0)
    return poses


def noisy(poses: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = poses.copy()
    out[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, 1e-3, (len(poses), 3))).as_matrix() @ out[:, :3, :3]
    )
    out[:, :3, 3] += rng.normal(0, 0.01, (len(poses), 3))
    return out


def write_sequence(root, seq: str, gt: np.ndarray, *, velodyne: bool = True) -> None:
    seq_dir = root / "sequences" / seq
    kitti.write_calib(seq_dir / "calib.txt", kitti.Calib(P0, P1, P0, P1))
    kitti.write_times(seq_dir / "times.txt", 0.1 * np.arange(len(gt)))
    image = np.zeros((4, 6), dtype=np.uint8)
    for sensor in ("image_0", "image_1"):
        (seq_dir / sensor).mkdir(parents=True)
        for i in range(len(gt)):
            cv2.imwrite(str(seq_dir / sensor / f"{i:06d}.png"), image)
    if velodyne:
        (seq_dir / "velodyne").mkdir()
        for i in range(len(gt)):
            np.zeros((1, 4), dtype="<f4").tofile(seq_dir / "velodyne" / f"{i:06d}.bin")
    kitti.write_poses(root / "poses" / f"{seq}.txt", gt)


def write_replay(
    run_dir, est: np.ndarray, has: np.ndarray, states=None, sequence: str | None = None
) -> RunInput:
    run_dir.mkdir(parents=True)
    frames = np.flatnonzero(has)
    kitti.write_poses(run_dir / "trajectory.txt", est[frames], frames=frames)
    states = states or ["tracked"] * len(has)
    lines = ["frame,timestamp,state,has_pose"]
    lines += [
        f"{i},{0.1 * i!r},{s},{int(h)}" for i, (s, h) in enumerate(zip(states, has, strict=True))
    ]
    (run_dir / "status.csv").write_text("\n".join(lines) + "\n")
    sequence = sequence or run_dir.name
    (run_dir / "run.json").write_text(json.dumps({"backend": "replay", "sequence": sequence}))
    return RunInput(sequence, run_dir)
