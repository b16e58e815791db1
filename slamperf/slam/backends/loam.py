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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import JOB_JSON, Job, JobPaths, Modality, check_lidar_input
from slamperf.slam.backends.orbslam3 import _read_tum
from slamperf.slam.contract import Estimate, align_by_timestamp, states_from_mask
from slamperf.slam.settings import parse_options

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


class Loam:
    """``loam``: LOAM-family lidar odometry, only in a container."""

    name: ClassVar[str] = "loam"
    modality: ClassVar[Modality] = Modality.LIDAR
    native: ClassVar[bool] = False

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options = parse_loam(options)
        self.frame = LoamFrame(self.options.frame)

    def settings(self) -> dict[str, Any]:
        return asdict(self.options)

    def version(self) -> str:
        return "LOAM (variant and version as built in the image)"

    def check(self, seq: KittiSequence) -> None:
        check_lidar_input(seq, self.name)

    def inputs(self) -> dict[str, Path]:
        return {}

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        job = {"backend": self.name, "sequence_id": seq.sequence_id, "n_frames": len(seq)}
        (raw / JOB_JSON).write_text(json.dumps(job, indent=2) + "\n")
        return Job((), dict(self.options.env))

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        return align_loam(raw / ODOMETRY, seq, self.frame)


def parse_loam(options: Mapping[str, Any]) -> LoamOptions:
    """Parse the loam options and check the frame name."""
    opts = parse_options(LoamOptions, options, "slam.loam")
    try:
        LoamFrame(opts.frame)
    except ValueError as err:
        raise SlamError(
            f"slam.loam.frame: {opts.frame!r}; expected one of {[f.value for f in LoamFrame]}"
        ) from err
    return opts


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
