"""The monitor's two sides, each in its own process: the SLAM system and the predictor.

As on a robot, SLAM runs on its own cores and the introspection model on one thread (at
SLAM's CPU priority unless asked lower), and neither can stall or crash the other or the
replay that feeds them. The replay (the parent)
sends each side frame indices over a pipe as the frames fall due; each side reads the frame
from the sequence itself (as from a camera driver) and answers:

- ``("ready", info)`` once loaded (the predictor: its :class:`ModelInfo` as a dict);
- per frame ``("slam", i, state, ms)`` / ``("pred", i, probs (2, K) float32, (ood score,
  flag), ms)``;
- ``("done", record)`` after ``None`` (end of sequence): the SLAM side has then written its
  run (:func:`slamperf.slam.contract.write_run`) into the run directory it was given;
- ``("error", message)`` on a failure (one line), after which the side exits.

Native backends with a per-frame API (ORB-SLAM3, KISS-ICP) are fed frame by frame through
the same tracker the batch job uses (``Tracker``, ``Registrar``) and report their state live.
A backend that only runs as a whole job in its container (ORB-SLAM2, A-LOAM) is started on
the whole sequence when the replay starts (:func:`slamperf.slam.run.run_slam`, paced by its
own driver) and reports its states at the end; its live state is ``pending``.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Mapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Protocol

from slamperf import kitti
from slamperf.atomic import atomic_dir
from slamperf.errors import MonitorError, SlamperfError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends import make_backend
from slamperf.slam.backends.base import Backend, JobPaths
from slamperf.slam.backends.kissicp import KissIcp, Registrar
from slamperf.slam.backends.orbslam3 import OrbSlam3, Tracker
from slamperf.slam.contract import LOG, write_run
from slamperf.slam.runtimes import Runtime

PENDING = "pending"  # the live state of a backend that reports only at the end
FAILED = "failed"  # the state of frames after the backend died


class Stepper(Protocol):
    """A SLAM system fed one frame at a time."""

    def step(self, i: int) -> tuple[str, float]:
        """Process frame ``i`` → (state after it, seconds taken)."""
        ...

    def finish(self) -> None:
        """Stop the system and write its raw output (what the backend's ``collect`` reads)."""
        ...


class _OrbSlam3Feed:
    def __init__(self, backend: OrbSlam3, seq: KittiSequence, raw: Path) -> None:
        vocabulary = str(backend.vocabulary())
        paths = JobPaths(str(seq.path), str(raw), {"vocabulary.txt": vocabulary}, sys.executable)
        backend.job(seq, raw, paths)  # writes the settings file the tracker reads
        self.seq = seq
        self.tracker = Tracker(raw, Path(vocabulary))

    def step(self, i: int) -> tuple[str, float]:
        left, right = kitti.load_image(self.seq.image_0[i]), kitti.load_image(self.seq.image_1[i])
        state, took = self.tracker.step(left, right, float(self.seq.times[i]))
        return state.lower(), took

    def finish(self) -> None:
        self.tracker.finish()


class _KissIcpFeed:
    def __init__(self, backend: KissIcp, seq: KittiSequence, raw: Path) -> None:
        self.seq = seq
        self.registrar = Registrar(raw, backend.options)

    def step(self, i: int) -> tuple[str, float]:
        path = self.seq.velodyne[i]
        return "tracked", self.registrar.step(kitti.load_velodyne(path), path)

    def finish(self) -> None:
        self.registrar.finish()


def _stepper(backend: Backend, seq: KittiSequence, raw: Path) -> Stepper | None:
    """The per-frame feed of ``backend``, or None for one that runs only as a whole job."""
    if isinstance(backend, OrbSlam3):
        return _OrbSlam3Feed(backend, seq, raw)
    if isinstance(backend, KissIcp):
        return _KissIcpFeed(backend, seq, raw)
    return None


def online(backend: str) -> bool:
    """The backend is fed frame by frame (else it runs as one job and reports at the end)."""
    return backend in (OrbSlam3.name, KissIcp.name)


def _message(err: BaseException, where: str | None = None) -> str:
    """The failure in the project's one-line form, a path first: a :class:`SlamperfError`
    says its own (it names the file), an ``OSError`` its file, anything else (a library's
    ``RuntimeError``) is put after ``where`` (if given) with its type, then the only clue."""
    text = (str(err).strip().splitlines() or [""])[0]
    if isinstance(err, SlamperfError) and text:
        return text
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or text}"
    what = type(err).__name__ + (f": {text}" if text else "")
    return f"{where}: {what}" if where else what


def _to_log(log_path: Path) -> None:
    """Send this process's stdout/stderr (a C++ core's prints included) into ``log_path``."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def slam_side(
    conn: Connection, backend: str, seq_dir: str, run_dir: str, options: Mapping[str, Any]
) -> None:
    """Process target: run ``backend`` on the frames the parent sends; write the run to ``run_dir``."""
    run = Path(run_dir)
    log_path = run.with_name(run.name + ".log")
    _to_log(log_path)
    try:
        seq = kitti.open_sequence(Path(seq_dir))
        be = make_backend(backend, options)
        started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
        with tempfile.TemporaryDirectory(dir=run.parent, prefix=".slam-raw-") as tmp:
            raw = Path(tmp)
            stepper = _stepper(be, seq, raw)
            conn.send(("ready", {}))
            if stepper is None:
                from slamperf.slam.run import run_slam

                record = run_slam(backend, seq.path, run, runtime=Runtime.PODMAN, options=options)
                while conn.recv() is not None:
                    pass
                conn.send(("done", record))
                return
            busy, frames = 0.0, 0
            while (i := conn.recv()) is not None:
                state, took = stepper.step(int(i))
                busy, frames = busy + took, frames + 1
                conn.send(("slam", int(i), state, took * 1e3))
            stepper.finish()
            estimate = be.collect(raw, seq)
            record = {
                "backend": backend,
                "version": be.version(),
                "runtime": Runtime.NATIVE.value,
                "settings": be.settings(),
                "sequence": str(seq.path.resolve()),
                "sequence_id": seq.sequence_id,
                "frames": len(seq),
                "frames_with_pose": int(len(estimate.frames)),
                "processing_frames_per_s": round(frames / busy, 3) if busy > 0 else None,
                "fed_by": "slamperf monitor",
                "started": started,
            }
            with atomic_dir(run, overwrite=True) as out:
                shutil.copytree(raw, out / "raw")
                shutil.copyfile(log_path, out / LOG)
                write_run(out, estimate, seq.times, record)
        conn.send(("done", record))
    except (SlamperfError, OSError, RuntimeError, ValueError) as err:
        conn.send(("error", _message(err)))


def _realtime() -> None:
    """Put this process under the kernel's FIFO real-time policy at its lowest priority: it
    runs the moment a frame arrives and keeps the core until it answers (or blocks), ahead
    of every ordinary thread, SLAM's included; the kernel's real-time throttling
    (``sched_rt_runtime_us``) still leaves ordinary threads 5 % of each second."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except PermissionError as err:
        raise MonitorError(
            "--predictor-realtime: the kernel refused the FIFO real-time policy; run as root, "
            "with CAP_SYS_NICE, or with a real-time priority limit (ulimit -r >= 1, rtprio in "
            "/etc/security/limits.conf)"
        ) from err


def predictor_side(
    conn: Connection,
    model: str,
    precision: str,
    table: str | None,
    seq_dir: str,
    log: str,
    nice: int,
    realtime: bool = False,
) -> None:
    """Process target: the predictor on one thread, answering each frame the parent sends
    (read from the sensors the model reads: images, scans or both); what the libraries
    print goes to ``log``.

    ``nice``: how much lower than the parent's the process's CPU priority is. Each frame
    reaches both sides at once, so the predictor's one thread takes a core from the
    tracker's parallel feature extraction exactly when it runs; a lower priority lets SLAM
    have both cores first and the predictor the idle time between frames, at the price of
    skipped frames when that idle time is short (its latency includes the wait: it is
    measured around the scoring, waits and all). The ready info
    carries the niceness the process got (capped at 19 by the kernel). ``realtime``: the
    process runs under the FIFO real-time policy instead (:func:`_realtime`), so a frame
    never waits for a core: the one thread takes it from SLAM for exactly its scoring time.
    """
    _to_log(Path(log))
    got = os.nice(nice)  # raising one's own niceness needs no privilege
    try:
        if realtime:
            _realtime()
        from slamperf.predict.predictor import InferenceBackend, Precision, Predictor

        predictor = Predictor.load(
            model,
            InferenceBackend.ONNXRUNTIME,
            Precision(precision),
            threads=1,
            table=Path(table) if table else None,
        )
        from slamperf.predict.stream import frame_inputs

        seq = kitti.open_sequence(Path(seq_dir))
        info = predictor.info.as_dict()
        granted = os.sched_getscheduler(0) == os.SCHED_FIFO  # what the kernel gave
        ready = {**info, "validation": predictor.validation, "nice": got, "realtime": granted}
        conn.send(("ready", ready))
        while (i := conn.recv()) is not None:
            inputs = frame_inputs(seq, int(i), predictor.info.kind)
            start = time.perf_counter()
            scored = predictor.score(**inputs)
            took = (time.perf_counter() - start) * 1e3
            ood = (scored.ood, scored.out_of_distribution)
            conn.send(("pred", int(i), scored.probabilities, ood, took))
        conn.send(("done", {}))
    except (SlamperfError, OSError, RuntimeError, ValueError) as err:
        conn.send(("error", _message(err, model)))
