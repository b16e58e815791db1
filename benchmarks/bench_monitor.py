"""ORB-SLAM3 and the int8 predictor side by side at ``--rate 10`` (``slamperf monitor``).

Targets of issue 15 on this 2-core machine: the predictor skips no frame, its p99 latency
beside SLAM is under 25 ms, and SLAM's own frame rate is within 10 % of ORB-SLAM3 running
alone, measured in one run.

SLAM's own frame rate is its processing rate, frames per second of time spent in
``track_stereo`` (the monitor's ``slam_ms`` per frame; image loading and the 10 Hz pacing
excluded): paced at 10 Hz, the wall-clock rate is 10 frames/s whatever SLAM costs. Both
sides of the ratio run the same SLAM work through the same code: the monitor's SLAM process
(``feed.slam_side``: the same tracker, the same frames read the same way, fed over the same
pipe at the same 10 Hz), alone (this benchmark's replay of only that side) or beside the
predictor (``run_monitor``). One alone run next to another differed 1.7-1.9x on this shared
VM: the processing rate of a tracker that extracts features on 2 threads on 2 cores is set
by whatever else runs (each run records the CPU the rest of the machine took meanwhile,
``others_cores``, and an alone run's CPU seconds, which stay put when only the waiting
changes). So the kinds are interleaved, ``--rounds`` times in one process, each round one
alone run and one beside run per ``--priorities`` entry (a niceness below SLAM's, or
``realtime``: the predictor under the FIFO real-time policy, ``--predictor-realtime``), the
order rotated and reversed from round to round so that a drift in the machine's load
favours no kind; the result per kind is the median of the rounds' ratios (beside / the
same round's alone) with every ratio, and the latency pooled over its runs.

The model: ``--model RUN --table TABLE``, else the default model trained once on ORB-SLAM3
labels of synthetic sequences (``_trained_model.py``, cached in
``results/bench/latency_model/``), on its held-out sequence; exported once as ``slamperf
monitor`` exports it by default (ONNX, precision ``auto``: int8 where its validation change
is negligible) so that every beside run loads the same file.

    .venv/bin/python benchmarks/bench_monitor.py [--model RUN --table TABLE --sequence DIR
        --vocabulary VOC] [--frames 150] [--rounds 4] [--priorities 0,realtime]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from _trained_model import ROOT, VAL_SEQUENCE, trained_run  # noqa: E402

from slamperf import kitti  # noqa: E402
from slamperf.monitor import feed  # noqa: E402
from slamperf.monitor.monitor import PREDICTOR_NICE, Rate, run_monitor  # noqa: E402
from slamperf.monitor.stream import STREAM, read_stream  # noqa: E402
from slamperf.predict.export import ExportFormat  # noqa: E402
from slamperf.predict.release import ExportPrecision, export_release  # noqa: E402

RATE_HZ = 10.0


def _prefix(seq_dir: Path, frames: int, into: Path) -> Path:
    """The first ``frames`` frames of a stereo sequence at ``RATE_HZ`` timestamps (copies)."""
    seq = kitti.open_sequence(seq_dir)
    dst = into / "sequences" / seq.sequence_id
    for cam, paths in (("image_0", seq.image_0), ("image_1", seq.image_1)):
        (dst / cam).mkdir(parents=True)
        for path in paths[:frames]:
            shutil.copyfile(path, dst / cam / path.name)
    shutil.copyfile(seq.path / "calib.txt", dst / "calib.txt")
    kitti.write_times(dst / "times.txt", np.arange(frames) / RATE_HZ)
    return dst


class _Machine:
    """CPU seconds the rest of the machine used over a stretch: all busy time (``/proc/stat``)
    less this process's children that ended in it (SLAM, the predictor) and this process."""

    def __init__(self) -> None:
        self.start = self._busy(), self._ours(), os.getloadavg()[0]

    @staticmethod
    def _busy() -> float:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
        user, nice, system, _idle, _iowait, irq, softirq, steal = map(int, fields[:8])
        return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def _ours() -> float:
        me = resource.getrusage(resource.RUSAGE_SELF)
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime

    def stop(self, wall_s: float) -> dict[str, float]:
        busy, ours, load = self.start
        others = (self._busy() - busy) - (self._ours() - ours)
        return {"load_1min": round(load, 2), "others_cores": round(max(0.0, others) / wall_s, 2)}


def _cpu_s(pid: int) -> float:
    """CPU seconds process ``pid`` has used so far, all its threads (``/proc/PID/stat``)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _alone(seq: Path, vocabulary: Path, out: Path) -> tuple[np.ndarray, float]:
    """The monitor's SLAM process alone, fed at ``RATE_HZ`` as the monitor feeds it → the
    milliseconds of ``track_stereo`` per frame, and the CPU seconds the process used from
    the first frame to the last answer (tracking and ORB-SLAM3's mapping threads)."""
    ctx = multiprocessing.get_context("spawn")
    conn, child = ctx.Pipe()
    options = {"vocabulary": str(vocabulary)}
    process = ctx.Process(
        target=feed.slam_side, args=(child, "orbslam3", str(seq), str(out / "slam"), options)
    )
    out.mkdir(parents=True)
    process.start()
    child.close()
    try:
        if conn.recv()[0] != "ready":
            raise RuntimeError(f"the SLAM side failed to start; see {out / 'slam.log'}")
        n = len(kitti.open_sequence(seq))
        due = Rate(hz=RATE_HZ).due(np.zeros(n))
        ms = np.full(n, np.nan)
        cpu = _cpu_s(process.pid)
        start, sent, answered = time.perf_counter(), 0, 0
        while answered < n:
            while sent < n and time.perf_counter() - start >= due[sent]:
                conn.send(sent)
                sent += 1
            wait = due[sent] - (time.perf_counter() - start) if sent < n else None
            if conn.poll(wait):
                message = conn.recv()
                if message[0] != "slam":
                    raise RuntimeError(f"the SLAM side: {message}")
                ms[message[1]] = message[3]
                answered += 1
        cpu = _cpu_s(process.pid) - cpu
        conn.send(None)
        while conn.recv()[0] != "done":
            pass
    finally:
        process.join(30)
        if process.is_alive():
            process.terminate()
            process.join(10)
    return ms, cpu


def _beside(
    seq: Path, model: Path, vocabulary: Path, out: Path, kind: str
) -> tuple[np.ndarray, Any, int]:
    """``run_monitor`` of ORB-SLAM3 and the int8 export, the predictor at priority ``kind``
    (``nice=N``: N below SLAM; ``realtime``) → (SLAM ms per frame, its stream, its niceness)."""
    record = run_monitor(
        seq,
        "orbslam3",
        model,
        out,
        rate=Rate(hz=RATE_HZ),
        options={"vocabulary": str(vocabulary)},
        **(
            {"predictor_realtime": True}
            if kind == "realtime"
            else {"predictor_nice": int(kind.removeprefix("nice="))}
        ),
    )
    stream = read_stream(out / STREAM)
    return stream["slam_ms"].to_numpy(np.float64), stream, record["predictor_nice"]


def _rate(ms: np.ndarray) -> float:
    """Frames per second of SLAM busy time."""
    return float(len(ms) / (np.nansum(ms) / 1e3))


def _run(kind: str, seq: Path, model: Path, vocabulary: Path, out: Path) -> dict[str, Any]:
    """One run, ``alone``, ``nice=N`` or ``realtime`` (beside the predictor at that priority)
    → its figures."""
    machine, wall = _Machine(), time.perf_counter()
    if kind == "alone":
        ms, cpu = _alone(seq, vocabulary, out)
        # equal work takes equal CPU time, however long it waited for a core
        extra: dict[str, Any] = {"slam_cpu_s": round(cpu, 2)}
    else:
        ms, stream, got = _beside(seq, model, vocabulary, out, kind)
        latency = stream["latency_ms"].dropna().to_numpy()
        extra = {
            "predictor_niceness": got,
            "skipped": int((stream["kept_up"] == 0).sum()),
            "latency_ms": latency,
            "latency_ms_median": round(float(np.median(latency)), 2),
            "latency_ms_p99": round(float(np.percentile(latency, 99)), 2),
        }
    return {
        "kind": kind,
        "slam_frames_per_s": round(_rate(ms), 2),
        "slam_ms_median": round(float(np.nanmedian(ms)), 2),
        **extra,
        **machine.stop(time.perf_counter() - wall),
    }


def _summary(runs: list[dict[str, Any]], kind: str) -> dict[str, Any]:
    """The beside runs of ``kind`` against the alone run of the same round."""
    alone = {r["round"]: r["slam_frames_per_s"] for r in runs if r["kind"] == "alone"}
    beside = [r for r in runs if r["kind"] == kind]
    ratios = np.array([r["slam_frames_per_s"] / alone[r["round"]] for r in beside])
    pooled = np.concatenate([r["latency_ms"] for r in beside])
    return {
        "predictor_skipped_frames": sum(r["skipped"] for r in beside),
        "predictor_latency_ms_median": round(float(np.median(pooled)), 2),
        "predictor_latency_ms_p99": round(float(np.percentile(pooled, 99)), 2),
        "predictor_latency_ms_p99_per_run": [r["latency_ms_p99"] for r in beside],
        "slam_rate_ratio_median": round(float(np.median(ratios)), 3),
        "slam_rate_ratios": [round(float(r), 3) for r in ratios],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="training run (default: the bench model)")
    parser.add_argument("--table", type=Path, help="its label table")
    parser.add_argument("--sequence", type=Path, help="held-out sequence folder")
    parser.add_argument("--vocabulary", type=Path, help="ORB vocabulary (default: the bench one)")
    parser.add_argument("--frames", type=int, default=150, help="frames of the sequence used")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds")
    parser.add_argument(
        "--priorities",
        default=f"{PREDICTOR_NICE},realtime",
        help="comma-separated predictor priorities, each run beside SLAM in every round: a "
        "niceness below SLAM's, or realtime (default: the monitor's default niceness, and "
        "realtime)",
    )
    args = parser.parse_args()
    if args.model is None:
        args.model, args.table = trained_run()
    sequence = args.sequence or ROOT / "world" / "sequences" / VAL_SEQUENCE
    vocabulary = args.vocabulary or ROOT / "voc.txt"
    kinds = ["alone"] + [
        n if n == "realtime" else f"nice={int(n)}" for n in args.priorities.split(",")
    ]
    load_before = os.getloadavg()
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        seq = _prefix(sequence, args.frames, tmp / "data")
        model = tmp / "model.onnx"
        # what slamperf monitor runs by default (precision auto), exported once
        export = export_release(
            args.model, ExportFormat.ONNX, model, ExportPrecision.AUTO, args.table
        )
        for round_ in range(args.rounds):
            # rotate the order so that no kind always runs first or after the same one
            shift = round_ % len(kinds)
            order = kinds[shift:] + kinds[:shift]
            for kind in order if round_ % 2 == 0 else order[::-1]:
                run = _run(kind, seq, model, vocabulary, tmp / f"{kind}-{round_}")
                runs.append({"round": round_, **run})
                print({k: v for k, v in runs[-1].items() if k != "latency_ms"}, flush=True)
    alone = [r for r in runs if r["kind"] == "alone"]
    figures = {
        "rate_hz": RATE_HZ,
        "frames": args.frames,
        "rounds": args.rounds,
        "predictor_precision": export.get("precision"),
        "slam_frames_per_s_alone": [r["slam_frames_per_s"] for r in alone],
        "slam_cpu_s_alone": [r["slam_cpu_s"] for r in alone],
        **{kind: _summary(runs, kind) for kind in kinds[1:]},
        "runs": [{k: v for k, v in r.items() if k != "latency_ms"} for r in runs],
        "load_before": load_before,
        "load_after": os.getloadavg(),
        "targets": {"skipped": 0, "latency_ms_p99_below": 25, "slam_rate_ratio_at_least": 0.9},
    }
    write_result("monitor", figures)


if __name__ == "__main__":
    main()
