"""``MlflowObserver``: logs one training run to MLflow (the training ↔ tracking contract).

Implements ``slamperf.train.observer.TrainingObserver`` and ``EvaluationObserver`` by duck
typing (no import of the learning package). What lands in the run:

- params: every resolved config value, flattened (:mod:`slamperf.tracking.params`);
  artifact ``config.resolved.json`` keeps the untruncated config.
- tags: see :mod:`slamperf.tracking.tags` (config hash, git, SLURM, labels, SLAM,
  ``slamperf.run_dir``, ``slamperf.checkpoint``) plus the ``tags`` given by the grid-point training,
  and ``mlflow.parentRunId`` when a parent is given.
- metrics per epoch (step = epoch) named ``{split}.{head}.{metric}`` / ``{split}.loss``;
  at the end the numeric entries of ``result`` (including ``baseline.*``) at the last epoch.
- matrices (``{split}.{head}.confusion``, ``{split}.{head}.aggregated_probs``, K×K) as one
  JSON ``{"epoch": e, "matrices": {NAME: matrix}}`` per epoch (``matrices/epoch_NNNN.json``)
  and at the end (``matrices/final.json``), plus one PNG per split
  (``figures/{split}.matrices.png``: rows = heads, columns = confusion, aggregated
  probabilities). One file per epoch, not per matrix: 16 tasks logging through one server
  spend their time on uploads otherwise. Label sidecar (quantile edges) and label plots under
  ``labels/``, the label-noise ceiling as metrics ``noise.{head}.{qwk,spearman,agreement}``; the model as an MLflow PyTorch model named ``model`` with an input example.

Retries: on start the run is looked up by config hash (:func:`runs.find_or_create_run`). A
FINISHED run makes the observer inert (``skipped`` is True) — the grid-point training should check
:meth:`MlflowObserver.existing_outcome` first and not train at all. A crashed run is
resumed. Re-logging a metric at a step it already has is skipped, and so is an epoch's
matrices file the run has, so after a resume each metric has exactly one value per epoch (the
first one logged wins); the training hands a resumed run's finished epochs to
:meth:`MlflowObserver.on_epoch_end` again, which is how an epoch whose logging failed (the
server was down past the client's retries) still arrives. A key and step count as logged only
once the store accepted them.
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import slamperf.tracking  # noqa: F401  (offline environment before mlflow is imported)
from slamperf.config import config_hash, flatten
from slamperf.errors import TrackingError
from slamperf.label.noise import noise_ceiling, read_noise
from slamperf.label.table import read_sidecar
from slamperf.tracking import runs
from slamperf.tracking.params import config_params
from slamperf.tracking.plots import split_figures
from slamperf.tracking.tags import PREFIX, git_tags, label_tags, slam_tags, slurm_tags

log = logging.getLogger(__name__)

MODEL_NAME = "model"
FINAL_MATRICES = "matrices/final.json"
#: Evaluation (``slamperf evaluate``) in the training's run: metric prefix, artifact folder, tag.
EVAL_PREFIX = "eval."
EVAL_ARTIFACTS = "evaluation"
EVALUATED_SPLIT_TAG = f"{PREFIX}evaluated_split"
#: Metric prefix of the label set's repeat-vs-repeat ceiling (``noise.t.qwk``, …).
NOISE_PREFIX = "noise."
#: A monitor run (``slamperf monitor``) in the model's training run: metric prefix, folder.
MONITOR_PREFIX = "monitor."
MONITOR_ARTIFACTS = "monitor"
_BATCH = 100  # MLflow accepts at most 100 params/tags and 1000 metrics per log_batch
_NO_RUN = "MlflowObserver: on_start must be called before other hooks"


def _chunks(items: Sequence, size: int) -> Iterable[Sequence]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


def _now_ms() -> int:
    return int(time.time() * 1000)


def _matrices_file(epoch: int) -> str:
    """Artifact path of one epoch's matrices (one file per epoch, see the module doc)."""
    return f"matrices/epoch_{epoch:04d}.json"


def numeric_items(result: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Flat ``key → float`` of every int/float in a (nested) result; bools and text dropped."""
    out: dict[str, float] = {}
    for key, value in result.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(numeric_items(value, f"{name}."))
        elif isinstance(value, int | float) and not isinstance(value, bool):
            out[name] = float(value)
    return out


class MlflowObserver:
    """Log one configuration's training to MLflow; safe to use again on a retried task.

    ``tracking_uri``/``experiment_id``: from ``slamperf mlflow init`` (never created here).
    ``parent_run_id``: the grid launch's run. ``tags``: from the grid-point training (hypothesis,
    experiment_group, freeze, loss, split, …). Keyword-only extras: ``label_sidecar`` (the
    label table's JSON sidecar: provenance tags and quantile edges), ``label_plots`` (files
    logged under ``labels/``), ``label_noise`` (the label set's ``noise.json``: its
    repeat-vs-repeat ceiling also becomes metrics ``noise.{head}.{figure}`` at step 0, so
    figures read it from MLflow like every other number), ``slam_run_json`` (backend/image
    tags), ``run_name``, ``log_model`` (False skips the model artifact, e.g. for quick tests).
    """

    def __init__(
        self,
        tracking_uri: str,
        experiment_id: str,
        parent_run_id: str | None = None,
        tags: Mapping[str, str] | None = None,
        *,
        label_sidecar: Path | None = None,
        label_plots: Sequence[Path] = (),
        label_noise: Path | None = None,
        slam_run_json: Path | None = None,
        run_name: str | None = None,
        log_model: bool = True,
    ) -> None:
        from mlflow import MlflowClient

        self.tracking_uri = tracking_uri
        self.experiment_id = str(experiment_id)
        self.parent_run_id = parent_run_id
        self.tags = dict(tags or {})
        self.label_sidecar = Path(label_sidecar) if label_sidecar else None
        self.label_plots = [Path(p) for p in label_plots]
        self.label_noise = Path(label_noise) if label_noise else None
        self.slam_run_json = Path(slam_run_json) if slam_run_json else None
        self.run_name = run_name
        self.log_model = log_model
        self.client = MlflowClient(tracking_uri=tracking_uri)
        self.run_id: str | None = None
        self.outcome: runs.RunOutcome | None = None
        self._logged: set[tuple[str, int]] = set()
        self._matrix_epochs: set[int] = set()
        self._last_step = 0
        self._last_matrices: dict[str, list[list[float]]] = {}

    @property
    def skipped(self) -> bool:
        """True when the run was already FINISHED: nothing is logged."""
        return self.outcome is runs.RunOutcome.FINISHED

    def config_hash(self, config: Mapping[str, Any]) -> str:
        """The grid's ``slamperf.config_hash`` tag if given, else the hash of ``config``."""
        return self.tags.get(runs.CONFIG_HASH_TAG) or config_hash(config)

    def existing_outcome(self, config: Mapping[str, Any]) -> runs.RunOutcome | None:
        """Status of this configuration's run before starting: None, or FINISHED/RESUMED-able."""
        found = runs.find_runs(
            self.tracking_uri, self.experiment_id, runs.CONFIG_HASH_TAG, self.config_hash(config)
        )
        if not found:
            return None
        finished = found[0].info.status == "FINISHED"
        return runs.RunOutcome.FINISHED if finished else runs.RunOutcome.RESUMED

    # -- TrainingObserver -------------------------------------------------------------

    def on_start(self, config: Mapping[str, Any], run_dir: Path) -> None:
        """Find or create the run, then log params, tags, config and label artifacts."""
        run_dir = Path(run_dir).resolve()
        digest = self.config_hash(config)
        tags: dict[str, Any] = {
            **git_tags(),
            **slurm_tags(),
            runs.KIND_TAG: runs.RunKind.CONFIG.value,
            f"{PREFIX}run_dir": str(run_dir),
            f"{PREFIX}checkpoint": str(run_dir / "checkpoint.pt"),
        }
        if self.label_sidecar:
            tags.update(label_tags(self.label_sidecar))
        if self.slam_run_json:
            tags.update(slam_tags(self.slam_run_json))
        tags.update(self.tags)
        if self.parent_run_id:
            tags[runs.PARENT_TAG] = self.parent_run_id
        name = self.run_name or "-".join(
            p for p in (self.tags.get(f"{PREFIX}hypothesis"), digest[:8]) if p
        )
        handle = runs.find_or_create_run(
            self.tracking_uri,
            self.experiment_id,
            runs.CONFIG_HASH_TAG,
            digest,
            run_name=name,
            tags=tags,
        )
        self.run_id, self.outcome = handle.run_id, handle.outcome
        if self.skipped:
            log.warning("run %s (config %s) is FINISHED; not logging again", self.run_id, digest)
            return
        if self.outcome is runs.RunOutcome.RESUMED:
            log.info("resuming run %s (config %s)", self.run_id, digest)
            self._load_logged()
        self._log_params(config)
        self.client.log_dict(self._run, dict(config), "config.resolved.json")
        self._log_labels()

    def on_epoch_end(
        self,
        epoch: int,
        metrics: Mapping[str, float],
        matrices: Mapping[str, list[list[float]]],
    ) -> None:
        """Metrics at step ``epoch`` (once per key and step) and this epoch's matrices."""
        if self._inactive():
            return
        self._log_metrics(metrics, int(epoch))
        if matrices:
            self._last_matrices = {name: [list(r) for r in m] for name, m in matrices.items()}
            if int(epoch) not in self._matrix_epochs:
                self.client.log_dict(
                    self._run,
                    {"epoch": int(epoch), "matrices": self._last_matrices},
                    _matrices_file(int(epoch)),
                )
                self._matrix_epochs.add(int(epoch))
        self._last_step = max(self._last_step, int(epoch))

    def on_end(self, result: Mapping[str, Any], model: Any, input_example: Any) -> None:
        """Final metrics/baselines, final matrices and figures, the model; then FINISHED."""
        if self._inactive():
            return
        self._log_metrics(numeric_items(result), self._last_step)
        self.client.log_dict(self._run, json.loads(json.dumps(result, default=str)), "result.json")
        matrices = self._last_matrices or self._logged_matrices()
        if matrices:
            self.client.log_dict(
                self._run, {"epoch": self._last_step, "matrices": matrices}, FINAL_MATRICES
            )
            for split, fig in split_figures(matrices).items():
                self.client.log_figure(self._run, fig, f"figures/{split}.matrices.png")
        if self.log_model and model is not None and not self._model_logged():
            self._log_model(model, input_example)
        self.client.set_terminated(self._run, status="FINISHED")

    # -- EvaluationObserver -----------------------------------------------------------

    @classmethod
    def for_run(cls, tracking_uri: str, run_id: str) -> MlflowObserver:
        """An observer of a training run that exists already (for its evaluation)."""
        from mlflow import MlflowClient

        run = MlflowClient(tracking_uri=tracking_uri).get_run(run_id)
        observer = cls(tracking_uri, run.info.experiment_id)
        observer.run_id = run_id
        return observer

    @classmethod
    def for_training(
        cls,
        tracking_uri: str,
        experiment: str,
        run_dir: str | Path,
        *,
        run_id: str | None = None,
        config_hash: str | None = None,
    ) -> MlflowObserver:
        """The observer of the run that logged the training of ``run_dir``
        (:func:`slamperf.tracking.runs.find_training_run`), for what is done with its model."""
        found = runs.find_training_run(
            tracking_uri, experiment, run_dir, run_id=run_id, config_hash=config_hash
        )
        return cls.for_run(tracking_uri, found)

    def on_evaluation(self, record: Mapping[str, Any], files: Sequence[Path]) -> None:
        """Log the evaluation's numbers (prefix ``eval.``) and files into the training's run.

        Step = the run's last epoch, like the final metrics of :meth:`on_end`. The run's
        status is left as training ended it (FINISHED).
        """
        from mlflow.entities import RunTag

        if self.run_id is None:
            raise TrackingError(
                "MlflowObserver: on_evaluation needs a run (MlflowObserver.for_run)"
            )
        numbers = numeric_items({k: v for k, v in record.items() if "." in k})
        self._log_record(numbers, files, EVAL_PREFIX, EVAL_ARTIFACTS, int(record["epochs"]) - 1)
        self.client.log_batch(self._run, tags=[RunTag(EVALUATED_SPLIT_TAG, record["split"])])

    def on_monitor(self, record: Mapping[str, Any], files: Sequence[Path]) -> None:
        """Log a monitor run's numbers (prefix ``monitor.``: the alarm scores of the model
        and the baselines, latency, skipped frames) and its stream, score and timeline
        (artifacts ``monitor/``) into the model's training run, at the run's last step."""
        if self.run_id is None:
            raise TrackingError("MlflowObserver: on_monitor needs a run (MlflowObserver.for_run)")
        history = [
            m.step for k in ("train.loss",) for m in self.client.get_metric_history(self._run, k)
        ]
        self._log_record(
            numeric_items(record), files, MONITOR_PREFIX, MONITOR_ARTIFACTS, max(history, default=0)
        )

    def _log_record(
        self,
        numbers: Mapping[str, float],
        files: Sequence[Path],
        prefix: str,
        folder: str,
        step: int,
    ) -> None:
        from mlflow.entities import Metric

        stamp = _now_ms()
        metrics = [Metric(f"{prefix}{k}", v, stamp, max(step, 0)) for k, v in numbers.items()]
        for chunk in _chunks(metrics, 1000):
            self.client.log_batch(self._run, metrics=list(chunk))
        for path in files:
            self.client.log_artifact(self._run, str(path), folder)

    # -- helpers ----------------------------------------------------------------------

    def _inactive(self) -> bool:
        if self.run_id is None:
            raise TrackingError(_NO_RUN)
        return self.skipped

    @property
    def _run(self) -> str:
        """The run's id, which on_start (or for_run) sets before any other hook needs it."""
        if self.run_id is None:
            raise TrackingError(_NO_RUN)
        return self.run_id

    def _load_logged(self) -> None:
        """Remember (key, step) pairs and matrices files already in the run (no repeats)."""
        run = self.client.get_run(self._run)
        for key in run.data.metrics:
            for metric in self.client.get_metric_history(self._run, key):
                self._logged.add((key, metric.step))
                self._last_step = max(self._last_step, metric.step)
        files = {f.path for f in self.client.list_artifacts(self._run, "matrices")}
        self._matrix_epochs = {
            epoch for epoch in range(self._last_step + 1) if _matrices_file(epoch) in files
        }

    def _log_params(self, config: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        existing = self.client.get_run(self._run).data.params
        wanted = config_params(config)
        for key, value in wanted.items():
            if key in existing and existing[key] != value:
                raise TrackingError(
                    f"run {self.run_id}: param {key} was {existing[key]!r}, now {value!r}; "
                    "a resumed run must have the same configuration"
                )
        todo = [Param(k, v) for k, v in wanted.items() if k not in existing]
        for chunk in _chunks(todo, _BATCH):
            self.client.log_batch(self._run, params=list(chunk))

    def _log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        stamp = _now_ms()
        todo = []
        for key, value in metrics.items():
            if (key, step) in self._logged:
                continue
            number = float(value)
            todo.append(Metric(key, number, stamp, step))
            if math.isnan(number):
                log.warning("run %s: metric %s is NaN at step %d", self.run_id, key, step)
        for chunk in _chunks(todo, 1000):
            self.client.log_batch(self._run, metrics=list(chunk))
            self._logged.update((m.key, step) for m in chunk)

    def _log_labels(self) -> None:
        if self.label_sidecar:
            data = read_sidecar(self.label_sidecar) or {}
            flat = flatten(data, strict=False)
            edges = {k: flat[k] for k in sorted(flat) if "edges" in k}
            self.client.log_artifact(self._run, str(self.label_sidecar), "labels")
            if edges:
                self.client.log_dict(self._run, edges, "labels/quantile_edges.json")
        for plot in self.label_plots:
            if not plot.is_file():
                raise TrackingError(f"{plot}: label plot not found")
            self.client.log_artifact(self._run, str(plot), "labels")
        if self.label_noise:
            ceiling = noise_ceiling(read_noise(self.label_noise))
            self._log_metrics({f"{NOISE_PREFIX}{k}": v for k, v in ceiling.items()}, 0)

    def _logged_matrices(self) -> dict[str, list[list[float]]]:
        """The last epoch's matrices from the run's artifacts (a resume after the last epoch)."""
        files = [f.path for f in self.client.list_artifacts(self._run, "matrices")]
        epochs = sorted(p for p in files if Path(p).name.startswith("epoch_"))
        if not epochs:
            return {}
        with tempfile.TemporaryDirectory() as tmp:
            local = Path(self.client.download_artifacts(self._run, epochs[-1], tmp))
            return json.loads(local.read_text())["matrices"]

    def _model_logged(self) -> bool:
        """Whether the run holds its finished model already.

        on_end runs again when a rerun resumes an attempt whose on_end failed after logging
        the model (the store went away before the run's end was recorded, so the run stayed
        RUNNING and training wrote no result.json), and each ``log_model`` adds one more
        model to the run. One left unfinished (PENDING, FAILED: the store went away while it
        uploaded) does not count; the rerun logs a whole one.
        """
        from mlflow.entities import LoggedModelStatus

        query = f"source_run_id = '{self._run}' AND name = '{MODEL_NAME}'"
        found = self.client.search_logged_models([self.experiment_id], query)
        return any(m.status == LoggedModelStatus.READY for m in found)

    def _log_model(self, model: Any, input_example: Any) -> None:
        import mlflow
        import mlflow.pytorch
        import torch

        previous = mlflow.get_tracking_uri()
        mlflow.set_tracking_uri(self.tracking_uri)
        try:
            with mlflow.start_run(run_id=self.run_id):
                mlflow.pytorch.log_model(
                    model,
                    name=MODEL_NAME,
                    input_example=input_example,
                    serialization_format="pickle",
                    # Explicit requirements: inference would start a subprocess per model.
                    pip_requirements=[f"torch=={torch.__version__.split('+')[0]}"],
                )
        finally:
            mlflow.set_tracking_uri(previous)
