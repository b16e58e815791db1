"""Shared helper for benchmarks: print figures and store them for comparison over time."""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from pathlib import Path
from typing import Any

from slamperf.config import load_study

RESULTS = Path(__file__).resolve().parents[1] / "results" / "bench"


# CPU features that change CNN inference speed several-fold (int8 dot products, 512-bit SIMD)
SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8")


def cpu() -> dict[str, Any]:
    """CPU model and SIMD features (Linux /proc/cpuinfo; empty elsewhere): the same code ran
    2.6x slower on an AVX2-only 2 GHz EPYC than on the machine the targets were set on."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    first = text.split("\n\n", 1)[0].splitlines()  # the first core stands for all
    info = {k.strip(): v.strip() for k, v in (line.split(":", 1) for line in first if ":" in line)}
    flags = set(info.get("flags", "").split())
    return {"model": info.get("model name", ""), "mhz": info.get("cpu MHz", ""),
            "simd": [f for f in SIMD_FLAGS if f in flags]}  # fmt: skip


def machine() -> dict[str, Any]:
    """Describe the machine a benchmark ran on, so figures are compared like with like."""
    return {
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu(),
        "python": platform.python_version(),
    }


def default_size() -> str:
    """The train section's default input size (e.g. '64x208')."""
    height, width = load_study({"train": {}})["train"]["model"]["input_size"]
    return f"{height}x{width}"


def write_result(name: str, figures: dict[str, Any]) -> Path:
    """Print ``figures`` and write them to ``results/bench/<name>.json`` with machine and date."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    record = {
        "name": name,
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "figures": figures,
    }
    for key, value in figures.items():
        print(f"{name}: {key} = {value}")
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    return path
