"""What the MLflow 3.18 UI shows first: the training runs, with the headline metrics as columns.

Three things of MLflow's own make that happen, none of them a patch:

- the experiment tag ``mlflow.experimentKind = custom_model_development`` marks the
  experiment as model training (its runs table, not the GenAI traces overview);
- the UI's global mode defaults to GenAI (browser storage ``mlflow.workflowType``) until the
  user switches; the URL parameter ``workflowType=machine_learning`` selects model training;
- a saved view is an experiment tag ``mlflow.sharedViewState.<id>`` whose value is the
  envelope the UI's "Save view" writes (``{"name", "createdAt", "updatedAt", "state"}``,
  ``state`` the JSON of the runs table's UI state: ``selectedColumns`` as
  ``metrics.`KEY``` / ``tags.`KEY``` and the search's ``orderByKey``/``orderByAsc``); the UI
  lists it under "Views" and opens it from ``?viewStateShareKey=<id>`` (read from MLflow's
  built UI, ``mlflow/server/js``: the share-view loader and ``getExperimentPageRoute``).

So :func:`experiment_tags` go on every experiment the project creates
(:func:`slamperf.tracking.store.init_store`), and :func:`runs_url` is the link the demo
summary prints; :func:`compare_url` opens MLflow's side-by-side comparison of given runs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from urllib.parse import quote

from slamperf.tracking.runs import KIND_TAG as RUN_KIND_TAG
from slamperf.tracking.runs import RunKind

KIND_TAG = "mlflow.experimentKind"
KIND = "custom_model_development"
VIEW_PREFIX = "mlflow.sharedViewState."
VIEW_ID = "slamperf-headline"
VIEW_NAME = "slamperf: headline metrics"
#: Metric columns of the view: the final validation metrics of both heads (the training logs
#: ``val.*`` per epoch; the table shows the latest, i.e. the final epoch's).
HEADLINE_METRICS = tuple(
    f"val.{head}.{metric}"
    for metric in ("kappa", "spearman", "accuracy", "mae")
    for head in ("t", "r")
)
TAG_COLUMNS = ("slamperf.loss", "slamperf.freeze", "slamperf.hypothesis")
ORDER_BY = "val.t.kappa"
#: Fixed times (ms) so the tag's value is the same on every init (no churn in the store).
_CREATED_MS = 1_700_000_000_000


def view_state() -> dict[str, object]:
    """The runs table's UI state of the view: configuration runs only, columns, sort order.

    Only the configuration runs (``slamperf.kind = config``, not the launches' parent runs):
    the UI nests children under a collapsed parent, and a saved view cannot expand rows
    (the UI drops ``runsExpanded`` from shared state); filtered, the children are rows.
    """
    return {
        "searchFilter": f"tags.`{RUN_KIND_TAG}` = '{RunKind.CONFIG.value}'",
        "selectedColumns": [f"metrics.`{m}`" for m in HEADLINE_METRICS]
        + [f"tags.`{t}`" for t in TAG_COLUMNS],
        "orderByKey": f"metrics.`{ORDER_BY}`",
        "orderByAsc": False,
    }


def experiment_tags() -> dict[str, str]:
    """Tags every experiment of the project gets: model-training kind and the saved view."""
    envelope = {
        "name": VIEW_NAME,
        "createdAt": _CREATED_MS,
        "updatedAt": _CREATED_MS,
        "state": json.dumps(view_state(), separators=(",", ":")),
    }
    return {
        KIND_TAG: KIND,
        f"{VIEW_PREFIX}{VIEW_ID}": json.dumps(envelope, separators=(",", ":")),
    }


def runs_url(base: str, experiment_id: str) -> str:
    """The experiment's runs table in model-training mode, opened on the saved view."""
    return (
        f"{base.rstrip('/')}/#/experiments/{experiment_id}/runs"
        f"?viewStateShareKey={VIEW_ID}&workflowType=machine_learning"
    )


def compare_url(base: str, experiment_id: str, run_ids: Sequence[str]) -> str:
    """MLflow's comparison page of ``run_ids`` (params and metrics side by side)."""
    runs = quote(json.dumps(list(run_ids), separators=(",", ":")))
    experiments = quote(json.dumps([str(experiment_id)], separators=(",", ":")))
    return f"{base.rstrip('/')}/#/compare-runs?runs={runs}&experiments={experiments}"
