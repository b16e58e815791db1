"""Figures of one label set: error over time per sequence with class edges, and histograms.

Both as PNG and PDF (matplotlib, Agg). Errors are drawn on log axes because RPE spans
orders of magnitude (KITTI: 1 mm … 0.3 m per frame); the class edges are the training-only
edges of the sidecar (for loso, those of the fold that holds the sequence out).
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


def _edges_for(sidecar: dict[str, Any], sequence: str, component: str) -> list[float]:
    folds = sidecar["split"]["folds"]
    fold = next(
        (f for f in folds if sequence in f["held_out"] and f["index"] is not None), folds[0]
    )
    return fold["edges"][component]["edges"]


def _save(fig: plt.Figure, stem: Path) -> list[Path]:
    written = []
    for fmt in FORMATS:
        target = stem.with_name(f"{stem.name}.{fmt}")
        with atomic_path(target) as tmp:
            fig.savefig(tmp, format=fmt, dpi=120, bbox_inches="tight")
        written.append(target)
    plt.close(fig)
    return written


def _positive(values: np.ndarray) -> np.ndarray:
    """Zeros (a perfect estimate) cannot sit on a log axis; lift them to the smallest positive."""
    pos = values[values > 0]
    floor = pos.min() if len(pos) else 1e-9
    return np.maximum(values, floor)


def plot_errors_over_time(table: pd.DataFrame, sidecar: dict[str, Any], stem: Path) -> list[Path]:
    """One row per sequence, translational and rotational error against time, edges dashed."""
    sequences = sorted(table["sequence"].astype(str).unique())
    fig, axes = plt.subplots(
        len(sequences),
        2,
        figsize=(12, 2.2 * len(sequences) + 0.6),
        squeeze=False,
        layout="constrained",
    )
    for row, seq in enumerate(sequences):
        part = table[table["sequence"].astype(str) == seq]
        for col, (component, label) in enumerate(PANELS):
            ax = axes[row, col]
            ax.plot(part["timestamp"], _positive(part[component].to_numpy()), lw=0.6)
            for edge in _edges_for(sidecar, seq, component):
                if edge > 0:
                    ax.axhline(edge, color="crimson", ls="--", lw=0.8, zorder=3)
            ax.set_yscale("log")
            ax.set_title(f"sequence {seq}: {label}", fontsize=9)
            if row == len(sequences) - 1:
                ax.set_xlabel("time (s)")
    fig.suptitle("per-frame RPE with class edges (training split only, dashed red)")
    return _save(fig, stem)


def plot_histograms(table: pd.DataFrame, sidecar: dict[str, Any], stem: Path) -> list[Path]:
    """Histogram per component and split part on log-spaced bins, log counts, edges dashed."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), layout="constrained")
    splits = table["split"].astype(str)
    loso = sidecar["split"]["config"]["split"]["kind"] == "loso"
    for ax, (component, label) in zip(axes, PANELS, strict=True):
        values = _positive(table[component].to_numpy(dtype=np.float64))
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
    return _save(fig, stem)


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
