"""Evaluate a finished training run on its held-out split: ``slamperf evaluate``.

Why a stage of its own: the held-out numbers of the paper (test split when the label
table has one, else validation) should come from the final model as saved, by one code
path for every grid point, with the baselines' numbers beside them, and land in the same
MLflow run as the training. Training keeps what it needs while it runs (train/val metrics
per epoch for the loss curves); the evaluation reads the run directory afterwards
(``checkpoint.pt`` after the last epoch, ``result.json``, ``config.resolved.yaml``, see
docs/design.md "Training run") and never changes it.

Metrics are the training's own (:func:`slamperf.train.train.evaluate`, which calls
:func:`slamperf.train.metrics.class_metrics`); baselines are
:func:`slamperf.train.baselines.run_baselines`, fitted on the training split and scored on
the held-out split only. When the run's ``result.json`` already holds the baselines of that
split (``train.baselines: true``) they are taken from there instead of being fitted again.

Output folder: ``evaluation.json`` (written last, so its presence means the folder is
complete) with flat keys as in result.json — ``{split}.{head}.{metric}``,
``{split}.loss``, ``baseline.{name}.{split}.{head}.{metric}`` and ``matrices`` — and
``confusion.png``/``confusion.pdf`` (rows: the model and each baseline, columns: heads).
A classification run also gets its calibration on the same split
(:mod:`slamperf.train.calibration`): per head ``{split}.{head}.ece`` and
``{split}.{head}.nll`` with the temperature training fitted on val
(``{split}.{head}.temperature``; 1.0 for a run without one), ``*.ece_uncalibrated`` and
``*.nll_uncalibrated`` of the raw softmax, ECE with :data:`~slamperf.train.calibration.ECE_BINS`
equal-width bins, ``*.ece_floor`` (the ECE that perfectly calibrated probabilities would show
on this many frames: the noise an ECE is read against) and ``*.ece_crossfit`` (each half of
the split scaled by the temperature fitted on the other half: out of sample even where the
held-out split is the validation split the run's temperature was fitted on); and ``reliability.png``/``.pdf`` (rows: heads, columns: before and after
temperature scaling; bars: accuracy per confidence bin, the diagonal: perfect calibration).
The other metrics are those of the raw softmax (a temperature moves no argmax).
With the run's out-of-distribution reference (the checkpoint's ``calibration.ood``):
``{split}.ood.flagged`` (share of frames above the threshold) and, where the held-out
sequences have ``conditions.csv`` (synthetic ones), per condition ``{split}.ood.auroc.{c}``:
how well the score ranks frames under condition ``c`` (strength > 0) above frames under no
condition (sklearn's ``roc_auc_score``; absent when either group is empty) and
``{split}.ood.flagged.{c}``, the flag's recall on them. The question it answers: does the
flag find frames of a condition the training never saw (train without fog, test on fog).
Observers (:class:`slamperf.train.observer.EvaluationObserver`) are told the record and
files once both are written, as training tells its observers each epoch; in MLflow
(:meth:`slamperf.tracking.observer.MlflowObserver.on_evaluation`) the same numbers land in
the training's run with the prefix ``eval.`` (``eval.test.t.kappa``,
``eval.baseline.features.test.t.kappa``) at its last epoch, so they never mix with the
per-epoch histories training logged; files go under ``evaluation/``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from sklearn.metrics import roc_auc_score

from slamperf.atomic import write_text
from slamperf.config import read_yaml
from slamperf.errors import ConfigError, TrainingError
from slamperf.label.plots import read_conditions
from slamperf.train import checkpoint
from slamperf.train.baselines import HEADS, run_baselines
from slamperf.train.calibration import (
    ECE_BINS,
    FeatureStats,
    Reliability,
    crossfit_probabilities,
    ece,
    ece_floor,
    nll,
    reliability,
    softmax,
)
from slamperf.train.config import Formulation, TrainConfig, parse_train_config
from slamperf.train.data import Splits, TrainDataset, load_splits
from slamperf.train.model import StereoNet, build_network
from slamperf.train.observer import EvaluationObserver
from slamperf.train.targets import Targets
from slamperf.train.train import build_datasets, device_for, split_outputs, torch_settings
from slamperf.train.train import evaluate as evaluate_split

log = logging.getLogger(__name__)

RUN_FILES = ("checkpoint.pt", "result.json", "config.resolved.yaml")
EVALUATION_FILE = "evaluation.json"
PLOT_STEM = "confusion"
RELIABILITY_STEM = "reliability"


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate_run` wrote: the evaluation record and its files."""

    record: dict[str, Any]
    files: list[Path]

    @property
    def split(self) -> str:
        return self.record["split"]


def _read_run(run_dir: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(resolved config, result) of a finished run; refuses an unfinished or foreign folder."""
    missing = [name for name in RUN_FILES if not (run_dir / name).is_file()]
    if missing:
        raise TrainingError(
            f"{run_dir}: missing {missing}; expected a finished training run directory "
            f"({', '.join(RUN_FILES)}; result.json is written when training ends)"
        )
    try:
        config = read_yaml(run_dir / "config.resolved.yaml")
        result = json.loads((run_dir / "result.json").read_text())
    except (OSError, ValueError, ConfigError) as err:
        raise TrainingError(f"{run_dir}: unreadable run files: {err}") from err
    if not isinstance(config, Mapping) or "train" not in config:
        raise TrainingError(
            f"{run_dir}/config.resolved.yaml: no 'train' section; expected the resolved config "
            "slamperf train writes"
        )
    return dict(config), result


def _targets(ckpt: Mapping[str, Any], K: int, path: Path) -> Targets:
    """The training's target transform as saved in the checkpoint (regression statistics)."""
    try:
        saved = ckpt["targets"]
        return Targets(
            Formulation(saved["formulation"]),
            K,
            np.asarray(saved["log1p_mean"], dtype=np.float64),
            np.asarray(saved["log1p_std"], dtype=np.float64),
            np.asarray(saved["edges"], dtype=np.float64),
        )
    except (KeyError, ValueError, TypeError) as err:
        raise TrainingError(f"{path}: checkpoint has no usable 'targets' entry ({err!r})") from err


def _final_model(
    cfg: TrainConfig, path: Path
) -> tuple[StereoNet, Targets, dict[str, float], dict[str, Any]]:
    """The model as training left it after its last epoch (not a mid-epoch checkpoint), its
    targets, its temperature per head (1.0 where training fitted none) and its
    out-of-distribution reference (empty where training fitted none)."""
    ckpt = checkpoint.load(path, checkpoint.model_identity(cfg))
    if (ckpt.get("epoch"), ckpt.get("step")) != (cfg.epochs, 0):
        raise TrainingError(
            f"{path}: checkpoint is at epoch {ckpt.get('epoch')} step {ckpt.get('step')}; "
            f"expected the end of training (epoch {cfg.epochs} step 0)"
        )
    model = build_network(cfg.model, cfg.K, None)
    model.load_state_dict(ckpt["model"])
    calibration = ckpt.get("calibration") or {}
    saved = calibration.get("temperature", {})
    temperature = {head: float(saved.get(head, 1.0)) for head in HEADS}
    return model, _targets(ckpt, cfg.K, path), temperature, dict(calibration.get("ood") or {})


def held_out(splits: Splits) -> str:
    """``test`` when the table has a test split, else ``val``."""
    return "test" if len(splits.test) else "val"


def _baselines(
    splits: Splits,
    split: str,
    cfg: TrainConfig,
    result: Mapping[str, Any],
    datasets: Mapping[str, TrainDataset],
) -> tuple[dict[str, float], dict[str, list[list[float]]], str]:
    """Baselines on ``split``: from result.json when training computed them, else fitted.

    ``datasets``: the run's Datasets by split (its cache when it had one), for the features.
    """

    def of_split(key: str) -> bool:
        parts = key.split(".")
        return parts[0] == "baseline" and len(parts) > 3 and parts[2] == split

    metrics = {k: v for k, v in result.items() if of_split(k)}
    if metrics:
        matrices = {k: v for k, v in (result.get("matrices") or {}).items() if of_split(k)}
        return metrics, matrices, "result.json"
    empty = splits.train.iloc[:0]
    # only the training split (to fit) and the held-out one: no features of the other split
    subset = Splits(
        train=splits.train,
        val=splits.val if split == "val" else empty,
        test=splits.test if split == "test" else empty,
    )
    metrics, matrices = run_baselines(
        subset, cfg.K, cfg.seed, datasets, cfg.model.input, cfg.model.range_image
    )
    keep = {k: v for k, v in metrics.items() if of_split(k)}
    return keep, {k: v for k, v in matrices.items() if of_split(k)}, "computed"


def _confusion_figure(record: Mapping[str, Any], stem: Path) -> list[Path]:
    """Confusion matrices of the model and every baseline on the evaluated split."""
    from slamperf.tracking.plots import draw_matrix, new_figure, save_figure

    split, matrices = record["split"], record["matrices"]
    rows = [("model", split)] + [
        (name, f"baseline.{name}.{split}") for name in record["baseline_names"]
    ]
    fig = new_figure(6.4, 2.9 * len(rows))
    axes = fig.subplots(len(rows), len(HEADS), squeeze=False)
    for r, (name, prefix) in enumerate(rows):
        for h, head in enumerate(HEADS):
            kappa = record[f"{prefix}.{head}.kappa"]
            title = f"{name}, {head} ({split}, QWK {kappa:.2f})"
            draw_matrix(axes[r, h], matrices[f"{prefix}.{head}.confusion"], title, fmt=".0f")
    fig.suptitle(f"confusion matrices ({split}, {record['counts'][split]} frames)")
    return save_figure(fig, stem)


def _calibration(
    logits: np.ndarray, classes: np.ndarray, temperature: Mapping[str, float], split: str
) -> tuple[dict[str, float], dict[str, tuple[Reliability, Reliability]]]:
    """ECE and NLL before/after temperature scaling per head; the reliability bins of both."""
    metrics: dict[str, float] = {}
    bins: dict[str, tuple[Reliability, Reliability]] = {}
    for h, head in enumerate(HEADS):
        z, y, t = logits[:, h], classes[:, h], temperature[head]
        scaled = softmax(z, t)
        before, after = reliability(softmax(z), y), reliability(scaled, y)
        bins[head] = (before, after)
        metrics.update(
            {
                f"{split}.{head}.temperature": t,
                f"{split}.{head}.ece_uncalibrated": before.ece,
                f"{split}.{head}.ece": after.ece,
                f"{split}.{head}.ece_floor": ece_floor(scaled),
                f"{split}.{head}.ece_crossfit": ece(crossfit_probabilities(z, y), y),
                f"{split}.{head}.nll_uncalibrated": nll(z, y),
                f"{split}.{head}.nll": nll(z, y, t),
            }
        )
    return metrics, bins


def ood_metrics(frame: pd.DataFrame, scores: np.ndarray, threshold: float) -> dict[str, float]:
    """Flag rate ``flagged``, and per condition ``c`` of the sequences' ``conditions.csv`` the
    AUROC of the score (``auroc.c``) and the flag's recall (``flagged.c``) (module docstring);
    ``frame``: rows with ``image_0`` and ``frame``; ``scores[i]`` belongs to row ``i``. The
    monitor scores its stream's frames with it too."""
    flagged = scores > threshold
    metrics = {"flagged": float(flagged.mean())}
    parts = []
    for seq_dir, rows in frame.groupby(frame["image_0"].map(lambda p: str(Path(p).parent.parent))):
        conditions = read_conditions(Path(seq_dir))
        if conditions is None:
            return metrics  # a sequence without conditions: no clean/condition split to score
        idx = rows.index.to_numpy()
        parts.append(rows[["frame"]].assign(row=idx).merge(conditions, on="frame", how="left"))
    strengths = pd.concat(parts).sort_values("row").drop(columns=["frame", "row"]).fillna(0.0)
    clean = (strengths.to_numpy() <= 0).all(axis=1)
    for name in strengths.columns:
        under = strengths[name].to_numpy() > 0
        if under.any() and clean.any():
            chosen = under | clean
            metrics[f"auroc.{name}"] = float(roc_auc_score(under[chosen], scores[chosen]))
            metrics[f"flagged.{name}"] = float(flagged[under].mean())
    return metrics


def _reliability_figure(
    bins: Mapping[str, tuple[Reliability, Reliability]], split: str, stem: Path
) -> list[Path]:
    """Reliability diagrams: accuracy per confidence bin against the diagonal, per head,
    before and after temperature scaling."""
    from slamperf.tracking.plots import new_figure, save_figure

    fig = new_figure(6.4, 2.9 * len(bins))
    axes = fig.subplots(len(bins), 2, squeeze=False)
    for r, (head, pair) in enumerate(bins.items()):
        for c, (name, rel) in enumerate(
            zip(("raw softmax", "temperature-scaled"), pair, strict=True)
        ):
            ax = axes[r, c]
            centres, width = (rel.edges[:-1] + rel.edges[1:]) / 2, np.diff(rel.edges)
            full = rel.counts > 0
            ax.bar(centres[full], rel.accuracy[full], width[full], edgecolor="black",
                   linewidth=0.5, label="accuracy")  # fmt: skip
            ax.plot(rel.confidence[full], rel.accuracy[full], "o", color="tab:red", ms=3,
                    label="(confidence, accuracy)")  # fmt: skip
            ax.plot([0, 1], [0, 1], "--", color="grey", linewidth=0.8)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ax.set_xlabel("confidence (top probability)")
            ax.set_ylabel("accuracy")
            ax.set_title(f"{head}, {name} (ECE {rel.ece:.3f})")
    axes[0, 0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"reliability ({split}, {ECE_BINS} equal-width bins)")
    return save_figure(fig, stem)


def read_evaluation(out_dir: str | Path) -> dict[str, Any]:
    """The record :func:`evaluate_run` wrote into ``out_dir`` (its ``evaluation.json``)."""
    path = Path(out_dir) / EVALUATION_FILE
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise TrainingError(
            f"{path}: unreadable evaluation ({err}); expected the JSON `slamperf evaluate` writes"
        ) from err
    if not isinstance(record, dict) or "split" not in record:
        raise TrainingError(f"{path}: not an evaluation record (expected an object with 'split')")
    return record


def evaluate_run(
    run_dir: str | Path,
    out_dir: str | Path,
    table: str | Path | None = None,
    observers: Sequence[EvaluationObserver] = (),
) -> Evaluation:
    """Evaluate ``run_dir``'s final model on the held-out split of ``table``; write ``out_dir``.

    ``table``: the label table (default: the run's ``train.table``); its splits must be the
    ones the model was trained with (same rows marked train), which the caller vouches for.
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    config, result = _read_run(run_dir)
    if table is not None:
        config = {**config, "train": {**config["train"], "table": str(table)}}
    cfg = parse_train_config(config)
    splits = load_splits(cfg.table, cfg.K, cfg.fold, cfg.model.input.columns)
    split = held_out(splits)
    device = device_for(cfg)
    with torch_settings(cfg, device):
        model, targets, temperature, ood = _final_model(cfg, run_dir / "checkpoint.pt")
        model = model.to(device)
        frame = getattr(splits, split)
        datasets = build_datasets(cfg, splits)  # the run's train.cache when it had one
        metrics, matrices = evaluate_split(model, datasets[split], cfg, targets, device, split)
        bins: dict[str, tuple[Reliability, Reliability]] = {}
        if cfg.model.formulation == Formulation.CLASSIFICATION:
            logits, features, classes = split_outputs(model, datasets[split], cfg, device)
            calibrated, bins = _calibration(logits, classes, temperature, split)
            metrics.update(calibrated)
            if ood:
                stats = FeatureStats(np.asarray(ood["mean"]), np.asarray(ood["scale"]))
                scores = stats.score(features)
                frame_rows = frame.reset_index(drop=True)
                flagged = ood_metrics(frame_rows, scores, float(ood["threshold"]))
                metrics.update({f"{split}.ood.{k}": v for k, v in flagged.items()})
    base_metrics, base_matrices, source = _baselines(splits, split, cfg, result, datasets)
    names = sorted({k.split(".")[1] for k in base_metrics})
    record: dict[str, Any] = {
        **metrics,
        **base_metrics,
        "matrices": {**matrices, **base_matrices},
        "split": split,
        "counts": {"train": len(splits.train), split: len(frame)},
        "baseline_names": names,
        "baselines_from": source,
        "epochs": cfg.epochs,
        "run_dir": str(run_dir.resolve()),
        "table": str(cfg.table),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    files = _confusion_figure(record, out_dir / PLOT_STEM)
    if bins:
        files += _reliability_figure(bins, split, out_dir / RELIABILITY_STEM)
    path = out_dir / EVALUATION_FILE
    write_text(path, json.dumps(record, indent=1, sort_keys=True) + "\n")
    log.info(
        "%s: %s (%d frames) t.kappa %.3f r.kappa %.3f -> %s",
        run_dir,
        split,
        len(frame),
        record[f"{split}.t.kappa"],
        record[f"{split}.r.kappa"],
        path,
    )
    evaluation = Evaluation(record, [*files, path])
    for observer in observers:
        observer.on_evaluation(evaluation.record, evaluation.files)
    return evaluation
