"""A-LOAM for real: the image built from docker/loam (make images) on real and synthetic scans.

The frame conventions of slamperf.slam.backends.loam are checked against what the real system
outputs, with independent references: the six real KITTI scans (no ground truth, but the car's
forward steps of ~0.70 m, and KISS-ICP's own estimate of the same scans) and a synthetic drive
with ground truth (the project's RPE code, through ``slamperf label build``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from slam_images import build_image

from slamperf import kitti
from slamperf.cli import main
from slamperf.errors import ConfigError, SlamError
from slamperf.label.rpe import label_files
from slamperf.slam.backends.loam import IMAGE, Loam
from slamperf.slam.contract import FrameState, read_estimate
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import Runtime
from slamperf.synth.writer import SynthSpec, synthesize

REPO = Path(__file__).resolve().parents[1]
N_SYNTH = 150


@pytest.fixture(scope="module")
def loam_image() -> str:
    """The A-LOAM image, as `make images` builds it (skipped when up to date; from scratch
    ~16 min on a loaded 2-core machine, docker/README.md)."""
    build_image("loam")
    return IMAGE


def lidar_only(root: Path, velodyne: Path, calib: Path, times: np.ndarray) -> Path:
    """ROOT/sequences/00 with velodyne/, calib.txt and times.txt only (no image folders)."""
    seq = root / "sequences" / "00"
    seq.mkdir(parents=True)
    shutil.copytree(velodyne, seq / "velodyne")  # a copy: a link would not reach into the container
    shutil.copyfile(calib, seq / "calib.txt")
    kitti.write_times(seq / "times.txt", times)
    return seq


@pytest.fixture()
def real_scans(kitti_root: Path, tmp_path: Path) -> Path:
    """The six real HDL-64E scans with KITTI 00's calibration (Tr) and its first six times."""
    times = kitti.read_times(kitti_root / "sequences" / "00" / "times.txt")[:6]
    calib = kitti_root / "sequences" / "00" / "calib.txt"
    return lidar_only(tmp_path / "real", kitti_root / "velodyne_unposed", calib, times)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 150-scan synthetic drive (slamperf synth), as a lidar-only sequence with ground truth."""
    full = tmp_path_factory.mktemp("synth")
    synthesize(full, SynthSpec(sequences=1, frames=N_SYNTH, seed=0), progress=False)
    src = full / "sequences" / "00"
    root = tmp_path_factory.mktemp("synth-lidar")
    seq = lidar_only(root, src / "velodyne", src / "calib.txt", kitti.read_times(src / "times.txt"))
    (root / "poses").mkdir()
    shutil.copyfile(full / "poses" / "00.txt", root / "poses" / "00.txt")
    return seq


def steps(poses: np.ndarray) -> np.ndarray:
    """(N-1, 4, 4) relative poses between consecutive frames."""
    return np.linalg.inv(poses[:-1]) @ poses[1:]


@pytest.mark.containers
def test_real_scans_six_poses_forward_in_camera_frame(
    loam_image: str, real_scans: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "run"
    # the CLI with --runtime podman and no --image: the A-LOAM image is the default
    argv = ["slam", "run", "--backend", "loam", "--runtime", "podman"]
    assert main([*argv, "--sequence", str(real_scans), "--out", str(out)]) == 0
    assert "6/6 frames with a pose" in capsys.readouterr().out
    est = read_estimate(out)
    assert est.frames.tolist() == list(range(6))
    assert est.states == (FrameState.TRACKED,) * 6
    rel = steps(est.poses)
    # camera 0 looks along +z: the car's ~0.70 m steps appear there, not along x or y
    assert (rel[:, 2, 3] > 0.6).all() and (rel[:, 2, 3] < 0.8).all(), rel[:, :3, 3]
    assert np.abs(rel[:, :2, 3]).max() < 0.05, rel[:, :3, 3]  # measured: 0.017 m
    np.testing.assert_allclose(est.poses[0], np.eye(4), atol=1e-6)  # world = first scan
    # an independent estimate of the same scans: KISS-ICP, natively
    run_slam("kiss-icp", real_scans, tmp_path / "kiss")
    kiss = steps(read_estimate(tmp_path / "kiss").poses)
    np.testing.assert_allclose(rel[:, :3, 3], kiss[:, :3, 3], atol=0.05)
    record = json.loads((out / "run.json").read_text())
    assert record["image"] == IMAGE and record["runtime"] == "podman"
    assert record["version"] == "A-LOAM e51f88c12b483ce42dfa219783712c7234dc8c08"
    assert record["frames_with_pose"] == 6 and record["processing_frames_per_s"] > 0
    log = (out / "log.txt").read_text()
    # A-LOAM's own printf output, line-buffered into the log, and the bridge's lock step
    assert "whole mapping time" in log and "bridge: 6 scans mapped" in log


@pytest.mark.containers
def test_synthetic_drive_matches_ground_truth_through_label_build(
    loam_image: str, synthetic: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    record = run_slam("loam", synthetic, out, runtime=Runtime.PODMAN)
    assert record["frames_with_pose"] == N_SYNTH
    gt_path = synthetic.parent.parent / "poses" / "00.txt"
    errors = label_files(gt_path, out / "trajectory.txt", out / "status.csv")
    assert len(errors.frames) == N_SYNTH - 1
    # 1-frame RPE against the synthetic ground truth (steps of up to ~1.4 m); measured: median
    # 0.007 m / 0.03 deg, 95th percentile 0.04 m. A wrong frame convention (no Tr conjugation,
    # or axes swapped) puts the whole step into the error: ~0.5-1.4 m.
    assert np.median(errors.rpe_t) < 0.03, errors.summary()
    assert np.percentile(errors.rpe_t, 95) < 0.1, errors.summary()
    assert np.median(errors.rpe_r) < 0.15, errors.summary()
    table = tmp_path / "labels.csv"
    argv = ["label", "build", "--root", str(synthetic.parent.parent), "--run", f"00={out}"]
    assert main([*argv, "--out", str(table)]) == 0
    side = json.loads(table.with_suffix(".json").read_text())
    entry = side["runs"]["00"]
    assert entry["labelled"] == N_SYNTH - 1 and entry["sensors"] == ["velodyne"]
    assert entry["run_json"]["backend"] == "loam"


@pytest.mark.containers
def test_scan_timeout_fails_clearly_with_the_log_tail(
    loam_image: str, real_scans: Path, tmp_path: Path
) -> None:
    with pytest.raises(
        SlamError,
        match=r"exited with code 1; log tail:\n(.|\n)*scan 0 \(000000.bin, t = 0.000000 s\): "
        r"no mapped pose within 0.001 s",
    ):
        # runtime "docker": the same SDK on DOCKER_HOST (podman's docker-compatible socket here)
        run_slam(
            "loam", real_scans, tmp_path / "run", runtime=Runtime.DOCKER,
            options={"scan_timeout_s": 0.001},
        )  # fmt: skip
    assert not (tmp_path / "run").exists()


@pytest.mark.containers
def test_missing_image_names_make_images(real_scans: Path, tmp_path: Path) -> None:
    with pytest.raises(
        SlamError, match=r"image 'localhost/nope:1' not found \(build it with `make images`"
    ):
        run_slam(
            "loam", real_scans, tmp_path / "run", runtime=Runtime.PODMAN, image="localhost/nope:1"
        )
    assert not (tmp_path / "run").exists()


def test_sequence_without_velodyne_is_refused(real_scans: Path, tmp_path: Path) -> None:
    shutil.rmtree(real_scans / "velodyne")
    (real_scans / "image_0").mkdir()
    for i in range(6):
        (real_scans / "image_0" / f"{i:06d}.png").write_bytes(b"")
    with pytest.raises(SlamError, match=rf"{real_scans}: no velodyne folder; loam needs lidar"):
        run_slam("loam", real_scans, tmp_path / "run", runtime=Runtime.PODMAN)
    assert not (tmp_path / "run").exists()


def test_scan_timeout_must_be_positive() -> None:
    with pytest.raises(ConfigError, match=r"slam.loam.scan_timeout_s: 0 is less than or equal"):
        Loam({"scan_timeout_s": 0})


def test_no_or_short_odometry_is_a_clear_error(real_scans: Path, tmp_path: Path) -> None:
    seq = kitti.open_sequence(real_scans)
    with pytest.raises(SlamError, match=r"odometry.tum: A-LOAM recorded no odometry"):
        Loam({}).collect(tmp_path, seq)
    (tmp_path / "odometry.tum").write_text(
        "".join(f"{float(t)!r} 0 0 0 0 0 0 1\n" for t in np.delete(seq.times, 3))
    )
    with pytest.raises(SlamError, match=r"5 poses for 6 scans \(none for frame 3\)"):
        Loam({}).collect(tmp_path, seq)
