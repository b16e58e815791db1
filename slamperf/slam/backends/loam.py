"""A-LOAM (HKUST-Aerial-Robotics/A-LOAM) in its image ``localhost/slamperf-loam:latest``.

The image (``docker/loam/``: A-LOAM built with catkin on Debian 12's ROS 1) runs its three nodes
and a bridge that feeds the scans in lock step: scan k is published with its ``times.txt``
stamp, its mapped pose (``/aft_mapped_to_init``) is awaited and recorded, then scan k+1 goes
out. So there is exactly one pose per scan, whatever the machine's speed, and ``odometry.tum``
holds ``stamp tx ty tz qx qy qz qw`` rows, one per scan.

Frames, as measured on the real system's output (tests/test_slam_loam.py): A-LOAM's world
frame ``/camera_init`` is, despite its name, the first scan's velodyne frame (x forward,
y left, z up: on six real KITTI scans the car's ~0.70 m steps come out along +x; on a
synthetic drive the poses match the velodyne ground truth ``Tr⁻¹·T·Tr``), and each pose is
the scan's velodyne frame in it. The usual conjugation with ``Tr`` (velodyne → camera 0),
``T_cam = Tr · T_velo · Tr⁻¹``, gives camera-0 poses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    JOB_JSON,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
    check_lidar_input,
)
from slamperf.slam.backends.orbslam3 import read_tum
from slamperf.slam.contract import Estimate, align_by_timestamp, states_from_mask

ODOMETRY = "odometry.tum"
IMAGE = "localhost/slamperf-loam:latest"  # docker/build.sh loam (make images)


@dataclass(frozen=True)
class LoamOptions:
    """``scan_timeout_s``: how long the bridge waits for one scan's mapped pose before it
    fails the run (A-LOAM maps a KITTI scan in ~0.1-0.3 s; a hung node must not hang the run).
    """

    scan_timeout_s: float = 60.0


class Loam(OptionsBackend[LoamOptions]):
    """``loam``: A-LOAM lidar odometry and mapping, only in its container."""

    name: ClassVar[str] = "loam"
    modality: ClassVar[Modality] = Modality.LIDAR
    native: ClassVar[bool] = False
    image: ClassVar[str] = IMAGE
    options_type = LoamOptions
    options: LoamOptions

    def version(self) -> str:
        # The image's org.slamperf.version label (the A-LOAM commit) replaces this in run.json.
        return "A-LOAM (commit as built in the image)"

    def check(self, seq: KittiSequence) -> None:
        check_lidar_input(seq, self.name)  # scan_timeout_s > 0: slam.schema.json checks it

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        job = {
            "backend": self.name,
            "sequence_id": seq.sequence_id,
            "n_frames": len(seq),
            "scan_timeout_s": self.options.scan_timeout_s,
        }
        (raw / JOB_JSON).write_text(json.dumps(job, indent=2) + "\n")
        return Job(())

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        return align_loam(raw / ODOMETRY, seq)


def align_loam(path: Path, seq: KittiSequence) -> Estimate:
    """A-LOAM's velodyne-frame poses, one per scan, → camera-0 poses of every frame."""
    if not path.is_file() or path.stat().st_size == 0:
        raise SlamError(f"{path}: A-LOAM recorded no odometry")
    stamps, poses = read_tum(path)
    frames, poses = align_by_timestamp(stamps, poses, seq.times, str(path))
    if len(frames) != len(seq):
        missing = sorted(set(range(len(seq))) - set(frames.tolist()))
        raise SlamError(
            f"{path}: {len(frames)} poses for {len(seq)} scans (none for frame {missing[0]}); "
            "the lock-step bridge records one per scan"
        )
    tr = seq.calib.Tr
    if tr is None:
        raise SlamError(f"{seq.path / 'calib.txt'}: no Tr line; needed for LOAM poses")
    poses = tr @ poses @ np.linalg.inv(tr)
    return Estimate(frames, poses, states_from_mask(np.ones(len(seq), dtype=bool)))
