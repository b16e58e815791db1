"""``slamperf export``: write a run's model as TorchScript/ONNX, int8 only where it is harmless.

Precision ``auto`` tries the int8 variants of :mod:`slamperf.infer.quantize`, fastest first
(ONNX: ``int8-static``, then ``int8``; TorchScript: ``int8``), measures each against fp32 on
the label table's validation split and writes the first whose every compared metric moves by
at most :data:`~slamperf.infer.quantize.NEGLIGIBLE`; if none does, fp32. Static calibration
uses evenly spaced frames of the train split. The comparisons are written next to the model
(same stem, ``.json``).
"""

from __future__ import annotations

import enum
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from slamperf.atomic import write_text
from slamperf.errors import InferenceError
from slamperf.infer import export as ex
from slamperf.infer import quantize
from slamperf.infer.dataset import CachedStereoDataset
from slamperf.infer.model_io import ModelInfo, load_trained
from slamperf.infer.predictor import Runner, ort_runner, ort_session, torch_runner
from slamperf.learn.data import StereoDataset, load_splits
from slamperf.learn.model import StereoNet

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


@dataclass(frozen=True)
class Variant:
    """One exportable form of the model plus a runner for measuring it."""

    info: ModelInfo
    artefact: Any  # onnx.ModelProto or torch.jit.ScriptModule
    runner: Runner


def _variant(
    net: StereoNet,
    info: ModelInfo,
    fmt: ex.ExportFormat,
    precision: ExportPrecision,
    calibration: np.ndarray | None,
) -> Variant:
    info = ModelInfo(info.arch, info.K, info.input_size, precision.value)
    if fmt == ex.ExportFormat.ONNX:
        graph = ex.onnx_model(net, info)
        if precision == ExportPrecision.INT8:
            graph = quantize.quantize_onnx(graph)
        elif precision == ExportPrecision.INT8_STATIC:
            assert calibration is not None
            graph = quantize.quantize_onnx_static(graph, calibration)
        return Variant(info, graph, ort_runner(ort_session(graph, None)))
    if precision == ExportPrecision.INT8_STATIC:
        raise InferenceError("int8-static is an ONNX Runtime variant: use --format onnx")
    int8 = precision == ExportPrecision.INT8
    module = ex.torchscript_module(quantize.quantize_torch(net) if int8 else net, info)
    return Variant(info, module, torch_runner(module))


def labelled_splits(table: Path, info: ModelInfo, cache: Path | None) -> tuple[Dataset, Dataset]:
    """The table's train and val splits at the model's input size (from the cache if given)."""
    splits = load_splits(Path(table), info.K)
    if cache is not None:
        return tuple(CachedStereoDataset(f, cache, info.input_size, info.K)
                     for f in (splits.train, splits.val))  # fmt: skip
    return StereoDataset(splits.train, info.input_size), StereoDataset(splits.val, info.input_size)


def export_release(
    model: Path,
    fmt: ex.ExportFormat,
    out: Path,
    precision: ExportPrecision = ExportPrecision.FP32,
    table: Path | None = None,
    cache: Path | None = None,
) -> dict[str, Any]:
    """Export ``model`` (run dir / checkpoint) to ``out``; returns what was written and why.

    int8 variants are measured against fp32 on the table's val split when a table is given
    (``int8-static`` and ``auto`` need one: calibration uses the train split).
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
        train, val = labelled_splits(table, info, cache)  # refuse bad input before exporting
        calibration = quantize.calibration_pairs(train)
    fp32 = _variant(net, info, fmt, ExportPrecision.FP32, None)
    candidates = AUTO_ORDER[fmt] if precision == ExportPrecision.AUTO else (precision,)
    chosen, reports = fp32, {}
    if precision != ExportPrecision.FP32:
        truth, p32 = (None, None) if val is None else quantize.split_probabilities(fp32.runner, val)
        for candidate in candidates:
            variant = _variant(net, info, fmt, candidate, calibration)
            if val is not None:
                _, p8 = quantize.split_probabilities(variant.runner, val)
                report = quantize.compare(truth, p32, p8, info.K)
                reports[candidate.value] = report.as_dict()
                if precision == ExportPrecision.AUTO and not report.negligible:
                    continue
            chosen = variant
            break
    if fmt == ex.ExportFormat.ONNX:
        ex.write_onnx(chosen.artefact, chosen.info, out)
    else:
        ex.write_torchscript(chosen.artefact, chosen.info, out)
    summary = {
        "model": str(out),
        "format": fmt.value,
        "precision": chosen.info.precision,
        "asked": precision.value,
        "source": str(model),
        "quantization": reports,
        "calibration_frames": 0 if calibration is None else len(calibration),
    }
    if reports:
        write_text(out.with_suffix(".json"), json.dumps(summary, indent=1, sort_keys=True) + "\n")
    log.info("exported %s (%s, %s)", out, fmt, chosen.info.precision)
    return summary
