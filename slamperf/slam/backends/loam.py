"""A-LOAM / loam_velodyne in a user's image (``docker/loam/``).

Entrypoint contract: the sequence is mounted read-only at ``/data/sequence``, ``/out`` holds
``job.json`` (``sequence_id``, ``n_frames``); the entrypoint publishes every scan with its
``times.txt`` stamp and records the mapped odometry topic (``/aft_mapped_to_init``) as
``/out/odometry.tum`` (``stamp tx ty tz qx qy qz qw``, the LOAM world frame).

LOAM publishes fewer poses than scans (it drops scans while mapping is busy), so rows are
matched to frames by timestamp and frames without a pose are marked lost. A-LOAM's world
frame is the first scan's velodyne frame; loam_velodyne's is a rotated, camera-like one
(x left, y up, z forward), undone with :data:`LOAM_CAMERA_TO_VELO` before the usual ``Tr``
conjugation into camera 0.
"""

from __future__ import annotations

import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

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
from slamperf.slam.backends.orbslam3 import _read_tum
from slamperf.slam.contract import Estimate, align_by_timestamp, states_from_mask

ODOMETRY = "odometry.tum"

# loam_velodyne axes (x = velodyne y, y = velodyne z, z = velodyne x) → velodyne axes.
LOAM_CAMERA_TO_VELO = np.array(
    [[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


class LoamFrame(enum.Enum):
    """The world frame the LOAM variant publishes in."""

    VELODYNE = "velodyne"  # A-LOAM
    LOAM_CAMERA = "loam_camera"  # loam_velodyne


@dataclass(frozen=True)
class LoamOptions:
    frame: str = LoamFrame.VELODYNE.value
    env: dict[str, str] = field(default_factory=dict)


class Loam(OptionsBackend):
    """``loam``: LOAM-family lidar odometry, only in a container."""

    name: ClassVar[str] = "loam"
    modality: ClassVar[Modality] = Modality.LIDAR
    native: ClassVar[bool] = False
    image: ClassVar[str] = "localhost/slamperf-loam:latest"
    options_type: ClassVar[type] = LoamOptions
    options: LoamOptions

    def __init__(self, options: Mapping[str, Any]) -> None:
        super().__init__(options)
        try:
            self.frame = LoamFrame(self.options.frame)
        except ValueError as err:
            raise SlamError(
                f"slam.loam.frame: {self.options.frame!r}; expected one of "
                f"{[f.value for f in LoamFrame]}"
            ) from err

    def version(self) -> str:
        return "LOAM (variant and version as built in the image)"

    def check(self, seq: KittiSequence) -> None:
        check_lidar_input(seq, self.name)

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        job = {"backend": self.name, "sequence_id": seq.sequence_id, "n_frames": len(seq)}
        (raw / JOB_JSON).write_text(json.dumps(job, indent=2) + "\n")
        return Job((), dict(self.options.env))

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        return align_loam(raw / ODOMETRY, seq, self.frame)


def align_loam(path: Path, seq: KittiSequence, frame: LoamFrame) -> Estimate:
    """Timestamped LOAM poses → camera-0 poses at the matching frames; the rest are lost."""
    if not path.is_file():
        raise SlamError(f"{path}: LOAM recorded no odometry")
    stamps, poses = _read_tum(path)
    frames, poses = align_by_timestamp(stamps, poses, seq.times, str(path))
    if frame is LoamFrame.LOAM_CAMERA:
        m = LOAM_CAMERA_TO_VELO
        poses = m @ poses @ np.linalg.inv(m)
    tr = seq.calib.Tr
    if tr is None:
        raise SlamError(f"{seq.path / 'calib.txt'}: no Tr line; needed for LOAM poses")
    poses = tr @ poses @ np.linalg.inv(tr)
    has = np.zeros(len(seq), dtype=bool)
    has[frames] = True
    return Estimate(frames, poses, states_from_mask(has))
