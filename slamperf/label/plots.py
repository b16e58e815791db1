"""Figures of one label set: error over frames per sequence with class edges, and histograms.

Both as PNG and PDF (matplotlib, Agg). Errors are drawn on log axes because RPE spans
orders of magnitude (KITTI: 1 mm … 0.3 m per frame); the class edges are the training-only
edges of the sidecar (for loso, those of the fold that holds the sequence out).

The error line breaks where frames have no label (a frame of the pair has no SLAM pose:
lost, or before initialisation), and those frames are shaded grey, so a gap never reads as
data. Where the sequence folder has a ``conditions.csv`` (synthetic sequences: one strength
in [0, 1] per frame and condition, :mod:`slamperf.synth.conditions`), the frames where a
condition is on are shaded in its colour, so a reader sees why the error rises there.
KITTI sequences have no such file and get no condition shading.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from slamperf.atomic import atomic_path  # noqa: E402
from slamperf.errors import LabelError  # noqa: E402

PANELS = (("rpe_t", "translational RPE (m)"), ("rpe_r", "rotational RPE (deg)"))
FORMATS = ("png", "pdf")
CONDITIONS_FILE = "conditions.csv"
#: A condition counts as on at a frame from this strength up (strengths ramp in and out).
CONDITION_ON = 0.05
UNLABELLED = "no label (SLAM pose missing)"


def _edges_for(sidecar: dict[str, Any], sequence: str, component: str) -> list[float]:
    folds = sidecar["split"]["folds"]
    fold = next(
        (f for f in folds if sequence in f["held_out"] and f["index"] is not None), folds[0]
    )
    return fold["edges"][component]["edges"]


def save_figure(fig: plt.Figure, stem: Path) -> list[Path]:
    """``fig`` as ``stem.png`` and ``stem.pdf`` (atomic), then closed."""
    written = []
    for fmt in FORMATS:
        target = stem.with_name(f"{stem.name}.{fmt}")
        with atomic_path(target) as tmp:
            fig.savefig(tmp, format=fmt, dpi=120, bbox_inches="tight")
        written.append(target)
    plt.close(fig)
    return written


def positive(values: np.ndarray) -> np.ndarray:
    """Zeros (a perfect estimate) cannot sit on a log axis; lift them to the smallest positive."""
    pos = values[values > 0]
    floor = pos.min() if len(pos) else 1e-9
    return np.maximum(values, floor)


def with_gaps(frames: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) to plot: a NaN between two labelled frames that are not neighbours.

    ``frames`` (N,) int ascending, ``values`` (N,); matplotlib breaks a line at NaN.
    """
    frames = np.asarray(frames, dtype=float)
    values = np.asarray(values, dtype=float)
    breaks = np.flatnonzero(np.diff(frames) > 1) + 1
    return np.insert(frames, breaks, np.nan), np.insert(values, breaks, np.nan)


def spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True in ``mask`` (N,) as (first, last) indices, inclusive."""
    padded = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def read_conditions(seq_dir: Path) -> pd.DataFrame | None:
    """``conditions.csv`` of a sequence folder (frame + one strength column each), or None."""
    path = Path(seq_dir) / CONDITIONS_FILE
    if not path.is_file():
        return None
    try:
        frame = pd.read_csv(path)
    except (OSError, ValueError) as err:
        raise LabelError(f"{path}: cannot read the sequence's conditions: {err}") from err
    if "frame" not in frame.columns:
        raise LabelError(f"{path}: no column 'frame'; expected frame + one column per condition")
    return frame


def _sequence_context(
    sidecar: dict[str, Any], seq: str, labelled: np.ndarray
) -> tuple[int, pd.DataFrame | None]:
    """(frame count, conditions or None) of a sequence from the sidecar's root and runs."""
    run = (sidecar.get("runs") or {}).get(seq) or {}
    count = int(run.get("frames") or (labelled.max() + 1 if len(labelled) else 0))
    root = sidecar.get("root")
    conditions = read_conditions(Path(root) / "sequences" / seq) if root else None
    return count, conditions


def shade_conditions(
    ax: plt.Axes, conditions: pd.DataFrame | None, colours: dict[str, Any], legend: dict[str, Any]
) -> None:
    """Shade the frames where each condition is on, one colour per condition across panels.

    ``colours`` and ``legend`` are shared by every panel of a figure (filled in here), so a
    condition keeps its colour and gets one legend entry.
    """
    if conditions is None:
        return
    at = conditions["frame"].to_numpy(np.int64)
    for name in conditions.columns.drop("frame"):
        strength = conditions[name].to_numpy(dtype=float)
        if not (strength >= CONDITION_ON).any():
            continue
        colour = colours.setdefault(name, plt.cm.tab10(len(colours) % 10))
        for first, last in spans(strength >= CONDITION_ON):
            legend[name] = ax.axvspan(at[first] - 0.5, at[last] + 0.5, color=colour, alpha=0.2,
                                      lw=0, zorder=0)  # fmt: skip


def errors_figure(table: pd.DataFrame, sidecar: dict[str, Any]) -> plt.Figure:
    """One row per sequence, translational and rotational error per frame; see the module."""
    sequences = sorted(table["sequence"].astype(str).unique())
    fig, axes = plt.subplots(
        len(sequences),
        2,
        figsize=(12, 2.4 * len(sequences) + 1.0),
        squeeze=False,
        layout="constrained",
    )
    colours: dict[str, Any] = {}
    legend: dict[str, Any] = {}
    for row, seq in enumerate(sequences):
        part = table[table["sequence"].astype(str) == seq].sort_values("frame")
        frames = part["frame"].to_numpy(np.int64)
        count, conditions = _sequence_context(sidecar, seq, frames)
        unlabelled = np.ones(max(count, int(frames.max()) + 1 if len(frames) else 0), bool)
        unlabelled[frames] = False
        for col, (component, label) in enumerate(PANELS):
            ax = axes[row, col]
            shade_conditions(ax, conditions, colours, legend)
            for first, last in spans(unlabelled):
                legend[UNLABELLED] = ax.axvspan(first - 0.5, last + 0.5, facecolor="none",
                                                edgecolor="grey", hatch="////", lw=0,
                                                zorder=1)  # fmt: skip
            x, y = with_gaps(frames, positive(part[component].to_numpy(dtype=float)))
            ax.plot(x, y, lw=0.7, color="black", zorder=2)
            for edge in _edges_for(sidecar, seq, component):
                if edge > 0:
                    ax.axhline(edge, color="crimson", ls="--", lw=0.8, zorder=3)
            ax.set_yscale("log")
            ax.set_xlim(-0.5, len(unlabelled) - 0.5)
            lost = int(unlabelled.sum())
            ax.set_title(f"sequence {seq}: {label} ({lost} frames unlabelled)", fontsize=9)
            if row == len(sequences) - 1:
                ax.set_xlabel("frame")
    fig.suptitle("per-frame RPE with class edges (training split only, dashed red)")
    if legend:  # conditions in colour order, the unlabelled frames last
        legend = {k: legend[k] for k in sorted(legend, key=lambda k: k == UNLABELLED)}
        fig.legend(legend.values(), legend.keys(), loc="outside lower center",
                   ncol=min(len(legend), 6), fontsize=7, frameon=False)  # fmt: skip
    return fig


def plot_errors_over_time(table: pd.DataFrame, sidecar: dict[str, Any], stem: Path) -> list[Path]:
    """:func:`errors_figure` as ``stem.png`` and ``stem.pdf``."""
    return save_figure(errors_figure(table, sidecar), stem)


def plot_histograms(table: pd.DataFrame, sidecar: dict[str, Any], stem: Path) -> list[Path]:
    """Histogram per component and split part on log-spaced bins, log counts, edges dashed."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
    splits = table["split"].astype(str)
    loso = sidecar["split"]["config"]["split"]["kind"] == "loso"
    for ax, (component, label) in zip(axes, PANELS, strict=True):
        values = positive(table[component].to_numpy(dtype=np.float64))
        bins = np.geomspace(values.min(), values.max() * 1.0001, 60)
        for name in sorted(splits.unique()):
            label_of = f"fold {name} (held out)" if loso else f"split {name}"
            ax.hist(values[splits == name], bins=bins, histtype="step", label=label_of)
        first = sidecar["split"]["folds"][0]
        for edge in first["edges"][component]["edges"]:
            if edge > 0:
                ax.axvline(edge, color="crimson", ls="--", lw=0.8, zorder=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("frames")
        ax.set_title("class edges dashed" + (" (fold 0)" if loso else ""), fontsize=9)
        ax.legend(fontsize=7)
    return save_figure(fig, stem)


def plot_label_set(
    table: pd.DataFrame, sidecar: dict[str, Any], out_dir: Path, name: str
) -> list[Path]:
    """Write ``NAME_errors.{png,pdf}`` and ``NAME_hist.{png,pdf}`` into ``out_dir``."""
    if table.empty:
        raise LabelError(f"plot {name}: the label table is empty")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return plot_errors_over_time(table, sidecar, out_dir / f"{name}_errors") + plot_histograms(
        table, sidecar, out_dir / f"{name}_hist"
    )
