"""Labelling speed: slamperf.label RPE against evo's RPE on all of KITTI 00–10.

Target (issue 5): labelling the 23,201 frames of KITTI 00–10 takes under 1 s of compute and
is at least 20× faster than evo's ``RPE`` (translation_part + rotation_angle_deg, delta 1,
consecutive pairs) on the same pairs. The real ground truth in ../shared/data/kitti/poses
stands in for both trajectories, the estimate with seeded noise (2 cm, 0.1°); without it,
eleven synthetic drives of the same lengths. Both are timed in this one process, best of
REPEATS, poses already in memory (file parsing is bench_kitti's subject).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
from evo.core import metrics
from evo.core.trajectory import PosePath3D
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from slamperf import kitti  # noqa: E402
from slamperf.label.labelset import LabelConfig, apply_labels  # noqa: E402
from slamperf.label.rpe import FrameErrors, frame_errors  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "poses"
SIZES = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)
REPEATS = 3
TARGET_S = 1.0
TARGET_RATIO = 20.0


def ground_truth() -> tuple[str, list[np.ndarray]]:
    if all((REAL / f"{i:02d}.txt").is_file() for i in range(11)):
        return "real KITTI 00-10 ground truth", [
            kitti.read_poses(REAL / f"{i:02d}.txt") for i in range(11)
        ]
    drives = []
    for i, n in enumerate(SIZES):
        poses = np.tile(np.eye(4), (n, 1, 1))
        yaw = np.cumsum(np.random.default_rng(i).normal(0, 0.01, n))
        poses[:, :3, :3] = Rotation.from_euler("y", yaw[:, None]).as_matrix()
        poses[:, :3, 3] = np.cumsum(np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], 1), axis=0)
        drives.append(poses)
    return "synthetic drives of KITTI 00-10 lengths", drives


def noisy(poses: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = poses.copy()
    turn = Rotation.from_rotvec(rng.normal(0, np.radians(0.1), (len(poses), 3))).as_matrix()
    out[:, :3, :3] = turn @ poses[:, :3, :3]
    out[:, :3, 3] += rng.normal(0, 0.02, (len(poses), 3))
    return out


def rpe_all(gts: list[np.ndarray], ests: list[np.ndarray]) -> list[FrameErrors]:
    """Per-frame RPE of every sequence."""
    labels = []
    for gt, est in zip(gts, ests, strict=True):
        frames = np.arange(len(gt))
        labels.append(frame_errors(frames, gt, frames, est))
    return labels


def label_all(gts: list[np.ndarray], ests: list[np.ndarray]) -> pd.DataFrame:
    """The whole labelling: RPE, then classes, random split and leakage on one table."""
    parts = []
    for i, lab in enumerate(rpe_all(gts, ests)):
        parts.append(
            pd.DataFrame(
                {
                    "sequence": f"{i:02d}",
                    "frame": lab.frames,
                    "rpe_t": lab.rpe_t,
                    "rpe_r": lab.rpe_r,
                }
            )
        )
    table, _ = apply_labels(pd.concat(parts, ignore_index=True), LabelConfig())
    return table


def evo_rpe(refs: list[PosePath3D], ests: list[PosePath3D]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for ref, est in zip(refs, ests, strict=True):
        errs = []
        for relation in (
            metrics.PoseRelation.translation_part,
            metrics.PoseRelation.rotation_angle_deg,
        ):
            rpe = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
            rpe.process_data((ref, est))
            errs.append(rpe.error)
        out.append((errs[0], errs[1]))
    return out


def best(fn, *args):
    times, result = [], None
    for _ in range(REPEATS):
        start = time.perf_counter()
        result = fn(*args)
        times.append(time.perf_counter() - start)
    return min(times), result


def main() -> int:
    source, gts = ground_truth()
    ests = [noisy(gt, 100 + i) for i, gt in enumerate(gts)]
    frames = sum(len(g) for g in gts)
    pairs = sum(len(g) - 1 for g in gts)
    # evo keeps orientations as quaternions; build its trajectories outside the timing.
    evo_refs = [PosePath3D(poses_se3=list(g)) for g in gts]
    evo_ests = [PosePath3D(poses_se3=list(e)) for e in ests]

    t_rpe, labels = best(rpe_all, gts, ests)
    t_label, table = best(label_all, gts, ests)
    t_evo, evo = best(evo_rpe, evo_refs, evo_ests)

    dt = max(float(np.abs(lab.rpe_t - e[0]).max()) for lab, e in zip(labels, evo, strict=True))
    dr = max(float(np.abs(lab.rpe_r - e[1]).max()) for lab, e in zip(labels, evo, strict=True))
    figures = {
        "data": source,
        "frames": frames,
        "pairs": pairs,
        "labelled_rows": len(table),
        "repeats_best_of": REPEATS,
        "slamperf_rpe_s": round(t_rpe, 4),
        "slamperf_full_labelling_s": round(t_label, 4),
        "evo_rpe_s": round(t_evo, 4),
        "speedup_rpe_vs_evo": round(t_evo / t_rpe, 1),
        "speedup_full_labelling_vs_evo": round(t_evo / t_label, 1),
        "max_abs_diff_rpe_t_m": dt,
        "max_abs_diff_rpe_r_deg": dr,
        "target_under_1s": t_label < TARGET_S,
        "target_20x": t_evo / t_label >= TARGET_RATIO,
    }
    write_result("labels", figures)
    ok = figures["target_under_1s"] and figures["target_20x"] and dt < 1e-6 and dr < 1e-6
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
