"""Contact sheet of a written sequence: left/right images, lidar bird's-eye view, conditions.

Reads the sequence back through :mod:`slamperf.kitti` (so it shows what was written, not
what was meant), picks four frames (the first, and the peaks of the strongest events, or
evenly spaced), and draws one row per frame plus a strip of every condition's strength
over time. Written as PNG and PDF (matplotlib, Agg).
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from slamperf.atomic import atomic_path  # noqa: E402
from slamperf.kitti import load_image, load_velodyne, open_sequence  # noqa: E402

_BEV_RANGE = 40.0  # metres either side of the sensor
PDF_STAMPS = ("Creator", "Producer", "CreationDate")


def _conditions(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0][1:], np.array([[float(x) for x in r[1:]] for r in rows[1:]]).reshape(
        -1, len(rows[0]) - 1
    )


def _pick_frames(table: np.ndarray, n: int, k: int = 4) -> list[int]:
    """Frame 0 plus the frames where the most strongly affected conditions peak."""
    picks = [0]
    for c in np.argsort(-table.max(axis=0)) if len(table) else []:
        if len(picks) >= k or table[:, c].max() <= 0:
            break
        f = int(np.argmax(table[:, c]))
        if all(abs(f - p) > 3 for p in picks):
            picks.append(f)
    for f in np.linspace(0, n - 1, k + 2).astype(int)[1:-1]:
        if len(picks) < k and int(f) not in picks:
            picks.append(int(f))
    return sorted(picks)


def write_preview(seq_dir: Path, out: Path) -> Path:
    """Draw the contact sheet of ``seq_dir`` to ``out`` (PNG) and ``out`` with ``.pdf``."""
    seq = open_sequence(seq_dir)
    names, table = _conditions(Path(seq_dir) / "conditions.csv")
    frames = _pick_frames(table, len(seq))
    fig = plt.figure(figsize=(15, 2.3 * len(frames) + 3.2))
    grid = fig.add_gridspec(
        len(frames) + 1, 3, width_ratios=[3.3, 3.3, 1.0], height_ratios=[1] * len(frames) + [1.6]
    )
    for row, f in enumerate(frames):
        active = [f"{n} {table[f, i]:.2f}" for i, n in enumerate(names) if table[f, i] > 0]
        for col, files in enumerate((seq.image_0, seq.image_1)):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(load_image(files[f]), cmap="gray", vmin=0, vmax=255)
            ax.set_axis_off()
            ax.set_title(
                f"frame {f} image_{col}" + (f" — {', '.join(active)}" if active else ""),
                fontsize=8,
                loc="left",
            )
        ax = fig.add_subplot(grid[row, 2])
        pts = load_velodyne(seq.velodyne[f])
        lim = [-_BEV_RANGE, _BEV_RANGE]
        hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=160, range=[lim, lim])
        # Rows: x (forward) from the top down; columns: y (left) from the left.
        ax.imshow(np.log1p(hist)[::-1, ::-1], cmap="magma", extent=(lim[1], lim[0], lim[0], lim[1]))
        ax.set_title(f"lidar BEV ({len(pts)} pts, x up)", fontsize=8)
        ax.tick_params(labelsize=6)
    ax = fig.add_subplot(grid[len(frames), :])
    ax.imshow(table.T, aspect="auto", cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_xlabel("frame")
    ax.set_title("condition strength per frame", fontsize=9, loc="left")
    for f in frames:
        ax.axvline(f, color="w", lw=0.6, ls=":")
    fig.suptitle(f"{seq_dir}: {len(seq)} frames", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    # no software names or dates stamped into the files
    metadata = {".png": {"Software": None}, ".pdf": dict.fromkeys(PDF_STAMPS)}
    for target in (out, out.with_suffix(".pdf")):
        with atomic_path(target) as tmp:
            fig.savefig(tmp, format=target.suffix[1:], dpi=90, metadata=metadata[target.suffix])
    plt.close(fig)
    return out
