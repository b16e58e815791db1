"""Speed and memory of ``slamperf synth`` at half resolution (target: ≥ 10 frames/s on 2 cores,
peak RSS < 2 GiB whatever the sequence length).

Figures: end-to-end frames/s (stereo pair + lidar scan rendered, files written) with the
default worker count (one per available core, what ``slamperf synth`` uses), 1 and 2
worker processes; the same for the file writing alone (PNG encoding + scan write of frames
rendered beforehand), run in the same process as a baseline so a loaded machine shows up as
a lower baseline too; peak RSS (this process plus its workers) for a sequence and a 2× longer
sequence, which should match because frames are streamed to disk.

Run: ``.venv/bin/python benchmarks/bench_synth.py [--frames N]``.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402

from slamperf.kitti import write_velodyne  # noqa: E402
from slamperf.synth.writer import SynthSpec, default_workers, synthesize  # noqa: E402


def _measure(frames: int, workers: int, seed: int) -> tuple[float, float]:
    """(frames/s, peak RSS MiB of the process plus its workers) writing one sequence, with
    ``workers`` processes (0: synth's default); run in a fresh process so each peak is its
    own."""
    out = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        t0 = time.perf_counter()
        spec = SynthSpec(sequences=1, frames=frames, seed=seed)
        synthesize(out, spec, False, False, workers or None)
        elapsed = time.perf_counter() - t0
    finally:
        shutil.rmtree(out, ignore_errors=True)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss += resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return frames / elapsed, rss / 1024


def _fps(frames: int, workers: int, seed: int) -> tuple[float, float]:
    cmd = [sys.executable, __file__, "--one", str(frames), str(workers), str(seed)]
    fps, rss = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.split()
    return float(fps), float(rss)


def _io_fps(frames: int) -> float:
    """Frames/s of writing two 620×188 PNGs and a 57,600-point scan per frame (no rendering)."""
    out = Path(tempfile.mkdtemp(prefix="bench_synth_io_"))
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (188, 620), dtype=np.uint8), (0, 0), 2)
    pts = rng.standard_normal((57600, 4)).astype(np.float32)
    try:
        t0 = time.perf_counter()
        for f in range(frames):
            cv2.imwrite(str(out / f"{f:06d}_0.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            cv2.imwrite(str(out / f"{f:06d}_1.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
            write_velodyne(out / f"{f:06d}.bin", pts)
        return frames / (time.perf_counter() - t0)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # The demo's sequence length by default: a worker pool's start-up is paid once per
    # sequence, so a short run under-states what users get.
    parser.add_argument("--frames", type=int, default=400)
    parser.add_argument("--one", type=int, nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(*_measure(*args.one))
        return
    io = _io_fps(args.frames)
    # the same scene for every worker count, so only the worker count differs
    fps_default, rss_default = _fps(args.frames, 0, seed=1)
    fps1, rss_short = _fps(args.frames, 1, seed=1)
    _, rss_long = _fps(2 * args.frames, 1, seed=2)
    fps2, rss_two = _fps(args.frames, 2, seed=1)
    write_result(
        "synth",
        {
            "frames": args.frames,
            "default_workers": default_workers(args.frames),
            "fps_default_workers": round(fps_default, 2),
            "fps_1_worker": round(fps1, 2),
            "fps_2_workers": round(fps2, 2),
            "fps_file_writing_only": round(io, 2),
            "render_cost_vs_writing": round(io / fps1, 2),
            "peak_rss_mib_1_worker": round(rss_short, 1),
            "peak_rss_mib_1_worker_2x_frames": round(rss_long, 1),
            "peak_rss_mib_2_workers_total": round(rss_two, 1),
            "peak_rss_mib_default_workers_total": round(rss_default, 1),
            "load_average_1min": round(psutil.getloadavg()[0], 2),
            "cpu_count": psutil.cpu_count(),
        },
    )


if __name__ == "__main__":
    main()
