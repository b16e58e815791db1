"""Read a SLAM run's ``status.csv``: one row per input frame, ``frame,timestamp,state,has_pose``.

The SLAM stage writes it next to ``trajectory.txt`` so that frames a system lost or
re-initialised on are explicit instead of silently filled in; labelling uses it to refuse
pairs that span such frames.
"""

from __future__ import annotations

import csv
import enum
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamperf.errors import LabelError

COLUMNS = ("frame", "timestamp", "state", "has_pose")
_TRUE = {"1", "true", "True"}
_FALSE = {"0", "false", "False"}


class TrackState(enum.Enum):
    """Per-frame tracking state reported by a SLAM backend."""

    TRACKED = "tracked"
    LOST = "lost"
    REINITIALISED = "reinitialised"


@dataclass(frozen=True)
class RunStatus:
    """Per-frame status of one run; all arrays (N,), N = number of input frames.

    ``frames`` int64 (0..N-1), ``timestamps`` float64 seconds, ``states`` object array of
    :class:`TrackState`, ``has_pose`` bool (the frame has a row in ``trajectory.txt``).
    """

    path: Path
    frames: np.ndarray
    timestamps: np.ndarray
    states: np.ndarray
    has_pose: np.ndarray

    @property
    def lost(self) -> np.ndarray:
        """(N,) bool: frames the system reported as lost."""
        return np.array([s is TrackState.LOST for s in self.states], dtype=bool)

    @property
    def reinitialised(self) -> np.ndarray:
        """(N,) bool: frames on which a new map (a new world frame) was started."""
        return np.array([s is TrackState.REINITIALISED for s in self.states], dtype=bool)


def read_status(path: str | Path) -> RunStatus:
    """Parse and validate ``status.csv``; raise :class:`LabelError` naming file, line, field."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise LabelError(f"{path}: cannot read status file: {err}") from err
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0]) != COLUMNS:
        got = ",".join(rows[0]) if rows else "(empty file)"
        raise LabelError(f"{path}:1: header {got!r}, expected {','.join(COLUMNS)!r}")
    frames, stamps, states, has = [], [], [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(COLUMNS):
            raise LabelError(f"{path}:{line}: {len(row)} fields, expected {len(COLUMNS)}")
        frame, stamp, state, flag = (c.strip() for c in row)
        try:
            frames.append(int(frame))
            stamps.append(float(stamp))
        except ValueError:
            raise LabelError(
                f"{path}:{line}: frame {frame!r} / timestamp {stamp!r}: expected an integer and a number"
            ) from None
        try:
            states.append(TrackState(state))
        except ValueError:
            allowed = "|".join(s.value for s in TrackState)
            raise LabelError(f"{path}:{line}: state {state!r}, expected {allowed}") from None
        if flag not in _TRUE | _FALSE:
            raise LabelError(f"{path}:{line}: has_pose {flag!r}, expected 0/1 or true/false")
        has.append(flag in _TRUE)
    if not frames:
        raise LabelError(f"{path}: no rows after the header")
    frame_arr = np.asarray(frames, dtype=np.int64)
    expected = np.arange(len(frame_arr), dtype=np.int64)
    bad = np.flatnonzero(frame_arr != expected)
    if len(bad):
        i = int(bad[0])
        raise LabelError(
            f"{path}:{i + 2}: frame {frame_arr[i]}, expected {i} (one row per input frame, in order)"
        )
    return RunStatus(
        path=path,
        frames=frame_arr,
        timestamps=np.asarray(stamps, dtype=np.float64),
        states=np.asarray(states, dtype=object),
        has_pose=np.asarray(has, dtype=bool),
    )
