"""The results table: every final metric and baseline of every configuration, per split.

Rows: one per (FINISHED configuration run, split). Columns: the run's identity (run id and
name, ``experiment_group``, ``hypothesis``, ``freeze``, ``loss_fn`` (tag ``slamperf.loss``),
``config_hash``), then one
column per metric: ``{head}.{metric}`` and ``loss`` from ``{split}.{head}.{metric}`` /
``{split}.loss``, and ``baseline.{name}.{head}.{metric}`` from
``baseline.{name}.{split}.{head}.{metric}``. Values are the runs' latest logged values.
Metrics with no split in their name go in rows with split ``all``; the ``eval.`` metrics of
``slamperf evaluate`` go in their split's row (the test split is scored only there).
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from slamperf.atomic import atomic_path, write_text
from slamperf.tracking import select
from slamperf.tracking.tags import PREFIX

SPLITS = ("train", "val", "test")
# Identity columns and the slamperf.* tag each comes from ("loss_fn": the metric ``loss`` is
# the total loss, so the loss-function tag needs another name).
TAG_COLUMNS = {
    "experiment_group": "experiment_group",
    "hypothesis": "hypothesis",
    "freeze": "freeze",
    "loss_fn": "loss",
    "config_hash": "config_hash",
}
ID_COLUMNS = ["run_id", "run_name", *TAG_COLUMNS, "split"]


def split_key(key: str) -> tuple[str, str]:
    """``val.t.kappa`` → (``val``, ``t.kappa``); ``baseline.prior.val.r.mae`` → (``val``,
    ``baseline.prior.r.mae``); ``eval.test.t.kappa`` (logged by ``slamperf evaluate``) →
    (``test``, ``t.kappa``); anything else → (``all``, key)."""
    parts = key.split(".")
    if parts[0] == "eval" and len(parts) > 1:
        # the held-out evaluation of the final model: its split's row (for val, the same
        # numbers as training's final val metrics)
        split, column = split_key(".".join(parts[1:]))
        if split != "all":
            return split, column
    if parts[0] in SPLITS and len(parts) > 1:
        return parts[0], ".".join(parts[1:])
    if parts[0] == "baseline" and len(parts) > 3 and parts[2] in SPLITS:
        return parts[2], ".".join([parts[0], parts[1], *parts[3:]])
    return "all", key


def results_table(client, experiment_id: str) -> pd.DataFrame:
    """One row per (run, split) of every FINISHED configuration run of the experiment."""
    rows: dict[tuple[str, str], dict[str, object]] = {}
    for run in select.finished_runs(client, experiment_id):
        tags = run.data.tags
        ident = {
            "run_id": run.info.run_id,
            "run_name": run.info.run_name,
            **{col: tags.get(f"{PREFIX}{tag}", "") for col, tag in TAG_COLUMNS.items()},
        }
        for key, value in run.data.metrics.items():
            split, column = split_key(key)
            row = rows.setdefault((run.info.run_id, split), {**ident, "split": split})
            row[column] = value
    frame = pd.DataFrame(list(rows.values()))
    if frame.empty:
        return pd.DataFrame(columns=ID_COLUMNS)
    metrics = sorted(c for c in frame.columns if c not in ID_COLUMNS)
    frame = frame[ID_COLUMNS + metrics]
    order = ["experiment_group", "freeze", "loss_fn", "run_name", "run_id", "split"]
    return frame.sort_values(order, kind="stable").reset_index(drop=True)


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4f}"
    return str(value).replace("|", "\\|")


def to_markdown(frame: pd.DataFrame) -> str:
    """A GitHub-style pipe table (no extra dependency)."""
    header = "| " + " | ".join(frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    body = ["| " + " | ".join(_cell(v) for v in row) + " |" for row in frame.itertuples(False)]
    return "\n".join([header, rule, *body]) + "\n"


def write_results_table(frame: pd.DataFrame, stem: Path) -> list[Path]:
    """``stem.csv`` (full precision) and ``stem.md`` (4 decimals), both atomic."""
    csv, md = stem.with_suffix(".csv"), stem.with_suffix(".md")
    with atomic_path(csv) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.10g")
    write_text(md, to_markdown(frame))
    return [csv, md]
