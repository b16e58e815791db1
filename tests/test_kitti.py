"""slamperf.kitti against the real KITTI samples, round trips, and every malformed input."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slamperf import kitti
from slamperf.errors import KittiFormatError

GT_COUNTS = {
    "00": 4541,
    "01": 1101,
    "02": 4661,
    "03": 801,
    "04": 271,
    "05": 2761,
    "06": 1101,
    "07": 1101,
    "08": 4071,
    "09": 1591,
    "10": 1201,
}


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) rigid transforms with random rotations and translations up to 100 m."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-100, 100, size=(n, 3))
    return poses


def pose_line(pose: np.ndarray) -> str:
    return " ".join(f"{v:.6e}" for v in pose[:3].ravel())


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


# ---------------------------------------------------------------------------- real data
@pytest.mark.parametrize("seq", sorted(GT_COUNTS))
def test_real_ground_truth_loads_with_exact_count(kitti_root: Path, seq: str) -> None:
    poses = kitti.read_poses(kitti_root / "poses" / f"{seq}.txt")
    assert poses.shape == (GT_COUNTS[seq], 4, 4)
    assert poses.dtype == np.float64
    np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(poses), 1)))
    # KITTI ground truth starts at the identity.
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)


def test_real_ground_truth_matches_numpy_loadtxt(kitti_root: Path) -> None:
    path = kitti_root / "poses" / "05.txt"
    expected = np.loadtxt(path).reshape(-1, 3, 4)
    np.testing.assert_array_equal(kitti.read_poses(path)[:, :3, :], expected)


def test_real_orbslam2_estimate(kitti_root: Path) -> None:
    path = kitti_root / "estimates" / "00_orbslam2_stereo.txt"
    frames, poses = kitti.read_indexed_poses(path)
    assert poses.shape == (4541, 4, 4)
    np.testing.assert_array_equal(frames, np.arange(4541))
    np.testing.assert_array_equal(kitti.read_poses(path), poses)


def test_real_calib_07(kitti_root: Path) -> None:
    calib = kitti.read_calib(kitti_root / "sequences" / "07" / "calib.txt")
    assert calib.fx == pytest.approx(707.0912)
    assert calib.fy == pytest.approx(707.0912)
    assert calib.cx == pytest.approx(601.8873)
    assert calib.cy == pytest.approx(183.1104)
    assert calib.baseline == pytest.approx(0.537, abs=1e-3)
    assert calib.Tr is None
    assert calib.P2.shape == (3, 4)


def test_real_calib_00_has_velodyne_to_cam(kitti_root: Path) -> None:
    calib = kitti.read_calib(kitti_root / "sequences" / "00" / "calib.txt")
    assert calib.fx == pytest.approx(718.856)
    assert calib.baseline == pytest.approx(386.1448 / 718.856)
    assert calib.Tr is not None and calib.Tr.shape == (4, 4)
    assert calib.Tr[0, 3] == pytest.approx(-1.198459927713e-02)
    # velodyne x (forward) maps to camera z (forward)
    assert calib.Tr[2, 0] == pytest.approx(1.0, abs=1e-3)


def test_real_times(kitti_root: Path) -> None:
    times = kitti.read_times(kitti_root / "sequences" / "00" / "times.txt")
    assert times.shape == (4541,)
    assert times[0] == 0.0
    assert 0.09 < np.median(np.diff(times)) < 0.11  # 10 Hz


def test_real_images_07(kitti_root: Path) -> None:
    frames = kitti.list_frames(kitti_root / "sequences" / "07", kitti.Sensor.IMAGE_0)
    assert [p.name for p in frames] == [f"{i:06d}.png" for i in range(60)]
    for path in frames:
        image = kitti.load_image(path)
        assert image.shape == (370, 1226)
        assert image.dtype == np.uint8
    assert 20 < image.mean() < 235  # a real picture, not blank


def test_real_velodyne_scan(kitti_root: Path) -> None:
    points = kitti.load_velodyne(kitti_root / "velodyne_unposed" / "000000.bin")
    assert points.dtype == np.float32 and points.shape[1] == 4
    assert abs(len(points) - 124_600) < 500
    assert points[:, 3].min() >= 0.0 and points[:, 3].max() <= 1.0
    assert 50 < np.abs(points[:, :2]).max() < 130  # HDL-64E range, metres


def test_real_sequence_07_sample_has_too_few_images(kitti_root: Path) -> None:
    # The sample holds 60 of 1101 frames: open_sequence must refuse, not truncate.
    with pytest.raises(KittiFormatError, match=r"image_0: 60 entries but .*times.txt has 1101"):
        kitti.open_sequence(kitti_root / "sequences" / "07")


def test_real_sample_cut_to_its_60_frames_opens(kitti_root: Path, tmp_path: Path) -> None:
    real = kitti_root / "sequences" / "07"
    seq_dir = tmp_path / "sequences" / "07"
    seq_dir.mkdir(parents=True)
    (seq_dir / "image_0").symlink_to(real / "image_0")
    (seq_dir / "calib.txt").symlink_to(real / "calib.txt")
    kitti.write_times(seq_dir / "times.txt", kitti.read_times(real / "times.txt")[:60])
    gt = kitti.read_poses(kitti_root / "poses" / "07.txt")[:60]
    kitti.write_poses(tmp_path / "poses" / "07.txt", gt)
    seq = kitti.open_sequence(seq_dir)
    assert (seq.sequence_id, len(seq), len(seq.image_0)) == ("07", 60, 60)
    assert seq.image_1 == () and seq.velodyne == ()
    assert seq.poses is not None
    np.testing.assert_array_equal(seq.poses, gt)
    assert seq.calib.fx == pytest.approx(707.0912)


def test_real_sequence_00_sample_has_no_sensor_folder(kitti_root: Path) -> None:
    with pytest.raises(KittiFormatError, match=r"00: no sensor folder, expected at least one"):
        kitti.open_sequence(kitti_root / "sequences" / "00")


def test_real_scans_as_a_lidar_only_sequence_open(kitti_root: Path, tmp_path: Path) -> None:
    # velodyne/, calib.txt, times.txt and no image folder: what a lidar study has.
    seq_dir = tmp_path / "sequences" / "00"
    seq_dir.mkdir(parents=True)
    (seq_dir / "velodyne").symlink_to(kitti_root / "velodyne_unposed")
    (seq_dir / "calib.txt").symlink_to(kitti_root / "sequences" / "00" / "calib.txt")
    times = kitti.read_times(kitti_root / "sequences" / "00" / "times.txt")[:6]
    kitti.write_times(seq_dir / "times.txt", times)
    seq = kitti.open_sequence(seq_dir)
    assert [p.name for p in seq.velodyne] == [f"{i:06d}.bin" for i in range(6)]
    assert seq.image_0 == () and seq.image_1 == () and seq.poses is None
    assert seq.calib.Tr is not None
    kitti.write_times(seq_dir / "times.txt", times[:5])
    with pytest.raises(KittiFormatError, match=r"velodyne: 6 entries but .*times.txt has 5"):
        kitti.open_sequence(seq_dir)


# --------------------------------------------------------------------------- round trips
def test_pose_round_trip_is_bit_exact(tmp_path: Path) -> None:
    poses = random_poses(500)
    kitti.write_poses(tmp_path / "p.txt", poses)
    np.testing.assert_array_equal(kitti.read_poses(tmp_path / "p.txt"), poses)
    lines = (tmp_path / "p.txt").read_text().splitlines()
    assert len(lines) == 500 and all(len(line.split()) == 12 for line in lines)


def test_write_accepts_round_off_in_last_row(tmp_path: Path) -> None:
    poses = np.linalg.inv(random_poses(10, seed=6))  # last row may carry ~1e-17 round-off
    kitti.write_poses(tmp_path / "p.txt", poses)
    got = kitti.read_poses(tmp_path / "p.txt")
    np.testing.assert_array_equal(got[:, :3], poses[:, :3])
    np.testing.assert_array_equal(got[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (10, 1)))


def test_indexed_pose_round_trip(tmp_path: Path) -> None:
    poses = random_poses(50, seed=1)
    frames = np.array([0, 1, 2, 5, 9] + list(range(20, 65)), dtype=np.int64)
    kitti.write_poses(tmp_path / "t.txt", poses, frames=frames)
    got_frames, got = kitti.read_indexed_poses(tmp_path / "t.txt")
    assert got_frames.dtype == np.int64
    np.testing.assert_array_equal(got_frames, frames)
    np.testing.assert_array_equal(got, poses)
    assert (tmp_path / "t.txt").read_text().startswith("0 ")


def test_real_ground_truth_round_trip(kitti_root: Path, tmp_path: Path) -> None:
    poses = kitti.read_poses(kitti_root / "poses" / "04.txt")
    kitti.write_poses(tmp_path / "04.txt", poses)
    np.testing.assert_array_equal(kitti.read_poses(tmp_path / "04.txt"), poses)


def test_evo_reads_what_we_write(tmp_path: Path) -> None:
    from evo.tools import file_interface

    poses = random_poses(20, seed=2)
    kitti.write_poses(tmp_path / "p.txt", poses)
    traj = file_interface.read_kitti_poses_file(str(tmp_path / "p.txt"))
    assert traj.num_poses == 20
    np.testing.assert_allclose(np.array(traj.poses_se3), poses, atol=1e-12)


def test_times_round_trip(tmp_path: Path) -> None:
    times = np.cumsum(np.random.default_rng(3).uniform(0.05, 0.15, 300))
    kitti.write_times(tmp_path / "times.txt", times)
    np.testing.assert_array_equal(kitti.read_times(tmp_path / "times.txt"), times)


def test_calib_round_trip(tmp_path: Path) -> None:
    tr = random_poses(1, seed=4)[0]
    p0 = np.array([[700.1, 0, 600.5, 0], [0, 700.1, 180.2, 0], [0, 0, 1, 0]])
    p1 = p0.copy()
    p1[0, 3] = -700.1 * 0.54
    calib = kitti.Calib(P0=p0, P1=p1, P2=p0 + 0.25, P3=p1 + 0.5, Tr=tr)
    kitti.write_calib(tmp_path / "calib.txt", calib)
    text = (tmp_path / "calib.txt").read_text()
    assert [line.split(":")[0] for line in text.splitlines()] == ["P0", "P1", "P2", "P3", "Tr"]
    got = kitti.read_calib(tmp_path / "calib.txt")
    for key in ("P0", "P1", "P2", "P3", "Tr"):
        np.testing.assert_array_equal(getattr(got, key), getattr(calib, key))
    assert got.baseline == pytest.approx(0.54)

    kitti.write_calib(tmp_path / "notr.txt", kitti.Calib(p0, p1, p0, p1))
    assert kitti.read_calib(tmp_path / "notr.txt").Tr is None


def test_velodyne_round_trip(tmp_path: Path) -> None:
    points = np.random.default_rng(5).normal(size=(1000, 4)).astype(np.float32)
    kitti.write_velodyne(tmp_path / "000000.bin", points)
    assert (tmp_path / "000000.bin").stat().st_size == 16_000
    np.testing.assert_array_equal(kitti.load_velodyne(tmp_path / "000000.bin"), points)


def test_no_temporary_left_on_failed_write(tmp_path: Path) -> None:
    with pytest.raises(KittiFormatError):
        kitti.write_poses(tmp_path / "p.txt", np.zeros((3, 4, 4)))
    assert list(tmp_path.iterdir()) == []


def make_sequence(root: Path, n: int = 4, velodyne: bool = True, poses: int | None = None) -> Path:
    """A tiny KITTI-layout sequence ROOT/sequences/00 with n frames of each sensor."""
    seq = root / "sequences" / "00"
    p0 = np.array([[500.0, 0, 60, 0], [0, 500.0, 20, 0], [0, 0, 1, 0]])
    p1 = p0.copy()
    p1[0, 3] = -500.0 * 0.5
    kitti.write_calib(seq / "calib.txt", kitti.Calib(p0, p1, p0, p1))
    kitti.write_times(seq / "times.txt", np.arange(n) * 0.1)
    for cam in ("image_0", "image_1"):
        (seq / cam).mkdir()
        for i in range(n):
            cv2.imwrite(str(seq / cam / f"{i:06d}.png"), np.full((40, 120), i, np.uint8))
    if velodyne:
        for i in range(n):
            kitti.write_velodyne(seq / "velodyne" / f"{i:06d}.bin", np.ones((10, 4)))
    kitti.write_poses(root / "poses" / "00.txt", random_poses(n if poses is None else poses))
    return seq


def test_open_sequence(tmp_path: Path) -> None:
    seq = kitti.open_sequence(make_sequence(tmp_path))
    assert seq.sequence_id == "00" and len(seq) == 4
    assert [p.name for p in seq.image_1] == [f"{i:06d}.png" for i in range(4)]
    assert len(seq.velodyne) == 4
    assert seq.poses is not None and seq.poses.shape == (4, 4, 4)
    assert seq.calib.baseline == pytest.approx(0.5)
    assert kitti.load_image(seq.image_0[3]).max() == 3


def test_open_sequence_without_velodyne(tmp_path: Path) -> None:
    seq = kitti.open_sequence(make_sequence(tmp_path, velodyne=False))
    assert seq.velodyne == ()


def test_open_sequence_camera_only_and_lidar_only(tmp_path: Path) -> None:
    seq_dir = make_sequence(tmp_path / "cam", velodyne=False)
    shutil.rmtree(seq_dir / "image_1")
    seq = kitti.open_sequence(seq_dir)
    assert (len(seq.image_0), seq.image_1, seq.velodyne) == (4, (), ())
    seq_dir = make_sequence(tmp_path / "lidar")
    for cam in ("image_0", "image_1"):
        shutil.rmtree(seq_dir / cam)
    seq = kitti.open_sequence(seq_dir)
    assert (seq.image_0, seq.image_1, len(seq.velodyne)) == ((), (), 4)


def test_open_sequence_count_mismatches(tmp_path: Path) -> None:
    seq_dir = make_sequence(tmp_path / "a", poses=5)
    with pytest.raises(KittiFormatError, match=r"poses/00.txt: 5 entries but .* has 4"):
        kitti.open_sequence(seq_dir)
    seq_dir = make_sequence(tmp_path / "b")
    (seq_dir / "image_1" / "000003.png").unlink()
    with pytest.raises(KittiFormatError, match=r"image_1: 3 entries but .* has 4"):
        kitti.open_sequence(seq_dir)
    seq_dir = make_sequence(tmp_path / "c")
    kitti.write_velodyne(seq_dir / "velodyne" / "000004.bin", np.ones((10, 4)))
    with pytest.raises(KittiFormatError, match=r"velodyne: 5 entries but .* has 4"):
        kitti.open_sequence(seq_dir)


def test_list_frames_rejects_gaps_and_odd_names(tmp_path: Path) -> None:
    seq_dir = make_sequence(tmp_path)
    (seq_dir / "image_0" / "000001.png").rename(seq_dir / "image_0" / "000007.png")
    with pytest.raises(
        KittiFormatError, match=r"image_0: frame 000001.png is missing \(next is 000002.png\)"
    ):
        kitti.list_frames(seq_dir, "image_0")
    with pytest.raises(KittiFormatError, match=r"unknown sensor 'image_2', expected one of"):
        kitti.list_frames(seq_dir, "image_2")
    (seq_dir / "velodyne" / "scan.bin").write_bytes(b"")
    with pytest.raises(KittiFormatError, match=r"scan.bin: not a frame file, expected NNNNNN.bin"):
        kitti.list_frames(seq_dir, kitti.Sensor.VELODYNE)


# ------------------------------------------------------------------------ malformed input
GOOD = pose_line(np.eye(4))


@pytest.mark.parametrize(
    ("lines", "pattern"),
    [
        ([GOOD, GOOD + " 1.0"], r"p.txt:2: 13 columns, expected 12 like line 1"),
        ([GOOD, " ".join(GOOD.split()[:11])], r"p.txt:2: 11 columns, expected 12"),
        ([GOOD + " 1.0"], r"p.txt:1: 13 columns, expected 12 \("),
        ([GOOD, GOOD.replace("0.000000e+00", "abc", 1)], r"p.txt:2: column 2: 'abc' is not a"),
        ([GOOD, GOOD.replace("0.000000e+00", "nan", 1)], r"p.txt:2: column 2: 'nan' is not fin"),
        ([GOOD, GOOD.replace("0.000000e+00", "-inf", 1)], r"p.txt:2: column 2: '-inf' is not"),
        ([GOOD, GOOD, "end of file"], r"p.txt:3: 3 columns, expected 12"),
        ([GOOD, GOOD, "1.0 2.0"], r"p.txt:3: 2 columns"),
        ([GOOD, "", GOOD], r"p.txt:2: empty line, expected 12 pose values"),
        (["  ", GOOD], r"p.txt:1: empty line"),
        ([GOOD, "1,0 " * 12], r"p.txt:2: column 1: '1,0' is not a number"),
        ([GOOD, GOOD + " # comment"], r"p.txt:2: 14 columns, expected 12 like line 1"),
        ([GOOD, GOOD.replace("1.000000e+00", "1.010000e+00")], r"p.txt:2: rotation is not orth"),
        ([GOOD.replace("1.000000e+00", "-1.000000e+00", 1)], r"p.txt:1: .*det = -1"),
        ([GOOD.replace("0.000000e+00", "5.000000e-02", 1)], r"p.txt:1: rotation is not orth"),
    ],
    ids=[
        "extra-column",
        "missing-column",
        "first-line-13",
        "non-numeric",
        "nan",
        "inf",
        "trailing-text",
        "trailing-short-row",
        "blank-line-inside",
        "blank-first-line",
        "decimal-comma",
        "comment",
        "scaled-rotation",
        "reflection",
        "sheared-rotation",
    ],
)
def test_read_poses_rejects(tmp_path: Path, lines: list[str], pattern: str) -> None:
    path = write_lines(tmp_path / "p.txt", lines)
    with pytest.raises(KittiFormatError, match=pattern):
        kitti.read_poses(path)


def test_rotation_tolerance_boundary(tmp_path: Path) -> None:
    # Scale by 1 ± ε moves RᵀR − I by ≈ 2ε: 1e-5 passes, 1e-4 fails with tolerance 1e-4.
    for scale, ok in ((1 + 1e-5, True), (1 + 1e-4, False)):
        pose = np.eye(4)
        pose[:3, :3] *= scale
        path = write_lines(tmp_path / "p.txt", [" ".join(map(repr, pose[:3].ravel().tolist()))])
        if ok:
            kitti.read_poses(path)
        else:
            with pytest.raises(KittiFormatError, match="tolerance 0.0001"):
                kitti.read_poses(path)


def test_empty_and_blank_files(tmp_path: Path) -> None:
    for text in ("", "\n\n  \n"):
        (tmp_path / "p.txt").write_text(text)
        with pytest.raises(KittiFormatError, match=r"p.txt: empty file"):
            kitti.read_poses(tmp_path / "p.txt")
        (tmp_path / "times.txt").write_text(text)
        with pytest.raises(KittiFormatError, match=r"times.txt: empty file"):
            kitti.read_times(tmp_path / "times.txt")


def test_trailing_newlines_are_not_data(tmp_path: Path) -> None:
    (tmp_path / "p.txt").write_text(GOOD + "\n" + GOOD + "\n\n")
    assert len(kitti.read_poses(tmp_path / "p.txt")) == 2


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(KittiFormatError, match=r"nope.txt: cannot read"):
        kitti.read_poses(tmp_path / "nope.txt")


@pytest.mark.parametrize(
    ("first", "pattern"),
    [
        ("3", r"t.txt:2: frame 2 after 3, expected strictly increasing"),
        ("2", r"t.txt:2: frame 2 after 2"),
        ("-1", r"t.txt:1: frame index -1.0 is not a non-negative integer"),
        ("0.5", r"t.txt:1: frame index 0.5 is not"),
    ],
)
def test_read_indexed_poses_rejects_bad_frames(tmp_path: Path, first: str, pattern: str) -> None:
    path = write_lines(tmp_path / "t.txt", [f"{first} {GOOD}", f"2 {GOOD}"])
    with pytest.raises(KittiFormatError, match=pattern):
        kitti.read_indexed_poses(path)


def test_read_indexed_poses_rejects_mixed_widths(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "t.txt", [f"0 {GOOD}", GOOD])
    with pytest.raises(KittiFormatError, match=r"t.txt:2: 12 columns, expected 13 like line 1"):
        kitti.read_indexed_poses(path)
    path = write_lines(tmp_path / "t.txt", [f"0 1 {GOOD}"])
    with pytest.raises(KittiFormatError, match=r"t.txt:1: 14 columns, expected 12 or 13"):
        kitti.read_indexed_poses(path)


def test_write_poses_rejects_bad_input(tmp_path: Path) -> None:
    path = tmp_path / "p.txt"
    with pytest.raises(KittiFormatError, match=r"shape \(3, 3, 4\)"):
        kitti.write_poses(path, np.zeros((3, 3, 4)))
    bad = random_poses(3)
    bad[1, 0, 0] = np.nan
    with pytest.raises(KittiFormatError, match="NaN or inf"):
        kitti.write_poses(path, bad)
    bad = random_poses(3)
    bad[2, :3, :3] *= 2
    with pytest.raises(KittiFormatError, match=r"pose index\):2: rotation is not orthonormal"):
        kitti.write_poses(path, bad)
    bad = random_poses(3)
    bad[0, 3, 0] = 1e-6
    with pytest.raises(KittiFormatError, match="last row is not 0 0 0 1"):
        kitti.write_poses(path, bad)
    with pytest.raises(KittiFormatError, match="strictly increasing"):
        kitti.write_poses(path, random_poses(3), frames=[0, 2, 2])
    with pytest.raises(KittiFormatError, match=r"frames of shape \(2,\)"):
        kitti.write_poses(path, random_poses(3), frames=[0, 1])
    assert not path.exists()


def test_read_times_rejects(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "times.txt", ["0.0", "0.1", "0.1"])
    with pytest.raises(KittiFormatError, match=r"times.txt:3: time 0.1 after 0.1"):
        kitti.read_times(path)
    path = write_lines(tmp_path / "times.txt", ["0.0", "0.1 0.2"])
    with pytest.raises(KittiFormatError, match=r"times.txt:2: 2 columns, expected 1"):
        kitti.read_times(path)
    path = write_lines(tmp_path / "times.txt", ["0.0", "x"])
    with pytest.raises(KittiFormatError, match=r"times.txt:2: column 1: 'x' is not a number"):
        kitti.read_times(path)


CALIB_ROW = " ".join(["7.0e+02", "0", "6.0e+02", "0", "0", "7.0e+02", "1.8e+02", "0"] + ["0"] * 4)


@pytest.mark.parametrize(
    ("lines", "pattern"),
    [
        ([f"P{i}: {CALIB_ROW}" for i in range(3)], r"calib.txt: missing calibration key\(s\) P3"),
        ([f"P{i}: {CALIB_ROW}" for i in (0, 1, 2, 3, 3)], r"calib.txt:5: duplicate key P3"),
        ([f"P{i}: {CALIB_ROW}" for i in range(4)] + ["junk"], r"calib.txt:5: expected 'KEY: 12"),
        (["P0: 1 2 3"], r"calib.txt:1: P0: 3 values, expected 12 finite numbers"),
        ([f"P0: {CALIB_ROW} 9"], r"calib.txt:1: P0: 13 values"),
        ([f"P0: {CALIB_ROW.replace('0', 'x', 1)}"], r"calib.txt:1: P0: values are not all num"),
        ([f"P0: {CALIB_ROW.replace('6.0e+02', 'nan')}"], r"calib.txt:1: P0: 12 values, expected"),
        ([f"P0: {CALIB_ROW}", "", f"P1: {CALIB_ROW}"], r"calib.txt:2: empty line"),
        (["K: 1 2 3"], r"calib.txt:1: expected 'KEY: 12 numbers' with KEY in P0, P1"),
        ([f"P{i}: {CALIB_ROW}" for i in range(4)] + [f"Tr: {CALIB_ROW}"], r"\(Tr\):0: rotation"),
        ([], r"calib.txt: missing calibration key\(s\) P0, P1, P2, P3"),
    ],
    ids=[
        "missing-key",
        "duplicate",
        "trailing-garbage",
        "too-few",
        "too-many",
        "non-numeric",
        "nan",
        "blank-inside",
        "unknown-key",
        "bad-Tr",
        "empty",
    ],
)
def test_read_calib_rejects(tmp_path: Path, lines: list[str], pattern: str) -> None:
    path = write_lines(tmp_path / "calib.txt", lines)
    with pytest.raises(KittiFormatError, match=pattern):
        kitti.read_calib(path)


def test_load_velodyne_rejects(tmp_path: Path) -> None:
    path = tmp_path / "000000.bin"
    path.write_bytes(np.ones(10, np.float32).tobytes())  # 40 bytes
    with pytest.raises(KittiFormatError, match=r"000000.bin: 40 bytes, expected a non-zero mult"):
        kitti.load_velodyne(path)
    path.write_bytes(b"")
    with pytest.raises(KittiFormatError, match=r"0 bytes"):
        kitti.load_velodyne(path)
    path.write_bytes(np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0]], np.float32).tobytes())
    with pytest.raises(KittiFormatError, match=r"point 1 is not finite"):
        kitti.load_velodyne(path)
    with pytest.raises(KittiFormatError, match=r"cannot read"):
        kitti.load_velodyne(tmp_path / "missing.bin")
    with pytest.raises(KittiFormatError, match=r"shape \(3, 3\)"):
        kitti.write_velodyne(tmp_path / "w.bin", np.zeros((3, 3)))


def test_load_image_rejects(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(KittiFormatError, match=r"rgb.png: 3-channel uint8 image, expected 8-bit"):
        kitti.load_image(tmp_path / "rgb.png")
    cv2.imwrite(str(tmp_path / "deep.png"), np.zeros((4, 5), np.uint16))
    with pytest.raises(KittiFormatError, match=r"deep.png: 1-channel uint16 image"):
        kitti.load_image(tmp_path / "deep.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(KittiFormatError, match=r"broken.png: cannot read as an image"):
        kitti.load_image(tmp_path / "broken.png")
    with pytest.raises(KittiFormatError, match=r"absent.png: cannot read as an image"):
        kitti.load_image(tmp_path / "absent.png")
