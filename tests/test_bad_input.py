"""Bad input that used to pass silently or end in a traceback: one line, exit 2, nothing written.

File-system faults are real ones: a read-only and a full file system are tmpfs mounts the test
makes (root only, as ``make test`` runs), a directory where a file is read, a file where a
directory is wanted.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from train_tables import make_table, tiny_config

from slamperf import kitti
from slamperf.cli import main


def _one_line(capsys: pytest.CaptureFixture[str], *names: object) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    for name in names:
        assert str(name) in lines[0], lines[0]
    return lines[0]


def _drive(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = np.arange(n) * 1.0
    return poses


def test_label_rpe_delta_longer_than_the_run(tmp_path: Path, capsys) -> None:
    """Was: a header-only CSV and exit 0."""
    gt, est, out = tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "rpe.csv"
    kitti.write_poses(gt, _drive(40))
    kitti.write_poses(est, _drive(40))
    assert main(["label", "rpe", str(gt), str(est), "--delta", "100", "--out", str(out)]) == 2
    _one_line(capsys, "delta = 100", "40 frames", "delta <= 39")
    assert not out.exists()
    assert main(["label", "rpe", str(gt), str(est), "--delta", "39", "--out", str(out)]) == 0
    assert len(pd.read_csv(out)) == 1  # the one pair (0, 39)


def test_a_table_with_fewer_classes_than_declared_is_refused(tmp_path: Path, capsys) -> None:
    """Was: training ran to result.json on a table whose every frame is class 0."""
    table = make_table(tmp_path / "data", {"train": 10, "val": 5})
    rows = pd.read_csv(table)
    rows["class_t"] = 0
    rows.to_csv(table, index=False)
    config = tmp_path / "train.yaml"
    config.write_text(__import__("yaml").safe_dump({"train": tiny_config(table)}))
    run = tmp_path / "run"
    assert main(["train", "--config", str(config), "--out", str(run)]) == 2
    _one_line(capsys, table, "class_t has 1 distinct class(es) [0]", "expected all 5")
    assert not (run / "result.json").exists()


def test_resume_without_a_checkpoint_is_refused(tmp_path: Path, capsys) -> None:
    """Was: a silent fresh start."""
    run = tmp_path / "run"
    argv = ["train", "--table", str(tmp_path / "t.csv"), "--out", str(run), "--resume"]
    assert main(argv) == 2
    _one_line(capsys, run / "checkpoint.pt", "nothing to continue")
    assert not run.exists()


def test_a_grid_point_with_bad_input_says_only_the_one_line(tmp_path: Path) -> None:
    """Was: ``INFO … row 0 (…): training into …`` before the error, and an empty run
    directory left behind. Run as an array task runs it: its own process (the CLI's logging
    set up as in a task's log), logging to a real store named by the environment."""
    from slamperf.grid.expand import GridSpec, expand_grid
    from slamperf.grid.manifest import read_manifest, write_manifest
    from slamperf.tracking.store import init_store, sqlite_uri

    table = tmp_path / "labels" / "missing.parquet"
    points = expand_grid(GridSpec.from_dict({"hypotheses": [{"name": "final"}]}),
                         {"study": {"name": "bad"}, "train": tiny_config(table)})  # fmt: skip
    manifest = write_manifest(points, tmp_path / "grid" / "manifest.csv", tmp_path / "runs")
    (row,) = read_manifest(manifest).rows
    store = init_store(sqlite_uri(tmp_path / "mlflow.db"), "bad")
    env = {**os.environ, "SLAMPERF_MLFLOW_TRACKING_URI": store.tracking_uri,
           "SLAMPERF_MLFLOW_EXPERIMENT_ID": store.experiment_id}  # fmt: skip
    argv = [sys.executable, "-m", "slamperf", "train", "--manifest", str(manifest), "--index", "0"]
    done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 2, done.stderr
    assert done.stderr.splitlines() == [f"slamperf train: error: {table}: label table not found"]
    assert done.stdout == ""
    assert not row.run_dir.exists()


@pytest.mark.parametrize(("fmt", "name"), [("onnx", "m.pt"), ("torchscript", "m.onnx")])
def test_export_name_must_match_the_format(fmt: str, name: str, tmp_path: Path, capsys) -> None:
    """Was: ONNX written to m.pt, which predict then read as TorchScript."""
    out = tmp_path / name
    argv = ["export", "--model", str(tmp_path / "run"), "--format", fmt, "--out", str(out)]
    assert main(argv) == 2
    _one_line(capsys, out, f"--format {fmt} needs")
    assert not out.exists()


def test_a_directory_where_a_file_is_read(tmp_path: Path, capsys) -> None:
    gt = tmp_path / "gt"
    gt.mkdir()
    est = tmp_path / "est.txt"
    kitti.write_poses(est, _drive(5))
    assert main(["label", "rpe", str(gt), str(est), "--out", str(tmp_path / "o.csv")]) == 2
    _one_line(capsys, gt)


def test_a_file_where_a_directory_is_read(tmp_path: Path, capsys) -> None:
    seq = tmp_path / "seq"
    seq.write_text("not a folder\n")
    argv = ["slam", "run", "--backend", "replay", "--sequence", str(seq), "--out",
            str(tmp_path / "run")]  # fmt: skip
    assert main(argv) == 2
    _one_line(capsys, seq)
    assert not (tmp_path / "run").exists()


@contextlib.contextmanager
def _tmpfs(where: Path, options: str) -> Iterator[Path]:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root (make test runs as root)")
    where.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], check=True)
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=True)


def test_a_read_only_file_system(tmp_path: Path, capsys) -> None:
    gt = tmp_path / "gt.txt"
    kitti.write_poses(gt, _drive(5))
    with _tmpfs(tmp_path / "ro", "ro,size=1m") as ro:
        out = ro / "rpe.csv"
        assert main(["label", "rpe", str(gt), str(gt), "--out", str(out)]) == 2
        _one_line(capsys, ro, "Read-only file system")


def _as_nobody(argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``python -m slamperf ARGV`` as the unprivileged user nobody (uid 65534).

    With one capability kept, CAP_DAC_READ_SEARCH (read and traverse any folder: the
    interpreter lives under root's 0700 home, the inputs in pytest's 0700 folders) and none
    to write: a write into a folder nobody does not own is a real EACCES, as for a user on a
    cluster, which root never meets. Its HOME is a folder of its own in /tmp (``access()``,
    which matplotlib asks about its config folder, ignores capabilities).
    """
    if os.geteuid() != 0:
        pytest.skip("changing to another user needs root (make test runs as root)")
    cmd = ["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups",
           "--inh-caps=+dac_read_search", "--ambient-caps=+dac_read_search",
           sys.executable, "-m", "slamperf", *argv]  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="slamperf-nobody-") as home:
        os.chmod(home, 0o777)
        env = {**os.environ, "HOME": home, "MPLCONFIGDIR": home}
        return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.parametrize("command", ["label rpe", "synth", "train"])
def test_an_output_folder_the_user_cannot_write(command: str, tmp_path: Path) -> None:
    """Was: a PermissionError traceback. Now one line naming the path, exit 2, nothing made."""
    gt = tmp_path / "gt.txt"
    kitti.write_poses(gt, _drive(5))
    table = make_table(tmp_path / "data", {"train": 10, "val": 5})  # every class in both
    config = tmp_path / "train.yaml"
    train = tiny_config(table, freeze={"schedule": "all"})  # no warning of frozen random layers
    config.write_text(__import__("yaml").safe_dump({"train": train}))
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o755)  # root's: nobody may not write into it
    argv = {
        "label rpe": ["label", "rpe", str(gt), str(gt), "--out", str(locked / "rpe.csv")],
        "synth": ["synth", "--out", str(locked / "world"), "--sequences", "1", "--frames", "4",
                  "--no-progress", "--workers", "1"],
        "train": ["train", "--config", str(config), "--out", str(locked / "run")],
    }[command]  # fmt: skip
    done = _as_nobody(argv)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert str(locked) in lines[0] and "Permission denied" in lines[0], lines[0]
    assert ".tmp" not in lines[0], lines[0]  # the folder, not the temporary's hidden name
    assert list(locked.iterdir()) == []


def test_a_full_file_system_during_synth(tmp_path: Path, capsys) -> None:
    """The disk fills up mid-sequence: one line, no sequence that looks finished, and the
    same command completes once there is room."""
    with _tmpfs(tmp_path / "small", "size=600k") as small:
        out = small / "world"
        argv = ["synth", "--out", str(out), "--sequences", "1", "--frames", "40",
                "--no-progress", "--workers", "1"]  # fmt: skip
        assert main(argv) == 2
        line = _one_line(capsys)
        assert "No space left on device" in line or "could not write" in line, line
        assert not (out / "poses" / "00.txt").exists()
        assert list((out / "sequences").iterdir()) == []  # the temporary folder is gone
        subprocess.run(["mount", "-o", "remount,size=64m", str(small)], check=True)
        assert main(argv) == 0
        assert len(kitti.open_sequence(out / "sequences" / "00")) == 40


@pytest.fixture(scope="module")
def stereo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A rendered 4-frame sequence and a DBoW2 vocabulary built from it."""
    import cv2
    from slam_scene import write_sequence

    from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors

    root = tmp_path_factory.mktemp("stereo")
    seq = write_sequence(root / "root", 4)
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(seq.glob("image_0/*"))]
    vocabulary = root / "voc.txt"
    build_vocabulary(orb_descriptors(images), vocabulary)
    return seq, vocabulary


def _broken_copy(seq: Path, where: Path, frame: str, write) -> tuple[Path, Path]:
    import shutil

    copy = where / "sequences" / "00"
    shutil.copytree(seq, copy)
    bad = copy / "image_1" / frame
    write(bad)
    return copy, bad


def _wider(path: Path) -> None:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(path), np.hstack([image, image[:, :8]]))


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-100])


def _colour(path: Path) -> None:
    import cv2

    cv2.imwrite(str(path), cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))


@pytest.mark.parametrize(
    ("write", "reason"),
    [(_wider, "488x160 pixels, but"), (_cut, "truncated PNG"),
     (lambda p: p.write_text("not an image\n"), "not a PNG image"),
     (_colour, "8-bit RGB PNG, expected 8-bit greyscale")],
    ids=["other-size", "truncated", "not-png", "colour"],
)  # fmt: skip
def test_a_bad_stereo_frame_is_named_before_orbslam3_starts(
    stereo: tuple[Path, Path], write, reason: str, tmp_path: Path, capsys
) -> None:
    """Was: ORB-SLAM3 aborting natively with vector::_M_default_append, no file named."""
    seq, vocabulary = stereo
    copy, bad = _broken_copy(seq, tmp_path, "000002.png", write)
    out = tmp_path / "run"
    argv = ["slam", "run", "--backend", "orbslam3", "--sequence", str(copy), "--out", str(out),
            "--vocabulary", str(vocabulary)]  # fmt: skip
    assert main(argv) == 2
    _one_line(capsys, bad, reason)
    assert not out.exists() and not (tmp_path / "run.failed-log.txt").exists()


def test_a_lidar_only_sequence_runs_labels_and_is_refused_by_image_stages(
    tmp_path: Path, capsys
) -> None:
    """KITTI's velodyne download alone (velodyne, calib.txt, times.txt): KISS-ICP runs on it,
    it is labelled and plotted; the cache and the stereo model, which need images, say so
    naming the sequence (the cache read the missing path as 'nan')."""
    import shutil

    from scipy.spatial.transform import Rotation
    from slam_scene import write_sequence

    seq = write_sequence(tmp_path / "root", 12)
    shutil.rmtree(seq / "image_0")
    shutil.rmtree(seq / "image_1")
    assert main(["slam", "run", "--backend", "kiss-icp", "--sequence", str(seq), "--out",
                 str(tmp_path / "kiss")]) == 0  # fmt: skip
    gt = kitti.read_poses(tmp_path / "root" / "poses" / "00.txt")
    rng = np.random.default_rng(0)
    noisy = gt.copy()
    noisy[:, :3, 3] += np.cumsum(rng.normal(0, 0.05, (len(gt), 3)), axis=0)
    turn = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.01, (len(gt), 3)), axis=0))
    noisy[:, :3, :3] = turn.as_matrix() @ gt[:, :3, :3]
    kitti.write_poses(tmp_path / "noisy.txt", noisy)
    run = tmp_path / "run"
    assert main(["slam", "run", "--backend", "replay", "--sequence", str(seq), "--trajectory",
                 str(tmp_path / "noisy.txt"), "--out", str(run)]) == 0  # fmt: skip
    table = tmp_path / "labels" / "table.csv"
    assert main(["label", "build", "--root", str(tmp_path / "root"), "--run", f"00={run}",
                 "--out", str(table)]) == 0  # fmt: skip
    rows = pd.read_csv(table)
    assert rows["image_0"].isna().all() and rows["velodyne"].notna().all()
    assert main(["label", "plot", str(table), "--out", str(tmp_path / "plots")]) == 0
    capsys.readouterr()
    cache = ["cache", "build", "--table", str(table), "--out", str(tmp_path / "c"), "--size",
             "32x96"]  # fmt: skip
    assert main(cache) == 2
    _one_line(capsys, table, "sequence(s) 00 have no image_0", "preprocessing cache")
    config = tmp_path / "train.yaml"
    config.write_text(__import__("yaml").safe_dump({"train": tiny_config(table)}))
    assert main(["train", "--config", str(config), "--out", str(tmp_path / "t")]) == 2
    _one_line(capsys, "sequence(s) 00 have no image_0", "stereo model")


def test_a_full_file_system_during_cache_build(tmp_path: Path, capsys) -> None:
    """Was: SIGBUS (exit 135, no message, a temporary .npy left): the memory-mapped array was
    sparse, and its pages found no room only when written."""
    table = make_table(tmp_path / "data", {"train": 16, "val": 8})
    with _tmpfs(tmp_path / "small", "size=64k") as small:
        argv = ["cache", "build", "--table", str(table), "--out", str(small / "cache"),
                "--size", "32x96"]  # fmt: skip
        assert main(argv) == 2
        _one_line(capsys, small / "cache", "No space left on device")
        assert [p for p in (small / "cache").rglob("*") if p.is_file()] == []
        subprocess.run(["mount", "-o", "remount,size=8m", str(small)], check=True)
        assert main(argv) == 0
        arrays = list((small / "cache").rglob("pairs-*.npy"))
        assert sum(np.load(a, mmap_mode="r").shape[0] for a in arrays) == 24


def test_a_full_file_system_during_a_slam_run(tmp_path: Path, capsys) -> None:
    """A replayed 3,000-frame run (its trajectory alone ~450 kB) into a 128 kB file system."""
    seq = tmp_path / "root" / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    n = 3000
    for i in range(n):
        kitti.write_velodyne(seq / "velodyne" / f"{i:06d}.bin", np.zeros((1, 4), np.float32))
    kitti.write_times(seq / "times.txt", np.arange(n) * 0.1)
    (seq / "calib.txt").write_text(
        "".join(f"P{i}: 1 0 0 0 0 1 0 0 0 0 1 0\n" for i in range(4))
        + "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n"
    )
    traj = tmp_path / "traj.txt"
    kitti.write_poses(traj, _drive(n))
    with _tmpfs(tmp_path / "small", "size=128k") as small:
        out = small / "run"
        argv = ["slam", "run", "--backend", "replay", "--sequence", str(seq), "--trajectory",
                str(traj), "--out", str(out)]  # fmt: skip
        assert main(argv) == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert "No space left on device" in line, line
        assert not out.exists()
        assert not [p for p in small.iterdir() if p.name.startswith(".run.")]  # no temporary
        subprocess.run(["mount", "-o", "remount,size=16m", str(small)], check=True)
        assert main(argv) == 0
        assert (out / "run.json").is_file()
