"""A tiny rendered corridor in KITTI odometry layout, for SLAM tests and benchmarks.

Until the synthetic world (``slamperf synth``) is available the SLAM tests need real stereo
geometry, not a shifted copy of one image: this module ray-casts a camera pair and a
32-beam lidar through a corridor of textured planes (ground, two walls, ceiling, an end
wall) with boxes on the ground, and writes ``ROOT/sequences/XX/{image_0,image_1,velodyne}``, ``calib.txt``,
``times.txt`` and ``ROOT/poses/XX.txt``. The world frame is camera 0 at frame 0
(x right, y down, z forward, metres), as in KITTI.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

# velodyne (x forward, y left, z up) -> camera 0 (x right, y down, z forward), KITTI-like.
TR = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]]
)

# Planes as (axis, offset, texture axes): points with X[axis] == offset.
_PLANES = (
    (1, 1.65, (0, 2)),
    (1, -3.5, (0, 2)),
    (0, -4.5, (2, 1)),
    (0, 4.5, (2, 1)),
    (2, 70.0, (0, 1)),
)
_TEXEL = 0.015  # metres per texture pixel
# Boxes standing on the ground along both sides (min corner, max corner), for image features
# and lidar structure. Note for ICP: the lidar's rings on a flat ground move with the sensor
# and pull scan matching towards zero motion; the end wall (within 100 m) is what pins it.
_BOX_RNG = np.random.default_rng(7)
_BOXES = tuple(
    (np.array([x, 1.65 - h, z]), np.array([x + w, 1.65, z + d]))
    for z in np.arange(-10.0, 160.0, 2.5)
    for x, w, h, d in [
        (_BOX_RNG.uniform(-4.5, -3.0), _BOX_RNG.uniform(0.5, 1.5), _BOX_RNG.uniform(0.5, 2.5), 1.0),
        (_BOX_RNG.uniform(2.0, 3.5), _BOX_RNG.uniform(0.5, 1.0), _BOX_RNG.uniform(0.5, 2.5), 1.5),
    ]
)


@dataclass(frozen=True)
class Scene:
    """Camera and motion parameters of the corridor (pixels, metres, seconds)."""

    width: int = 480
    height: int = 160
    focal: float = 240.0
    baseline: float = 0.54
    step: float = 0.5
    dt: float = 0.1
    seed: int = 0


def _texture(seed: int, size: int = 1024) -> np.ndarray:
    """(size, size) uint8 Mondrian-like texture: random rectangles over band-passed noise."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2.0)
    tex = (tex - tex.mean()) * 4.0 + 128.0
    for _ in range(1500):
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(4, 40, 2)
        cv2.rectangle(
            tex, (int(x), int(y)), (int(x + w), int(y + h)), float(rng.uniform(0, 255)), -1
        )
    return np.clip(tex, 0, 255).astype(np.float32)


def _pose(scene: Scene, i: int) -> np.ndarray:
    """(4, 4) camera-0 pose of frame ``i`` in the world frame: forward with a gentle weave."""
    yaw = 0.05 * np.sin(0.3 * i)
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    pose[:3, 3] = [0.6 * np.sin(0.2 * i), 0.0, scene.step * i]
    return pose


def _hit_box(origin: np.ndarray, dirs: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Entry distance of rays into an axis-aligned box (slab method); inf where they miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / dirs, (hi - origin) / dirs
    near = np.nan_to_num(np.minimum(t1, t2), nan=-np.inf).max(axis=1)
    far = np.nan_to_num(np.maximum(t1, t2), nan=np.inf).min(axis=1)
    return np.where((near <= far) & (near > 1e-6), near, np.inf)


def _cast(
    origin: np.ndarray, dirs: np.ndarray, box_rays: dict[int, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest surface hit of rays (world frame): returns (range, surface index, hit points).

    ``box_rays`` maps a box index to the indices of the rays that may hit it (culling).
    """
    best = np.full(dirs.shape[0], np.inf)
    which = np.full(dirs.shape[0], -1)
    for k, (axis, offset, _) in enumerate(_PLANES):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (offset - origin[axis]) / dirs[:, axis]
        hit = (t > 1e-6) & (t < best)
        best[hit] = t[hit]
        which[hit] = k
    for j, rays in box_rays.items():
        t = _hit_box(origin, dirs[rays], *_BOXES[j])
        closer = t < best[rays]
        best[rays[closer]] = t[closer]
        which[rays[closer]] = len(_PLANES) + j
    return best, which, origin + best[:, None] * dirs


def _camera_box_rays(scene: Scene, pose: np.ndarray) -> dict[int, np.ndarray]:
    """Per box ahead of the camera, the pixel (ray) indices inside its projected bounding box."""
    out = {}
    for j, (lo, hi) in enumerate(_BOXES):
        if not -2.0 < lo[2] - pose[2, 3] < 45.0:
            continue
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        cam = (corners - pose[:3, 3]) @ pose[:3, :3]
        if (cam[:, 2] < 0.2).any():
            if (cam[:, 2] < 0.2).all():
                continue
            out[j] = np.arange(scene.width * scene.height)
            continue
        u = cam[:, 0] / cam[:, 2] * scene.focal + scene.width / 2
        v = cam[:, 1] / cam[:, 2] * scene.focal + scene.height / 2
        u0, u1 = max(int(u.min()) - 1, 0), min(int(u.max()) + 2, scene.width)
        v0, v1 = max(int(v.min()) - 1, 0), min(int(v.max()) + 2, scene.height)
        if u0 < u1 and v0 < v1:
            vv, uu = np.mgrid[v0:v1, u0:u1]
            out[j] = (vv * scene.width + uu).ravel()
    return out


def _render(scene: Scene, tex: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(H, W) uint8 image seen by a camera with world pose ``pose``."""
    u, v = np.meshgrid(np.arange(scene.width), np.arange(scene.height))
    rays = np.stack(
        [
            (u - scene.width / 2) / scene.focal,
            (v - scene.height / 2) / scene.focal,
            np.ones_like(u, float),
        ],
        axis=-1,
    ).reshape(-1, 3)
    dirs = rays @ pose[:3, :3].T
    _, which, pts = _cast(pose[:3, 3], dirs, _camera_box_rays(scene, pose))
    map_x = np.zeros(len(dirs), np.float32)
    map_y = np.zeros(len(dirs), np.float32)
    for k, (_, _, (a, b)) in enumerate(_PLANES):
        sel = which == k
        map_x[sel] = (pts[sel, a] / _TEXEL + 97 * k) % tex.shape[1]
        map_y[sel] = (pts[sel, b] / _TEXEL + 53 * k) % tex.shape[0]
    boxes = which >= len(_PLANES)
    # a box face: texture on the two coordinates that vary across it (largest-spread pair)
    map_x[boxes] = ((pts[boxes, 0] + pts[boxes, 2]) / _TEXEL) % tex.shape[1]
    map_y[boxes] = (pts[boxes, 1] / _TEXEL + 11 * which[boxes]) % tex.shape[0]
    img = cv2.remap(
        tex,
        map_x.reshape(scene.height, scene.width),
        map_y.reshape(scene.height, scene.width),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_WRAP,
    )
    return np.clip(img, 0, 255).astype(np.uint8)


def _scan(pose_cam: np.ndarray) -> np.ndarray:
    """(N, 4) float32 points (x, y, z, reflectance) of a 32-beam lidar, velodyne frame."""
    pose_velo = pose_cam @ TR
    el = np.deg2rad(np.linspace(-24.8, 2.0, 32))
    az = np.deg2rad(np.linspace(-180.0, 180.0, 720, endpoint=False))
    el, az = np.meshgrid(el, az)
    local = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(
        -1, 3
    )
    ray_az = az.ravel()
    near = {}
    for j, (lo, hi) in enumerate(_BOXES):
        if not -50.0 < lo[2] - pose_cam[2, 3] < 50.0:
            continue
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        v = (corners - pose_velo[:3, 3]) @ pose_velo[:3, :3]
        c_az = np.arctan2(v[:, 1], v[:, 0])
        centre = np.arctan2(np.sin(c_az).mean(), np.cos(c_az).mean())
        spread = np.abs(np.angle(np.exp(1j * (c_az - centre)))).max() + 0.02
        off = np.abs(np.angle(np.exp(1j * (ray_az - centre))))
        near[j] = np.flatnonzero(off <= spread) if spread < 1.5 else np.arange(len(local))
    rng_, _, _ = _cast(pose_velo[:3, 3], local @ pose_velo[:3, :3].T, near)
    keep = rng_ < 80.0
    pts = local[keep] * rng_[keep, None]
    return np.hstack([pts, np.full((len(pts), 1), 0.5)]).astype(np.float32)


def _row(matrix: np.ndarray) -> str:
    return " ".join(f"{x:.12e}" for x in matrix[:3, :4].ravel())


def write_sequence(
    root: Path, n_frames: int, seq: str = "00", scene: Scene = Scene(), lidar: bool = True
) -> Path:
    """Render ``n_frames`` frames into ``root`` in KITTI layout; returns the sequence folder."""
    seq_dir = root / "sequences" / seq
    for sub in ("image_0", "image_1") + (("velodyne",) if lidar else ()):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    tex = _texture(scene.seed)
    offset = np.eye(4)
    offset[0, 3] = scene.baseline
    poses = [_pose(scene, i) for i in range(n_frames)]
    for i, pose in enumerate(poses):
        cv2.imwrite(str(seq_dir / "image_0" / f"{i:06d}.png"), _render(scene, tex, pose))
        cv2.imwrite(str(seq_dir / "image_1" / f"{i:06d}.png"), _render(scene, tex, pose @ offset))
        if lidar:
            _scan(pose).tofile(seq_dir / "velodyne" / f"{i:06d}.bin")
    k = np.array([[scene.focal, 0, scene.width / 2], [0, scene.focal, scene.height / 2], [0, 0, 1]])
    p0 = np.hstack([k, np.zeros((3, 1))])
    p1 = p0.copy()
    p1[0, 3] = -scene.focal * scene.baseline
    lines = [
        f"P0: {_row(p0)}",
        f"P1: {_row(p1)}",
        f"P2: {_row(p0)}",
        f"P3: {_row(p1)}",
        f"Tr: {_row(TR)}",
    ]
    (seq_dir / "calib.txt").write_text("\n".join(lines) + "\n")
    (seq_dir / "times.txt").write_text("".join(f"{i * scene.dt:.6e}\n" for i in range(n_frames)))
    (root / "poses").mkdir(exist_ok=True)
    (root / "poses" / f"{seq}.txt").write_text("".join(_row(p) + "\n" for p in poses))
    return seq_dir
