"""Shared helper for benchmarks: print figures and store them for comparison over time."""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parents[1] / "results" / "bench"


def machine() -> dict[str, Any]:
    """Describe the machine a benchmark ran on, so figures are compared like with like."""
    return {
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
    }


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
