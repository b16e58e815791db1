"""LiDAR odometry with KISS-ICP through its Python API (its CLI pipeline breaks on numpy 2.4).

KISS-ICP estimates the velodyne pose of every scan relative to the first scan. The contract
wants camera 0, so each pose is conjugated with the calibration's ``Tr`` (velodyne → camera 0):
``T_cam = Tr · T_velo · Tr⁻¹``. Deskewing is off: KITTI scans come already motion-compensated
and without per-point times (zero times with deskew on give NaN poses).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from tqdm import tqdm

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    PROJECT_IMAGE,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
    check_lidar_input,
    worker_job,
    write_timing,
)
from slamperf.slam.contract import Estimate, states_from_mask
from slamperf.slam.settings import KissIcpOptions

POSES = "kissicp_velodyne_poses.txt"  # 12-column, velodyne frame, one row per scan


class KissIcp(OptionsBackend[KissIcpOptions]):
    """``kiss-icp``: LiDAR odometry; the project's own LOAM-class lidar backend."""

    name: ClassVar[str] = "kiss-icp"
    modality: ClassVar[Modality] = Modality.LIDAR
    native: ClassVar[bool] = True
    image: ClassVar[str] = PROJECT_IMAGE
    options_type = KissIcpOptions
    options: KissIcpOptions

    def settings(self) -> dict[str, Any]:
        return super().settings() | {"deskew": False}

    def version(self) -> str:
        return f"kiss-icp {metadata.version('kiss-icp')}"

    def check(self, seq: KittiSequence) -> None:
        check_lidar_input(seq, self.name)

    @staticmethod
    def worker_arguments(parser: argparse.ArgumentParser) -> None:
        for opt in ("voxel-size", "max-range", "min-range"):
            parser.add_argument(f"--{opt}", type=float, required=True)
        parser.add_argument("--max-points-per-voxel", type=int, required=True)

    @staticmethod
    def work(args: argparse.Namespace) -> None:
        opts = KissIcpOptions(
            args.voxel_size, args.max_range, args.min_range, args.max_points_per_voxel
        )
        register_scans(args.sequence, args.out, opts)

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        options = [
            f"--{k.replace('_', '-')}={v}" for k, v in dataclasses.asdict(self.options).items()
        ]
        return worker_job(self.name, paths, *options)

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        poses_velo = kitti.read_poses(raw / POSES)
        if len(poses_velo) != len(seq):
            raise SlamError(f"{raw / POSES}: {len(poses_velo)} poses for {len(seq)} scans")
        tr = seq.calib.Tr
        assert tr is not None  # checked before the job
        poses = tr @ poses_velo @ np.linalg.inv(tr)
        frames = np.arange(len(seq), dtype=np.int64)
        return Estimate(frames, poses, states_from_mask(np.ones(len(seq), dtype=bool)))


class Registrar:
    """KISS-ICP fed one scan at a time: what the batch job and an online feed share."""

    def __init__(self, raw: Path, options: KissIcpOptions) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        config = KISSConfig()
        config.data.deskew = False
        config.data.max_range = options.max_range
        config.data.min_range = options.min_range
        config.mapping.voxel_size = options.voxel_size
        config.mapping.max_points_per_voxel = options.max_points_per_voxel
        self.raw = raw
        self.poses: list[np.ndarray] = []
        self.busy = 0.0
        self._odometry = KissICP(config)

    def step(self, points: np.ndarray, where: object) -> float:
        """Register one (N, 3+) scan (``where`` names it in errors) → seconds taken."""
        start = time.perf_counter()
        xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
        self._odometry.register_frame(xyz, np.zeros(len(xyz)))
        pose = np.array(self._odometry.last_pose, dtype=np.float64)
        took = time.perf_counter() - start
        if not np.isfinite(pose).all():
            raise SlamError(f"{where}: KISS-ICP returned a non-finite pose")
        self.busy += took
        self.poses.append(pose)
        return took

    def finish(self) -> None:
        """Write the velodyne-frame poses and the timing into ``raw``."""
        print(f"kiss-icp: registered {len(self.poses)} scans in {self.busy:.2f} s")
        write_timing(self.raw, len(self.poses), self.busy)
        kitti.write_poses(self.raw / POSES, np.stack(self.poses))


def register_scans(seq_dir: Path, out: Path, options: KissIcpOptions) -> None:
    """The job: register every scan with KISS-ICP; write velodyne-frame poses into ``out``."""
    seq = kitti.open_sequence(seq_dir)
    registrar = Registrar(out, options)
    for path in tqdm(seq.velodyne, desc="kiss-icp", unit="scan", mininterval=2.0):
        registrar.step(kitti.load_velodyne(path), path)
    registrar.finish()
