"""The results tables: the full metric dump (CSV) and the compact table a person reads.

Full table (``results.csv``), every final metric and baseline of every configuration, per split.

Rows: one per (FINISHED configuration run, split), grouped by input and SLAM backend.
Columns: the run's identity (run id and name, ``input`` (tag ``slamperf.input``, ``stereo``
for a run without it), ``slam_backend`` (tag ``slamperf.slam_backend``, empty without it),
``experiment_group``, ``hypothesis``, ``freeze``, ``loss_fn`` (tag ``slamperf.loss``),
``config_hash``), then one
column per metric: ``{head}.{metric}`` and ``loss`` from ``{split}.{head}.{metric}`` /
``{split}.loss``, and ``baseline.{name}.{head}.{metric}`` from
``baseline.{name}.{split}.{head}.{metric}``. Values are the runs' latest logged values.
Metrics with no split in their name go in rows with split ``all``; the ``eval.`` metrics of
``slamperf evaluate`` go in their split's row (the test split is scored only there).

Compact table (``results.md``, :func:`compact_table`): one row per configuration run and
one per baseline, one column per headline metric (:data:`HEADLINE`: QWK, Spearman,
accuracy, macro-MAE) per head and split (val, test; a split no run has is left out), the
best value of each column in bold (highest, lowest for MAE). Baselines are fitted per run
on that run's training split; runs on the same label table give them the same numbers, so
a baseline is one row unless runs disagree (then one row per distinct set of numbers,
named after its first run).

A study with more than one input × SLAM backend (:class:`~slamperf.tracking.select.Group`)
gets ``input`` and ``backend`` columns after ``model``, one block of rows per group (its runs,
then its baselines: a lidar run's feature baseline is fitted on scan features, another
backend's on another label table), and each column's best in bold within its group. A study
of one group (every study before lidar input) keeps the table it had.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import cast

import numpy as np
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
ID_COLUMNS = ["run_id", "run_name", "input", "slam_backend", *TAG_COLUMNS, "split"]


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
    for run in select.finished_summaries(client, experiment_id):
        group = select.Group.of(run.tags)
        ident = {
            "run_id": run.run_id,
            "run_name": run.run_name,
            "input": group.input,
            "slam_backend": group.backend,
            **{col: run.tags.get(f"{PREFIX}{tag}", "") for col, tag in TAG_COLUMNS.items()},
        }
        for key, value in run.metrics.items():
            split, column = split_key(key)
            row = rows.setdefault((run.run_id, split), {**ident, "split": split})
            row[column] = value
    frame = pd.DataFrame(list(rows.values()))
    if frame.empty:
        return pd.DataFrame(columns=ID_COLUMNS)
    metrics = sorted(c for c in frame.columns if c not in ID_COLUMNS)
    frame = frame[ID_COLUMNS + metrics]
    order = ["input", "slam_backend", "experiment_group", "freeze", "loss_fn", "run_name"]
    order += ["run_id", "split"]
    return frame.sort_values(order, kind="stable").reset_index(drop=True)


#: Headline metrics of the compact table: metric name -> (column label, higher is better).
HEADLINE = {
    "kappa": ("QWK", True),
    "spearman": ("Spearman", True),
    "accuracy": ("acc", True),
    "mae": ("MAE", False),
}
HEADS = ("t", "r")
BASELINES = ("majority", "prior", "features")
COMPACT_SPLITS = ("val", "test")
NAME_COLUMNS = ["model", "loss_fn", "freeze"]
#: The compact table's group columns (only with more than one group), after ``model``.
GROUP_COLUMNS = ["input", "backend"]
LABEL_COLUMNS = frozenset(NAME_COLUMNS + GROUP_COLUMNS)


def headline_column(split: str, head: str, metric: str) -> str:
    """``val t QWK``: the compact table's column of ``{split}.{head}.{metric}``."""
    return f"{split} {head} {HEADLINE[metric][0]}"


def _headline_frame(
    by_split: dict[str, pd.DataFrame], splits: list[str], prefix: str
) -> pd.DataFrame:
    """One column per :func:`headline_column` of ``{prefix}{head}.{metric}`` (NaN if absent)."""
    columns: dict[str, pd.Series] = {}
    for split in splits:
        part = by_split[split]
        for head in HEADS:
            for metric in HEADLINE:
                key = f"{prefix}{head}.{metric}"
                values = part[key] if key in part else pd.Series(math.nan, index=part.index)
                columns[headline_column(split, head, metric)] = values.astype(float)
    return pd.DataFrame(columns)


def compact_table(full: pd.DataFrame) -> pd.DataFrame:
    """The compact table from :func:`results_table`'s frame; see the module docstring.

    Columns: ``model`` (run name, or ``baseline: NAME``), with more than one group ``input``
    and ``backend``, then ``loss_fn``, ``freeze``, then :func:`headline_column` per split,
    head and metric. Rows: per group (one block without groups), runs in the full table's
    order, then the baselines in :data:`BASELINES` order.

    Column-wise over all runs at once: selecting each run's rows from the whole frame made
    the table cost ~13 ms a run (13 s for 1,000 runs) and grow as runs x rows.
    """
    splits = [s for s in COMPACT_SPLITS if s in set(full.get("split", []))]
    headlines = [
        headline_column(split, head, metric)
        for split in splits
        for head in HEADS
        for metric in HEADLINE
    ]
    if not len(full):
        return pd.DataFrame(columns=NAME_COLUMNS + headlines)
    keys = ["input", "slam_backend"]
    grouped = full.drop_duplicates(keys).shape[0] > 1
    names = [NAME_COLUMNS[0], *GROUP_COLUMNS, *NAME_COLUMNS[1:]] if grouped else NAME_COLUMNS
    rows: list[dict[str, object]] = []
    for (input_, backend), part in full.groupby(keys, sort=False):
        group = {"input": input_, "backend": backend} if grouped else {}
        rows += [{**row, **group} for row in _compact_rows(part, splits)]
    return pd.DataFrame(rows, columns=names + headlines)


def _compact_rows(full: pd.DataFrame, splits: list[str]) -> list[dict[str, object]]:
    """:func:`compact_table`'s rows of one group's part of the full table."""
    first = full.drop_duplicates("run_id").set_index("run_id")  # runs in the full table's order
    order = first.index
    by_split = {
        split: full[full["split"] == split]
        .drop_duplicates("run_id")
        .set_index("run_id")
        .reindex(order)
        for split in splits
    }
    runs = pd.DataFrame(
        {"model": first["run_name"], "loss_fn": first["loss_fn"], "freeze": first["freeze"]}
    )
    runs = pd.concat([runs, _headline_frame(by_split, splits, "")], axis=1)
    # (pandas types a record as Hashable -> Any; these frames' columns are named by str)
    rows = cast(list[dict[str, object]], runs.reset_index(drop=True).to_dict("records"))
    for name in BASELINES:
        found = _headline_frame(by_split, splits, f"baseline.{name}.")
        distinct: list[tuple[str, dict[str, float]]] = []
        records = cast(list[dict[str, float]], found.to_dict("records"))  # headline -> value
        for run_name, values in zip(first["run_name"], records, strict=True):
            if all(math.isnan(v) for v in values.values()):
                continue
            if not any(_same(values, seen) for _, seen in distinct):
                distinct.append((str(run_name), values))
        for run_name, values in distinct:
            label = f"baseline: {name}" + (f" ({run_name})" if len(distinct) > 1 else "")
            rows.append({"model": label, "loss_fn": "", "freeze": "", **values})
    return rows


def _same(a: dict[str, float], b: dict[str, float]) -> bool:
    return a.keys() == b.keys() and all(
        (math.isnan(a[k]) and math.isnan(b[k])) or math.isclose(a[k], b[k], abs_tol=1e-12)
        for k in a
    )


def best_rows(compact: pd.DataFrame) -> dict[str, list[int]]:
    """Column -> row positions holding its best value (ties all count; NaN never), within
    each input × backend group when the table has :data:`GROUP_COLUMNS`."""
    best: dict[str, list[int]] = {}
    if set(GROUP_COLUMNS) <= set(compact.columns):
        keys = compact[GROUP_COLUMNS].astype(str).agg("\0".join, axis=1).to_numpy()
    else:
        keys = np.zeros(len(compact), dtype=object)
    for column in (c for c in compact.columns if c not in LABEL_COLUMNS):
        higher = HEADLINE[_metric_of(column)][1]
        values = pd.to_numeric(compact[column], errors="coerce").to_numpy(dtype=float)
        for key in dict.fromkeys(keys):
            mine = np.flatnonzero(keys == key)
            part = values[mine]
            if np.isnan(part).all():
                continue
            target = np.nanmax(part) if higher else np.nanmin(part)
            hits = mine[np.isclose(part, target, atol=5e-5)]
            best.setdefault(column, []).extend(int(i) for i in hits)
    return best


def _metric_of(column: str) -> str:
    label = column.rsplit(" ", 1)[-1]
    return next(m for m, (text, _) in HEADLINE.items() if text == label)


def compact_markdown(compact: pd.DataFrame) -> str:
    """The compact table as a pipe table, 3 decimals, each column's best in bold."""
    best = best_rows(compact)
    header = "| " + " | ".join(compact.columns) + " |"
    rule = "|" + "|".join("---" if c in LABEL_COLUMNS else "---:" for c in compact.columns) + "|"
    body = []
    for i, row in enumerate(compact.itertuples(False)):
        cells = []
        for column, value in zip(compact.columns, row, strict=True):
            if column in LABEL_COLUMNS:
                cells.append(_cell(value))
                continue
            text = "" if pd.isna(value) else f"{float(value):.3f}"
            cells.append(f"**{text}**" if i in best.get(column, []) else text)
        body.append("| " + " | ".join(cells) + " |")
    note = (
        "\nQWK: quadratic weighted kappa; MAE: macro-averaged class error (lower is better); "
        f"t/r: translational/rotational RPE head. Bold: {_bold_note(compact)}.\n"
    )
    return "\n".join([header, rule, *body]) + "\n" + note


def compact_html(compact: pd.DataFrame, title: str = "Results") -> str:
    """The compact table as a small self-contained HTML page (for ``snakemake --report``)."""
    best = best_rows(compact)
    head = "".join(f"<th>{html.escape(str(c))}</th>" for c in compact.columns)
    body = []
    for i, row in enumerate(compact.itertuples(False)):
        cells = []
        for column, value in zip(compact.columns, row, strict=True):
            if column in LABEL_COLUMNS:
                cells.append(f"<td>{html.escape(str(value))}</td>")
                continue
            text = "" if pd.isna(value) else f"{float(value):.3f}"
            bold = i in best.get(column, [])
            cells.append(f'<td class="num">{"<b>" + text + "</b>" if bold else text}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    style = (
        "table{border-collapse:collapse;font:13px sans-serif}"
        "th,td{border:1px solid #ccc;padding:3px 6px}td.num{text-align:right}"
    )
    return (
        f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}'
        f"</title><style>{style}</style></head><body><table><tr>{head}</tr>"
        + "".join(body)
        + "</table><p>QWK: quadratic weighted kappa; MAE: macro-averaged class error (lower "
        f"is better); t/r: translational/rotational RPE head. Bold: {_bold_note(compact)}.</p>"
        "</body></html>\n"
    )


def _bold_note(compact: pd.DataFrame) -> str:
    if set(GROUP_COLUMNS) <= set(compact.columns):
        return "best in its column within its input and backend"
    return "best in its column"


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4f}"
    return str(value).replace("|", "\\|")


def write_results_table(frame: pd.DataFrame, stem: Path) -> list[Path]:
    """``stem.csv`` (the full dump, full precision), ``stem.md`` and ``stem.html`` (the
    compact table; the HTML one is what ``snakemake --report`` embeds)."""
    csv, md, page = (stem.with_suffix(s) for s in (".csv", ".md", ".html"))
    with atomic_path(csv) as tmp:
        frame.to_csv(tmp, index=False, float_format="%.10g")
    compact = compact_table(frame)
    write_text(md, compact_markdown(compact))
    write_text(page, compact_html(compact))
    return [csv, md, page]
