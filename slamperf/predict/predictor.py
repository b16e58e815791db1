"""The online predictor: two uint8 camera images (or a lidar scan, or both) in, per-head
class probabilities out.

``Predictor.load(model).predict(left, right)`` is what a robot's process embeds: ``left``
and ``right`` are the raw grey frames of camera 0 and camera 1 ((H, W) uint8, equal
sizes); they are resized to the model's input size with the same filter as training
(cv2 INTER_AREA, :mod:`slamperf.cache.cache`) and the result is ``(2, K)`` float32, row 0
the translational head, row 1 the rotational head, each row summing to 1, calibrated by the
temperature per head training fitted on val (:mod:`slamperf.train.calibration`).
``Predictor.load(model).score(left, right)`` adds the frame's out-of-distribution score and
flag (:class:`Prediction`): probabilities of a frame unlike the training data mean little,
however calibrated, and a consumer (``slamperf monitor``) should say so instead of acting on
them. ``Predictor.temperature`` and ``Predictor.ood_threshold`` say what was fitted.

A lidar model (``train.model.input: lidar``) takes the scan instead: ``predict(scan=points)``
with ``points`` (N, 4) x, y, z, reflectance as :func:`slamperf.kitti.load_velodyne` reads a
``.bin``; it is projected to the range image with the run's own parameters by the one
projection training and the cache use (:func:`slamperf.cache.range_image.project`). A
``stereo+lidar`` model takes both: ``predict(left, right, scan=points)``.

Backends (:class:`InferenceBackend`): PyTorch eager, TorchScript, ONNX Runtime (CPU, full graph
optimisation). ``model`` is a training run directory / checkpoint (any backend, exported in
memory) or a file written by ``slamperf export`` (its own backend and precision). Precision
``auto`` (``slamperf predict``'s default) exports a run the way ``slamperf export
--precision auto`` does: the fastest int8 variant whose change on the validation split
passes :data:`slamperf.predict.quantize.RULE`, else fp32; ``Predictor.validation`` holds what
was measured.
"""

from __future__ import annotations

import dataclasses
import enum
import tempfile
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from slamperf.cache.range_image import project
from slamperf.errors import InferenceError
from slamperf.predict import export as export_mod
from slamperf.predict import quantize, release
from slamperf.predict.export import ExportFormat
from slamperf.predict.model_io import ModelInfo, ProbabilityNet, load_trained, trained_input
from slamperf.predict.runners import Runner, ort_runner, ort_session, torch_runner
from slamperf.train.config import InputKind


class InferenceBackend(enum.StrEnum):
    EAGER = "eager"
    TORCHSCRIPT = "torchscript"
    ONNXRUNTIME = "onnxruntime"


class Precision(enum.StrEnum):
    FP32 = "fp32"
    INT8 = "int8"  # dynamic int8 linear layers (see slamperf.predict.quantize)
    INT8_STATIC = "int8-static"  # calibrated int8 convolutions + linear layers, ONNX Runtime
    # the fastest variant whose change on the validation split passes quantize.RULE
    # (slamperf.predict.release.choose); an exported file: its own precision; eager: fp32
    AUTO = "auto"


def _is_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        return any(n.endswith(f"extra/{export_mod.META_KEY}.json") for n in z.namelist())


def model_input(model: str | Path) -> InputKind:
    """The sensors ``model`` (a run directory, checkpoint or exported file) reads, without
    loading its network: what a caller must check its sequence for before streaming it."""
    path = Path(model)
    if path.is_file() and (path.suffix == ".onnx" or _is_torchscript(path)):
        return export_mod.read_info(path)[1].kind
    return trained_input(path)


@dataclass(frozen=True)
class Prediction:
    """One frame: calibrated probabilities (2, K) float32 and its out-of-distribution score.

    ``ood``: the mean squared standardised distance of the frame's penultimate features to
    the training split's (about 1 for training-like frames; higher is stranger);
    ``out_of_distribution``: ``ood`` above the model's threshold (the 95th percentile of the
    validation frames' scores), False when the model has none (trained before it existed).
    """

    probabilities: np.ndarray
    ood: float
    out_of_distribution: bool


class Predictor:
    """Per-frame classifier of a stereo pair, a scan or both; see the module docstring."""

    def __init__(
        self,
        runner: Runner,
        info: ModelInfo,
        backend: InferenceBackend,
        validation: Mapping[str, Any] | None = None,
    ) -> None:
        self.runner = runner
        self.info = info
        self.backend = backend
        self.validation = validation  # what export measured (export.read_validation)
        # one batch-of-1 buffer per model input (ModelInfo.inputs)
        self._batch = [np.empty((1, *spec.shape), spec.dtype) for spec in info.inputs]

    @property
    def temperature(self) -> tuple[float, float]:
        """(T_t, T_r) the heads' logits are divided by (1.0: uncalibrated)."""
        return self.info.temperature

    @property
    def ood_threshold(self) -> float | None:
        """Scores above it are flagged; None: the model has no feature statistics."""
        return self.info.ood_threshold

    def flags(self, ood: np.ndarray) -> np.ndarray:
        """(B,) scores -> (B,) bool out-of-distribution flags (all False without a threshold)."""
        if self.ood_threshold is None:
            return np.zeros(np.shape(ood), bool)
        return np.asarray(ood) > self.ood_threshold

    @classmethod
    def load(
        cls,
        model: str | Path,
        backend: InferenceBackend = InferenceBackend.ONNXRUNTIME,
        precision: Precision | None = None,
        threads: int | None = None,
        calibration: np.ndarray | Sequence[np.ndarray] | None = None,
        table: Path | None = None,
    ) -> Predictor:
        """Load ``model`` for ``backend``; ``threads`` (eager/TorchScript: process-wide torch
        threads; ONNX Runtime: the session's intra-op threads; OpenCV's resize: process-wide);
        None keeps the defaults.

        ``precision``: None = an exported file's own, fp32 for a run; ``calibration``:
        training frames per model input ((N, 2, H, W) uint8 pairs, (N, 3, rows, cols) range
        images; :func:`slamperf.predict.quantize.calibration_inputs`), needed for
        ``int8-static`` of a run; ``table``:
        the label table whose val split ``auto`` measures on (default: the run's own,
        :func:`slamperf.predict.release.run_table`).
        """
        path = Path(model)
        if threads:  # resizing is part of predict: OpenCV gets the same budget
            cv2.setNumThreads(threads)
        if threads and backend != InferenceBackend.ONNXRUNTIME:
            torch.set_num_threads(threads)
        if path.is_file() and path.suffix == ".onnx":
            _, info = export_mod.read_info(path)
            cls._check_file_backend(path, backend, InferenceBackend.ONNXRUNTIME, precision, info)
            validation = export_mod.read_validation(path)
            return cls(ort_runner(ort_session(path, threads)), info, backend, validation)
        if path.is_file() and _is_torchscript(path):
            _, info = export_mod.read_info(path)
            cls._check_file_backend(path, backend, InferenceBackend.TORCHSCRIPT, precision, info)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                module = torch.jit.load(str(path), map_location="cpu")
            validation = export_mod.read_validation(path)
            return cls(torch_runner(module.eval()), info, backend, validation)
        if precision == Precision.AUTO:
            return cls._auto(path, backend, threads, table)
        net, info = load_trained(path)
        precision = precision or Precision.FP32
        info = dataclasses.replace(info, precision=precision.value)
        if precision == Precision.INT8_STATIC and (
            backend != InferenceBackend.ONNXRUNTIME or calibration is None
        ):
            raise InferenceError(
                f"{path}: int8-static runs on onnxruntime and needs calibration pairs "
                "(or export it once: slamperf export --format onnx --precision int8-static "
                "--table TABLE)"
            )
        if backend == InferenceBackend.ONNXRUNTIME:
            graph = export_mod.onnx_model(net, info)
            if precision == Precision.INT8:
                graph = quantize.quantize_onnx(graph)
            elif precision == Precision.INT8_STATIC:
                assert calibration is not None  # refused above
                graph = quantize.quantize_onnx_static(graph, calibration)
            return cls(ort_runner(ort_session(graph, threads)), info, backend)
        if precision == Precision.INT8:
            net = quantize.quantize_torch(net)
        if backend == InferenceBackend.TORCHSCRIPT:
            return cls(torch_runner(export_mod.torchscript_module(net, info)), info, backend)
        return cls(torch_runner(ProbabilityNet(net, info.temperature).eval()), info, backend)

    @classmethod
    def _auto(
        cls, run: Path, backend: InferenceBackend, threads: int | None, table: Path | None
    ) -> Predictor:
        """Export ``run`` with precision auto (in memory, via a temporary file) and load it."""
        if backend == InferenceBackend.EAGER:  # the reference backend: int8 only when asked by name
            return cls.load(run, backend, Precision.FP32, threads)
        fmt = (
            ExportFormat.ONNX
            if backend == InferenceBackend.ONNXRUNTIME
            else ExportFormat.TORCHSCRIPT
        )
        table = table or release.run_table(run)
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / ("model.onnx" if fmt == ExportFormat.ONNX else "model.ts")
            release.export_release(run, fmt, out, release.ExportPrecision.AUTO, table)
            return cls.load(out, backend, threads=threads)

    @staticmethod
    def _check_file_backend(
        path: Path,
        asked: InferenceBackend,
        own: InferenceBackend,
        precision: Precision | None,
        info: ModelInfo,
    ) -> None:
        if asked != own:
            raise InferenceError(
                f"{path}: an exported {own} file runs on backend {own}, not {asked}"
            )
        if precision not in (None, Precision.AUTO) and precision.value != info.precision:
            raise InferenceError(
                f"{path}: exported as {info.precision}; precision {precision} was asked for "
                "(quantisation happens at export: slamperf export --precision)"
            )

    @staticmethod
    def _check_image(name: str, image: object) -> np.ndarray:
        if not isinstance(image, np.ndarray):
            raise InferenceError(f"{name}: expected a numpy array, got {type(image).__name__}")
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        if image.dtype != np.uint8 or image.ndim != 2 or image.size == 0:
            raise InferenceError(
                f"{name}: expected a grey (H, W) uint8 image, got {image.dtype} {image.shape}"
            )
        return image

    def predict(
        self,
        left: np.ndarray | None = None,
        right: np.ndarray | None = None,
        *,
        scan: np.ndarray | None = None,
    ) -> np.ndarray:
        """left, right: (H, W) uint8 frames of camera 0 / 1 and/or ``scan`` (N, 4) points, as
        the model reads (module docstring) -> (2, K) float32 probabilities."""
        return self.score(left, right, scan=scan).probabilities

    def _sensors(self, left: object, right: object, scan: object) -> None:
        """Refuse a frame without the sensors the model reads, or with one it does not."""
        kind = self.info.kind
        stereo = left is not None or right is not None
        if kind.stereo and (left is None or right is None):
            raise InferenceError(
                f"a {kind} model reads the stereo pair: give both left and right images"
            )
        if kind.lidar and scan is None:
            raise InferenceError(f"a {kind} model reads the lidar scan: give scan=(N, 4) points")
        if stereo and not kind.stereo:
            raise InferenceError(f"a {kind} model reads no camera images; give only the scan")
        if scan is not None and not kind.lidar:
            raise InferenceError(f"a {kind} model reads no lidar scan; give only the images")

    def _put_pair(self, buffer: np.ndarray, left: object, right: object) -> None:
        left = self._check_image("left", left)
        right = self._check_image("right", right)
        if left.shape != right.shape:
            raise InferenceError(
                f"left image is {left.shape[1]}x{left.shape[0]} but right is "
                f"{right.shape[1]}x{right.shape[0]} (WxH): a stereo pair needs equal sizes"
            )
        height, width = self.info.input_size
        for i, image in enumerate((left, right)):
            if image.shape == (height, width):
                buffer[0, i] = image
            else:
                cv2.resize(image, (width, height), dst=buffer[0, i], interpolation=cv2.INTER_AREA)

    def score(
        self,
        left: np.ndarray | None = None,
        right: np.ndarray | None = None,
        *,
        scan: np.ndarray | None = None,
    ) -> Prediction:
        """One frame (see :meth:`predict`) -> :class:`Prediction`."""
        self._sensors(left, right, scan)
        for spec, buffer in zip(self.info.inputs, self._batch, strict=True):
            if spec.name == "pair":
                self._put_pair(buffer, left, right)
            else:
                project(np.asarray(scan), self.info.projection, "scan", out=buffer[0])
        probs, ood = self.runner(*self._batch)
        return Prediction(probs[0].copy(), float(ood[0]), bool(self.flags(ood)[0]))

    def predict_pairs(self, pairs: np.ndarray) -> np.ndarray:
        """pairs: (B, 2, H, W) uint8 already at the input size -> (B, 2, K) float32."""
        return self.score_pairs(pairs)[0]

    def score_pairs(self, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pairs: (B, 2, H, W) uint8 at the input size -> probabilities (B, 2, K) float32,
        out-of-distribution scores (B,) float32 (flag them with :meth:`flags`)."""
        return self.score_batch(pairs)

    def predict_batch(self, *inputs: np.ndarray) -> np.ndarray:
        """The model's inputs, batch first (:attr:`ModelInfo.inputs`) -> (B, 2, K) float32."""
        return self.score_batch(*inputs)[0]

    def score_batch(self, *inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's inputs, batch first and at their sizes (stereo pairs resized, range
        images projected) -> probabilities (B, 2, K) float32, out-of-distribution scores
        (B,) float32."""
        specs = self.info.inputs
        if len(inputs) != len(specs):
            names = ", ".join(spec.name for spec in specs)
            raise InferenceError(
                f"a {self.info.input} model takes {len(specs)} input(s) ({names}), "
                f"got {len(inputs)}"
            )
        for spec, x in zip(specs, inputs, strict=True):
            if x.dtype != spec.dtype or x.ndim != 4 or x.shape[1:] != spec.shape:
                raise InferenceError(
                    f"{spec.name}: expected {spec.describe()} at the model's input size, got "
                    f"{x.dtype} {x.shape}"
                )
            if len(x) != len(inputs[0]):
                raise InferenceError(
                    f"{spec.name}: {len(x)} frames but {specs[0].name} has {len(inputs[0])}"
                )
        return self.runner(*(np.ascontiguousarray(x) for x in inputs))


def expected_class(probs: np.ndarray) -> np.ndarray:
    """(..., K) probabilities -> (...) expected class sum_k k p_k (an ordinal score in [0, K-1])."""
    return probs @ np.arange(probs.shape[-1], dtype=probs.dtype)
