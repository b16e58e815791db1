"""The closing summary of a study: where the store is, links into the UI, the compact table.

Written by the workflow's last rule (``slamperf mlflow summary``, workflow/rules/mlflow.smk)
so that a finished ``make demo`` or cluster run ends by saying where to look and what came
out. What a person needs without opening anything: how to open the MLflow UI,
the direct links to the grid's runs (the saved headline-metrics view,
:mod:`slamperf.tracking.views`) and to MLflow's side-by-side comparison of them, the
compact results table (:func:`slamperf.tracking.tables.compact_table`), and one line per
head saying whether the CNN beats the baselines on the held-out split (test when the runs
have one, else val), the hand-feature baseline named explicitly: per input × SLAM backend
when the study has more than one (a lidar model against its own baselines, never the
camera model's).
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.atomic import write_text
from slamperf.tracking import select
from slamperf.tracking.runs import PARENT_TAG
from slamperf.tracking.store import experiment_id
from slamperf.tracking.tables import (
    BASELINES,
    COMPACT_SPLITS,
    GROUP_COLUMNS,
    HEADS,
    compact_markdown,
    compact_table,
    headline_column,
    results_table,
)
from slamperf.tracking.views import compare_url, runs_url

UI = "http://127.0.0.1:5000"
#: Files of the figures folder the summary lists.
FIGURE_SUFFIXES = frozenset({".png", ".pdf", ".md"})


def comparison_lines(compact: pd.DataFrame) -> list[str]:
    """Per head (and per input × backend group, ``[lidar, kiss_icp] `` before each of its
    lines, when the table has groups): the best CNN's QWK on the held-out split against
    each baseline's.

    Held-out split: ``test`` when the table has its columns with a value, else ``val``
    (chosen once for the whole table, so every group's lines compare the same split).
    """
    if not set(GROUP_COLUMNS) <= set(compact.columns):
        return _comparison_lines(compact, compact, "")
    lines = []
    for (input_, backend), part in compact.groupby(GROUP_COLUMNS, sort=False):
        label = ", ".join(str(p) for p in (input_, backend) if p)
        lines += _comparison_lines(compact, part, f"[{label}] ")
    return lines


def _comparison_lines(compact: pd.DataFrame, part: pd.DataFrame, prefix: str) -> list[str]:
    """:func:`comparison_lines` of the rows ``part`` of ``compact``, each line ``prefix`` first."""
    split = next(
        (
            s
            for s in reversed(COMPACT_SPLITS)
            if headline_column(s, "t", "kappa") in compact
            and compact[headline_column(s, "t", "kappa")].notna().any()
        ),
        None,
    )
    if split is None:
        return ["no QWK to compare (no finished run with validation metrics)"]
    is_base = part["model"].str.startswith("baseline: ")
    models, bases = part[~is_base], part[is_base]
    lines = []
    for head in HEADS:
        column = headline_column(split, head, "kappa")
        scores = models[column].dropna()
        if scores.empty:
            lines.append(f"{prefix}{split} QWK {head}: no CNN run has it")
            continue
        # pandas' own idiom; pandas-stubs types idxmax's label as Hashable, which no overload
        # of loc takes (a tuple is Hashable too)
        best = models.loc[scores.idxmax()]  # type: ignore[call-overload]
        parts = []
        for name in BASELINES:
            rows = bases[bases["model"].str.startswith(f"baseline: {name}")][column].dropna()
            if rows.empty:
                continue
            value = float(rows.max())
            verdict = "beats" if best[column] > value else "does not beat"
            parts.append(f"{verdict} {name} {value:.3f}")
        lines.append(
            f"{prefix}{split} QWK {head}: best CNN {best['model']} {best[column]:.3f} "
            + ("; ".join(parts) if parts else "(no baselines logged)")
        )
    return lines


def _grid_runs(client, exp_id: str, parent_run_id: str | None) -> list[select.RunSummary]:
    """FINISHED configuration runs of the launch ``parent_run_id`` (all of them without one)."""
    runs = select.finished_summaries(client, exp_id)
    if parent_run_id:
        runs = [r for r in runs if r.tags.get(PARENT_TAG) == parent_run_id]
    return runs


def study_summary(
    uri: str, study: str, figures: Path, parent_run_id: str | None = None, ui: str = UI
) -> str:
    """The summary text (ends with a newline); see the module docstring."""
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp_id = experiment_id(uri, study)
    run_ids = [r.run_id for r in _grid_runs(client, exp_id, parent_run_id)]
    compact = compact_table(results_table(client, exp_id))
    files = sorted(p for p in Path(figures).rglob("*") if p.suffix in FIGURE_SUFFIXES)
    lines = [
        f"study {study}: done",
        f"MLflow store: {uri}",
        f"open the UI:  mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000",
        "              (from a cluster: ssh -L 5000:127.0.0.1:5000 first), then",
        f"  the grid's runs with the headline metrics: {runs_url(ui, exp_id)}",
    ]
    if run_ids:
        lines.append(f"  the {len(run_ids)} runs side by side: {compare_url(ui, exp_id, run_ids)}")
    lines += ["", "results (best per column in bold; full dump: results.csv):", ""]
    lines += compact_markdown(compact).rstrip("\n").splitlines()
    lines += ["", *comparison_lines(compact), ""]
    lines += [f"figures ({len(files)} files in {figures}):", *(f"  {p}" for p in files)]
    return "\n".join(lines) + "\n"


def write_summary(
    study: str, uri: str, figures: Path, out: Path, parent_run_id: str | None = None
) -> str:
    """Write :func:`study_summary` to ``out`` (atomically) and return it."""
    text = study_summary(uri, study, figures, parent_run_id)
    write_text(out, text)
    return text
