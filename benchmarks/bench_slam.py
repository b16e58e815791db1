"""SLAM speed and accuracy: frames/s of each backend, container overhead, hard-frame errors.

For each native backend (orbslam3, kiss-icp) on one synthetic demo sequence: frames/s end to
end (child process start-up and vocabulary loading included) and of the processing loop
alone (orbslam3 unpaced: as fast as it goes), against KITTI's 10 Hz (target: >= 10
frames/s). When podman's socket and the project image are there, the same runs inside the container give the overhead per run
(seconds, and the wall-time ratio to the native run measured in this process). With ground
truth, the per-frame errors of the relative pose to the next frame (translation m,
rotation deg); with ``conditions.csv``, the median error on hard frames (any condition of the
backend's sensor at strength >= 0.5) over that on clean frames (all conditions 0).

    python benchmarks/bench_slam.py [--sequence ROOT/sequences/XX] [--frames 150]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from slamperf import kitti  # noqa: E402
from slamperf.cli import main as slamperf_main  # noqa: E402
from slamperf.slam.contract import read_estimate  # noqa: E402
from slamperf.slam.run import DEFAULT_IMAGE, run_slam  # noqa: E402
from slamperf.slam.runtimes import Runtime  # noqa: E402
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors  # noqa: E402

CAMERA_CONDITIONS = (
    "texture_poor", "fog", "low_light", "over_exposure", "under_exposure", "motion_blur",
    "sensor_noise", "fast_rotation", "moving_objects",
)  # fmt: skip
LIDAR_CONDITIONS = ("lidar_corridor", "lidar_open_field", "fast_rotation", "moving_objects")


def accuracy(out: Path, seq: kitti.KittiSequence, conditions: tuple[str, ...]) -> dict[str, Any]:
    """Error statistics of one run; pairs (i, i+1) where both frames have a pose."""
    est = read_estimate(out)
    if seq.poses is None:
        return {}
    has = est.has_pose
    pose_of = dict(zip(est.frames.tolist(), est.poses, strict=True))
    frames = np.array([i for i in range(len(seq) - 1) if has[i] and has[i + 1]])
    est_pairs = np.stack([[pose_of[i], pose_of[i + 1]] for i in frames])
    gt_pairs = np.stack([seq.poses[frames], seq.poses[frames + 1]], axis=1)
    rel_e = np.linalg.inv(est_pairs[:, 0]) @ est_pairs[:, 1]
    rel_g = np.linalg.inv(gt_pairs[:, 0]) @ gt_pairs[:, 1]
    delta = np.linalg.inv(rel_g) @ rel_e
    trans = np.linalg.norm(delta[:, :3, 3], axis=1)
    rot = np.degrees(Rotation.from_matrix(delta[:, :3, :3]).magnitude())
    figures: dict[str, Any] = {
        "frames_with_pose": int(has.sum()),
        "t_err_median_m": float(np.median(trans)),
        "t_err_mean_m": float(trans.mean()),
        "t_err_p95_m": float(np.percentile(trans, 95)),
        "r_err_median_deg": float(np.median(rot)),
        "r_err_p95_deg": float(np.percentile(rot, 95)),
    }
    cond_path = seq.path / "conditions.csv"
    if cond_path.exists():
        table = pd.read_csv(cond_path).set_index("frame").loc[frames]
        strength = table[[c for c in conditions if c in table]].max(axis=1).to_numpy()
        hard, clean = strength >= 0.5, strength == 0
        figures["hard_frames"] = int(hard.sum())
        if hard.any() and clean.any():
            figures["t_err_median_hard_over_clean"] = float(
                np.median(trans[hard]) / np.median(trans[clean])
            )
            figures["r_err_median_hard_over_clean"] = float(
                np.median(rot[hard]) / np.median(rot[clean])
            )
    return figures


def containers_ready() -> bool:
    """True when the docker SDK reaches an engine that has the project image."""
    if not os.environ.get("DOCKER_HOST"):
        return False
    try:
        from slamperf.slam.runtimes import docker_client

        docker_client(Runtime.PODMAN).images.get(DEFAULT_IMAGE)
    except Exception:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", type=Path, help="default: a fresh `slamperf synth` demo")
    parser.add_argument("--frames", type=int, default=150, help="frames of the synthetic sequence")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq_dir = args.sequence
        if seq_dir is None:
            synth = ["synth", "--out", str(tmp / "data"), "--sequences", "1"]
            slamperf_main([*synth, "--frames", str(args.frames), "--no-progress"])
            seq_dir = tmp / "data" / "sequences" / "00"
        seq = kitti.open_sequence(seq_dir)
        images = [kitti.load_image(p) for p in seq.image_0[:: max(1, len(seq) // 100)]]
        voc = tmp / "voc.txt"
        build_vocabulary(orb_descriptors(images), voc)
        os.chmod(voc, 0o644)
        figures: dict[str, Any] = {"frames": len(seq), "width_px": int(images[0].shape[1])}
        with_containers = containers_ready()
        for backend, options, conds in (
            ("orbslam3", {"vocabulary": str(voc), "pace": False}, CAMERA_CONDITIONS),
            ("kiss-icp", {}, LIDAR_CONDITIONS),
        ):
            native = run_slam(backend, seq_dir, tmp / f"{backend}-native", options=options)
            figures[f"{backend}.frames_per_s"] = native["frames_per_s"]
            figures[f"{backend}.processing_frames_per_s"] = native["processing_frames_per_s"]
            for key, value in accuracy(tmp / f"{backend}-native", seq, conds).items():
                figures[f"{backend}.{key}"] = value
            if with_containers:
                inside = run_slam(
                    backend, seq_dir, tmp / f"{backend}-podman", runtime=Runtime.PODMAN,
                    options=options,
                )  # fmt: skip
                figures[f"{backend}.podman_frames_per_s"] = inside["frames_per_s"]
                figures[f"{backend}.podman_overhead_s"] = round(
                    inside["wall_s"] - native["wall_s"], 3
                )
                figures[f"{backend}.podman_wall_ratio"] = round(
                    inside["wall_s"] / native["wall_s"], 3
                )
        figures["load_average_1min"] = os.getloadavg()[0]
    write_result("slam", figures)


if __name__ == "__main__":
    main()
