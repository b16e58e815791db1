"""Per-frame relative pose error (RPE), vectorised over a whole sequence.

For a step Δ (frames) and ground-truth / estimated camera-0-to-world poses P, P̂ (4×4,
metres):

    E_i = (P_i⁻¹ P_{i+Δ})⁻¹ (P̂_i⁻¹ P̂_{i+Δ})

``rpe_t = ‖t(E_i)‖`` in metres and ``rpe_r`` = the rotation angle of R(E_i) in degrees. This is
evo's ``RPE`` (``translation_part`` / ``rotation_angle_deg``, ``Unit.frames``, consecutive
pairs) computed on all pairs at once instead of one 4×4 product at a time.

The angle uses ``atan2(‖vee(R − Rᵀ)‖ / 2, (tr R − 1) / 2)``: ``arccos((tr R − 1)/2)`` loses
about half the digits near 0 (d(arccos)/dx → ∞ at x = 1), and KITTI's frame-to-frame errors
are mostly below 0.1°, where that costs ~1e-6° of precision; atan2 keeps full precision over
the whole range [0, 180°].

Convention (``Anchor``): by default the label of frame i is the error of the pair (i, i+Δ)
(``Anchor.START``, the design's choice). ``Anchor.END`` gives it to frame i+Δ instead, which
is the causal choice for an online predictor that sees frame i+Δ when the error occurs.

A pair gets no label when any frame i..i+Δ has no estimate (lost, or missing from the
trajectory), or when the system started a new map on a frame in (i, i+Δ]: never the error
of a longer jump, never a pose difference across two unrelated world frames.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slamperf import kitti
from slamperf.errors import KittiFormatError, LabelError, SlamError
from slamperf.slam.contract import RunStatus, read_status


class Anchor(enum.Enum):
    """Which frame of the pair (i, i+Δ) carries the pair's error as its label."""

    START = "start"
    END = "end"


@dataclass(frozen=True)
class FrameErrors:
    """Per-frame RPE labels of one run.

    ``frames`` (M,) int64: the labelled frames (per ``anchor``), strictly increasing;
    ``rpe_t`` (M,) float64 metres; ``rpe_r`` (M,) float64 degrees; ``n_pairs`` = number of
    pairs (i, i+Δ) the ground truth spans, so ``n_pairs - M`` pairs were refused.
    """

    frames: np.ndarray
    rpe_t: np.ndarray
    rpe_r: np.ndarray
    delta: int
    anchor: Anchor
    n_pairs: int

    def summary(self) -> dict[str, Any]:
        """Count and mean/median/max of each component (metres, degrees)."""
        out: dict[str, Any] = {
            "count": len(self.frames),
            "unlabelled": self.n_pairs - len(self.frames),
        }
        for name, values in (("rpe_t", self.rpe_t), ("rpe_r", self.rpe_r)):
            if len(values) == 0:
                out[name] = {"mean": float("nan"), "median": float("nan"), "max": float("nan")}
                continue
            out[name] = {
                "mean": float(np.mean(values)),
                "median": float(np.median(values)),
                "max": float(np.max(values)),
            }
        return out


def se3_inverse(poses: np.ndarray) -> np.ndarray:
    """Rigid inverse of (N, 4, 4) poses: [Rᵀ, −Rᵀt] (as evo's ``se3_inverse``, not ``inv``)."""
    rot_t = np.swapaxes(poses[:, :3, :3], 1, 2)
    out = np.zeros_like(poses)
    out[:, :3, :3] = rot_t
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rot_t, poses[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Angle of the SO(3) log of (N, 3, 3) rotations, degrees in [0, 180], precise near 0."""
    vee = np.stack(
        (
            rot[:, 2, 1] - rot[:, 1, 2],
            rot[:, 0, 2] - rot[:, 2, 0],
            rot[:, 1, 0] - rot[:, 0, 1],
        ),
        axis=1,
    )
    sin = np.linalg.norm(vee, axis=1) / 2.0
    cos = (np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def pair_errors(
    gt_i: np.ndarray, gt_j: np.ndarray, est_i: np.ndarray, est_j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """RPE of pairs of (N, 4, 4) poses → (rpe_t metres, rpe_r degrees), each (N,)."""
    rel_gt = se3_inverse(gt_i) @ gt_j
    rel_est = se3_inverse(est_i) @ est_j
    err = se3_inverse(rel_gt) @ rel_est
    return np.linalg.norm(err[:, :3, 3], axis=1), rotation_angle_deg(err[:, :3, :3])


def _window_any(flags: np.ndarray, start: np.ndarray, stop: np.ndarray) -> np.ndarray:
    """For each k: any(flags[start[k]:stop[k]]), by cumulative sums (O(N), no Python loop)."""
    csum = np.concatenate(([0], np.cumsum(flags, dtype=np.int64)))
    return csum[stop] - csum[start] > 0


def frame_errors(
    gt_frames: np.ndarray,
    gt_poses: np.ndarray,
    est_frames: np.ndarray,
    est_poses: np.ndarray,
    *,
    delta: int = 1,
    anchor: Anchor = Anchor.START,
    usable: np.ndarray | None = None,
    new_map: np.ndarray | None = None,
    where: str = "trajectory",
) -> FrameErrors:
    """Label every pair (f, f+Δ) of frame numbers that both trajectories cover.

    ``gt_frames`` (N,) / ``est_frames`` (M,) strictly increasing int frame numbers with their
    (·, 4, 4) poses; the estimate may miss frames (gaps), never have extra ones. ``usable``
    and ``new_map`` are optional (max_frame+1,) bool masks over frame numbers (from the run
    status): a frame that is not usable counts as having no estimate, and a pair whose
    (i, i+Δ] contains a new-map frame is refused. ``where`` names the input in errors.
    """
    if isinstance(delta, bool) or not isinstance(delta, int | np.integer) or delta < 1:
        raise LabelError(f"{where}: delta = {delta!r}, expected an integer ≥ 1 (frames)")
    delta = int(delta)
    for name, frames, poses in (
        ("ground truth", gt_frames, gt_poses),
        ("estimate", est_frames, est_poses),
    ):
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(frames) != len(poses):
            raise LabelError(
                f"{where}: {name} poses of shape {poses.shape} for {len(frames)} frames, "
                "expected (N, 4, 4)"
            )
        bad = np.flatnonzero(~np.isfinite(poses).all(axis=(1, 2)))
        if len(bad):
            raise LabelError(f"{where}: {name} pose of frame {frames[bad[0]]} is not finite")
    pos = np.searchsorted(gt_frames, est_frames)
    pos = np.minimum(pos, len(gt_frames) - 1)
    extra = np.flatnonzero(gt_frames[pos] != est_frames)
    if len(extra):
        raise LabelError(
            f"{where}: estimate has frame {est_frames[extra[0]]}, which the ground truth "
            f"(frames {gt_frames[0]}..{gt_frames[-1]}, {len(gt_frames)} poses) does not have"
        )
    size = int(gt_frames[-1]) + 1
    if delta >= size:
        raise LabelError(
            f"{where}: delta = {delta} frames, but the ground truth covers {size} frames "
            f"(0..{size - 1}), so no pair (i, i+{delta}) exists; expected delta <= {size - 1}"
        )
    for name, mask in (("usable", usable), ("new_map", new_map)):
        if mask is not None and mask.shape != (size,):
            raise LabelError(
                f"{where}: {name} mask covers {mask.shape[0]} frames, expected {size} "
                f"(frames 0..{size - 1} of the ground truth)"
            )
    has_gt = np.zeros(size, dtype=bool)
    has_gt[gt_frames] = True
    has_est = np.zeros(size, dtype=bool)
    has_est[est_frames] = True
    if usable is not None:
        has_est &= usable
    missing = ~(has_gt & has_est)
    starts = np.arange(max(size - delta, 0))
    ok = ~_window_any(missing, starts, starts + delta + 1)
    if new_map is not None:
        ok &= ~_window_any(new_map, starts + 1, starts + delta + 1)
    n_pairs = int((has_gt[starts] & has_gt[starts + delta]).sum())
    first = starts[ok]
    gt_dense = np.empty((size, 4, 4))
    gt_dense[gt_frames] = gt_poses
    est_dense = np.empty((size, 4, 4))
    est_dense[est_frames] = est_poses
    rpe_t, rpe_r = pair_errors(
        gt_dense[first], gt_dense[first + delta], est_dense[first], est_dense[first + delta]
    )
    labelled = first if anchor is Anchor.START else first + delta
    return FrameErrors(labelled.astype(np.int64), rpe_t, rpe_r, delta, anchor, n_pairs)


def _has_frame_index(path: Path) -> bool:
    """True for a 13-column (frame index first) pose file; kitti.read_indexed_poses hides it."""
    with path.open() as fh:
        return len(fh.readline().split()) == 13


def _read(path: Path, what: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        return kitti.read_indexed_poses(path)
    except KittiFormatError as err:
        raise LabelError(f"{what}: {err}") from err


def align_estimate(
    gt_path: Path,
    gt_frames: np.ndarray,
    est_path: Path,
    est_frames: np.ndarray,
    status: RunStatus | None,
) -> np.ndarray:
    """Frame numbers of the estimate's rows; refuse anything that cannot be aligned exactly.

    A 13-column estimate carries its own frame numbers. A 12-column one is taken as frames
    0..N-1 only when it has as many rows as the ground truth; with a status file its rows
    are the frames marked ``has_pose``, in order. Anything else is an error, never a
    truncation.
    """
    if status is not None:
        if len(status.frames) != len(gt_frames) or not np.array_equal(status.frames, gt_frames):
            raise LabelError(
                f"{status.path}: {len(status.frames)} status rows (frames 0..{len(status.frames) - 1}) "
                f"but ground truth {gt_path} has {len(gt_frames)} frames "
                f"{gt_frames[0]}..{gt_frames[-1]}"
            )
        with_pose = status.frames[status.has_pose]
        if not _has_frame_index(est_path):
            if len(with_pose) != len(est_frames):
                raise LabelError(
                    f"{est_path}: {len(est_frames)} poses without frame indices but "
                    f"{status.path} marks {len(with_pose)} frames has_pose"
                )
            return with_pose
        if not np.array_equal(with_pose, est_frames):
            only_status = np.setdiff1d(with_pose, est_frames)
            only_traj = np.setdiff1d(est_frames, with_pose)
            detail = (
                f"frame {only_status[0]} has_pose in the status but no row in the trajectory"
                if len(only_status)
                else f"frame {only_traj[0]} has a trajectory row but has_pose=0 in the status"
            )
            raise LabelError(f"{status.path}: does not match {est_path}: {detail}")
        return est_frames
    if not _has_frame_index(est_path) and len(est_frames) != len(gt_frames):
        raise LabelError(
            f"{est_path}: {len(est_frames)} poses without frame indices, ground truth {gt_path} "
            f"has {len(gt_frames)}: cannot align them (give a 13-column frame-indexed "
            "trajectory or the run's status.csv)"
        )
    return est_frames


@dataclass(frozen=True)
class AlignedRun:
    """A ground truth and an estimate on one frame axis, with the run's status masks.

    ``gt_frames`` (N,) / ``est_frames`` (M,) frame numbers of the (·, 4, 4) poses;
    ``usable`` / ``new_map`` (N,) bool masks from ``status``, or None without one.
    """

    gt_frames: np.ndarray
    gt_poses: np.ndarray
    est_frames: np.ndarray
    est_poses: np.ndarray
    usable: np.ndarray | None
    new_map: np.ndarray | None
    status: RunStatus | None
    where: str

    def has_estimate(self) -> np.ndarray:
        """(max_frame+1,) bool: frames with a usable estimate."""
        has = np.zeros(int(self.gt_frames[-1]) + 1, dtype=bool)
        has[self.est_frames] = True
        return has if self.usable is None else has & self.usable

    def dense_estimate(self) -> np.ndarray:
        """(max_frame+1, 4, 4) estimate per frame number, identity where there is none."""
        dense = np.tile(np.eye(4), (int(self.gt_frames[-1]) + 1, 1, 1))
        dense[self.est_frames] = self.est_poses
        return dense


def load_run(
    gt_path: str | Path, est_path: str | Path, status_path: str | Path | None = None
) -> AlignedRun:
    """Read and align a trajectory file with a ground-truth file (both KITTI format)."""
    gt_path, est_path = Path(gt_path), Path(est_path)
    gt_frames, gt_poses = _read(gt_path, "ground truth")
    est_frames, est_poses = _read(est_path, "estimate")
    try:
        status = read_status(status_path) if status_path is not None else None
    except SlamError as err:  # the SLAM run's file: a labelling input here
        raise LabelError(str(err)) from err
    est_frames = align_estimate(gt_path, gt_frames, est_path, est_frames, status)
    usable = new_map = None
    if status is not None:
        usable = status.has_pose & ~status.lost
        new_map = status.reinitialised
    return AlignedRun(
        gt_frames, gt_poses, est_frames, est_poses, usable, new_map, status, str(est_path)
    )


def label_run(run: AlignedRun, *, delta: int = 1, anchor: Anchor = Anchor.START) -> FrameErrors:
    """Per-frame RPE labels of an aligned run (see :func:`frame_errors`)."""
    return frame_errors(
        run.gt_frames,
        run.gt_poses,
        run.est_frames,
        run.est_poses,
        delta=delta,
        anchor=anchor,
        usable=run.usable,
        new_map=run.new_map,
        where=run.where,
    )


def label_files(
    gt_path: str | Path,
    est_path: str | Path,
    status_path: str | Path | None = None,
    *,
    delta: int = 1,
    anchor: Anchor = Anchor.START,
) -> FrameErrors:
    """RPE labels of a trajectory file against a ground-truth file (both KITTI format)."""
    return label_run(load_run(gt_path, est_path, status_path), delta=delta, anchor=anchor)
