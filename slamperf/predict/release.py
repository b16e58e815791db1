"""``slamperf export``: write a run's model as TorchScript/ONNX, int8 only where it is harmless.

Precision ``auto`` tries the int8 variants of :mod:`slamperf.predict.quantize` fastest first
(:data:`AUTO_ORDER`, the order ``benchmarks/bench_latency.py`` measures: ONNX
``int8-static``, then ``int8``; TorchScript ``int8``), measures each against fp32 on the
label table's validation split and keeps the first that passes
:data:`~slamperf.predict.quantize.RULE`; if none does, fp32 (:func:`choose`). Static
calibration uses evenly spaced frames of the train split. What was measured is written
into the exported file (:func:`slamperf.predict.export.read_validation`) and next to it
(same stem, ``.json``).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from slamperf.atomic import write_text
from slamperf.cache.dataset import CachedLidarDataset, CachedStereoDataset
from slamperf.config import read_yaml
from slamperf.errors import ConfigError, InferenceError
from slamperf.predict import export as ex
from slamperf.predict import quantize
from slamperf.predict.model_io import ModelInfo, checkpoint_path, load_trained
from slamperf.predict.runners import Runner, ort_runner, ort_session, torch_runner
from slamperf.train.data import (
    FusedDataset,
    LidarDataset,
    StereoDataset,
    TrainDataset,
    load_splits,
)
from slamperf.train.model import StereoNet

log = logging.getLogger(__name__)


class ExportPrecision(enum.StrEnum):
    FP32 = "fp32"
    INT8 = "int8"  # dynamic int8 linear layers
    INT8_STATIC = "int8-static"  # calibrated int8 convolutions + linear layers (ONNX only)
    AUTO = "auto"  # the fastest int8 variant whose validation change is negligible, else fp32


# fastest first: what AUTO tries, per format
AUTO_ORDER: dict[ex.ExportFormat, tuple[ExportPrecision, ...]] = {
    ex.ExportFormat.ONNX: (ExportPrecision.INT8_STATIC, ExportPrecision.INT8),
    ex.ExportFormat.TORCHSCRIPT: (ExportPrecision.INT8,),
}


class VariantUnavailable(InferenceError):
    """An int8 variant this architecture does not have (dynamic int8 of a ResNet)."""

    def __init__(self, precision: str, reason: str) -> None:
        super().__init__(f"{precision}: {reason}")
        self.precision = precision


@dataclass(frozen=True)
class Variant:
    """One exportable form of the model plus a runner for measuring it."""

    info: ModelInfo
    artefact: Any  # onnx.ModelProto or torch.jit.ScriptModule
    runner: Runner


def build_variant(
    net: StereoNet,
    info: ModelInfo,
    fmt: ex.ExportFormat,
    precision: ExportPrecision,
    calibration: np.ndarray | tuple[np.ndarray, ...] | None,
) -> Variant:
    info = dataclasses.replace(info, precision=precision.value)
    if fmt == ex.ExportFormat.ONNX:
        graph = ex.onnx_model(net, info)
        if precision == ExportPrecision.INT8:
            try:
                graph = quantize.quantize_onnx(graph)
            except InferenceError as err:
                raise VariantUnavailable(precision.value, str(err)) from err
        elif precision == ExportPrecision.INT8_STATIC:
            assert calibration is not None
            graph = quantize.quantize_onnx_static(graph, calibration)
        return Variant(info, graph, ort_runner(ort_session(graph, None)))
    if precision == ExportPrecision.INT8_STATIC:
        raise InferenceError("int8-static is an ONNX Runtime variant: use --format onnx")
    int8 = precision == ExportPrecision.INT8
    module = ex.torchscript_module(quantize.quantize_torch(net) if int8 else net, info)
    return Variant(info, module, torch_runner(module))


def run_table(run: Path) -> Path:
    """The label table a training run was trained on (``config.resolved.yaml``: train.table)."""
    config = checkpoint_path(run).parent / "config.resolved.yaml"
    try:
        table = Path(read_yaml(config)["train"]["table"])
    except (ConfigError, KeyError, TypeError) as err:
        raise InferenceError(
            f"{config}: cannot read train.table ({err}); precision auto measures int8 on a "
            "label table's val split: give one (--table) or choose --precision fp32"
        ) from err
    if not table.is_file():
        raise InferenceError(
            f"{config}: train.table {table} does not exist; give the table (--table) or "
            "choose --precision fp32"
        )
    return table


def input_dataset(
    frame: pd.DataFrame,
    info: ModelInfo,
    cache: Path | None = None,
    lidar_cache: Path | None = None,
) -> TrainDataset:
    """Label-table rows as the model's inputs (:attr:`ModelInfo.inputs`): stereo pairs at
    its input size (from ``cache`` if given), range images of its projection (from
    ``lidar_cache`` if given), or both."""
    kind = info.kind
    stereo = lidar = None
    if kind.stereo:
        stereo = (
            StereoDataset(frame, info.input_size)
            if cache is None
            else CachedStereoDataset(frame, cache, info.input_size, info.K)
        )
    if kind.lidar:
        lidar = (
            LidarDataset(frame, info.projection)
            if lidar_cache is None
            else CachedLidarDataset(frame, lidar_cache, info.projection, info.K)
        )
    if stereo is not None and lidar is not None:
        return FusedDataset(stereo, lidar)
    out = stereo if stereo is not None else lidar
    assert out is not None  # every kind reads a sensor
    return out


def labelled_splits(
    table: Path, info: ModelInfo, cache: Path | None, lidar_cache: Path | None = None
) -> tuple[TrainDataset, TrainDataset]:
    """The table's train and val splits as the model's inputs (:func:`input_dataset`)."""
    kind = info.kind
    if cache is not None and not kind.stereo:
        raise InferenceError(f"--cache {cache}: a {kind} model reads no stereo pairs")
    if lidar_cache is not None and not kind.lidar:
        raise InferenceError(f"--lidar-cache {lidar_cache}: a {kind} model reads no scans")
    splits = load_splits(Path(table), info.K, columns=kind.columns)
    return (
        input_dataset(splits.train, info, cache, lidar_cache),
        input_dataset(splits.val, info, cache, lidar_cache),
    )


def _measure(
    truth: np.ndarray, p32: np.ndarray, variant: Variant, val: TrainDataset
) -> quantize.QuantReport:
    _, probs = quantize.split_probabilities(variant.runner, val)
    return quantize.compare(truth, p32, probs, variant.info.K)


def choose(
    fp32: Variant,
    candidates: Iterable[Callable[[], Variant]],
    val: TrainDataset,
    rule: quantize.NegligibleRule = quantize.RULE,
) -> tuple[Variant, dict[str, dict[str, Any]]]:
    """The first of ``candidates`` (fastest first) whose change on ``val`` passes ``rule``.

    Candidates are built lazily: a static int8 variant that passes spares quantising the
    slower ones; one the architecture lacks (:class:`VariantUnavailable`) is skipped.
    Returns the chosen variant (``fp32`` if none passes) and the report of every variant
    tried, keyed by precision.
    """
    truth, p32 = quantize.split_probabilities(fp32.runner, val)
    reports: dict[str, dict[str, Any]] = {}
    for build in candidates:
        try:
            variant = build()
        except VariantUnavailable as err:
            reports[err.precision] = {"skipped": str(err), "negligible": False}
            log.info("%s skipped: %s", err.precision, err)
            continue
        report = _measure(truth, p32, variant, val)
        reports[variant.info.precision] = report.as_dict(rule)
        if report.negligible(rule):
            return variant, reports
        log.info("%s not negligible: %s", variant.info.precision, "; ".join(rule.failures(report)))
    return fp32, reports


def export_release(
    model: Path,
    fmt: ex.ExportFormat,
    out: Path,
    precision: ExportPrecision = ExportPrecision.FP32,
    table: Path | None = None,
    cache: Path | None = None,
    lidar_cache: Path | None = None,
) -> dict[str, Any]:
    """Export ``model`` (run dir / checkpoint) to ``out``; returns what was written and why.

    int8 variants are measured against fp32 on the table's val split when a table is given
    (``int8-static`` and ``auto`` need one: calibration uses the train split); ``cache`` and
    ``lidar_cache`` (a model that reads scans) are that table's preprocessing caches.
    """
    net, info = load_trained(model)
    if precision in (ExportPrecision.AUTO, ExportPrecision.INT8_STATIC) and table is None:
        raise InferenceError(
            f"--precision {precision} needs --table: int8 is chosen only after measuring its "
            "validation metric change against fp32 (and int8-static calibrates on train frames)"
        )
    if precision == ExportPrecision.INT8_STATIC and fmt != ex.ExportFormat.ONNX:
        raise InferenceError("int8-static is an ONNX Runtime variant: use --format onnx")
    train = val = calibration = None
    if table is not None and precision != ExportPrecision.FP32:
        # refuse bad input before exporting
        train, val = labelled_splits(table, info, cache, lidar_cache)
        calibration = quantize.calibration_inputs(train)
    fp32 = build_variant(net, info, fmt, ExportPrecision.FP32, None)
    candidates = AUTO_ORDER[fmt] if precision == ExportPrecision.AUTO else (precision,)
    chosen: Variant = fp32
    reports: dict[str, dict[str, Any]] = {}
    if precision != ExportPrecision.FP32:
        builds = [partial(build_variant, net, info, fmt, c, calibration) for c in candidates]
        if val is None:  # an explicit int8 without a table: written unmeasured
            chosen = builds[0]()
        elif precision == ExportPrecision.AUTO:
            chosen, reports = choose(fp32, builds, val)
        else:  # asked for by name: written whatever it costs, with that cost recorded
            chosen = builds[0]()
            truth, p32 = quantize.split_probabilities(fp32.runner, val)
            reports = {chosen.info.precision: _measure(truth, p32, chosen, val).as_dict()}
    summary = {
        "format": fmt.value,
        "precision": chosen.info.precision,
        "asked": precision.value,
        "source": str(model),
        "table": None if table is None else str(table),
        "quantization": reports,
        "calibration_frames": 0 if calibration is None else len(calibration[0]),
    }
    if fmt == ex.ExportFormat.ONNX:
        ex.write_onnx(chosen.artefact, chosen.info, out, summary)
    else:
        ex.write_torchscript(chosen.artefact, chosen.info, out, summary)
    summary = {"model": str(out), **summary}
    if reports:
        write_text(out.with_suffix(".json"), json.dumps(summary, indent=1, sort_keys=True) + "\n")
    log.info("exported %s (%s, %s)", out, fmt, chosen.info.precision)
    return summary
