"""Stereo ORB-SLAM3 through ``pyorbslam3`` (the C++ core bundled in the PyPI wheel).

The job tracks every stereo pair with the frame's timestamp, records ORB-SLAM3's tracking
state after each frame, and at the end saves the trajectory twice: TUM (with timestamps, used
to align rows to frames, since the KITTI saver drops frames after a reset without saying
which) and KITTI (kept in the raw directory for reference). Frames whose state is not OK get
no pose: ORB-SLAM's saver fills lost frames with a pose relative to the last reference
keyframe, which is a guess, not an estimate. When ORB-SLAM3 loses track before its first map
has enough keyframes it resets that map and starts a new one; the frames of the discarded map
were tracked at the time but no estimate of them survives, so they are lost too, and the new
map's first frame is marked re-initialised. (Seen here with pyorbslam3 on 24 frames with 4
blank ones: the KITTI file had 20 rows, the TUM file the 10 frames of the new map.)
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import time
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    PROJECT_IMAGE,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
    check_stereo_input,
    worker_job,
    write_timing,
)
from slamperf.slam.contract import Estimate, FrameState, align_by_timestamp, states_from_mask
from slamperf.slam.settings import OrbSlam3Options, write_orbslam_settings
from slamperf.slam.vocabulary import check_vocabulary

log = logging.getLogger(__name__)

SETTINGS_YAML = "orbslam3.yaml"
STATES_CSV = "orbslam3_states.csv"
TUM = "orbslam3_tum.txt"
KITTI = "orbslam3_kitti.txt"
_OK = ("OK", "OK_KLT")


class OrbSlam3(OptionsBackend[OrbSlam3Options]):
    """``orbslam3``: stereo ORB-SLAM3, runs natively or in the project's image."""

    name: ClassVar[str] = "orbslam3"
    modality: ClassVar[Modality] = Modality.STEREO
    native: ClassVar[bool] = True
    image: ClassVar[str] = PROJECT_IMAGE
    options_type = OrbSlam3Options
    options: OrbSlam3Options

    def vocabulary(self) -> Path:
        """The vocabulary file: the option, else ``$PYORBSLAM3_VOCAB`` (never a download)."""
        path = self.options.vocabulary or os.environ.get("PYORBSLAM3_VOCAB", "")
        if not path:
            raise SlamError(
                "orbslam3: no vocabulary; set slam.orbslam3.vocabulary or PYORBSLAM3_VOCAB to an "
                "ORBvoc.txt, or build one with `slamperf slam vocabulary --images DIR --out voc.txt`"
            )
        return Path(path)

    def settings(self) -> dict[str, Any]:
        return super().settings() | {"vocabulary": str(self.vocabulary())}

    def version(self) -> str:
        return f"pyorbslam3 {metadata.version('pyorbslam3')}"

    def check(self, seq: KittiSequence) -> None:
        check_stereo_input(seq, self.name)
        check_vocabulary(self.vocabulary())

    def inputs(self) -> dict[str, Path]:
        return {"vocabulary.txt": self.vocabulary()}

    @staticmethod
    def worker_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--vocabulary", type=Path, required=True)
        parser.add_argument("--pace", action="store_true", help="no faster than the timestamps")

    @staticmethod
    def work(args: argparse.Namespace) -> None:
        track(args.sequence, args.out, args.vocabulary, args.pace)

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        height, width = kitti.load_image(seq.image_0[0]).shape
        fps = 1.0 / float(np.median(np.diff(seq.times))) if len(seq.times) > 1 else 10.0
        write_orbslam_settings(raw / SETTINGS_YAML, seq.calib, width, height, fps, self.options)
        pace = ("--pace",) if self.options.pace else ()
        return worker_job(self.name, paths, "--vocabulary", paths.inputs["vocabulary.txt"], *pace)

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        ok = _read_ok(raw / STATES_CSV, len(seq))
        stamps, poses = read_tum(raw / TUM)
        # The saver writes one row per frame since initialisation; a lost frame repeats the
        # previous row's timestamp (and a guessed pose), so only first occurrences are estimates.
        _, first = np.unique(stamps, return_index=True)
        first.sort()
        stamps, poses = stamps[first], poses[first]
        frames, poses = align_by_timestamp(stamps, poses, seq.times, str(raw / TUM))
        keep = ok[frames]
        frames, poses = frames[keep], poses[keep]
        has = np.zeros(len(seq), dtype=bool)
        has[frames] = True
        states = list(states_from_mask(has))
        # Frames tracked in a map that was reset later: the first surviving one re-initialised.
        if len(frames) and ok[: frames[0]].any():
            states[frames[0]] = FrameState.REINITIALISED
        return Estimate(frames, poses, tuple(states))


def _read_ok(path: Path, n: int) -> np.ndarray:
    """(n,) bool: ORB-SLAM3's tracking state was OK after the frame (from the job's CSV)."""
    try:
        rows = list(csv.DictReader(path.open()))
    except OSError as err:
        raise SlamError(f"{path}: cannot read ORB-SLAM3 states: {err}") from err
    if len(rows) != n:
        raise SlamError(f"{path}: {len(rows)} frame states, expected {n} (the job stopped early?)")
    return np.array([row["state"] in _OK for row in rows], dtype=bool)


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM rows ``t tx ty tz qx qy qz qw`` → (stamps (M,) s, poses (M, 4, 4))."""
    try:
        if path.stat().st_size == 0:  # a run that ended without a map
            return np.zeros(0), np.zeros((0, 4, 4))
        table = np.loadtxt(path, ndmin=2)
    except (OSError, ValueError) as err:
        raise SlamError(f"{path}: not a TUM trajectory (t tx ty tz qx qy qz qw): {err}") from err
    if table.size == 0:
        return np.zeros(0), np.zeros((0, 4, 4))
    if table.shape[1] != 8:
        raise SlamError(f"{path}: {table.shape[1]} columns, expected 8 (t tx ty tz qx qy qz qw)")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(table[:, 4:8]).as_matrix()
    poses[:, :3, 3] = table[:, 1:4]
    return table[:, 0], poses


class Tracker:
    """ORB-SLAM3 fed one stereo pair at a time: what the batch job and an online feed share.

    ``raw`` must hold the settings file the backend's ``job`` wrote; ``finish`` shuts the
    system down and writes the raw files ``collect`` reads (states, TUM/KITTI, timing).
    """

    def __init__(self, raw: Path, vocabulary: Path) -> None:
        import pyorbslam3

        self.raw = raw
        self.states: list[tuple[int, str]] = []
        self.busy = 0.0
        self._slam = pyorbslam3.Slam(
            str(vocabulary), str(raw / SETTINGS_YAML), pyorbslam3.Sensor.STEREO
        )

    def step(self, left: np.ndarray, right: np.ndarray, stamp: float) -> tuple[str, float]:
        """Track one (H, W) uint8 pair at ``stamp`` s → (state name after it, seconds taken)."""
        start = time.perf_counter()
        self._slam.track_stereo(left, right, float(stamp))
        took = time.perf_counter() - start
        self.busy += took
        state = self._slam.tracking_state().name
        self.states.append((len(self.states), state))
        return state, took

    def finish(self) -> None:
        """Shut ORB-SLAM3 down and write its raw output into ``raw``."""
        self._slam.shutdown()
        log.info("tracked %d frames, %.2f s in track_stereo", len(self.states), self.busy)
        write_timing(self.raw, len(self.states), self.busy)
        self._slam.save_trajectory_tum(str(self.raw / TUM))
        self._slam.save_trajectory_kitti(str(self.raw / KITTI))
        with (self.raw / STATES_CSV).open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(("frame", "state"))
            writer.writerows(self.states)

    def close(self) -> None:
        """Shut down without writing (a feed that stopped early)."""
        self._slam.shutdown()


def track(seq_dir: Path, out: Path, vocabulary: Path, pace: bool) -> None:
    """The job: track the sequence with ORB-SLAM3 and write the raw files into ``out``.

    With ``pace``, frames are fed no faster than their timestamps, as ORB-SLAM's own KITTI
    examples do: tracking does not wait for the local-mapping thread, so on a busy machine an
    unpaced feed outruns the map and loses track. The recorded processing time is the time
    spent in ``track_stereo`` (image loading and pacing excluded).
    """
    seq = kitti.open_sequence(seq_dir)
    tracker = Tracker(out, vocabulary)
    try:
        for i, (left, right, t) in enumerate(zip(seq.image_0, seq.image_1, seq.times, strict=True)):
            _, took = tracker.step(kitti.load_image(left), kitti.load_image(right), float(t))
            if pace and i + 1 < len(seq):
                time.sleep(max(0.0, float(seq.times[i + 1] - t) - took))
    except BaseException:
        tracker.close()
        raise
    tracker.finish()
