"""Real SLAM runs through the native runtime: orbslam3 and kiss-icp, bad input, the CLI."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.cli import main
from slamperf.errors import ConfigError, KittiFormatError, SlamError
from slamperf.slam.backends.base import Job
from slamperf.slam.contract import FrameState, read_estimate, read_status
from slamperf.slam.run import run_slam
from slamperf.slam.runtimes import JobTimeout, Limits, run_native
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors

N_FRAMES = 24


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered stereo + lidar corridor sequence with ground truth (read-only for tests)."""
    return write_sequence(tmp_path_factory.mktemp("scene"), N_FRAMES)


@pytest.fixture(scope="module")
def vocabulary(scene: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    images = [kitti.load_image(p) for p in kitti.list_frames(scene, "image_0")[::2]]
    path = tmp_path_factory.mktemp("voc") / "voc.txt"
    build_vocabulary(orb_descriptors(images), path)
    return path


def copy_scene(scene: Path, tmp_path: Path) -> Path:
    """A private copy of the scene (for tests that break it), same sequence id."""
    dst = tmp_path / "sequences" / scene.name
    shutil.copytree(scene, dst)
    return dst


def step_errors(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Translation error (m) of each consecutive relative pose: (N-1,)."""
    rel_e = np.linalg.inv(est[:-1]) @ est[1:]
    rel_g = np.linalg.inv(gt[:-1]) @ gt[1:]
    return np.linalg.norm(rel_e[:, :3, 3] - rel_g[:, :3, 3], axis=1)


def test_orbslam3_tracks_the_rendered_scene(scene: Path, vocabulary: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    run_slam("orbslam3", scene, out, options={"vocabulary": str(vocabulary)})
    assert sorted(p.name for p in out.iterdir()) == [
        "log.txt",
        "raw",
        "run.json",
        "status.csv",
        "trajectory.txt",
    ]
    est = read_estimate(out)
    assert all(s is FrameState.TRACKED for s in est.states)
    np.testing.assert_array_equal(est.frames, np.arange(N_FRAMES))
    gt = kitti.read_poses(scene.parent.parent / "poses" / "00.txt")
    err = step_errors(est.poses, gt)
    assert err.mean() < 0.05 and err.max() < 0.2  # steps are 0.5 m
    assert np.linalg.norm(est.poses[-1, :3, 3] - gt[-1, :3, 3]) < 0.5
    run = json.loads((out / "run.json").read_text())
    assert run["backend"] == "orbslam3" and run["version"].startswith("pyorbslam3 ")
    assert run["exit_code"] == 0 and run["frames"] == N_FRAMES and run["frames_per_s"] > 0
    assert run["processing_frames_per_s"] > run["frames_per_s"]  # start-up excluded
    assert run["settings"]["pace"] and "--pace" in run["command"]
    assert run["settings"]["n_features"] == 1200 and run["settings"]["vocabulary"] == str(
        vocabulary
    )
    assert "Camera.bf: 129.6" in (out / "raw" / "orbslam3.yaml").read_text()
    assert "New Map created" in (out / "log.txt").read_text()  # ORB-SLAM3's own output


def test_orbslam3_map_reset_aligned_by_timestamp(
    scene: Path, vocabulary: Path, tmp_path: Path
) -> None:
    """Blank frames 10-13: ORB-SLAM3 loses track, resets its young map, starts a new one.

    Its KITTI saver then writes fewer rows than frames (and not the last ones: which frames
    they belong to cannot be told from the file); the TUM stamps place the new map's poses.
    """
    seq = copy_scene(scene, tmp_path)
    for i in range(10, 14):
        for cam in ("image_0", "image_1"):
            cv2.imwrite(str(seq / cam / f"{i:06d}.png"), np.zeros((160, 480), np.uint8))
    out = tmp_path / "run"
    run_slam("orbslam3", seq, out, options={"vocabulary": str(vocabulary)}, min_coverage=0.3)
    assert "Active map reset" in (out / "log.txt").read_text()
    assert len(kitti.read_poses(out / "raw" / "orbslam3_kitti.txt")) < N_FRAMES
    est = read_estimate(out)
    first = int(est.frames[0])
    assert 14 <= first <= 16
    np.testing.assert_array_equal(est.frames, np.arange(first, N_FRAMES))
    # the discarded map's frames were tracked at the time but have no estimate: lost
    assert est.states[:first] == (FrameState.LOST,) * first
    assert est.states[first] is FrameState.REINITIALISED
    assert set(est.states[first + 1 :]) == {FrameState.TRACKED}
    gt = kitti.read_poses(scene.parent.parent / "poses" / "00.txt")
    assert step_errors(est.poses, gt[est.frames]).max() < 0.2  # steps are 0.5 m


def test_kiss_icp_on_the_rendered_scene(scene: Path, tmp_path: Path) -> None:
    record = run_slam("kiss-icp", scene, tmp_path / "run")
    est = read_estimate(tmp_path / "run")
    gt = kitti.read_poses(scene.parent.parent / "poses" / "00.txt")
    err = step_errors(est.poses, gt)
    assert np.median(err) < 0.1, err  # steps are 0.5 m along camera z
    assert record["settings"] == {
        "voxel_size": 1.0,
        "max_range": 100.0,
        "min_range": 0.0,
        "max_points_per_voxel": 20,
        "deskew": False,
    }


@pytest.fixture()
def real_scans(kitti_root: Path, tmp_path: Path) -> Path:
    """The six real velodyne scans as a sequence with KITTI 00's calib (Tr) and 10 Hz times."""
    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "image_0").mkdir()
    for i in range(6):
        (seq / "velodyne" / f"{i:06d}.bin").symlink_to(
            kitti_root / "velodyne_unposed" / f"{i:06d}.bin"
        )
        (seq / "image_0" / f"{i:06d}.png").symlink_to(
            kitti_root / "sequences" / "07" / "image_0" / f"{i:06d}.png"
        )
    shutil.copyfile(kitti_root / "sequences" / "00" / "calib.txt", seq / "calib.txt")
    kitti.write_times(seq / "times.txt", np.arange(6) * 0.1)
    return seq


def test_kiss_icp_real_scans_step_forward_in_camera_frame(real_scans: Path, tmp_path: Path) -> None:
    run_slam("kiss-icp", real_scans, tmp_path / "run")
    est = read_estimate(tmp_path / "run")
    rel = np.linalg.inv(est.poses[:-1]) @ est.poses[1:]
    # camera 0: z forward, so the ~0.70 m steps of the car must appear along z, not x or y
    np.testing.assert_allclose(rel[:, 2, 3], 0.71, atol=0.05)
    assert np.abs(rel[:, :2, 3]).max() < 0.05
    assert np.allclose(est.poses[0], np.eye(4))


def test_lidar_backend_needs_tr(real_scans: Path, tmp_path: Path) -> None:
    calib = kitti.read_calib(real_scans / "calib.txt")
    kitti.write_calib(real_scans / "calib.txt", kitti.Calib(calib.P0, calib.P1, calib.P2, calib.P3))
    with pytest.raises(SlamError, match=r"calib.txt: no Tr line"):
        run_slam("kiss-icp", real_scans, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_bad_velodyne_file_fails_with_log_tail(real_scans: Path, tmp_path: Path) -> None:
    bad = real_scans / "velodyne" / "000003.bin"
    bad.unlink()
    bad.write_bytes(b"\x00" * 10)
    with pytest.raises(
        SlamError, match=r"exited with code 2; log tail:\n(.|\n)*000003.bin: 10 bytes"
    ):
        run_slam("kiss-icp", real_scans, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    assert "000003.bin" in (tmp_path / "run.failed-log.txt").read_text()


def test_missing_and_unequal_images_are_refused(scene: Path, tmp_path: Path) -> None:
    seq = copy_scene(scene, tmp_path)
    (seq / "image_1" / f"{N_FRAMES - 1:06d}.png").unlink()
    with pytest.raises(KittiFormatError, match=r"image_1: 23 entries but .*times.txt has 24"):
        run_slam("orbslam3", seq, tmp_path / "run", options={"vocabulary": "x"})
    (seq / "image_1" / "000005.png").unlink()
    with pytest.raises(KittiFormatError, match=r"frame 000005.png is missing"):
        run_slam("orbslam3", seq, tmp_path / "run", options={"vocabulary": "x"})
    assert not (tmp_path / "run").exists()


def test_unreadable_image_fails_the_run(scene: Path, vocabulary: Path, tmp_path: Path) -> None:
    seq = copy_scene(scene, tmp_path)
    (seq / "image_0" / "000004.png").write_bytes(b"not a png")
    # named before ORB-SLAM3 starts (slamperf.frames), no run and no failed-run log
    with pytest.raises(KittiFormatError, match=r"000004.png: not a PNG image \(9 bytes\)"):
        run_slam("orbslam3", seq, tmp_path / "run", options={"vocabulary": str(vocabulary)})
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed-log.txt").exists()


def test_malformed_vocabulary_never_reaches_the_core(scene: Path, tmp_path: Path) -> None:
    voc = tmp_path / "ORBvoc.txt"
    voc.write_text("10 6 0 0\n0 1 12 13\n")
    with pytest.raises(SlamError, match=r"ORBvoc.txt:2: malformed vocabulary row"):
        run_slam("orbslam3", scene, tmp_path / "run", options={"vocabulary": str(voc)})
    assert not (tmp_path / "run").exists() and not (tmp_path / "run.failed-log.txt").exists()


def test_orbslam3_without_vocabulary_says_how_to_get_one(
    scene: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PYORBSLAM3_VOCAB", raising=False)
    with pytest.raises(SlamError, match=r"no vocabulary.*slamperf slam vocabulary"):
        run_slam("orbslam3", scene, tmp_path / "run")


def test_vocabulary_from_environment(
    scene: Path, vocabulary: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PYORBSLAM3_VOCAB", str(vocabulary))
    seq = copy_scene(scene, tmp_path)
    shutil.rmtree(seq / "velodyne")
    for sensor in ("image_0", "image_1"):
        for p in sorted((seq / sensor).iterdir())[8:]:
            p.unlink()
    kitti.write_times(seq / "times.txt", kitti.read_times(seq / "times.txt")[:8])
    (tmp_path / "poses" / "00.txt").unlink(missing_ok=True)
    record = run_slam("orbslam3", seq, tmp_path / "run")
    assert record["settings"]["vocabulary"] == str(vocabulary)
    assert record["frames_with_pose"] == 8


def test_timeout_stops_the_job_and_leaves_nothing(
    scene: Path, vocabulary: Path, tmp_path: Path
) -> None:
    with pytest.raises(JobTimeout, match=r"timeout of 0.5 s; log tail"):
        run_slam(
            "orbslam3",
            scene,
            tmp_path / "run",
            options={"vocabulary": str(vocabulary)},
            limits=Limits(timeout_s=0.5),
        )
    assert not (tmp_path / "run").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["run.failed-log.txt"]


def test_container_only_backend_refuses_native(scene: Path, tmp_path: Path) -> None:
    with pytest.raises(SlamError, match=r"orbslam2: runs only in a container"):
        run_slam("orbslam2", scene, tmp_path / "run")
    with pytest.raises(SlamError, match=r"unknown; expected one of"):
        run_slam("orbslam9", scene, tmp_path / "run")
    with pytest.raises(
        ConfigError, match=r"slam.kiss-icp.voxel: unknown key; did you mean 'voxel_size'"
    ):
        run_slam("kiss-icp", scene, tmp_path / "run", options={"voxel": 1})


def test_cli_run_backends_vocabulary(
    scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    assert main(["slam", "backends"]) == 0
    names = [json.loads(line)["name"] for line in capsys.readouterr().out.splitlines()]
    assert names == ["orbslam3", "kiss-icp", "replay", "orbslam2", "loam"]
    voc = tmp_path / "v.txt"
    assert (
        main(
            [
                "slam",
                "vocabulary",
                "--images",
                str(scene / "image_0"),
                "--out",
                str(voc),
                "--k",
                "4",
                "--levels",
                "2",
                "--max-images",
                "6",
            ]
        )
        == 0
    )
    assert "20 nodes, 16 words from 6 images" in capsys.readouterr().out
    args = [
        "slam",
        "run",
        "--backend",
        "kiss-icp",
        "--sequence",
        str(scene),
        "--out",
        str(tmp_path / "run"),
        "--option",
        "voxel_size=0.5",
    ]
    assert main(args) == 0
    assert f"{N_FRAMES}/{N_FRAMES} frames with a pose" in capsys.readouterr().out
    status = read_status(tmp_path / "run" / "status.csv")
    assert status.has_pose.all() and len(status.states) == N_FRAMES
    assert main(args[:-2] + ["--option", "voxel"]) == 2
    assert "--option 'voxel': expected KEY=VALUE" in capsys.readouterr().err


def test_ctrl_c_kills_the_native_job(tmp_path: Path) -> None:
    pidfile = tmp_path / "pid"
    job = Job(("bash", "-c", f"echo $$ > {pidfile}; sleep 60"))

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGALRM, interrupt)
    signal.setitimer(signal.ITIMER_REAL, 1.0)
    try:
        with pytest.raises(KeyboardInterrupt):
            run_native(job, tmp_path / "log.txt", Limits(timeout_s=30))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    with pytest.raises(ProcessLookupError):
        os.kill(int(pidfile.read_text()), 0)
