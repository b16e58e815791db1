"""Label noise: how much per-frame labels change when the same SLAM system runs again.

SLAM systems are not deterministic (ORB-SLAM's tracking, mapping and loop-closing threads
race), so repeated runs of one sequence give different per-frame RPE and some frames change
class. No predictor can agree with one run's labels better than a second run agrees with
them: the figures here are that ceiling. ``slamperf label noise`` takes the repeats of one
backend (``slam.repeats`` runs of every sequence, given as ``label build`` takes runs) and
writes:

- ``NOISE.parquet``, one row per frame labelled by at least one repeat: ``sequence, frame,
  labelled`` (how many repeats labelled it), per repeat k ``rpe_t_r{k}``, ``rpe_r_r{k}``,
  ``class_t_r{k}``, ``class_r_r{k}`` (null where repeat k has no label), and the dispersion
  across the repeats that labelled the frame: ``rpe_t_std`` (ddof 1), ``rpe_t_iqr``
  (numpy's linear percentiles), ``rpe_t_min``, ``rpe_t_max`` (same for ``rpe_r``), and
  ``class_t_agreement`` / ``class_r_agreement``, the share of those repeats' pairs that give
  the frame the same class (null with fewer than two labels);
- ``NOISE.json``: per sequence and over all sequences, the mean and maximum of those
  per-frame figures, and for every pair of repeats, on the frames both labelled, the exact
  class agreement, the quadratic-weighted kappa (sklearn's ``cohen_kappa_score``) and
  Spearman's rho of the values (scipy), each with mean, min and max over the pairs.
  Read back by :func:`read_noise`; :func:`noise_ceiling` gives the figures that bound a
  predictor (logged to MLflow with the label set as ``noise.{head}.{figure}``).

Classes use K-quantile edges (:func:`slamperf.label.quantiles.fit_edges`, K =
``labels.classes``) of all repeats' values pooled: no repeat is the reference, and no split
is involved. A deterministic system (KISS-ICP, replay) gives std 0 and agreement 1: reported
as such (``deterministic: true``), not hidden.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats
from sklearn.metrics import cohen_kappa_score

from slamperf.atomic import atomic_path
from slamperf.errors import LabelError
from slamperf.label.labelset import COMPONENTS, LabelConfig
from slamperf.label.plots import (
    PANELS,
    plt,
    positive,
    read_conditions,
    save_figure,
    shade_conditions,
    with_gaps,
)
from slamperf.label.quantiles import ClassEdges, fit_edges
from slamperf.label.table import RunInput, group_repeats, json_ready, label_sequence

NOISE_VERSION = 1
#: per-frame dispersion columns of each component, as ``{component}_{name}``
DISPERSION = ("std", "iqr", "min", "max")


def noise_table_path(out: Path) -> Path:
    """``NOISE.json`` → ``NOISE.parquet`` (the per-frame table beside it)."""
    return Path(out).with_suffix(".parquet")


def _spread(values: list[float]) -> dict[str, Any]:
    """Mean, min and max of per-pair figures (NaN, an undefined figure, left out)."""
    finite = [v for v in values if np.isfinite(v)]
    if not finite:
        return {"mean": None, "min": None, "max": None}
    return {"mean": float(np.mean(finite)), "min": min(finite), "max": max(finite)}


def _frame_summary(values: pd.Series) -> dict[str, Any]:
    finite = values.dropna().to_numpy(dtype=np.float64)
    if not len(finite):
        return {"mean": None, "max": None, "frames": 0}
    return {"mean": float(finite.mean()), "max": float(finite.max()), "frames": len(finite)}


def frame_noise(
    sequence: str, repeats: Sequence[pd.DataFrame], edges: dict[str, ClassEdges]
) -> pd.DataFrame:
    """The per-frame table of one sequence (see the module) from each repeat's labelled rows.

    ``repeats``: one frame of ``frame, rpe_t, rpe_r`` per repeat, as :func:`label_sequence`
    gives them; ``edges``: class edges per component.
    """
    frames = np.unique(np.concatenate([r["frame"].to_numpy(np.int64) for r in repeats]))
    out = pd.DataFrame({"sequence": sequence, "frame": frames})
    present = np.zeros((len(repeats), len(frames)), dtype=bool)
    for k, repeat in enumerate(repeats):
        present[k, np.searchsorted(frames, repeat["frame"].to_numpy(np.int64))] = True
    out["labelled"] = present.sum(axis=0)
    for value_col, class_col in COMPONENTS:
        values = np.full((len(repeats), len(frames)), np.nan)
        for k, repeat in enumerate(repeats):
            at = np.searchsorted(frames, repeat["frame"].to_numpy(np.int64))
            values[k, at] = repeat[value_col].to_numpy(np.float64)
        classes = np.where(present, edges[value_col].assign(np.nan_to_num(values)), -1)
        for k in range(len(repeats)):
            out[f"{value_col}_r{k + 1}"] = values[k]
            out[f"{class_col}_r{k + 1}"] = pd.Series(classes[k], dtype="Int64").mask(~present[k])
        several = out["labelled"].to_numpy() >= 2
        spread = {name: np.full(len(frames), np.nan) for name in DISPERSION}
        agreement = np.full(len(frames), np.nan)
        for i in np.flatnonzero(several):
            v = values[present[:, i], i]
            c = classes[present[:, i], i]
            q1, q3 = np.percentile(v, [25, 75])
            spread["std"][i] = np.std(v, ddof=1)
            spread["iqr"][i] = q3 - q1
            spread["min"][i], spread["max"][i] = v.min(), v.max()
            pairs = list(itertools.combinations(c, 2))
            agreement[i] = sum(a == b for a, b in pairs) / len(pairs)
        for name in DISPERSION:
            out[f"{value_col}_{name}"] = spread[name]
        out[f"{class_col}_agreement"] = agreement
    return out


def pairwise(table: pd.DataFrame, n_repeats: int, k: int) -> dict[str, Any]:
    """Exact class agreement, QWK and Spearman's rho of every pair of repeats, per component.

    Each pair is scored on the frames of ``table`` (one or many sequences) both repeats
    labelled. Returns ``{component: {figure: {mean, min, max, pairs: [[a, b, value]]}}}``
    with repeats numbered from 1.
    """
    out: dict[str, Any] = {}
    for value_col, class_col in COMPONENTS:
        figures: dict[str, list[list[Any]]] = {"agreement": [], "qwk": [], "spearman": []}
        for a, b in itertools.combinations(range(1, n_repeats + 1), 2):
            both = table[f"{value_col}_r{a}"].notna() & table[f"{value_col}_r{b}"].notna()
            if not both.any():
                continue
            ca = table.loc[both, f"{class_col}_r{a}"].to_numpy(np.int64)
            cb = table.loc[both, f"{class_col}_r{b}"].to_numpy(np.int64)
            va = table.loc[both, f"{value_col}_r{a}"].to_numpy(np.float64)
            vb = table.loc[both, f"{value_col}_r{b}"].to_numpy(np.float64)
            kappa = cohen_kappa_score(ca, cb, labels=list(range(k)), weights="quadratic")
            rho = stats.spearmanr(va, vb).statistic if len(va) > 1 else np.nan
            figures["agreement"].append([a, b, float(np.mean(ca == cb))])
            figures["qwk"].append([a, b, float(kappa)])
            figures["spearman"].append([a, b, float(rho)])
        out[value_col] = {
            name: {**_spread([v for *_, v in rows]), "pairs": rows}
            for name, rows in figures.items()
        }
    return out


def _summary(table: pd.DataFrame, n_repeats: int, k: int) -> dict[str, Any]:
    frames = {
        "labelled_by_any": len(table),
        "labelled_by_all": int((table["labelled"] == n_repeats).sum()),
        "per_repeat": [int(table[f"rpe_t_r{r}"].notna().sum()) for r in range(1, n_repeats + 1)],
    }
    per_frame = {
        value_col: {
            **{name: _frame_summary(table[f"{value_col}_{name}"]) for name in ("std", "iqr")},
            "range": _frame_summary(table[f"{value_col}_max"] - table[f"{value_col}_min"]),
            "class_agreement": _frame_summary(table[f"{class_col}_agreement"]),
        }
        for value_col, class_col in COMPONENTS
    }
    return {"frames": frames, "per_frame": per_frame, "pairwise": pairwise(table, n_repeats, k)}


def label_noise(
    root: str | os.PathLike[str],
    runs: Sequence[RunInput],
    cfg: LabelConfig,
    out: str | os.PathLike[str],
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Label every repeat, write ``out`` (JSON) and its per-frame parquet; return both.

    Every sequence needs the same number (≥ 2) of repeats, given in repeat order.
    """
    root, out = Path(root), Path(out)
    if out.suffix != ".json":
        raise LabelError(f"{out}: the label noise report is a .json file")
    repeats = group_repeats(runs)
    counts = {seq: len(given) for seq, given in repeats.items()}
    if not counts or min(counts.values()) < 2 or len(set(counts.values())) != 1:
        raise LabelError(
            f"label noise: every sequence needs the same number (at least 2) of repeated runs, "
            f"got {counts or 'none'}"
        )
    n = next(iter(counts.values()))
    labelled = {
        seq: [label_sequence(root, run, cfg)[0] for run in given] for seq, given in repeats.items()
    }
    pooled = {
        value_col: np.concatenate(
            [r[value_col].to_numpy(np.float64) for rows in labelled.values() for r in rows]
        )
        for value_col, _ in COMPONENTS
    }
    edges = {c: fit_edges(v, cfg.classes, c, "all repeats") for c, v in pooled.items()}
    tables = {seq: frame_noise(seq, rows, edges) for seq, rows in labelled.items()}
    table = pd.concat(tables.values(), ignore_index=True)
    deterministic = all(
        (table[f"{value_col}_std"].fillna(0) == 0).all()
        and (table[f"{class_col}_agreement"].fillna(1) == 1).all()
        for value_col, class_col in COMPONENTS
    ) and bool((table["labelled"] == n).all())
    report = {
        "version": NOISE_VERSION,
        "table": noise_table_path(out).name,
        "root": str(root.resolve()),
        "config": {"delta": cfg.delta, "anchor": cfg.anchor.value, "classes": cfg.classes},
        "repeats": n,
        "edges": {c: e.as_dict() for c, e in edges.items()},
        "deterministic": deterministic,
        "runs": {seq: [str(r.path.resolve()) for r in given] for seq, given in repeats.items()},
        "all": _summary(table, n, cfg.classes),
        "sequences": {seq: _summary(t, n, cfg.classes) for seq, t in tables.items()},
    }
    report = json_ready(report)
    text = json.dumps(report, indent=2, sort_keys=True, allow_nan=False) + "\n"
    with atomic_path(out) as tmp_json, atomic_path(noise_table_path(out)) as tmp_table:
        table.to_parquet(tmp_table, index=False)
        tmp_json.write_text(text)
    return table, report


#: the repeat-vs-repeat figures that bound a predictor's score on the same frames: QWK and
#: Spearman bound the model's ``kappa`` and ``spearman``, exact agreement its ``accuracy``
CEILING_FIGURES = ("qwk", "spearman", "agreement")


def read_noise(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The report :func:`label_noise` wrote; a :class:`LabelError` naming the file if not one."""
    path = Path(path)
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise LabelError(f"{path}: not a readable label noise report: {err}") from err
    if not isinstance(report, dict) or report.get("version") != NOISE_VERSION:
        raise LabelError(f"{path}: not a label noise report of version {NOISE_VERSION}")
    return report


def noise_ceiling(report: dict[str, Any]) -> dict[str, float]:
    """``{head}.{figure}`` → mean over the pairs of repeats, over all sequences' frames.

    Heads ``t``/``r`` as the model names them (``rpe_t``/``rpe_r`` here); figures
    :data:`CEILING_FIGURES`. A figure undefined for every pair (null) is left out.
    """
    out: dict[str, float] = {}
    pairs = report["all"]["pairwise"]
    for value_col, _ in COMPONENTS:
        head = value_col.removeprefix("rpe_")
        for figure in CEILING_FIGURES:
            mean = pairs[value_col][figure]["mean"]
            if mean is not None:
                out[f"{head}.{figure}"] = float(mean)
    return out


def noise_figure(table: pd.DataFrame, root: Path) -> plt.Figure:
    """Per sequence, each component's band (min to max across repeats) and median per frame.

    Log axes as the label set's error figure; frames with conditions (``conditions.csv``)
    shaded in the same colours (:func:`slamperf.label.plots.shade_conditions`).
    """
    sequences = sorted(table["sequence"].astype(str).unique())
    fig, axes = plt.subplots(len(sequences), 2, figsize=(12, 2.4 * len(sequences) + 1.0),
                             squeeze=False, layout="constrained")  # fmt: skip
    colours: dict[str, Any] = {}
    legend: dict[str, Any] = {}
    n = int(table["labelled"].max())
    for row, seq in enumerate(sequences):
        part = table[table["sequence"].astype(str) == seq].sort_values("frame")
        frames = part["frame"].to_numpy(np.int64)
        conditions = read_conditions(root / "sequences" / seq)
        for col, (component, label) in enumerate(PANELS):
            ax = axes[row, col]
            shade_conditions(ax, conditions, colours, legend)
            values = part[[c for c in part.columns if c.startswith(f"{component}_r")]]
            low = positive(values.min(axis=1).to_numpy(np.float64))
            high = positive(values.max(axis=1).to_numpy(np.float64))
            x, lo = with_gaps(frames, low)
            _, hi = with_gaps(frames, high)
            legend["min to max across repeats"] = ax.fill_between(
                x, lo, hi, color="steelblue", alpha=0.4, lw=0, zorder=2
            )
            x, mid = with_gaps(frames, positive(values.median(axis=1).to_numpy(np.float64)))
            (legend["median"],) = ax.plot(x, mid, lw=0.7, color="black", zorder=3)
            ax.set_yscale("log")
            agree = part[f"{dict(COMPONENTS)[component]}_agreement"].mean()
            ax.set_title(f"sequence {seq}: {label}, class agreement {agree:.3f}", fontsize=9)
            if row == len(sequences) - 1:
                ax.set_xlabel("frame")
    fig.suptitle(f"per-frame RPE across {n} repeats")
    fig.legend(legend.values(), legend.keys(), loc="outside lower center",
               ncol=min(len(legend), 6), fontsize=7, frameon=False)  # fmt: skip
    return fig


def plot_noise(table: pd.DataFrame, root: Path, out_dir: Path, name: str) -> list[Path]:
    """``NAME_noise.png`` and ``.pdf`` in ``out_dir`` (see :func:`noise_figure`)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return save_figure(noise_figure(table, Path(root)), out_dir / f"{name}_noise")
