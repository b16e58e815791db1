"""Shared by the tracking tests: drive ``MlflowObserver`` as the training loop does.

The numbers are synthetic but deterministic per seed, and every value logged is returned so
tests compare what MLflow holds against what was sent. No tests live here.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from slamperf.tracking.observer import MlflowObserver
from slamperf.tracking.store import migrate, sqlite_uri

K = 5
SPLITS = ("train", "val")
HEADS = ("t", "r")
METRICS = ("loss", "accuracy", "macro_f1", "kappa", "mae", "spearman")


@dataclass
class Logged:
    """What one simulated training sent to the observer."""

    run_id: str
    metrics: dict[int, dict[str, float]] = field(default_factory=dict)  # epoch -> name -> value
    matrices: dict[int, dict[str, list[list[float]]]] = field(default_factory=dict)
    result: dict[str, float] = field(default_factory=dict)


def epoch_values(seed: int, epoch: int) -> tuple[dict[str, float], dict[str, list[list[float]]]]:
    """Metrics named ``{split}.{head}.{metric}`` / ``{split}.loss`` and K×K matrices."""
    rng = np.random.default_rng([seed, epoch])
    metrics: dict[str, float] = {}
    matrices: dict[str, list[list[float]]] = {}
    for split in SPLITS:
        for head in HEADS:
            for metric in METRICS:
                metrics[f"{split}.{head}.{metric}"] = float(rng.uniform(0, 1))
            counts = rng.integers(0, 20, size=(K, K)).astype(float)
            probs = rng.dirichlet(np.ones(K), size=K)
            matrices[f"{split}.{head}.confusion"] = counts.tolist()
            matrices[f"{split}.{head}.aggregated_probs"] = probs.tolist()
        metrics[f"{split}.loss"] = 2.0 / (epoch + 1) + (0.1 if split == "val" else 0.0) + seed
    return metrics, matrices


def final_result(seed: int, last: dict[str, float], epochs: int) -> dict[str, Any]:
    """A result.json-like mapping: final metrics plus ``baseline.{name}.{split}.{head}.{metric}``."""
    result: dict[str, Any] = dict(last)
    for name in ("majority", "prior", "features"):
        for split in SPLITS:
            for head in HEADS:
                result[f"baseline.{name}.{split}.{head}.accuracy"] = 0.2 + 0.01 * seed
    result["epochs"] = epochs
    return result


def write_sidecar(path: Path) -> Path:
    """A label sidecar as the labels stage writes it (quantile edges, counts, provenance)."""
    data = {
        "quantile_edges": {"t": [0.0, 0.1, 0.2, 0.3, 0.4, 9.0], "r": [0.0, 1, 2, 3, 4, 90]},
        "class_counts": {"t": [10, 10, 10, 10, 10]},
        "provenance": {"dataset_sha256": "ab" * 32, "delta": 1},
    }
    path.write_text(json.dumps(data))
    return path


def simulate_training(
    observer: MlflowObserver,
    config: dict[str, Any],
    run_dir: Path,
    *,
    seed: int,
    epochs: int = 3,
    start_epoch: int = 0,
    crash_after: int | None = None,
    model: Any = None,
    input_example: Any = None,
) -> Logged:
    """on_start, on_epoch_end per epoch, on_end — or stop after epoch ``crash_after``."""
    observer.on_start(config, run_dir)
    logged = Logged(run_id=observer.run_id or "")
    last: dict[str, float] = {}
    for epoch in range(start_epoch, epochs):
        metrics, matrices = epoch_values(seed, epoch)
        observer.on_epoch_end(epoch, metrics, matrices)
        logged.metrics[epoch], logged.matrices[epoch], last = metrics, matrices, metrics
        if crash_after is not None and epoch >= crash_after:
            return logged
    logged.result = final_result(seed, last, epochs)
    observer.on_end(logged.result, model, input_example)
    return logged


_TEMPLATE: list[Path] = []


def migrated_template(tmp_path_factory) -> Path:
    """An empty SQLite store with MLflow's schema, migrated once per test session.

    Migrating a fresh store runs MLflow's alembic steps (seconds on a loaded machine); tests
    copy this file instead (:func:`store_copy`), which is the same database. Each test module
    wraps this in its own session fixture.
    """
    if not _TEMPLATE:
        path = tmp_path_factory.mktemp("template") / "mlflow.db"
        migrate(sqlite_uri(path))
        _TEMPLATE.append(path)
    return _TEMPLATE[0]


def store_copy(template: Path, target: Path) -> str:
    """Copy the migrated template to ``target``; return its ``sqlite:///`` URI."""
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(template, target)
    return sqlite_uri(target)
