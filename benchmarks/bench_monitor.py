"""ORB-SLAM3 and the int8 predictor side by side at ``--rate 10`` (``slamperf monitor``).

Targets of issue 15 on this 2-core machine: the predictor skips no frame, its p99 latency
beside SLAM is under 25 ms, and SLAM's own frame rate (frames per second of time spent in
``track_stereo``) is within 10 % of ORB-SLAM3 running alone. The ratio is measured in one
run: SLAM alone (``slamperf slam run``, paced to the same 10 Hz), then the monitor, then SLAM
alone again; the reference is the mean of the two alone runs, so a load change on this
shared machine during the benchmark shows up as a gap between them (both recorded), with
the load average before and after.

The model: ``--model RUN --table TABLE``, else the default model trained once on ORB-SLAM3
labels of synthetic sequences (``_trained_model.py``, cached in
``results/bench/latency_model/``), on its held-out sequence.

    .venv/bin/python benchmarks/bench_monitor.py [--model RUN --table TABLE --sequence DIR
        --vocabulary VOC] [--frames 150]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from _trained_model import ROOT, VAL_SEQUENCE, trained_run  # noqa: E402

from slamperf import kitti  # noqa: E402
from slamperf.monitor.monitor import Rate, run_monitor  # noqa: E402
from slamperf.slam.run import run_slam  # noqa: E402

RATE_HZ = 10.0


def _prefix(seq_dir: Path, frames: int, into: Path) -> Path:
    """The first ``frames`` frames of a stereo sequence, ground truth included (copies)."""
    seq = kitti.open_sequence(seq_dir)
    dst = into / "sequences" / seq.sequence_id
    for cam, paths in (("image_0", seq.image_0), ("image_1", seq.image_1)):
        (dst / cam).mkdir(parents=True)
        for path in paths[:frames]:
            shutil.copyfile(path, dst / cam / path.name)
    shutil.copyfile(seq.path / "calib.txt", dst / "calib.txt")
    kitti.write_times(dst / "times.txt", seq.times[:frames])
    if seq.poses is not None:
        (into / "poses").mkdir()
        kitti.write_poses(into / "poses" / f"{seq.sequence_id}.txt", seq.poses[:frames])
    return dst


def _alone(seq: Path, vocabulary: Path, tmp: Path, name: str) -> float:
    """ORB-SLAM3 alone at the sequence's timestamps: frames/s of its processing loop."""
    record = run_slam("orbslam3", seq, tmp / name, options={"vocabulary": str(vocabulary)})
    return float(record["processing_frames_per_s"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="training run (default: the bench model)")
    parser.add_argument("--table", type=Path, help="its label table")
    parser.add_argument("--sequence", type=Path, help="held-out sequence folder")
    parser.add_argument("--vocabulary", type=Path, help="ORB vocabulary (default: the bench one)")
    parser.add_argument("--frames", type=int, default=150, help="frames of the sequence used")
    args = parser.parse_args()
    if args.model is None:
        args.model, args.table = trained_run()
    sequence = args.sequence or ROOT / "world" / "sequences" / VAL_SEQUENCE
    vocabulary = args.vocabulary or ROOT / "voc.txt"
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq = _prefix(sequence, args.frames, tmp / "data")
        # the alone runs pace to the timestamps: make them the benchmark's rate
        kitti.write_times(seq / "times.txt", np.arange(args.frames) / RATE_HZ)
        alone_before = _alone(seq, vocabulary, tmp, "alone-1")
        record = run_monitor(
            seq,
            "orbslam3",
            args.model,
            tmp / "monitor",
            rate=Rate(hz=RATE_HZ),
            precision="int8",
            table=args.table,
            options={"vocabulary": str(vocabulary)},
        )
        alone_after = _alone(seq, vocabulary, tmp, "alone-2")
        score_path = tmp / "monitor" / "score.json"
        score = json.loads(score_path.read_text()) if score_path.is_file() else {}
    alone = (alone_before + alone_after) / 2
    figures = {
        "rate_hz": RATE_HZ,
        "frames": record["frames"],
        "predictor_precision": record["precision"],
        "predictor_skipped_frames": record["skipped"],
        "predictor_latency_ms_median": record["latency_ms_median"],
        "predictor_latency_ms_p99": record["latency_ms_p99"],
        "slam_frames_per_s_beside_predictor": record["slam_frames_per_s"],
        "slam_frames_per_s_alone_before": alone_before,
        "slam_frames_per_s_alone_after": alone_after,
        "slam_rate_ratio_beside_vs_alone": record["slam_frames_per_s"] / alone,
        "alarm_f1": (score.get("model") or {}).get("alarm_f1"),
        "spearman": (score.get("model") or {}).get("spearman"),
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "targets": {"skipped": 0, "latency_ms_p99_below": 25, "slam_rate_ratio_at_least": 0.9},
    }
    write_result("monitor", figures)


if __name__ == "__main__":
    main()
