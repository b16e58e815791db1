"""Matplotlib drawing shared by the run logger and the paper figures, made deterministic.

The same data must give byte-identical PNGs: a fixed bundled font (DejaVu Sans ships with
matplotlib, so no system font lookup), no ``Software``/date metadata, fixed DPI and size,
and no hash salt that changes between processes.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from slamperf.atomic import atomic_path  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

STYLE: dict[RcKeyType, Any] = {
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
    matrix: Sequence[Sequence[float]] | np.ndarray,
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


def split_figures(matrices: Mapping[str, Sequence[Sequence[float]]]) -> dict[str, Figure]:
    """One figure per split from ``{split}.{head}.{kind}`` matrices, for a run's ``log_figure``.

    Rows: heads in name order; columns: ``confusion`` (counts), ``aggregated_probs``.
    """
    by_split: dict[str, dict[tuple[str, str], Sequence[Sequence[float]]]] = {}
    for name, matrix in matrices.items():
        split, head, kind = name.split(".", 2)
        by_split.setdefault(split, {})[(head, kind)] = matrix
    figures = {}
    for split, cells in sorted(by_split.items()):
        heads = sorted({head for head, _ in cells})
        kinds = sorted({kind for _, kind in cells}, key=lambda k: k != "confusion")
        fig = new_figure(3.4 * len(kinds), 3.0 * len(heads))
        axes = np.atleast_2d(fig.subplots(len(heads), len(kinds), squeeze=False))
        for (row, head), (col, kind) in itertools.product(enumerate(heads), enumerate(kinds)):
            ax = axes[row, col]
            if (head, kind) not in cells:
                ax.set_axis_off()
                continue
            fmt = ".0f" if kind == "confusion" else ".2f"
            draw_matrix(ax, cells[(head, kind)], f"{split}.{head}.{kind}", fmt=fmt)
        figures[split] = fig
    return figures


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
