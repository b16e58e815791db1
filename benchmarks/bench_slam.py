"""SLAM speed and accuracy: frames/s of each backend, container overhead, hard-frame errors.

For each native backend (orbslam3, kiss-icp) on synthetic demo sequences: frames/s end to
end (child process start-up and vocabulary loading included) and of the processing loop
alone (orbslam3 unpaced: as fast as it goes), against KITTI's 10 Hz (target: >= 10
frames/s). When podman's socket and the project image are there (and not
``--no-containers``), the same runs inside the container give the overhead per run
(seconds, and the wall-time ratio to the native run measured in this process). With ground
truth, the per-frame errors of the relative pose to the next frame (translation m,
rotation deg); with ``conditions.csv``, per sequence, the median error on hard frames over
that on clean frames for each condition family of the backend's sensor (hard: any of the
family's conditions at strength >= 0.5; clean: all of them 0), and per condition (its
frames at >= 0.5 over frames with no condition at all), so a family ratio is never read
without the conditions behind it.

A-LOAM (``--backends kiss-icp loam``) runs in its image with podman, fed in lock step: its
frames/s are scans/s of the lock-step loop, independent of any pacing. ORB-SLAM2
(``--backends orbslam2 orbslam3``) runs in its image with podman, unpaced, with the same
vocabulary as orbslam3 (built from the sequence).

    python benchmarks/bench_slam.py [--sequence ROOT/sequences/XX ...] [--frames 400]
        [--backends orbslam2 orbslam3 kiss-icp loam] [--name slam]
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
from slamperf.slam.backends.base import PROJECT_IMAGE as DEFAULT_IMAGE  # noqa: E402
from slamperf.slam.contract import read_estimate  # noqa: E402
from slamperf.slam.run import run_slam  # noqa: E402
from slamperf.slam.runtimes import Runtime  # noqa: E402
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors  # noqa: E402

CAMERA_CONDITIONS = (
    "texture_poor", "fog", "low_light", "over_exposure", "under_exposure", "motion_blur",
    "sensor_noise", "fast_rotation", "moving_objects",
)  # fmt: skip
LIDAR_CONDITIONS = ("lidar_corridor", "lidar_open_field", "fast_rotation", "moving_objects")
#: Condition families per backend: name -> the conditions whose frames count as hard.
FAMILIES = {
    "orbslam2": {"camera": CAMERA_CONDITIONS},
    "orbslam3": {"camera": CAMERA_CONDITIONS},
    "kiss-icp": {"lidar": LIDAR_CONDITIONS, "lidar_world": LIDAR_CONDITIONS[:2]},
    "loam": {"lidar": LIDAR_CONDITIONS, "lidar_world": LIDAR_CONDITIONS[:2]},
}
NATIVE = ("orbslam3", "kiss-icp")


def _ratio(err: np.ndarray, hard: np.ndarray, clean: np.ndarray) -> float | None:
    if hard.any() and clean.any():
        return round(float(np.median(err[hard]) / np.median(err[clean])), 2)
    return None


def hard_clean(
    trans: np.ndarray, rot: np.ndarray, table: pd.DataFrame, families: dict[str, tuple[str, ...]]
) -> dict[str, Any]:
    """Hard/clean median ratios per family and per condition (rows of ``table`` match the
    error pairs)."""
    figures: dict[str, Any] = {}
    for family, conditions in families.items():
        strength = table[[c for c in conditions if c in table]].max(axis=1).to_numpy()
        hard, clean = strength >= 0.5, strength == 0
        figures[f"{family}.hard_frames"] = int(hard.sum())
        figures[f"{family}.clean_frames"] = int(clean.sum())
        figures[f"{family}.t_err_median_hard_over_clean"] = _ratio(trans, hard, clean)
        figures[f"{family}.r_err_median_hard_over_clean"] = _ratio(rot, hard, clean)
    calm = (table.to_numpy() == 0).all(axis=1)
    for condition in sorted({c for cs in families.values() for c in cs} & set(table)):
        hard = table[condition].to_numpy() >= 0.5
        if hard.any():
            figures[f"{condition}.frames"] = int(hard.sum())
            figures[f"{condition}.t_err_median_over_calm"] = _ratio(trans, hard, calm)
            figures[f"{condition}.r_err_median_over_calm"] = _ratio(rot, hard, calm)
    return figures


def accuracy(
    out: Path, seq: kitti.KittiSequence, families: dict[str, tuple[str, ...]]
) -> dict[str, Any]:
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
        "frames_lost": int(len(seq) - has.sum()),
        "t_err_median_m": float(np.median(trans)),
        "t_err_mean_m": float(trans.mean()),
        "t_err_p95_m": float(np.percentile(trans, 95)),
        "r_err_median_deg": float(np.median(rot)),
        "r_err_p95_deg": float(np.percentile(rot, 95)),
    }
    cond_path = seq.path / "conditions.csv"
    if cond_path.exists():
        table = pd.read_csv(cond_path).set_index("frame").loc[frames]
        figures.update(hard_clean(trans, rot, table, families))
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


def bench_sequence(
    seq_dir: Path, tmp: Path, with_containers: bool, label: str, backends: list[str]
) -> dict[str, Any]:
    """Figures of ``backends`` on one sequence, keys prefixed with ``label``.

    The native backends run natively (and, with containers, in the project image too); a
    container-only backend (orbslam2, loam) runs in its own image with podman.
    """
    seq = kitti.open_sequence(seq_dir)
    options_of: dict[str, dict[str, Any]] = {b: {} for b in backends}
    orbslams = [b for b in ("orbslam2", "orbslam3") if b in backends]
    if orbslams:
        images = [kitti.load_image(p) for p in seq.image_0[:: max(1, len(seq) // 100)]]
        voc = tmp / f"voc-{label}.txt"
        build_vocabulary(orb_descriptors(images), voc)
        os.chmod(voc, 0o644)
        for backend in orbslams:
            options_of[backend] = {"vocabulary": str(voc), "pace": False}
    figures: dict[str, Any] = {f"{label}.frames": len(seq)}
    for backend in backends:
        options = options_of[backend]
        native_runtime = Runtime.NATIVE if backend in NATIVE else Runtime.PODMAN
        out = tmp / f"{label}-{backend}-{native_runtime.value}"
        # min_coverage 0: a system that loses track for good is measured, not refused
        native = run_slam(
            backend, seq_dir, out, runtime=native_runtime, options=options, min_coverage=0.0
        )
        figures[f"{label}.{backend}.frames_per_s"] = native["frames_per_s"]
        figures[f"{label}.{backend}.processing_frames_per_s"] = native["processing_frames_per_s"]
        for key, value in accuracy(out, seq, FAMILIES[backend]).items():
            figures[f"{label}.{backend}.{key}"] = value
        if with_containers and backend in NATIVE:
            inside = run_slam(
                backend, seq_dir, tmp / f"{label}-{backend}-podman", runtime=Runtime.PODMAN,
                options=options,
            )  # fmt: skip
            figures[f"{label}.{backend}.podman_frames_per_s"] = inside["frames_per_s"]
            figures[f"{label}.{backend}.podman_overhead_s"] = round(
                inside["wall_s"] - native["wall_s"], 3
            )
            figures[f"{label}.{backend}.podman_wall_ratio"] = round(
                inside["wall_s"] / native["wall_s"], 3
            )
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sequence", type=Path, nargs="+", help="default: a fresh `slamperf synth` demo"
    )
    parser.add_argument("--frames", type=int, default=400, help="frames of the synthetic sequence")
    parser.add_argument("--no-containers", action="store_true", help="native runs only")
    parser.add_argument(
        "--backends", nargs="+", default=list(NATIVE), choices=sorted(FAMILIES),
        help="default: orbslam3 kiss-icp; orbslam2 and loam run in their images (make images)",
    )  # fmt: skip
    parser.add_argument("--name", default="slam", help="results/bench/NAME.json (default slam)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq_dirs = args.sequence
        if seq_dirs is None:
            synth = ["synth", "--out", str(tmp / "data"), "--sequences", "1"]
            slamperf_main([*synth, "--frames", str(args.frames), "--no-progress"])
            seq_dirs = [tmp / "data" / "sequences" / "00"]
        with_containers = not args.no_containers and containers_ready()
        figures: dict[str, Any] = {}
        for seq_dir in seq_dirs:
            figures.update(
                bench_sequence(seq_dir, tmp, with_containers, seq_dir.name, args.backends)
            )
        figures["load_average_1min"] = os.getloadavg()[0]
    write_result(args.name, figures)


if __name__ == "__main__":
    main()
