"""Per-frame RPE against evo on real KITTI data, gaps, status handling, devkit segments."""

from __future__ import annotations

import math

import numpy as np
import pytest
from evo.core import metrics
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from slamperf import kitti
from slamperf.errors import LabelError
from slamperf.label.rpe import Anchor, frame_errors, label_files, rotation_angle_deg
from slamperf.label.segments import path_lengths, segment_errors


def _trajectory(n: int, seed: int = 0) -> np.ndarray:
    """A smooth drive: ~1 m steps forward (z, camera frame), slow yaw; (n, 4, 4)."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.01, n))
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler("y", yaw[:, None]).as_matrix()
    heading = np.stack([np.sin(yaw), np.zeros(n), np.cos(yaw)], axis=1)
    poses[:, :3, 3] = np.cumsum(heading, axis=0)
    return poses


def _noisy(
    poses: np.ndarray, seed: int = 1, sigma_t: float = 0.02, sigma_r: float = 0.002
) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = poses.copy()
    out[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, sigma_r, (len(poses), 3))).as_matrix() @ poses[:, :3, :3]
    )
    out[:, :3, 3] += rng.normal(0, sigma_t, (len(poses), 3))
    return out


def _evo_rpe(gt_path, est_path, delta: int = 1) -> tuple[np.ndarray, np.ndarray]:
    ref = file_interface.read_kitti_poses_file(str(gt_path))
    est = file_interface.read_kitti_poses_file(str(est_path))
    out = []
    for relation in (
        metrics.PoseRelation.translation_part,
        metrics.PoseRelation.rotation_angle_deg,
    ):
        rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((ref, est))
        out.append(rpe.error)
    return out[0], out[1]


def test_matches_evo_on_real_orbslam2_kitti00(kitti_root):
    gt = kitti_root / "poses" / "00.txt"
    est = kitti_root / "estimates" / "00_orbslam2_stereo.txt"
    labels = label_files(gt, est)
    evo_t, evo_r = _evo_rpe(gt, est)
    assert len(labels.frames) == len(evo_t) == 4540
    np.testing.assert_array_equal(labels.frames, np.arange(4540))
    assert np.abs(labels.rpe_t - evo_t).max() < 1e-6
    assert np.abs(labels.rpe_r - evo_r).max() < 1e-6
    # Real errors are not trivially zero: a few cm and a few hundredths of a degree.
    assert 0.005 < np.median(labels.rpe_t) < 0.1
    assert 0.005 < np.median(labels.rpe_r) < 0.5


@pytest.mark.parametrize("delta", [2, 5])
def test_delta_matches_evo(tmp_path, delta):
    gt = _trajectory(300)
    est = _noisy(gt)
    kitti.write_poses(tmp_path / "gt.txt", gt)
    kitti.write_poses(tmp_path / "est.txt", est)
    labels = label_files(tmp_path / "gt.txt", tmp_path / "est.txt", delta=delta)
    evo_t, evo_r = _evo_rpe(tmp_path / "gt.txt", tmp_path / "est.txt", delta=delta)
    # We label every frame (overlapping pairs); evo's consecutive pairs step by delta.
    assert len(labels.frames) == 300 - delta
    np.testing.assert_allclose(labels.rpe_t[::delta], evo_t, atol=1e-9)
    np.testing.assert_allclose(labels.rpe_r[::delta], evo_r, atol=1e-7)


def test_small_angles_are_precise():
    """atan2 keeps full precision at 1e-5°, where arccos of the trace has only ~1e-4° left."""
    angles = np.array([1e-5, 3e-4, 0.01, 1.0, 90.0, 179.9])
    axes = np.random.default_rng(3).normal(size=(len(angles), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rot = Rotation.from_rotvec(axes * np.radians(angles)[:, None]).as_matrix()
    np.testing.assert_allclose(rotation_angle_deg(rot), angles, rtol=1e-9)
    arccos = np.degrees(np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert abs(arccos[0] - angles[0]) / angles[0] > 1e-4  # the naive formula really is worse


def test_known_perturbation_gives_known_error():
    gt = _trajectory(50)
    bump = np.eye(4)
    bump[:3, :3] = Rotation.from_euler("x", 0.5, degrees=True).as_matrix()
    bump[:3, 3] = [0.3, 0.0, 0.4]
    # Chain the true relative motions, with one wrong motion (by `bump`) from frame 19 to 20.
    est = gt.copy()
    for k in range(49):
        rel = np.linalg.inv(gt[k]) @ gt[k + 1]
        est[k + 1] = est[k] @ (rel @ bump if k == 19 else rel)
    frames = np.arange(50)
    labels = frame_errors(frames, gt, frames, est)
    assert labels.rpe_t[19] == pytest.approx(0.5, abs=1e-9)
    assert labels.rpe_r[19] == pytest.approx(0.5, abs=1e-9)
    others = np.delete(np.arange(49), 19)
    assert labels.rpe_t[others].max() < 1e-9 and labels.rpe_r[others].max() < 1e-6
    end = frame_errors(frames, gt, frames, est, anchor=Anchor.END)
    np.testing.assert_array_equal(end.frames, labels.frames + 1)
    np.testing.assert_array_equal(end.rpe_t, labels.rpe_t)


def test_gap_gets_no_label_never_a_longer_jump(tmp_path):
    gt = _trajectory(20)
    est = _noisy(gt)
    keep = np.setdiff1d(np.arange(20), [5, 6, 12])
    kitti.write_poses(tmp_path / "gt.txt", gt)
    kitti.write_poses(tmp_path / "est.txt", est[keep], frames=keep)
    one = label_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert set(one.frames) == set(range(19)) - {4, 5, 6, 11, 12}
    assert one.n_pairs == 19
    two = label_files(tmp_path / "gt.txt", tmp_path / "est.txt", delta=2)
    assert set(two.frames) == set(range(18)) - {3, 4, 5, 6, 10, 11, 12}
    full = frame_errors(np.arange(20), gt, np.arange(20), est, delta=2)
    np.testing.assert_array_equal(two.rpe_t, full.rpe_t[two.frames])


def _write_status(path, states, has_pose):
    lines = ["frame,timestamp,state,has_pose"]
    lines += [
        f"{i},{0.1 * i:.1f},{s},{int(h)}"
        for i, (s, h) in enumerate(zip(states, has_pose, strict=True))
    ]
    path.write_text("\n".join(lines) + "\n")


def test_status_lost_and_reinitialised_frames(tmp_path):
    gt = _trajectory(12)
    est = _noisy(gt)
    states = ["tracked"] * 12
    states[3] = "lost"  # has a pose but the system says it is lost
    states[8] = "reinitialised"  # new map: pair (7, 8) crosses two world frames
    kitti.write_poses(tmp_path / "gt.txt", gt)
    kitti.write_poses(tmp_path / "est.txt", est, frames=np.arange(12))
    _write_status(tmp_path / "status.csv", states, [True] * 12)
    labels = label_files(tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "status.csv")
    assert set(labels.frames) == set(range(11)) - {2, 3, 7}


def test_twelve_column_short_estimate_aligned_by_status(tmp_path):
    gt = _trajectory(10)
    est = _noisy(gt)
    has = np.ones(10, dtype=bool)
    has[[4, 5]] = False
    kitti.write_poses(tmp_path / "gt.txt", gt)
    kitti.write_poses(tmp_path / "est.txt", est[has])  # 12 columns, 8 rows
    with pytest.raises(LabelError, match=r"est.txt: 8 poses without frame indices.*has 10"):
        label_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    _write_status(tmp_path / "status.csv", ["tracked"] * 10, has)
    labels = label_files(tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "status.csv")
    assert set(labels.frames) == {0, 1, 2, 6, 7, 8}
    full = frame_errors(np.arange(10), gt, np.arange(10), est)
    np.testing.assert_allclose(labels.rpe_t, full.rpe_t[labels.frames], atol=1e-12)


def test_status_that_does_not_match(tmp_path):
    gt = _trajectory(10)
    kitti.write_poses(tmp_path / "gt.txt", gt)
    kitti.write_poses(tmp_path / "est.txt", gt[:9], frames=np.arange(9))
    _write_status(tmp_path / "status.csv", ["tracked"] * 10, [True] * 10)
    with pytest.raises(LabelError, match=r"status.csv: does not match .*frame 9 has_pose"):
        label_files(tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "status.csv")
    _write_status(tmp_path / "short.csv", ["tracked"] * 8, [True] * 8)
    with pytest.raises(LabelError, match=r"short.csv: 8 status rows .* has 10 frames"):
        label_files(tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "short.csv")
    (tmp_path / "bad.csv").write_text("frame,timestamp,state,has_pose\n0,0.0,confused,1\n")
    with pytest.raises(LabelError, match=r"bad.csv:2: state 'confused'"):
        label_files(tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "bad.csv")


def test_bad_pose_files(tmp_path):
    gt = _trajectory(5)
    kitti.write_poses(tmp_path / "gt.txt", gt)
    rows = (tmp_path / "gt.txt").read_text().splitlines()
    rows[2] = " ".join(["nan"] + rows[2].split()[1:])
    (tmp_path / "nan.txt").write_text("\n".join(rows) + "\n")
    with pytest.raises(LabelError, match=r"estimate: .*nan.txt:3: column 1: 'nan' is not finite"):
        label_files(tmp_path / "gt.txt", tmp_path / "nan.txt")
    (tmp_path / "short_row.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(LabelError, match=r"ground truth: .*short_row.txt:1: 11 columns"):
        label_files(tmp_path / "short_row.txt", tmp_path / "gt.txt")
    with pytest.raises(LabelError, match=r"delta = 0"):
        label_files(tmp_path / "gt.txt", tmp_path / "gt.txt", delta=0)
    kitti.write_poses(tmp_path / "beyond.txt", gt, frames=np.arange(3, 8))
    with pytest.raises(LabelError, match=r"estimate has frame 5, which the ground truth"):
        label_files(tmp_path / "gt.txt", tmp_path / "beyond.txt")
    nan = gt.copy()
    nan[2, 0, 3] = np.nan
    with pytest.raises(LabelError, match=r"estimate pose of frame 2 is not finite"):
        frame_errors(np.arange(5), gt, np.arange(5), nan)


def _devkit_reference(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    """Line-by-line port of evaluate_odometry.cpp (calcSequenceErrors + averaging)."""
    dist = [0.0]
    for i in range(1, len(gt)):
        dist.append(dist[-1] + float(np.linalg.norm(gt[i, :3, 3] - gt[i - 1, :3, 3])))
    t_errs, r_errs = [], []
    for first in range(0, len(gt), 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = next((i for i in range(first, len(gt)) if dist[i] > dist[first] + length), -1)
            if last == -1:
                continue
            delta_gt = np.linalg.inv(gt[first]) @ gt[last]
            delta_est = np.linalg.inv(est[first]) @ est[last]
            err = np.linalg.inv(delta_est) @ delta_gt
            d = 0.5 * (np.trace(err[:3, :3]) - 1.0)
            r_errs.append(math.acos(max(min(d, 1.0), -1.0)) / length)
            t_errs.append(float(np.linalg.norm(err[:3, 3])) / length)
    return 100 * float(np.mean(t_errs)), math.degrees(float(np.mean(r_errs)))


def test_segment_errors_match_devkit_on_real_kitti00(kitti_root):
    gt = kitti.read_poses(kitti_root / "poses" / "00.txt")
    est = kitti.read_poses(kitti_root / "estimates" / "00_orbslam2_stereo.txt")
    ours = segment_errors(gt, est)
    ref_t, ref_r = _devkit_reference(gt, est)
    # The devkit inverts with a general inverse and reads the angle from the trace; we use
    # the rigid inverse and the skew part. On KITTI's 7-digit, slightly non-orthonormal
    # rotations (|RᵀR − I| up to 8e-7) that moves the means by 4e-7 (t) and 3e-5 (r) relative.
    assert ours.t_err_percent == pytest.approx(ref_t, rel=1e-5)
    assert ours.r_err_deg_per_m == pytest.approx(ref_r, rel=1e-4)
    # ORB-SLAM2's paper reports 0.70 % and 0.25 deg/100 m for stereo KITTI 00.
    assert ours.t_err_percent == pytest.approx(0.70, abs=0.01)
    assert 100 * ours.r_err_deg_per_m == pytest.approx(0.25, abs=0.01)
    assert sum(v["n_segments"] for v in ours.per_length.values()) == ours.n_segments > 3000


def test_segment_errors_skip_gaps_and_short_runs():
    gt = _trajectory(400)
    est = _noisy(gt, sigma_t=0.0, sigma_r=0.0005)
    assert path_lengths(gt)[-1] == pytest.approx(399, rel=1e-9)
    full = segment_errors(gt, est)
    has = np.ones(400, dtype=bool)
    has[0] = False  # every segment starting at frame 0 is skipped
    gapped = segment_errors(gt, est, has)
    assert gapped.n_segments == full.n_segments - 3  # the 100, 200 and 300 m segments from 0
    short = segment_errors(gt[:50], est[:50])
    assert short.n_segments == 0 and math.isnan(short.t_err_percent)
