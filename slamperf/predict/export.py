"""Export a trained model to TorchScript or ONNX, with its identity embedded in the file.

Both formats take the model's inputs (:attr:`~slamperf.predict.model_io.ModelInfo.inputs`:
``pair`` (B, 2, H, W) uint8 at the model's input size for a stereo model, ``range_image``
(B, 3, rows, cols) float32 for a lidar model, both for ``stereo+lidar``) and return
``probabilities`` (B, 2, K) float32, calibrated with the run's temperatures, and ``ood``
(B,) float32 out-of-distribution scores (see :mod:`slamperf.predict.model_io`). The file carries
:class:`~slamperf.predict.model_io.ModelInfo` (TorchScript: extra file ``slamperf.json``;
ONNX: metadata property ``slamperf``), so a predictor loading it knows K, the input kind and
sizes and a lidar model's projection parameters without the training run. Agreement with
PyTorch is tested to :data:`FP32_TOLERANCE`.
"""

from __future__ import annotations

import enum
import io
import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import onnx
import torch

from slamperf.atomic import atomic_path
from slamperf.errors import InferenceError
from slamperf.predict.fold import RawInputNet, fold_pool_into_classifier
from slamperf.predict.model_io import ModelInfo, ProbabilityNet, fixed_size
from slamperf.train.model import StereoNet

META_KEY = "slamperf"
VALIDATION_KEY = "slamperf.validation"  # what export measured: int8 vs fp32 on val
_OUR_KEYS = (META_KEY, VALIDATION_KEY)
FP32_TOLERANCE = 1e-5  # max |probability difference| of an fp32 export vs PyTorch eager
ONNX_OPSET = 17


class ExportFormat(enum.StrEnum):
    TORCHSCRIPT = "torchscript"
    ONNX = "onnx"


def torchscript_module(net: StereoNet, info: ModelInfo) -> torch.jit.ScriptModule:
    """Trace the probability network (its control flow does not depend on the data)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # torch.jit is deprecated, still supported
        return torch.jit.trace(ProbabilityNet(net, info.temperature).eval(), info.examples())


def onnx_model(net: StereoNet, info: ModelInfo) -> onnx.ModelProto:
    """ONNX graph with a dynamic batch axis and the model identity as metadata.

    Fixed to the input sizes (the predictor resizes and projects to them): adaptive pooling
    as matrix products or, where it only enlarges the map, folded into the first fully
    connected layer; the stereo input's normalisation folded into conv1, a range image's
    scaling kept in the graph (:mod:`slamperf.predict.fold`).
    """
    size = info.input_size
    range_size = info.projection.size if info.kind.lidar else None
    fixed = fold_pool_into_classifier(fixed_size(net, size, range_size))
    inner: StereoNet | RawInputNet = RawInputNet(fixed, size) if info.kind.stereo else fixed
    wrapped = ProbabilityNet(inner, info.temperature).eval()
    names = [spec.name for spec in info.inputs]
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation notices
        torch.onnx.export(
            wrapped,
            info.examples(),
            # torch types f as a path; its TorchScript exporter (dynamo=False) writes to a
            # file object as well
            buf,  # type: ignore[arg-type]
            dynamo=False,
            input_names=names,
            output_names=["probabilities", "ood"],
            dynamic_axes={name: {0: "batch"} for name in [*names, "probabilities", "ood"]},
            opset_version=ONNX_OPSET,
        )
    model = onnx.load_from_string(buf.getvalue())
    set_onnx_info(model, info)
    return model


def set_onnx_info(
    model: onnx.ModelProto, info: ModelInfo, validation: Mapping[str, Any] | None = None
) -> None:
    """Write (or replace) the ``slamperf`` metadata property (and ``slamperf.validation``)."""
    props = {p.key: p.value for p in model.metadata_props if p.key not in _OUR_KEYS}
    props[META_KEY] = info.to_json()
    if validation is not None:
        props[VALIDATION_KEY] = json.dumps(validation, sort_keys=True)
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)


def write_torchscript(
    module: torch.jit.ScriptModule,
    info: ModelInfo,
    out: Path,
    validation: Mapping[str, Any] | None = None,
) -> Path:
    """Save a traced module with its identity as ``slamperf.json``, atomically."""
    extra = {f"{META_KEY}.json": info.to_json()}
    if validation is not None:
        extra[f"{VALIDATION_KEY}.json"] = json.dumps(validation, sort_keys=True)
    with atomic_path(out) as tmp:
        torch.jit.save(module, str(tmp), _extra_files=extra)
    return Path(out)


def write_onnx(
    model: onnx.ModelProto,
    info: ModelInfo,
    out: Path,
    validation: Mapping[str, Any] | None = None,
) -> Path:
    """Save an ONNX graph with its identity (and validation record) as metadata, atomically."""
    set_onnx_info(model, info, validation)
    with atomic_path(out) as tmp:
        onnx.save(model, str(tmp))
    return Path(out)


def read_validation(path: Path) -> dict[str, Any] | None:
    """What ``slamperf export`` measured before writing ``path`` (None: exported unmeasured)."""
    if path.suffix == ".onnx":
        model = onnx.load(str(path), load_external_data=False)
        text = {p.key: p.value for p in model.metadata_props}.get(VALIDATION_KEY, "")
    else:
        extra = {f"{VALIDATION_KEY}.json": ""}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
        text = extra[f"{VALIDATION_KEY}.json"]
    return json.loads(text) if text else None


def export_model(net: StereoNet, info: ModelInfo, fmt: ExportFormat, out: Path) -> Path:
    """Write ``net`` (fp32) as ``fmt`` to ``out`` atomically."""
    if fmt == ExportFormat.TORCHSCRIPT:
        return write_torchscript(torchscript_module(net, info), info, out)
    return write_onnx(onnx_model(net, info), info, out)


def read_info(path: Path) -> tuple[ExportFormat, ModelInfo]:
    """Format and identity of an exported file (InferenceError if it is not one of ours)."""
    if path.suffix == ".onnx":
        try:
            model = onnx.load(str(path), load_external_data=False)
        except Exception as err:  # onnx raises DecodeError and others
            raise InferenceError(f"{path}: not a readable ONNX model: {err}") from err
        meta = {p.key: p.value for p in model.metadata_props}
        if META_KEY not in meta:
            raise InferenceError(f"{path}: ONNX model without slamperf metadata (K, input size)")
        return ExportFormat.ONNX, _parse(meta[META_KEY], path)
    extra = {f"{META_KEY}.json": ""}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as err:  # torch raises RuntimeError and others
        raise InferenceError(f"{path}: not a TorchScript file or ONNX model: {err}") from err
    if not extra[f"{META_KEY}.json"]:
        raise InferenceError(f"{path}: TorchScript file without slamperf.json (K, input size)")
    return ExportFormat.TORCHSCRIPT, _parse(extra[f"{META_KEY}.json"], path)


def _parse(text: str | bytes, path: Path) -> ModelInfo:
    try:
        data = json.loads(text)
    except ValueError as err:
        raise InferenceError(f"{path}: slamperf metadata is not JSON: {err}") from err
    return ModelInfo.from_mapping(data, str(path))
