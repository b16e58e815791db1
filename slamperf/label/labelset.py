"""Apply a label config to a table of raw RPE values: split, train-only classes, leakage.

Used both when a table is first built and when an existing table is re-split, so classes
are always recomputed from the training part of the split actually used.

Table columns it adds: ``class_t``, ``class_r`` (int64 in 0..K−1) and ``split``. For
``loso`` there is one set of edges per fold, so a frame has one class per fold: columns
``class_t_f{i}`` / ``class_r_f{i}`` hold the classes under fold i's edges (use them for the
training rows of fold i), and ``class_t`` / ``class_r`` are those of the fold in which the
frame is validated (``split`` = fold number), i.e. what fold i's validation scores against.
:func:`fold_view` turns a loso table into the train/val table of one fold.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from slamperf.errors import LabelError
from slamperf.label.leakage import leakage_report
from slamperf.label.quantiles import class_counts, fit_edges
from slamperf.label.rpe import Anchor
from slamperf.label.splits import Part, SplitConfig, SplitKind, make_split

COMPONENTS = (("rpe_t", "class_t"), ("rpe_r", "class_r"))


class Aggregate(enum.Enum):
    """How a table is labelled from a sequence's repeated SLAM runs (``labels.aggregate``)."""

    FIRST = "first"
    MEDIAN = "median"


@dataclass(frozen=True)
class LabelConfig:
    """The ``labels`` config section as typed values (see labels.schema.json)."""

    delta: int = 1
    anchor: Anchor = Anchor.START
    classes: int = 5
    leakage_k: tuple[int, ...] = (1, 10)
    split: SplitConfig = field(default_factory=SplitConfig)
    aggregate: Aggregate = Aggregate.FIRST

    @classmethod
    def from_dict(cls, section: Mapping[str, Any]) -> LabelConfig:
        """Build from an already schema-validated mapping (missing keys take defaults)."""
        values = dict(section)
        if "anchor" in values:
            values["anchor"] = Anchor(values["anchor"])
        if "aggregate" in values:
            values["aggregate"] = Aggregate(values["aggregate"])
        if "leakage_k" in values:
            values["leakage_k"] = tuple(int(k) for k in values["leakage_k"])
        values["split"] = SplitConfig.from_dict(values.get("split", {}))
        return cls(**values)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form, every default spelled out (hashed for provenance).

        Except ``aggregate: first``, which is left out: tables made before repeats existed
        were made that way, and their sidecars' config hashes stay what they were.
        """
        out: dict[str, Any] = {
            "delta": self.delta,
            "anchor": self.anchor.value,
            "classes": self.classes,
            "leakage_k": list(self.leakage_k),
            "split": self.split.as_dict(),
        }
        if self.aggregate is not Aggregate.FIRST:
            out["aggregate"] = self.aggregate.value
        return out


def under_conditions(table: pd.DataFrame, names: tuple[str, ...]) -> np.ndarray:
    """(N,) bool: rows whose sequence's ``conditions.csv`` has a condition of ``names`` on
    (strength > 0, as evaluate counts a frame under it) at the row's frame; the sequence
    folder is the one of the row's ``image_0`` (else ``velodyne``) file."""
    from slamperf.label.plots import CONDITIONS_FILE, read_conditions

    source = "image_0" if "image_0" in table.columns else "velodyne"
    if source not in table.columns:
        raise LabelError(f"labels.split.unseen: the table has no {source} column to find "
                         "the sequences' conditions by")  # fmt: skip
    folders = table[source].map(lambda p: str(Path(str(p)).parent.parent))
    out = np.zeros(len(table), dtype=bool)
    for folder, rows in table.groupby(folders):
        conditions = read_conditions(Path(str(folder)))
        if conditions is None:
            raise LabelError(
                f"{Path(str(folder)) / CONDITIONS_FILE}: absent, but labels.split.unseen "
                f"({', '.join(names)}) needs each sequence's conditions (synth writes them)"
            )
        missing = [c for c in names if c not in conditions.columns]
        if missing:
            raise LabelError(
                f"{Path(str(folder)) / CONDITIONS_FILE}: no condition {', '.join(missing)} "
                f"(labels.split.unseen); it has {', '.join(conditions.columns[1:])}"
            )
        on = np.asarray((conditions[list(names)].to_numpy(np.float64) > 0).any(axis=1))
        strength = dict(zip(conditions["frame"].astype(int), on.tolist(), strict=True))
        idx = rows.index.to_numpy()
        out[idx] = [strength.get(int(f), False) for f in rows["frame"]]
    return out


def apply_labels(table: pd.DataFrame, cfg: LabelConfig) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Split ``table`` (needs sequence, frame, rpe_t, rpe_r) and classify it.

    Returns a new table with class and split columns and the sidecar's ``split`` entry:
    config, per fold the held-out sequences, edges, class counts per part and the leakage
    report, and every tie warning.
    """
    missing = [c for c in ("sequence", "frame", "rpe_t", "rpe_r") if c not in table.columns]
    if missing:
        raise LabelError(f"label table: missing column(s) {', '.join(missing)}")
    out = table.drop(
        columns=[c for c in table.columns if c.startswith(("class_", "split"))]
    ).reset_index(drop=True)
    sequences = out["sequence"].astype(str).to_numpy()
    frames = out["frame"].to_numpy(dtype=np.int64)
    unseen = under_conditions(out, cfg.split.unseen) if cfg.split.unseen else None
    split = make_split(sequences, frames, cfg.split, unseen)
    _, seq_codes = np.unique(sequences, return_inverse=True)
    folds_meta = []
    warnings: list[str] = []
    for fold in split.folds:
        train = fold.parts[Part.TRAIN]
        where = "" if fold.index is None else f"{fold.name}, held out {', '.join(fold.held_out)}"
        edges, counts = {}, {}
        for value_col, class_col in COMPONENTS:
            values = out[value_col].to_numpy(dtype=np.float64)
            fitted = fit_edges(values[train], cfg.classes, value_col, where)
            warnings += fitted.warnings
            classes = fitted.assign(values)
            target = class_col if fold.index is None else f"{class_col}_f{fold.index}"
            out[target] = classes
            edges[value_col] = fitted.as_dict()
            counts[value_col] = {
                part.value: class_counts(classes[mask], cfg.classes)
                for part, mask in fold.parts.items()
            }
        evaluated = {p.value: m for p, m in fold.parts.items() if p in (Part.VAL, Part.TEST)}
        folds_meta.append(
            {
                "index": fold.index,
                "held_out": list(fold.held_out),
                "frames": {part.value: int(mask.sum()) for part, mask in fold.parts.items()},
                "edges": edges,
                "class_counts": counts,
                "leakage": leakage_report(
                    seq_codes, frames, train, evaluated, cfg.leakage_k, split.kind.value
                ),
            }
        )
    out["split"] = split.column
    if split.kind is SplitKind.LOSO:
        rows = np.arange(len(out))
        for _, class_col in COMPONENTS:
            per_fold = np.stack([out[f"{class_col}_f{f.index}"] for f in split.folds], axis=1)
            out[class_col] = per_fold[rows, split.column]
    meta = {"config": cfg.as_dict(), "folds": folds_meta, "warnings": warnings}
    return out, meta


def fold_view(table: pd.DataFrame, fold: int) -> pd.DataFrame:
    """The train/val table of one loso fold: ``split`` becomes train|val, classes fold's own."""
    if f"class_t_f{fold}" not in table.columns:
        raise LabelError(f"label table: no loso fold {fold} (no column class_t_f{fold})")
    view = table.copy()
    view["split"] = np.where(view["split"].to_numpy() == fold, Part.VAL.value, Part.TRAIN.value)
    for _, class_col in COMPONENTS:
        view[class_col] = view[f"{class_col}_f{fold}"]
    return view.drop(columns=[c for c in view.columns if "_f" in c and c.startswith("class_")])
