"""Calibration of a finished study's models on their held-out splits, against ECE's noise floor.

Issue 15's target: ECE after temperature scaling at most half of ECE before, on the held-out
split of the evidence study. Read from the study's ``slamperf evaluate`` outputs (one
``evaluation.json`` per run), per head: ECE before (``ece_uncalibrated``), after with the
run's temperature (``ece``; in a leave-one-sequence-out fold the temperature was fitted on
this same split, so this is in-sample), after with each half's temperature fitted on the
other half (``ece_crossfit``, out of sample), and the floor (``ece_floor``: what perfectly
calibrated probabilities would show on that many frames). The means over runs, their
ratios to ECE before, and the excess over the floor before and after.

    .venv/bin/python benchmarks/evidence_calibration.py results/eval/evidence [--name N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from slamperf.evaluate.evaluate import EVALUATION_FILE, read_evaluation  # noqa: E402
from slamperf.train.baselines import HEADS  # noqa: E402

KEYS = ("ece_uncalibrated", "ece", "ece_crossfit", "ece_floor", "temperature")


def summarise(eval_root: Path) -> dict[str, Any]:
    """Per run and mean over runs of :data:`KEYS` per head, with the ratios."""
    runs = []
    for path in sorted(eval_root.glob(f"*/{EVALUATION_FILE}")):
        record = read_evaluation(path.parent)
        split = record["split"]
        row: dict[str, Any] = {"id": path.parent.name, "frames": record["counts"][split]}
        row.update({f"{h}.{k}": round(record[f"{split}.{h}.{k}"], 4) for h in HEADS for k in KEYS})
        runs.append(row)
    if not runs:
        raise SystemExit(f"{eval_root}: no */{EVALUATION_FILE}; expected a study's eval folder")
    summary: dict[str, Any] = {"runs": len(runs)}
    for h in HEADS:
        mean = {k: float(np.mean([r[f"{h}.{k}"] for r in runs])) for k in KEYS[:-1]}
        before, floor = mean["ece_uncalibrated"], mean["ece_floor"]
        summary[h] = {
            **{k: round(v, 4) for k, v in mean.items()},
            "ratio_in_sample": round(mean["ece"] / before, 3),
            "ratio_crossfit": round(mean["ece_crossfit"] / before, 3),
            "before_over_floor": round(before / floor, 2),
            # the share of the miscalibration above the floor that is left; none when ECE
            # before is already at the floor (nothing to remove)
            **{
                f"excess_ratio_{name}": round((mean[key] - floor) / (before - floor), 3)
                if before > floor
                else None
                for name, key in (("in_sample", "ece"), ("crossfit", "ece_crossfit"))
            },
        }
    return {"summary": summary, "per_run": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("eval_root", type=Path, help="a study's eval folder (results/eval/<study>)")
    ap.add_argument("--name", default="calibration", help="results/bench/<name>.json")
    args = ap.parse_args()
    write_result(args.name, {"eval_root": str(args.eval_root), **summarise(args.eval_root)})


if __name__ == "__main__":
    main()
