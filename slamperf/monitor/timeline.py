"""The timeline figure of one monitor run (PNG + PDF): what SLAM did and what the model said.

Top: the true RPE of the alarm head per frame (the SLAM run against the ground truth; frames
from the bad class up drawn in red, the class's lower edge dashed), SLAM's lost and
re-initialised frames as ticks. Bottom: the predicted expected class (left axis) and the
alarm probability (right axis, the alarm threshold dotted), alarms as bands, frames the
out-of-distribution flag marked as ticks along the bottom. The sequence's
conditions (``conditions.csv``, where a strength is on) are shaded on both.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from slamperf.label.plots import CONDITION_ON, read_conditions, spans  # noqa: E402
from slamperf.monitor.stream import HEADS  # noqa: E402
from slamperf.slam.contract import RunStatus  # noqa: E402
from slamperf.tracking.plots import save_figure  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from slamperf.monitor.monitor import AlarmRule


def _shade(axes: list[Axes], conditions: pd.DataFrame | None) -> None:
    if conditions is None:
        return
    colours = plt.get_cmap("tab10")
    frames = conditions["frame"].to_numpy()
    for n, name in enumerate(c for c in conditions.columns if c != "frame"):
        runs = spans(conditions[name].to_numpy(np.float64) >= CONDITION_ON)
        for r, (a, b) in enumerate(runs):
            for ax in axes:
                label = name if ax is axes[0] and r == 0 else None
                ax.axvspan(frames[a] - 0.5, frames[b] + 0.5, color=colours(n % 10), alpha=0.15,
                           lw=0, label=label)  # fmt: skip


def plot_timeline(
    stream: pd.DataFrame,
    status: RunStatus | None,
    truth: tuple[np.ndarray, np.ndarray] | None,
    seq_dir: Path,
    rule: AlarmRule,
    bad_from: float | None,
    stem: Path,
) -> list[Path]:
    """Draw the run; ``truth`` (frames, RPE) of the alarm head or None; returns the files."""
    head = HEADS[rule.head]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    frames = stream["frame"].to_numpy()
    if truth is not None:
        t_frames, rpe = truth
        top.plot(t_frames, rpe, color="0.3", lw=0.8, label=f"true rpe_{head}")
        if bad_from is not None:
            bad = rpe >= bad_from
            top.scatter(t_frames[bad], rpe[bad], s=8, color="tab:red", zorder=3,
                        label=f"class ≥ {rule.alarm_class}")  # fmt: skip
            top.axhline(bad_from, color="tab:red", ls="--", lw=0.8)
    else:
        top.text(0.5, 0.5, "no ground truth: RPE not known", transform=top.transAxes,
                 ha="center", va="center", color="0.4")  # fmt: skip
    if status is not None:
        for mask, colour, name in ((status.lost, "black", "SLAM lost"),
                                   (status.reinitialised, "tab:orange", "re-initialised")):  # fmt: skip
            hits = np.flatnonzero(mask)
            if len(hits):
                top.plot(hits, np.zeros(len(hits)), "|", color=colour, ms=12,
                         transform=top.get_xaxis_transform(), label=name)  # fmt: skip
    top.set_ylabel(f"rpe_{head}")
    bottom.plot(frames, stream[f"expected_{head}"], color="tab:blue", lw=1.0,
                label=f"expected class ({head})")  # fmt: skip
    bottom.set_ylabel("expected class")
    right = bottom.twinx()
    right.plot(frames, stream["alarm_prob"], color="tab:purple", lw=0.8,
               label=f"P(class ≥ {rule.alarm_class})")  # fmt: skip
    right.axhline(rule.prob, color="tab:purple", ls=":", lw=0.8)
    right.set_ylim(0, 1)
    right.set_ylabel("alarm probability")
    for r, (a, b) in enumerate(spans(stream["alarm"].to_numpy(bool))):
        bottom.axvspan(frames[a] - 0.5, frames[b] + 0.5, color="tab:red", alpha=0.25, lw=0,
                       label="alarm" if r == 0 else None)  # fmt: skip
    flagged = frames[stream["ood_flag"].to_numpy() == 1]
    if len(flagged):
        bottom.plot(flagged, np.zeros(len(flagged)), "|", color="tab:green", ms=10,
                    transform=bottom.get_xaxis_transform(), label="out of distribution")  # fmt: skip
    _shade([top, bottom], read_conditions(seq_dir))
    bottom.set_xlabel("frame")
    for ax in (top, bottom, right):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left" if ax is not right else "upper right", fontsize=7)
    fig.tight_layout()
    files = save_figure(fig, stem)
    plt.close(fig)
    return files
