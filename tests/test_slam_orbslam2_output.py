"""ORB-SLAM2's raw output to frames, on a run the real system wrote (tests/data/orbslam2-blank).

The run: a map from frame 0, lost at frame 5 with 5 keyframes, a reset, frames 6-10 not
initialised, a new map from frame 11, lost for good at frame 60 (README.md there). The
expected values are read off the real files with plain parsers here, and checked against
ORB-SLAM2's second saver (the KITTI file, aligned by row since the reset), not against the
module's own reading.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.slam.backends.orbslam2 import collect_run
from slamperf.slam.contract import FrameState

DATA = Path(__file__).resolve().parent / "data" / "orbslam2-blank"
T, L, R = FrameState.TRACKED, FrameState.LOST, FrameState.REINITIALISED


@pytest.fixture()
def raw(tmp_path: Path) -> Path:
    """A writable copy of the recorded raw directory."""
    return Path(shutil.copytree(DATA, tmp_path / "raw"))


def test_reset_and_lost_stretch_of_the_real_run(raw: Path) -> None:
    times = kitti.read_times(raw / "times.txt")
    est = collect_run(raw, times)
    with (raw / "states.csv").open() as fh:
        states = [row["state"] for row in csv.DictReader(fh)]
    # what the real run did, from its own files and log
    assert states[:5] == ["OK"] * 5 and states[5] == "LOST"
    assert states[6:11] == ["NOT_INITIALIZED"] * 5 and set(states[11:60]) == {"OK"}
    assert set(states[60:]) == {"LOST"}
    log = (raw / "log.txt").read_text()
    assert log.index("frame 5: OK -> LOST") < log.index("System Reseting")
    assert log.index("System Reseting") < log.index("frame 6: LOST -> NOT_INITIALIZED")
    # frames of the discarded first map and every lost or uninitialised frame get no pose
    np.testing.assert_array_equal(est.frames, np.arange(11, 60))
    assert est.states == (L,) * 11 + (R,) + (T,) * 48 + (L,) * 140
    # the poses are the TUM rows; the KITTI saver (one row per frame since the reset, lost
    # frames included) agrees on every tracked frame
    tum = np.loadtxt(raw / "CameraTrajectory_TUM.txt")
    np.testing.assert_allclose(tum[:, 0], times[11:60], atol=1e-6)
    np.testing.assert_allclose(est.poses[:, :3, 3], tum[:, 1:4])
    np.testing.assert_allclose(
        est.poses[:, :3, :3], Rotation.from_quat(tum[:, 4:8]).as_matrix(), atol=1e-9
    )
    by_row = kitti.read_poses(raw / "CameraTrajectory.txt")
    assert len(by_row) == 200 - 11
    np.testing.assert_allclose(est.poses, by_row[: 60 - 11], atol=2e-6)
    # the new map starts at its first frame: identity
    np.testing.assert_allclose(est.poses[0], np.eye(4), atol=1e-9)


def test_a_run_that_stopped_early_or_a_pose_for_a_lost_frame_is_refused(raw: Path) -> None:
    times = kitti.read_times(raw / "times.txt")
    lines = (raw / "states.csv").read_text().splitlines()
    (raw / "states.csv").write_text("\n".join(lines[:150]) + "\n")
    with pytest.raises(SlamError, match=r"states.csv: 149 frame states for 200 frames"):
        collect_run(raw, times)
    lines[61] = lines[61].replace(",LOST", ",LOST?")  # frame 60
    (raw / "states.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SlamError, match=r"states.csv:62: .*expected frame 60"):
        collect_run(raw, times)
    lines[61] = lines[61].replace(",LOST?", ",LOST")
    lines[31] = lines[31].replace(",OK", ",LOST")  # frame 30 has a TUM row
    (raw / "states.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(SlamError, match=r"TUM.txt: a pose for frame 30, whose state was LOST"):
        collect_run(raw, times)


def test_a_run_that_ended_without_a_map(raw: Path) -> None:
    # the driver writes empty trajectories when the last state is not OK or LOST
    times = kitti.read_times(raw / "times.txt")
    (raw / "CameraTrajectory_TUM.txt").write_text("")
    est = collect_run(raw, times)
    assert len(est.frames) == 0 and set(est.states) == {L}
