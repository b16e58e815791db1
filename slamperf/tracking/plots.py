"""Matplotlib drawing shared by the run logger and the paper figures, made deterministic.

The same data must give byte-identical PNGs: a fixed bundled font (DejaVu Sans ships with
matplotlib, so no system font lookup), no ``Software``/date metadata, fixed DPI and size,
and no hash salt that changes between processes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from slamperf.atomic import atomic_path  # noqa: E402

STYLE = {
    "font.family": "DejaVu Sans",
    "font.size": 9,
    "svg.hashsalt": "slamperf",
    "path.simplify": False,
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "pdf.compression": 6,
}
PNG_METADATA = {"Software": None}
PDF_METADATA = {"Creator": None, "Producer": None, "CreationDate": None}


def new_figure(width: float, height: float) -> Figure:
    """A figure (inches) drawn with :data:`STYLE`, independent of the user's matplotlibrc."""
    with plt.rc_context(STYLE):
        return Figure(figsize=(width, height), layout="constrained")


def draw_matrix(
    ax,
    matrix: Sequence[Sequence[float]],
    title: str,
    *,
    fmt: str = ".2f",
    vmax: float | None = None,
) -> None:
    """Heat map of a K×K matrix; rows = true class, columns = predicted class (1-based)."""
    data = np.asarray(matrix, dtype=float)
    k = data.shape[0]
    with plt.rc_context(STYLE):
        image = ax.imshow(data, cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
        ticks = list(range(k))
        ax.set_xticks(ticks, [str(i + 1) for i in ticks])
        ax.set_yticks(ticks, [str(i + 1) for i in ticks])
        ax.set_xlabel("predicted class")
        ax.set_ylabel("true class")
        ax.set_title(title)
        limit = np.nanmax(data) if data.size else 0.0
        for (row, col), value in np.ndenumerate(data):
            colour = "black" if value > 0.6 * (vmax or limit or 1.0) else "white"
            ax.text(col, row, format(value, fmt), ha="center", va="center", color=colour)
        return image


def matrix_figure(matrix: Sequence[Sequence[float]], title: str, *, fmt: str = ".2f") -> Figure:
    """One matrix on its own figure, for ``log_figure`` of a run."""
    fig = new_figure(3.6, 3.2)
    draw_matrix(fig.add_subplot(), matrix, title, fmt=fmt)
    return fig


def save_figure(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf`` atomically with fixed metadata; return both paths."""
    out = []
    with plt.rc_context(STYLE):
        for suffix, metadata in ((".png", PNG_METADATA), (".pdf", PDF_METADATA)):
            target = stem.with_suffix(suffix)
            with atomic_path(target) as tmp:
                fig.savefig(tmp, format=suffix[1:], metadata=metadata)
            out.append(target)
    return out
