"""The SLAM run contract: per-frame states, alignment of estimates to frames, output files.

A finished run directory holds ``trajectory.txt`` (13-column KITTI: frame index, then the 3x4
camera-0 pose; only frames with an estimate, in frame order), ``status.csv`` (one row per input
frame: ``frame,timestamp,state,has_pose``), ``run.json`` and ``log.txt``. Backends never fill in
or shift frames: whatever a system outputs is matched to frame indices by timestamp or by index,
and every frame without an estimate is marked.
"""

from __future__ import annotations

import csv
import enum
import io
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slamperf import kitti
from slamperf.atomic import write_text
from slamperf.errors import SlamError

TRAJECTORY = "trajectory.txt"
STATUS = "status.csv"
RUN_JSON = "run.json"
LOG = "log.txt"
STATUS_COLUMNS = ("frame", "timestamp", "state", "has_pose")


class FrameState(enum.Enum):
    """What the system did at one input frame."""

    TRACKED = "tracked"
    LOST = "lost"
    REINITIALISED = "reinitialised"


@dataclass(frozen=True)
class Estimate:
    """A backend's result, aligned to the sequence.

    ``frames``: (M,) int64 strictly increasing frame indices that have a pose;
    ``poses``: (M, 4, 4) float64, camera 0 at that frame in the camera-0 frame of the
    trajectory's origin, metres; ``states``: one :class:`FrameState` per input frame (N).
    """

    frames: np.ndarray
    poses: np.ndarray
    states: tuple[FrameState, ...]

    def __post_init__(self) -> None:
        n = len(self.states)
        if self.poses.shape != (len(self.frames), 4, 4):
            raise SlamError(
                f"estimate: {len(self.frames)} frames but poses of shape {self.poses.shape}"
            )
        if len(self.frames) and (
            self.frames[0] < 0 or self.frames[-1] >= n or np.any(np.diff(self.frames) <= 0)
        ):
            raise SlamError(f"estimate: frame indices must be increasing within 0..{n - 1}")

    @property
    def has_pose(self) -> np.ndarray:
        """(N,) bool, True where the frame has an estimate."""
        mask = np.zeros(len(self.states), dtype=bool)
        mask[self.frames] = True
        return mask


def states_from_mask(has_pose: np.ndarray) -> tuple[FrameState, ...]:
    """States for a system that reports only which frames it estimated.

    A frame without a pose is lost; an estimated frame after lost frames that follow an
    earlier estimate is where the system re-initialised (leading lost frames are the wait
    for the first initialisation).
    """
    states = []
    for i, ok in enumerate(has_pose):
        if not ok:
            states.append(FrameState.LOST)
        elif i > 0 and not has_pose[i - 1] and has_pose[:i].any():
            states.append(FrameState.REINITIALISED)
        else:
            states.append(FrameState.TRACKED)
    return tuple(states)


def align_by_timestamp(
    stamps: np.ndarray,
    poses: np.ndarray,
    times: np.ndarray,
    source: str,
    tolerance: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match estimates with timestamps ``stamps`` (M,) s to sequence ``times`` (N,) s.

    ``tolerance`` defaults to a quarter of the smallest frame interval. An estimate that matches
    no frame, or a second estimate for the same frame, is an error naming ``source`` and the row.
    Returns (frames (M,) int64, poses (M, 4, 4)).
    """
    times = np.asarray(times, dtype=np.float64)
    if tolerance is None:
        tolerance = 0.25 * float(np.min(np.diff(times))) if len(times) > 1 else 1e-3
    idx = np.clip(np.searchsorted(times, stamps), 1, max(len(times) - 1, 1))
    lower = np.maximum(idx - 1, 0)
    nearest = np.where(np.abs(times[lower] - stamps) <= np.abs(times[idx] - stamps), lower, idx)
    if len(times) == 1:
        nearest = np.zeros(len(stamps), dtype=np.int64)
    off = np.abs(times[nearest] - stamps)
    bad = np.flatnonzero(off > tolerance)
    if len(bad):
        r = int(bad[0])
        raise SlamError(
            f"{source}: row {r + 1}: timestamp {stamps[r]:.6f} s matches no frame of the sequence "
            f"(nearest {times[nearest[r]]:.6f} s, tolerance {tolerance:.6f} s)"
        )
    order = np.argsort(nearest, kind="stable")
    frames, poses = nearest[order].astype(np.int64), poses[order]
    dup = np.flatnonzero(np.diff(frames) == 0)
    if len(dup):
        raise SlamError(
            f"{source}: two estimates for frame {frames[dup[0]]} (timestamps too close)"
        )
    return frames, poses


def check_coverage(estimate: Estimate, min_coverage: float, source: str) -> None:
    """Refuse a trajectory that does not cover the sequence: too few frames with a pose."""
    n = len(estimate.states)
    covered = len(estimate.frames) / n if n else 0.0
    if covered < min_coverage:
        raise SlamError(
            f"{source}: trajectory covers {len(estimate.frames)} of {n} frames ({covered:.0%}), "
            f"expected at least {min_coverage:.0%}"
        )


def write_run(
    outdir: Path, estimate: Estimate, times: np.ndarray, run_info: Mapping[str, Any]
) -> None:
    """Write ``trajectory.txt``, ``status.csv`` and ``run.json`` into ``outdir`` (a temp dir)."""
    if len(times) != len(estimate.states):
        raise SlamError(f"{outdir}: {len(estimate.states)} states for {len(times)} frames")
    if len(estimate.frames):
        kitti.write_poses(outdir / TRAJECTORY, estimate.poses, frames=estimate.frames)
    else:
        write_text(outdir / TRAJECTORY, "")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(STATUS_COLUMNS)
    for i, (t, state, has) in enumerate(
        zip(times, estimate.states, estimate.has_pose, strict=True)
    ):
        writer.writerow([i, repr(float(t)), state.value, int(has)])
    write_text(outdir / STATUS, buf.getvalue())
    write_text(outdir / RUN_JSON, json.dumps(dict(run_info), indent=2, sort_keys=True) + "\n")


_TRUE = frozenset({"1", "true", "True"})
_FALSE = frozenset({"0", "false", "False"})


@dataclass(frozen=True)
class RunStatus:
    """Per-frame status of one run (``status.csv``); all arrays (N,), N = input frames.

    ``frames`` int64 (0..N-1), ``timestamps`` float64 seconds, ``states`` object array of
    :class:`FrameState`, ``has_pose`` bool (the frame has a row in ``trajectory.txt``).
    """

    path: Path
    frames: np.ndarray
    timestamps: np.ndarray
    states: np.ndarray
    has_pose: np.ndarray

    @property
    def lost(self) -> np.ndarray:
        """(N,) bool: frames the system reported as lost."""
        return np.array([s is FrameState.LOST for s in self.states], dtype=bool)

    @property
    def reinitialised(self) -> np.ndarray:
        """(N,) bool: frames on which a new map (a new world frame) was started."""
        return np.array([s is FrameState.REINITIALISED for s in self.states], dtype=bool)


def read_status(path: str | Path) -> RunStatus:
    """Parse and validate ``status.csv`` (the one reader; labelling uses it too).

    Raises :class:`SlamError` naming file, line and field. ``has_pose`` is written 0/1;
    true/false are read as well.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise SlamError(f"{path}: cannot read status file: {err}") from err
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0]) != STATUS_COLUMNS:
        got = ",".join(rows[0]) if rows else "(empty file)"
        raise SlamError(f"{path}:1: header {got!r}, expected {','.join(STATUS_COLUMNS)!r}")
    frames, stamps, states, has = [], [], [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(STATUS_COLUMNS):
            raise SlamError(f"{path}:{line}: {len(row)} fields, expected {len(STATUS_COLUMNS)}")
        frame, stamp, state, flag = (c.strip() for c in row)
        try:
            frames.append(int(frame))
            stamps.append(float(stamp))
        except ValueError:
            raise SlamError(
                f"{path}:{line}: frame {frame!r} / timestamp {stamp!r}: expected an integer "
                "and a number"
            ) from None
        try:
            states.append(FrameState(state))
        except ValueError:
            allowed = "|".join(s.value for s in FrameState)
            raise SlamError(f"{path}:{line}: state {state!r}, expected {allowed}") from None
        if flag not in _TRUE | _FALSE:
            raise SlamError(f"{path}:{line}: has_pose {flag!r}, expected 0/1 or true/false")
        has.append(flag in _TRUE)
    if not frames:
        raise SlamError(f"{path}: no rows after the header")
    frame_arr = np.asarray(frames, dtype=np.int64)
    bad = np.flatnonzero(frame_arr != np.arange(len(frame_arr), dtype=np.int64))
    if len(bad):
        i = int(bad[0])
        raise SlamError(
            f"{path}:{i + 2}: frame {frame_arr[i]}, expected {i} (one row per input frame, "
            "in order)"
        )
    return RunStatus(
        path=path,
        frames=frame_arr,
        timestamps=np.asarray(stamps, dtype=np.float64),
        states=np.asarray(states, dtype=object),
        has_pose=np.asarray(has, dtype=bool),
    )


def read_run_info(path: str | Path) -> dict[str, Any]:
    """A run's ``run.json`` (what :func:`write_run` wrote): one JSON object."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise SlamError(f"{path}: cannot read run.json: {err}") from err
    if not isinstance(data, dict):
        raise SlamError(f"{path}: run.json must hold a JSON object, got {type(data).__name__}")
    return data


def read_estimate(outdir: Path) -> Estimate:
    """Read a run directory's trajectory and status back and check they agree."""
    status = read_status(outdir / STATUS)
    states, has = tuple(status.states), status.has_pose
    traj = outdir / TRAJECTORY
    if traj.exists() and traj.stat().st_size == 0:
        frames, poses = np.zeros(0, np.int64), np.zeros((0, 4, 4))
    else:
        frames, poses = kitti.read_indexed_poses(traj)
    estimate = Estimate(frames, poses, states)
    if not np.array_equal(estimate.has_pose, has):
        raise SlamError(f"{outdir}: frames in {TRAJECTORY} differ from has_pose in {STATUS}")
    return estimate


def log_tail(path: Path, lines: int = 20) -> str:
    """Last ``lines`` lines of a log, for error messages."""
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no log)"
    tail = text.splitlines()[-lines:]
    return "\n".join(tail) if tail else "(log is empty)"
