"""ORB-SLAM2 for real: its image (docker/orbslam2, built from source) on synthetic stereo.

The image is built by ``docker/build.sh orbslam2`` (``make images``; CI builds it before the
tests, and the fixture below is then a no-op that checks its inputs are unchanged). The
sequences come from ``slamperf synth`` at half resolution; one of them gets blank stretches
(a covered lens) to see what ORB-SLAM2 does when it loses track early (map reset) and late.
The expected behaviour is what the real system did on these inputs (docker/README.md).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from slam_images import build_image

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.label.rpe import label_files
from slamperf.slam.backends.orbslam2 import IMAGE
from slamperf.slam.contract import FrameState, read_estimate
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import Runtime, docker_client
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors
from slamperf.synth.conditions import LIDAR_CONDITIONS, Condition

pytestmark = pytest.mark.containers

REPO = Path(__file__).resolve().parents[1]
N = 150  # frames of the synthetic sequence
BIN = Path(sys.executable).parent
BANNER = "ORB-SLAM2 Copyright (C) 2014-2016 Raul Mur-Artal, University of Zaragoza."
EARLY = range(5, 11)  # blank frames right after the first map: lost with <= 5 keyframes
LATE = range(60, 71)  # blank frames once the map has grown
CAMERA_CONDITIONS = [c.value for c in Condition if c not in LIDAR_CONDITIONS]


@pytest.fixture(scope="module")
def image() -> str:
    """The ORB-SLAM2 image, (re)built only when its build files changed (docker/build.sh)."""
    build_image("orbslam2")
    return IMAGE


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic stereo sequence (half resolution, the demo preset's conditions)."""
    root = tmp_path_factory.mktemp("o2world")
    cmd = [str(BIN / "slamperf"), "synth", "--out", str(root), "--sequences", "1",
           "--frames", str(N), "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root


@pytest.fixture(scope="module")
def voc(world: Path) -> Path:
    images = [kitti.load_image(p) for p in kitti.list_frames(world / "sequences/00", "image_0")]
    path = world / "voc.txt"
    build_vocabulary(orb_descriptors(images), path)
    return path


def blanked(world: Path, root: Path) -> Path:
    """A copy of the world's sequence with the EARLY and LATE frames black in both cameras."""
    seq = root / "sequences" / "00"
    shutil.copytree(world / "sequences" / "00", seq, copy_function=os.link)
    shutil.copytree(world / "poses", root / "poses", copy_function=os.link)
    for i in (*EARLY, *LATE):
        for camera in ("image_0", "image_1"):
            path = seq / camera / f"{i:06d}.png"
            shape = kitti.load_image(path).shape
            path.unlink()
            cv2.imwrite(str(path), np.zeros(shape, np.uint8))
    return seq


def raw_states(run: Path) -> list[str]:
    with (run / "raw" / "states.csv").open() as fh:
        return [row["state"] for row in csv.DictReader(fh)]


def test_orbslam2_tracks_a_synthetic_sequence_through_labels(
    image: str, world: Path, voc: Path, tmp_path: Path
) -> None:
    """`slamperf slam run --backend orbslam2 --runtime podman` (the default image), then labels."""
    seq, out = world / "sequences" / "00", tmp_path / "run"
    cmd = [str(BIN / "slamperf"), "slam", "run", "--backend", "orbslam2", "--runtime", "podman",
           "--sequence", str(seq), "--vocabulary", str(voc), "--out", str(out),
           "--min-coverage", "0.2"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = json.loads((out / "run.json").read_text())
    labels = docker_client(Runtime.PODMAN).images.get(image).labels
    assert run["image"] == image and run["runtime"] == "podman" and run["exit_code"] == 0
    assert run["version"] == labels["org.slamperf.version"]
    assert "f2e6f51cdc8d067655d90a78c06261378e07e8f3" in run["version"]
    assert run["settings"]["pace"] is False and "--pace" not in run["command"]
    log = (out / "log.txt").read_text()
    assert BANNER in log and "Input sensor was set to: Stereo" in log
    assert "Vocabulary loaded!" in log and "Saving camera trajectory" in log
    # one ORB-SLAM2 state per frame; the status follows it (a pose only where it was OK)
    states = raw_states(out)
    est = read_estimate(out)
    assert len(states) == N == len(est.states)
    ok = np.array([s == "OK" for s in states])
    np.testing.assert_array_equal(est.has_pose, ok)
    # ORB-SLAM2 tracks the clean drive and loses track, for good, only in one of the world's
    # hard stretches (seen here: frame 72, in fog and blank walls, or 144, at the end of the
    # moving objects, depending on how far its mapping thread kept up on a loaded machine)
    conditions = pd.read_csv(seq / "conditions.csv").set_index("frame")
    hard = conditions[list(CAMERA_CONDITIONS)].max(axis=1).to_numpy()
    first_condition = int(np.argmax(hard > 0))
    lost = np.flatnonzero(~ok)
    end = int(lost[0]) if len(lost) else N
    assert end > first_condition and ok[:end].all(), states
    assert not len(lost) or hard[max(0, end - 5) : end + 1].max() > 0, (end, hard[end - 5 : end])
    # step errors against the ground truth with the project's RPE code (evo's RPE, Δ = 1)
    errors = label_files(world / "poses" / "00.txt", out / "trajectory.txt", out / "status.csv")
    tracked = errors.frames < end
    assert tracked.sum() >= end - 2
    assert np.median(errors.rpe_t[tracked]) < 0.03, np.percentile(errors.rpe_t[tracked], [50, 95])
    gt = kitti.read_poses(world / "poses" / "00.txt")
    travelled = np.linalg.norm(gt[end - 1, :3, 3] - gt[0, :3, 3])
    drift = np.linalg.norm(est.poses[end - 1, :3, 3] - gt[end - 1, :3, 3])
    assert travelled > 20 and drift < 0.05 * travelled, (travelled, drift)
    table = tmp_path / "labels.csv"
    build = subprocess.run(
        [str(BIN / "slamperf"), "label", "build", "--root", str(world), "--run", f"00={out}",
         "--out", str(table)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-3000:]
    built = pd.read_csv(table)
    assert len(built) == len(errors.frames)
    np.testing.assert_allclose(built["rpe_t"], errors.rpe_t, rtol=1e-9)


@pytest.fixture(scope="module")
def clean_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same street with no condition at all (``synth --preset clean``): the control."""
    root = tmp_path_factory.mktemp("o2clean")
    cmd = [str(BIN / "slamperf"), "synth", "--out", str(root), "--sequences", "1",
           "--frames", str(N), "--preset", "clean", "--seed", "1", "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root


def test_orbslam2_gives_a_pose_for_nearly_every_frame_of_a_clean_drive(
    image: str, clean_world: Path, voc: Path, tmp_path: Path
) -> None:
    """No condition on the drive: ORB-SLAM2 tracks it end to end (default --min-coverage)."""
    seq, out = clean_world / "sequences" / "00", tmp_path / "run"
    conditions = pd.read_csv(seq / "conditions.csv").set_index("frame")
    assert not conditions.to_numpy().any()
    cmd = [str(BIN / "slamperf"), "slam", "run", "--backend", "orbslam2", "--runtime", "podman",
           "--sequence", str(seq), "--vocabulary", str(voc), "--out", str(out)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert BANNER in (out / "log.txt").read_text()
    states = raw_states(out)
    est = read_estimate(out)
    assert len(states) == N == len(est.states)
    assert est.has_pose.sum() >= 0.97 * N, states
    np.testing.assert_array_equal(est.has_pose, [s == "OK" for s in states])
    errors = label_files(clean_world / "poses" / "00.txt", out / "trajectory.txt",
                         out / "status.csv")  # fmt: skip
    assert len(errors.frames) >= 0.95 * N
    assert np.median(errors.rpe_t) < 0.03, np.percentile(errors.rpe_t, [50, 95])
    table = tmp_path / "labels.csv"
    build = subprocess.run(
        [str(BIN / "slamperf"), "label", "build", "--root", str(clean_world), "--run",
         f"00={out}", "--out", str(table)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-3000:]
    assert len(pd.read_csv(table)) == len(errors.frames)


def test_orbslam2_resets_early_and_stays_lost_late(
    image: str, world: Path, voc: Path, tmp_path: Path
) -> None:
    """Blank frames: lost with <= 5 keyframes -> reset and a new map; later -> lost for good."""
    seq = blanked(world, tmp_path / "blank")
    out = tmp_path / "run"
    record = run_slam(
        "orbslam2", seq, out, runtime=Runtime.PODMAN, options={"vocabulary": str(voc)},
        min_coverage=0.2,
    )  # fmt: skip
    assert record["image"] == image
    states = raw_states(out)
    log = (out / "log.txt").read_text()
    # what ORB-SLAM2 did: lost on the first blank frame, reset ("System Reseting") before the
    # next one, not initialised while blank (< 500 features), a new map on the first textured
    # frame; on the late blank stretch lost, and never relocalised (the car drives on into
    # places its map has never seen; ORB-SLAM2 stereo starts no new map once it has > 5
    # keyframes)
    assert states[:5] == ["OK"] * 5 and states[5] == "LOST", states[:12]
    assert states[6:11] == ["NOT_INITIALIZED"] * 5 and states[11] == "OK", states[:12]
    assert "Track lost soon after initialisation, reseting..." in log
    assert log.index("frame 5: OK -> LOST") < log.index("System Reseting")
    assert log.index("System Reseting") < log.index("frame 6: LOST -> NOT_INITIALIZED")
    assert set(states[LATE.start :]) == {"LOST"}, states[LATE.start :]
    est = read_estimate(out)
    ok = np.array([s == "OK" for s in states])
    # the first map's frames left no estimate (the reset discarded it): lost, the new map's
    # first frame re-initialised, only frames tracked OK since then have a pose
    np.testing.assert_array_equal(est.has_pose, ok & (np.arange(N) >= 11))
    assert est.states[:11] == (FrameState.LOST,) * 11
    assert est.states[11] is FrameState.REINITIALISED
    assert ok[11 : LATE.start].sum() >= 0.9 * (LATE.start - 11)
    np.testing.assert_allclose(est.poses[0], np.eye(4), atol=1e-6)  # the new map's origin
    # the new map's steps agree with the ground truth
    errors = label_files(seq.parent.parent / "poses" / "00.txt", out / "trajectory.txt",
                         out / "status.csv")  # fmt: skip
    assert errors.frames.min() >= 11 and np.median(errors.rpe_t) < 0.03


def test_orbslam2_refuses_bad_input_before_starting(
    image: str, world: Path, voc: Path, tmp_path: Path
) -> None:
    seq = tmp_path / "sequences" / "00"
    shutil.copytree(world / "sequences" / "00", seq, copy_function=os.link)
    with pytest.raises(SlamError, match=r"orbslam2: no vocabulary; pass --vocabulary"):
        run_slam("orbslam2", seq, tmp_path / "run", runtime=Runtime.PODMAN)
    right = seq / "image_1" / "000000.png"
    right.unlink()
    cv2.imwrite(str(right), np.zeros((94, 310), np.uint8))
    with pytest.raises(
        SlamError, match=r"image_1/000000.png: 310x94 pixels but .*image_0/000000.png is 620x188"
    ):
        run_slam(
            "orbslam2",
            seq,
            tmp_path / "run",
            runtime=Runtime.PODMAN,
            options={"vocabulary": str(voc)},
        )
    shutil.rmtree(seq / "image_1")
    with pytest.raises(SlamError, match=r"no image_1 folder; orbslam2 needs stereo pairs"):
        run_slam(
            "orbslam2",
            seq,
            tmp_path / "run",
            runtime=Runtime.PODMAN,
            options={"vocabulary": str(voc)},
        )
    assert not (tmp_path / "run").exists()
