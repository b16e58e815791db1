"""Camera-0 trajectories at 10 Hz: procedural drives or a real KITTI ground-truth file.

Poses are (N, 4, 4) float64 camera-0 → world, world = camera 0 of frame 0 (x right, y down,
z forward), metres, as KITTI's ``poses/XX.txt``. The procedural drive alternates cruising
(gentle curves, speed changes), ~90° turns at lower speed and stops, with acceleration
limits, on gently rolling ground. Fast-rotation events add a camera shake on top.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slamperf.errors import KittiFormatError, SynthError
from slamperf.kitti import read_poses

DT = 0.1  # seconds between frames (KITTI's 10 Hz)
SHAKE_PERIOD = 7.0  # frames per yaw swing of a fast-rotation event
ACCEL, DECEL = 1.8, 3.0  # m/s²
HOLD_FRAMES = 5  # frames standing still at the start


def rot_y(a: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about the y (down) axis: yaw; angle 0 looks along +z."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2
    )


def rot_x(a: float | np.ndarray) -> np.ndarray:
    """Rotation(s) about the x (right) axis: pitch."""
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack(
        [np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2
    )


#: Fraction of its speed the car sheds, braking hard, where ``brake`` is set (see
#: :func:`procedural`).
BRAKE = 0.7


def procedural(
    n_frames: int,
    rng: np.random.Generator,
    straight: np.ndarray | None = None,
    brake: np.ndarray | None = None,
    through: bool = False,
) -> np.ndarray:
    """(n_frames, 4, 4) poses of a procedural drive starting at the identity.

    ``straight`` (n_frames,) bool marks frames driven without turning (a lidar corridor is
    only degenerate when straight). ``brake`` (n_frames,) bool marks frames where the car
    brakes hard (DECEL) to ``1 − BRAKE`` of its speed, and speeds up again (ACCEL) after:
    a lidar odometer that cannot observe motion along a degenerate stretch keeps its
    prediction (KISS-ICP: constant velocity), so a sharp speed change there is what turns
    degeneracy into error. Without either the drive is the same (same random draws);
    ``through`` drives a through road: cruising only (at 9–12 m/s), no stops or turns
    (another drive).
    """
    speeds = np.empty(n_frames)
    yaw_rates = np.empty(n_frames)
    # Start from rest, as a drive from a parked car does: odometry starts from zero velocity
    # (KISS-ICP's constant-velocity model) and a few still scans to build its map from.
    speeds[:HOLD_FRAMES], yaw_rates[:HOLD_FRAMES] = 0.0, 0.0
    speed = 0.0
    f = HOLD_FRAMES
    while f < n_frames:
        kinds = ["cruise"] if through else ["cruise", "cruise", "turn", "stop"]
        kind = rng.choice(kinds) if f > 30 else "cruise"
        if kind == "cruise":
            low = 9.0 if through else 6.0  # a through road is also a faster one
            frames, target = int(rng.uniform(60, 150)), float(rng.uniform(low, 12.0))
            rate = float(rng.uniform(-0.03, 0.03))
        elif kind == "turn":
            frames, target = int(rng.uniform(40, 70)), float(rng.uniform(4.0, 6.0))
            rate = float(rng.choice([-1, 1]) * np.deg2rad(rng.uniform(60, 100)) / (frames * DT))
        else:
            frames, target, rate = int(rng.uniform(30, 60)), 0.0, 0.0
        for _ in range(frames):
            if f >= n_frames:
                break
            goal = target * (1.0 - BRAKE) if brake is not None and brake[f] else target
            step = ACCEL if goal > speed else DECEL
            speed += float(np.clip(goal - speed, -step * DT, step * DT))
            speeds[f] = speed
            # Turning needs speed: no yaw while (nearly) stopped.
            yaw_rates[f] = rate * min(speed / 3.0, 1.0)
            f += 1
    if straight is not None:
        yaw_rates[straight] = 0.0
    yaw = np.concatenate([[0.0], np.cumsum(yaw_rates[:-1] * DT)])
    dist = np.concatenate([[0.0], np.cumsum(speeds[:-1] * DT)])
    fwd = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=1)
    pos = np.concatenate([np.zeros((1, 3)), np.cumsum(fwd[:-1] * (speeds[:-1, None] * DT), axis=0)])
    pos[:, 1] = 1.2 * (1.0 - np.cos(dist / 180.0))  # rolling ground, y is down
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    poses[:, :3, :3] = rot_y(yaw)
    poses[:, :3, 3] = pos
    return poses


def from_file(path: str | os.PathLike[str], n_frames: int | None) -> np.ndarray:
    """First ``n_frames`` (all when None) poses of a KITTI poses file, re-based so frame 0 is
    the identity. Refuses a file it cannot read or one shorter than ``n_frames``."""
    path = Path(path)
    try:
        poses = read_poses(path)
    except KittiFormatError as err:
        raise SynthError(f"--trajectory {path}: cannot use as a trajectory: {err}") from err
    if n_frames is not None and n_frames > len(poses):
        raise SynthError(
            f"--trajectory {path}: has {len(poses)} poses, fewer than the {n_frames} frames asked for"
        )
    poses = poses[: n_frames or len(poses)]
    base = np.linalg.inv(poses[0])
    out = base @ poses
    u, _, vt = np.linalg.svd(out[:, :3, :3])  # keep rotations exactly orthonormal
    out[:, :3, :3] = u @ vt
    return out


def shake(poses: np.ndarray, strength: np.ndarray) -> np.ndarray:
    """Add a fast yaw/pitch oscillation of amplitude ∝ ``strength`` (N,) in the camera frame.

    At strength 1 the yaw swings ±15° with a 0.7 s period (up to ~13° between frames),
    far beyond the ≤ 2°/frame of ordinary driving.
    """
    f = np.arange(len(poses))
    yaw = np.deg2rad(15.0) * strength * np.sin(2 * np.pi * f / SHAKE_PERIOD)
    pitch = np.deg2rad(4.0) * strength * np.sin(2 * np.pi * f / 5.3 + 1.0)
    out = poses.copy()
    out[:, :3, :3] = poses[:, :3, :3] @ rot_y(yaw) @ rot_x(pitch)
    return out


def arclength(poses: np.ndarray) -> np.ndarray:
    """(N,) horizontal distance travelled by camera 0 up to each frame, metres."""
    step = np.linalg.norm(np.diff(poses[:, :3, 3][:, [0, 2]], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])
