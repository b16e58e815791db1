"""The run contract: alignment to frames, replayed ORB-SLAM2 output, files.

A-LOAM's output is tested on the real system in tests/test_slam_loam.py.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.slam.contract import (
    Estimate,
    FrameState,
    align_by_timestamp,
    read_estimate,
    read_status,
    states_from_mask,
    write_run,
)
from slamperf.slam.run import run_slam

T, L, R = FrameState.TRACKED, FrameState.LOST, FrameState.REINITIALISED


def make_sequence(root: Path, kitti_root: Path, n: int | None = None) -> Path:
    """KITTI 00's times and calib, with one tiny image linked per frame (n: first n frames)."""
    seq = root / "sequences" / "00"
    (seq / "image_0").mkdir(parents=True)
    times = kitti.read_times(kitti_root / "sequences" / "00" / "times.txt")[:n]
    kitti.write_times(seq / "times.txt", times)
    shutil.copyfile(kitti_root / "sequences" / "00" / "calib.txt", seq / "calib.txt")
    png = root / "blank.png"
    cv2.imwrite(str(png), np.zeros((2, 2), np.uint8))
    for i in range(len(times)):
        os.link(png, seq / "image_0" / f"{i:06d}.png")
    return seq


@pytest.fixture(scope="module")
def seq00(kitti_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sequence(tmp_path_factory.mktemp("seq00"), kitti_root)


def test_states_from_mask() -> None:
    has = np.array([0, 0, 1, 1, 0, 0, 1, 1, 0], dtype=bool)
    assert states_from_mask(has) == (L, L, T, T, L, L, R, T, L)


def test_align_by_timestamp_matches_nearest_frame_and_refuses_strays() -> None:
    times = np.arange(10) * 0.1
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [7, 2, 5]
    frames, out = align_by_timestamp(np.array([0.7001, 0.2, 0.4999]), poses, times, "x.tum")
    np.testing.assert_array_equal(frames, [2, 5, 7])
    np.testing.assert_array_equal(out[:, 0, 3], [2, 5, 7])
    with pytest.raises(SlamError, match=r"x.tum: row 2: timestamp 0.350000 s matches no frame"):
        align_by_timestamp(np.array([0.1, 0.35]), poses[:2], times, "x.tum")
    with pytest.raises(SlamError, match=r"two estimates for frame 3"):
        align_by_timestamp(np.array([0.3, 0.31]), poses[:2], times, "x.tum")


def test_write_run_and_read_back(tmp_path: Path) -> None:
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 2, 3] = 1.5
    est = Estimate(np.array([1, 3]), poses, (L, T, L, R))
    write_run(tmp_path, est, np.array([0.0, 0.1, 0.2, 0.3]), {"backend": "x"})
    assert (tmp_path / "status.csv").read_text().splitlines() == [
        "frame,timestamp,state,has_pose",
        "0,0.0,lost,0",
        "1,0.1,tracked,1",
        "2,0.2,lost,0",
        "3,0.3,reinitialised,1",
    ]
    assert (tmp_path / "trajectory.txt").read_text().split("\n")[1].split()[0] == "3"
    back = read_estimate(tmp_path)
    assert back.states == est.states
    np.testing.assert_array_equal(back.poses, poses)
    assert json.loads((tmp_path / "run.json").read_text()) == {"backend": "x"}
    (tmp_path / "status.csv").write_text("frame,timestamp,state,has_pose\n0,0.0,drifting,1\n")
    with pytest.raises(
        SlamError, match=r"status.csv:2: state 'drifting', expected tracked\|lost\|reinitialised"
    ):
        read_status(tmp_path / "status.csv")


def test_estimate_refuses_frames_outside_the_sequence() -> None:
    with pytest.raises(SlamError, match=r"increasing within 0..2"):
        Estimate(np.array([1, 3]), np.tile(np.eye(4), (2, 1, 1)), (T, T, T))


def test_replay_of_the_real_orbslam2_run(seq00: Path, kitti_root: Path, tmp_path: Path) -> None:
    src = kitti_root / "estimates" / "00_orbslam2_stereo.txt"
    record = run_slam("replay", seq00, tmp_path / "run", options={"trajectory": str(src)})
    assert record["frames_with_pose"] == 4541 and record["frames"] == 4541
    est = read_estimate(tmp_path / "run")
    np.testing.assert_array_equal(est.poses, kitti.read_poses(src))
    assert (tmp_path / "run" / "raw" / "replayed_trajectory.txt").read_bytes() == src.read_bytes()


def test_replay_13_column_subset_and_coverage(
    seq00: Path, kitti_root: Path, tmp_path: Path
) -> None:
    poses = kitti.read_poses(kitti_root / "estimates" / "00_orbslam2_stereo.txt")
    frames = np.arange(0, 4541, 2)
    kitti.write_poses(tmp_path / "sub.txt", poses[frames], frames=frames)
    run_slam("replay", seq00, tmp_path / "run", options={"trajectory": str(tmp_path / "sub.txt")})
    est = read_estimate(tmp_path / "run")
    np.testing.assert_array_equal(est.frames, frames)
    assert est.states[:3] == (T, L, R)
    # a trajectory that does not cover the sequence is refused and leaves nothing behind
    with pytest.raises(
        SlamError,
        match=r"covers 2271 of 4541 frames \(50%\), expected at least 90%; log tail:\n"
        r"(.|\n)*replay: copied .*sub.txt \(2271 rows\)",
    ):
        run_slam(
            "replay",
            seq00,
            tmp_path / "run2",
            options={"trajectory": str(tmp_path / "sub.txt")},
            min_coverage=0.9,
        )
    assert not (tmp_path / "run2").exists()


def test_replay_refuses_a_12_column_file_of_the_wrong_length(
    seq00: Path, kitti_root: Path, tmp_path: Path
) -> None:
    rows = (kitti_root / "estimates" / "00_orbslam2_stereo.txt").read_text().splitlines()
    (tmp_path / "short.txt").write_text("\n".join(rows[:4000]) + "\n")
    with pytest.raises(SlamError, match=r"12-column trajectory with 4000 rows for 4541 frames"):
        run_slam(
            "replay", seq00, tmp_path / "run", options={"trajectory": str(tmp_path / "short.txt")}
        )
    with pytest.raises(SlamError, match=r"nope.txt: trajectory file to replay not found"):
        run_slam(
            "replay", seq00, tmp_path / "run", options={"trajectory": str(tmp_path / "nope.txt")}
        )
    assert not (tmp_path / "run").exists()


def test_slam_config_section_schema() -> None:
    from slamperf.config import load_config
    from slamperf.errors import ConfigError
    from slamperf.slam.settings import KissIcpOptions, OrbSlam3Options, parse_options

    section = load_config(
        {"backends": ["orbslam3", "kiss-icp"], "orbslam3": {"n_features": 900}}, "slam"
    )
    assert section["runtime"] == "native" and section["timeout_s"] == 3600
    assert section["min_coverage"] == 0.5 and section["orbslam3"]["pace"] is True
    # the schema's backend sections are exactly the backends' typed options
    assert parse_options(OrbSlam3Options, "orbslam3", section["orbslam3"]).n_features == 900
    kiss = load_config({"backends": ["kiss-icp"], "kiss-icp": {"voxel_size": 0.5}}, "slam")
    assert parse_options(KissIcpOptions, "kiss-icp", kiss["kiss-icp"]).voxel_size == 0.5
    with pytest.raises(ConfigError, match="voxel"):
        load_config({"backends": ["kiss-icp"], "kiss-icp": {"voxel": 1}}, "slam")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", r"s.csv:1: header '\(empty file\)'"),
        (
            "frame,time,state,has_pose\n0,0,tracked,1\n",
            r"s.csv:1: header 'frame,time,state,has_pose'",
        ),
        ("frame,timestamp,state,has_pose\n", r"s.csv: no rows after the header"),
        ("frame,timestamp,state,has_pose\n0,0.0,tracked,yes\n", r"s.csv:2: has_pose 'yes'"),
        ("frame,timestamp,state,has_pose\n0,0.0,tracked\n", r"s.csv:2: 3 fields, expected 4"),
        (
            "frame,timestamp,state,has_pose\n0,abc,tracked,1\n",
            r"s.csv:2: frame '0' / timestamp 'abc'",
        ),
        (
            "frame,timestamp,state,has_pose\n0,0.0,lost,0\n2,0.2,lost,0\n",
            r"s.csv:3: frame 2, expected 1",
        ),
    ],
)
def test_malformed_status_files(tmp_path, text, match):
    (tmp_path / "s.csv").write_text(text)
    with pytest.raises(SlamError, match=match):
        read_status(tmp_path / "s.csv")


def test_status_reads_states(tmp_path):
    path = tmp_path / "status.csv"
    path.write_text(
        "frame,timestamp,state,has_pose\n0,0.0,tracked,1\n1,0.1,lost,0\n2,0.2,reinitialised,true\n"
    )
    status = read_status(path)
    assert status.states.tolist() == [FrameState.TRACKED, FrameState.LOST, FrameState.REINITIALISED]
    np.testing.assert_array_equal(status.has_pose, [True, False, True])
    np.testing.assert_array_equal(status.lost, [False, True, False])
    np.testing.assert_array_equal(status.reinitialised, [False, False, True])
    np.testing.assert_allclose(status.timestamps, [0.0, 0.1, 0.2])
