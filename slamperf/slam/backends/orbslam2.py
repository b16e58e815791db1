"""ORB-SLAM2 stereo in its image (``docker/orbslam2/``: ``localhost/slamperf-orbslam2:latest``).

The job is the image's ``slamperf-orbslam2`` driver (``docker/orbslam2/slamperf_orbslam2.cc``):
ORB-SLAM2 without its viewer, fed every stereo pair with the frame's timestamp (paced to
``times.txt`` only with ``pace``), with settings written here from the sequence's
``calib.txt`` and the vocabulary mounted read-only. It leaves in the raw directory
``states.csv`` (``System::GetTrackingState()`` after every frame), ORB-SLAM2's own TUM and KITTI
trajectories, and ``timing.json``; ORB-SLAM2's banner and messages are the run's ``log.txt``.

What the real system writes, seen by running it (``tests/test_slam_orbslam2.py``;
``tests/data/orbslam2/`` holds one such run):

- Frames before the first initialisation (stereo needs > 500 ORB features) are
  ``NOT_INITIALIZED`` and in neither trajectory file.
- A lost frame (``LOST``) is in the KITTI file with a made-up pose (a motion-model guess or
  the previous frame's), but not in the TUM file, which skips frames flagged lost; a frame
  relocalised in the same map is ``OK`` again and in the TUM file, in the same map frame.
- Lost while the map has at most 5 keyframes, ORB-SLAM2 resets: map and frame lists are
  cleared ("System Reseting" in the log) and it initialises a new map on the next frame with
  enough features. Both files then hold only frames since the last reset; the poses are
  relative to the new map's first keyframe.

So ``collect`` aligns the TUM rows to frames by timestamp and checks each is a frame whose
state was ``OK``; every other frame gets no pose. Frames tracked in a map that was reset
later left no estimate and are lost too; the first frame of the surviving map is marked
re-initialised when such frames exist. Relocalised frames stay tracked (same map).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    JOB_JSON,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
    check_stereo_input,
)
from slamperf.slam.backends.orbslam3 import read_tum
from slamperf.slam.contract import Estimate, FrameState, align_by_timestamp
from slamperf.slam.settings import OrbSlam3Options, backend_section, write_orbslam_settings
from slamperf.slam.vocabulary import check_vocabulary

IMAGE = "localhost/slamperf-orbslam2:latest"  # docker/build.sh orbslam2 (`make images`)
SETTINGS = "orbslam2.yaml"
STATES = "states.csv"
TUM = "CameraTrajectory_TUM.txt"
KITTI = "CameraTrajectory.txt"  # the KITTI saver's file (lost frames included), for reference
#: ORB-SLAM2's Tracking::eTrackingState names, as the driver writes them.
STATES_KNOWN = ("SYSTEM_NOT_READY", "NO_IMAGES_YET", "NOT_INITIALIZED", "OK", "LOST")


_DEFAULTS = backend_section("orbslam2", {})


@dataclass(frozen=True)
class OrbSlam2Options(OrbSlam3Options):
    """ORB-SLAM3's options (the same settings file and extractor), but the vocabulary has no
    environment fallback, frames are unpaced by default (benchmarks; ``pace`` mimics a robot's
    camera), and ``env`` is the container's environment."""

    pace: bool = _DEFAULTS["pace"]
    env: dict[str, str] = field(default_factory=dict)


class OrbSlam2(OptionsBackend[OrbSlam2Options]):
    """``orbslam2``: ORB-SLAM2 stereo, only in a container (its image is built from source)."""

    name: ClassVar[str] = "orbslam2"
    modality: ClassVar[Modality] = Modality.STEREO
    native: ClassVar[bool] = False
    image: ClassVar[str] = IMAGE
    options_type = OrbSlam2Options
    options: OrbSlam2Options

    def vocabulary(self) -> Path:
        if not self.options.vocabulary:
            raise SlamError(
                "orbslam2: no vocabulary; pass --vocabulary (slam.orbslam2.vocabulary) an "
                "ORBvoc.txt, or build one with `slamperf slam vocabulary --images DIR --out voc.txt`"
            )
        return Path(self.options.vocabulary)

    def settings(self) -> dict[str, Any]:
        return super().settings() | {"vocabulary": str(self.vocabulary())}

    def version(self) -> str:
        # The image's org.slamperf.version label (ORB-SLAM2's commit) replaces this in run.json.
        return "ORB-SLAM2 (commit as built in the image)"

    def check(self, seq: KittiSequence) -> None:
        check_stereo_input(seq, self.name)
        check_vocabulary(self.vocabulary())

    def inputs(self) -> dict[str, Path]:
        return {"vocabulary.txt": self.vocabulary()}

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        height, width = kitti.load_image(seq.image_0[0]).shape
        fps = 1.0 / float(np.median(np.diff(seq.times))) if len(seq) > 1 else 10.0
        o = self.options
        write_orbslam_settings(raw / SETTINGS, seq.calib, width, height, fps, o)
        job = {"backend": self.name, "sequence_id": seq.sequence_id, "n_frames": len(seq)}
        (raw / JOB_JSON).write_text(json.dumps(job, indent=2) + "\n")
        argv = (
            "slamperf-orbslam2",
            *("--vocabulary", paths.inputs["vocabulary.txt"]),
            *("--settings", f"{paths.out}/{SETTINGS}"),
            *("--sequence", paths.sequence, "--out", paths.out),
            *(("--pace",) if o.pace else ()),
        )
        return Job(argv, dict(o.env))

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        return collect_run(raw, seq.times)


def read_states(path: Path, times: np.ndarray) -> tuple[str, ...]:
    """The driver's ``states.csv``: one ORB-SLAM2 tracking state per frame, checked."""
    try:
        rows = list(csv.DictReader(path.open()))
    except OSError as err:
        raise SlamError(f"{path}: cannot read ORB-SLAM2's frame states: {err}") from err
    if len(rows) != len(times):
        raise SlamError(
            f"{path}: {len(rows)} frame states for {len(times)} frames (the run stopped early?)"
        )
    for line, (i, row) in enumerate(enumerate(rows), start=2):
        try:
            ok = int(row["frame"]) == i and abs(float(row["timestamp"]) - times[i]) < 1e-6
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok or row.get("state") not in STATES_KNOWN:
            raise SlamError(
                f"{path}:{line}: {row}; expected frame {i}, timestamp {times[i]:.6f} and a "
                f"state in {', '.join(STATES_KNOWN)}"
            )
    return tuple(row["state"] for row in rows)


def collect_run(raw: Path, times: np.ndarray) -> Estimate:
    """Align the driver's output in ``raw`` to the frames with timestamps ``times``."""
    states = read_states(raw / STATES, times)
    ok = np.array([s == "OK" for s in states])
    stamps, poses = read_tum(raw / TUM)
    frames, poses = align_by_timestamp(stamps, poses, times, str(raw / TUM))
    if len(frames) and not ok[frames].all():
        bad = int(frames[~ok[frames]][0])
        raise SlamError(
            f"{raw / TUM}: a pose for frame {bad}, whose state was {states[bad]}; ORB-SLAM2's "
            f"TUM saver writes only frames tracked OK ({raw / STATES})"
        )
    frame_states = [FrameState.LOST] * len(times)
    for i in frames:
        frame_states[i] = FrameState.TRACKED
    if len(frames) and ok[: frames[0]].any():
        frame_states[frames[0]] = FrameState.REINITIALISED  # a new map after a reset
    return Estimate(frames, poses, tuple(frame_states))
