"""KITTI odometry devkit errors: length-normalised drift over 100, 200, …, 800 m segments.

A per-run summary next to the per-frame RPE labels, comparable with published KITTI
numbers. Follows ``evaluate_odometry.cpp`` of the devkit: segment starts every 10 frames;
for each length L the segment ends at the first frame whose ground-truth path length from
the start exceeds L; error pose = (P̂_a⁻¹P̂_b)⁻¹(P_a⁻¹P_b); translation error = ‖t‖ / L,
rotation error = angle / L. Reported as the mean over all segments: translation in percent,
rotation in degrees per metre (the devkit's rad/m × 180/π).

Differences from the devkit, both deliberate: the angle is the stable atan2 form of
:func:`~slamperf.label.rpe.rotation_angle_deg` (the devkit's clipped arccos loses precision
below ~0.1°), and with a trajectory that has gaps, segments whose first or last frame has no
estimate are skipped (the devkit cannot run on such a trajectory at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamperf.label.rpe import pair_errors

LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10


@dataclass(frozen=True)
class SegmentErrors:
    """Devkit summary of one run: means over all segments and per segment length."""

    t_err_percent: float
    r_err_deg_per_m: float
    n_segments: int
    per_length: dict[float, dict[str, float]]

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form (lengths as string keys)."""
        return {
            "t_err_percent": self.t_err_percent,
            "r_err_deg_per_m": self.r_err_deg_per_m,
            "n_segments": self.n_segments,
            "per_length": {f"{k:g}": v for k, v in self.per_length.items()},
        }


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """Cumulative ground-truth path length (N,) in metres along (N, 4, 4) poses."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(steps)))


def segment_errors(
    gt: np.ndarray,
    est: np.ndarray,
    has_estimate: np.ndarray | None = None,
    lengths: tuple[float, ...] = LENGTHS_M,
    step: int = STEP_FRAMES,
) -> SegmentErrors:
    """Devkit errors of ``est`` against ``gt``, both (N, 4, 4) over frames 0..N-1.

    ``has_estimate`` (N,) bool marks frames whose estimate is real (rows of ``est`` where it
    is False are ignored). Runs shorter than 100 m give ``n_segments = 0`` and NaN means.
    """
    n = len(gt)
    ok = np.ones(n, dtype=bool) if has_estimate is None else has_estimate
    dist = path_lengths(gt)
    first_all = np.arange(0, n, step)
    firsts, lasts, seg_len = [], [], []
    for length in lengths:
        last = np.searchsorted(dist, dist[first_all] + length, side="right")
        keep = last < n
        first, last = first_all[keep], last[keep]
        keep = ok[first] & ok[last]
        firsts.append(first[keep])
        lasts.append(last[keep])
        seg_len.append(np.full(int(keep.sum()), length))
    first = np.concatenate(firsts)
    last = np.concatenate(lasts)
    seg = np.concatenate(seg_len)
    # The devkit's error is (P̂_a⁻¹P̂_b)⁻¹(P_a⁻¹P_b), the inverse of the RPE's E; its
    # translation norm differs from E's, so call pair_errors with the roles swapped.
    t_abs, r_abs = pair_errors(est[first], est[last], gt[first], gt[last])
    t_rel = t_abs / seg
    r_rel = r_abs / seg
    per_length = {
        float(length): {
            "t_err_percent": float(100 * t_rel[seg == length].mean())
            if (seg == length).any()
            else float("nan"),
            "r_err_deg_per_m": float(r_rel[seg == length].mean())
            if (seg == length).any()
            else float("nan"),
            "n_segments": int((seg == length).sum()),
        }
        for length in lengths
    }
    if len(seg) == 0:
        return SegmentErrors(float("nan"), float("nan"), 0, per_length)
    return SegmentErrors(float(100 * t_rel.mean()), float(r_rel.mean()), len(seg), per_length)
