"""The monitor's per-frame stream ``stream.csv``: its one writer and its one reader.

One row per frame of the replay, written (line-buffered) as soon as both sides have
answered for that frame, so a reader can tail the file while the monitor runs and an
interrupted run keeps every row it wrote. Columns:

``frame, stamp`` (s, the sequence's ``times.txt``), ``p_t_0..p_t_{K-1}, p_r_0..p_r_{K-1}``
(the predictor's class probabilities; empty when it skipped the frame), ``expected_t,
expected_r`` (Σ k·p_k; empty when skipped), ``alarm_prob`` (P(class ≥ alarm class) of the
alarm head; empty when skipped), ``alarm`` (0/1: the decision in force at the frame; a skipped
frame keeps the last one, as a robot acts on the newest answer it has), ``ood``, ``ood_flag``
(the frame's out-of-distribution score and 0/1 whether it is above the model's threshold, as
in ``slamperf predict``'s table; empty when skipped), ``slam_state`` (the
SLAM system's tracking state after the frame as it reported it live, lower case: ``ok``,
``lost``, ... for ORB-SLAM3, ``tracked`` for KISS-ICP, ``pending`` for a backend that runs as a
whole job in its container and reports states only at the end, ``failed`` after the backend
died), ``slam_ms`` (time SLAM spent on the frame), ``latency_ms`` (time of the predictor's
``predict``), ``kept_up`` (1: the predictor was idle when the frame was due and took it; 0:
still busy with an earlier frame, so it skipped this one).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import IO

import numpy as np
import pandas as pd

from slamperf.errors import InferenceError

STREAM = "stream.csv"
HEADS = ("t", "r")


def columns(K: int) -> list[str]:
    """The stream's header for K classes."""
    probs = [f"p_{head}_{k}" for head in HEADS for k in range(K)]
    tail = ["expected_t", "expected_r", "alarm_prob", "alarm", "ood", "ood_flag", "slam_state"]
    return ["frame", "stamp", *probs, *tail, "slam_ms", "latency_ms", "kept_up"]


def _number(value: float | None, fmt: str = "{:.6g}") -> str:
    return (
        ""
        if value is None or (isinstance(value, float) and math.isnan(value))
        else fmt.format(value)
    )


class StreamWriter:
    """Appends rows to ``stream.csv`` line by line (each row on disk when written)."""

    def __init__(self, path: Path, K: int) -> None:
        self.path = path
        self.K = K
        self._fh: IO[str] = path.open("w", buffering=1, newline="")
        self._csv = csv.writer(self._fh, lineterminator="\n")
        self._csv.writerow(columns(K))
        self.rows = 0

    def write(
        self,
        frame: int,
        stamp: float,
        probs: np.ndarray | None,
        alarm_prob: float | None,
        alarm: bool,
        ood: tuple[float, bool] | None,
        slam_state: str,
        slam_ms: float | None,
        latency_ms: float | None,
    ) -> None:
        """One frame; ``probs`` (2, K) and ``ood`` (score, flag), or None when the predictor
        skipped the frame."""
        if probs is None:
            cells = [""] * (2 * self.K + 2)
        else:
            expected = probs @ np.arange(self.K)
            cells = [_number(float(p)) for p in probs.reshape(-1)]
            cells += [_number(float(e)) for e in expected]
        self._csv.writerow(
            [
                frame,
                repr(float(stamp)),
                *cells,
                _number(alarm_prob),
                int(alarm),
                *(("", "") if ood is None else (_number(ood[0]), int(ood[1]))),
                slam_state,
                _number(slam_ms, "{:.3f}"),
                _number(latency_ms, "{:.3f}"),
                int(probs is not None),
            ]
        )
        self.rows += 1

    def close(self) -> None:
        self._fh.close()


def read_stream(path: str | Path) -> pd.DataFrame:
    """The stream as a table (missing cells NaN); refuses a file that is not one."""
    path = Path(path)
    try:
        table = pd.read_csv(path, keep_default_na=False, na_values=[""])
    except (OSError, ValueError) as err:
        raise InferenceError(f"{path}: not a monitor stream: {err}") from err
    probs = [c for c in table.columns if c.startswith("p_t_")]
    if not probs or list(table.columns) != columns(len(probs)):
        raise InferenceError(
            f"{path}: columns {list(table.columns)[:4]}...; expected a monitor stream "
            f"({', '.join(columns(1)[:2])}, p_t_0.., ..., kept_up)"
        )
    table["slam_state"] = table["slam_state"].fillna("").astype(str)
    return table
