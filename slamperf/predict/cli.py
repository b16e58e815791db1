"""CLI: ``slamperf predict``, ``slamperf export`` (thin wrappers)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from slamperf.errors import InferenceError
from slamperf.predict.export import ExportFormat
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor
from slamperf.predict.release import ExportPrecision, export_release
from slamperf.predict.stream import predict_sequence


def _predict(args: argparse.Namespace) -> int:
    predictor = Predictor.load(
        args.model,
        InferenceBackend(args.backend),
        Precision(args.precision),
        threads=args.threads,
        table=Path(args.table) if args.table else None,
    )
    table = predict_sequence(predictor, Path(args.sequence), Path(args.out))
    latency = table["latency_ms"].to_numpy()
    summary = {
        "out": args.out,
        "frames": len(table),
        "backend": args.backend,
        "precision": predictor.info.precision,
        "validation": predictor.validation,
        "latency_ms_median": float(np.median(latency)),
        "latency_ms_p99": float(np.percentile(latency, 99)),
    }
    print(json.dumps(summary, indent=1))
    return 0


def _export(args: argparse.Namespace) -> int:
    fmt, out = ExportFormat(args.format), Path(args.out)
    if (fmt == ExportFormat.ONNX) != (out.suffix == ".onnx"):
        # predict tells the formats apart by this suffix: ONNX under another name is misread
        want = "a .onnx name" if fmt == ExportFormat.ONNX else "a name not ending in .onnx"
        raise InferenceError(f"--out {out}: --format {fmt.value} needs {want}")
    summary = export_release(
        Path(args.model),
        fmt,
        out,
        ExportPrecision(args.precision),
        Path(args.table) if args.table else None,
        Path(args.cache) if args.cache else None,
        Path(args.lidar_cache) if args.lidar_cache else None,
    )
    print(json.dumps(summary, indent=1, sort_keys=True))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict",
        help="stream a sequence's frames (stereo pairs, velodyne scans or both, as the model "
        "reads) through the online predictor",
    )
    p.add_argument("--model", required=True, help="training run directory, checkpoint or export")
    p.add_argument("--sequence", required=True, help="KITTI-layout sequence folder")
    p.add_argument("--out", required=True, help="per-frame table (.csv or .parquet)")
    p.add_argument("--backend", choices=[v.value for v in InferenceBackend], default="onnxruntime")
    p.add_argument(
        "--precision",
        choices=[v.value for v in Precision if v != Precision.INT8_STATIC],
        default="auto",
        help="of a run: auto (default: the fastest int8 variant whose change on the val split "
        "is negligible, else fp32; eager: fp32), fp32 or int8; an exported file runs at its "
        "own precision",
    )
    p.add_argument(
        "--table",
        help="label table whose val split 'auto' measures on (default: the run's train.table)",
    )
    p.add_argument("--threads", type=int, default=1, help="CPU threads for inference")
    p.set_defaults(func=_predict)

    e = subparsers.add_parser("export", help="export a trained model to TorchScript or ONNX")
    e.add_argument("--model", required=True, help="training run directory or checkpoint")
    e.add_argument("--format", required=True, choices=[v.value for v in ExportFormat])
    e.add_argument("--out", required=True, help="output file (.onnx for ONNX)")
    e.add_argument(
        "--precision",
        choices=[v.value for v in ExportPrecision],
        default="fp32",
        help="auto: the fastest int8 variant whose validation metric change is negligible",
    )
    e.add_argument(
        "--table", help="label table: val split measures int8 vs fp32, train split calibrates"
    )
    e.add_argument("--cache", help="stereo preprocessing cache of that table (faster)")
    e.add_argument(
        "--lidar-cache", help="lidar cache of that table (cache build --input lidar; faster)"
    )
    e.set_defaults(func=_export)
