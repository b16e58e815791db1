"""ORB-SLAM2 ``stereo_kitti`` in a user's image (``docker/orbslam2/``).

Entrypoint contract: the sequence is mounted read-only at ``/data/sequence``, ``/out`` is the
only writable mount and holds ``job.json`` (``sequence_id``, ``n_frames``, ``settings_file``);
the entrypoint runs ``stereo_kitti`` headless and leaves ORB-SLAM2's ``CameraTrajectory.txt``
(12-column KITTI, camera 0) in ``/out``, with the system's output on stdout/stderr.

ORB-SLAM2's KITTI saver writes one row per frame it has in its reference list. A reset (lost
before a map existed, or a user reset) clears that list, so after a reset the file holds only
the frames since the last (re)initialisation, which are the last rows of the sequence: the
rows are aligned to the *end* of the sequence, the frames before them are marked lost and
the first frame of the file is where the system re-initialised.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    CONTAINER_OUT,
    JOB_JSON,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
)
from slamperf.slam.contract import Estimate, FrameState
from slamperf.slam.settings import OrbSlam3Options, write_orbslam_settings

TRAJECTORY = "CameraTrajectory.txt"
GENERATED_SETTINGS = "orbslam2.yaml"


@dataclass(frozen=True)
class OrbSlam2Options:
    env: dict[str, str] = field(default_factory=dict)  # passed to the container


def settings_file(sequence_id: str) -> str | None:
    """The settings ORB-SLAM2 ships for KITTI sequence ``sequence_id``, or None (generate one)."""
    if not (sequence_id.isdigit() and len(sequence_id) == 2 and int(sequence_id) <= 12):
        return None
    number = int(sequence_id)
    return (
        "KITTI00-02.yaml" if number <= 2 else "KITTI03.yaml" if number == 3 else "KITTI04-12.yaml"
    )


class OrbSlam2(OptionsBackend):
    """``orbslam2``: ORB-SLAM2 stereo, only in a container (no native build here)."""

    name: ClassVar[str] = "orbslam2"
    modality: ClassVar[Modality] = Modality.STEREO
    native: ClassVar[bool] = False
    image: ClassVar[str] = "localhost/slamperf-orbslam2:latest"
    options_type: ClassVar[type] = OrbSlam2Options
    options: OrbSlam2Options

    def version(self) -> str:
        return "ORB-SLAM2 stereo_kitti (version as built in the image)"

    def check(self, seq: KittiSequence) -> None:
        if not seq.image_1:
            raise SlamError(f"{seq.path}: no image_1 folder; orbslam2 needs stereo pairs")

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        shipped = settings_file(seq.sequence_id)
        if shipped is None:
            height, width = kitti.load_image(seq.image_0[0]).shape
            fps = 1.0 / float(np.median(np.diff(seq.times))) if len(seq) > 1 else 10.0
            write_orbslam_settings(
                raw / GENERATED_SETTINGS, seq.calib, width, height, fps, OrbSlam3Options()
            )
        job = {
            "backend": self.name,
            "sequence_id": seq.sequence_id,
            "n_frames": len(seq),
            "settings_file": shipped or f"{CONTAINER_OUT}/{GENERATED_SETTINGS}",
        }
        (raw / JOB_JSON).write_text(json.dumps(job, indent=2) + "\n")
        return Job((), dict(self.options.env))

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        return align_suffix(raw / TRAJECTORY, len(seq))


def align_suffix(path: Path, n: int) -> Estimate:
    """Align an ORB-SLAM2 KITTI trajectory of M <= n rows to the last M frames."""
    if not path.is_file():
        raise SlamError(f"{path}: ORB-SLAM2 wrote no trajectory")
    poses = kitti.read_poses(path)
    m = len(poses)
    if m > n:
        raise SlamError(f"{path}: {m} rows for a sequence of {n} frames; expected at most {n}")
    start = n - m
    states = [FrameState.LOST] * start + [FrameState.TRACKED] * m
    if 0 < start < n:
        states[start] = FrameState.REINITIALISED
    return Estimate(np.arange(start, n, dtype=np.int64), poses, tuple(states))
