"""``slamperf export``: write a run's model as TorchScript/ONNX, int8 only where it is harmless.

Precision ``auto`` quantises the linear layers (:mod:`slamperf.infer.quantize`), measures
both variants on the label table's validation split and writes the int8 one only when every
compared metric moves by at most :data:`~slamperf.infer.quantize.NEGLIGIBLE`; otherwise fp32.
The comparison is written next to the model (same stem, ``.json``).
"""

from __future__ import annotations

import enum
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torch.utils.data import Dataset

from slamperf.atomic import write_text
from slamperf.infer import export as ex
from slamperf.infer import quantize
from slamperf.infer.dataset import CachedStereoDataset
from slamperf.infer.errors import InferenceError
from slamperf.infer.model_io import ModelInfo, load_trained
from slamperf.infer.predictor import Runner, ort_runner, ort_session, torch_runner
from slamperf.learn.data import StereoDataset, load_splits
from slamperf.learn.model import StereoNet

log = logging.getLogger(__name__)


class ExportPrecision(enum.StrEnum):
    FP32 = "fp32"
    INT8 = "int8"
    AUTO = "auto"  # int8 if its validation metric change is negligible, else fp32


@dataclass(frozen=True)
class Variant:
    """One exportable form of the model plus a runner for measuring it."""

    info: ModelInfo
    artefact: Any  # onnx.ModelProto or torch.jit.ScriptModule
    runner: Runner


def _variant(net: StereoNet, info: ModelInfo, fmt: ex.ExportFormat, int8: bool) -> Variant:
    info = ModelInfo(info.arch, info.K, info.input_size, "int8" if int8 else "fp32")
    if fmt == ex.ExportFormat.ONNX:
        graph = ex.onnx_model(net, info)
        if int8:
            graph = quantize.quantize_onnx(graph)
        return Variant(info, graph, ort_runner(ort_session(graph, None)))
    module = ex.torchscript_module(quantize.quantize_torch(net) if int8 else net, info)
    return Variant(info, module, torch_runner(module))


def validation_set(table: Path, info: ModelInfo, cache: Path | None) -> Dataset:
    """The table's ``val`` split at the model's input size (from the cache when given)."""
    val = load_splits(Path(table), info.K).val
    if cache is not None:
        return CachedStereoDataset(val, cache, info.input_size, info.K)
    return StereoDataset(val, info.input_size)


def export_release(
    model: Path,
    fmt: ex.ExportFormat,
    out: Path,
    precision: ExportPrecision = ExportPrecision.FP32,
    table: Path | None = None,
    cache: Path | None = None,
) -> dict[str, Any]:
    """Export ``model`` (run dir / checkpoint) to ``out``; returns what was written and why."""
    net, info = load_trained(model)
    if precision == ExportPrecision.AUTO and table is None:
        raise InferenceError(
            "--precision auto needs --table: int8 is chosen only after measuring its "
            "validation metric change against fp32"
        )
    measure = precision != ExportPrecision.FP32 and table is not None
    dataset = validation_set(table, info, cache) if measure else None  # refuse early
    fp32 = _variant(net, info, fmt, int8=False)
    int8 = None if precision == ExportPrecision.FP32 else _variant(net, info, fmt, int8=True)
    report = None
    if int8 is not None and dataset is not None:
        truth, p32 = quantize.split_probabilities(fp32.runner, dataset)
        _, p8 = quantize.split_probabilities(int8.runner, dataset)
        report = quantize.compare(truth, p32, p8, info.K)
    chosen = fp32
    if precision == ExportPrecision.INT8 or (
        precision == ExportPrecision.AUTO and report is not None and report.negligible
    ):
        chosen = int8
    assert chosen is not None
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
        "quantization": report.as_dict() if report is not None else None,
    }
    if report is not None:
        write_text(out.with_suffix(".json"), json.dumps(summary, indent=1, sort_keys=True) + "\n")
    log.info("exported %s (%s, %s)", out, fmt, chosen.info.precision)
    return summary
