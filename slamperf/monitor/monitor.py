"""``slamperf monitor``: replay a sequence into SLAM and the predictor at once; alarms; score.

Output folder ``OUT/`` (``docs/design.md``):

- ``stream.csv``: one row per frame, written as the replay goes (:mod:`slamperf.monitor.stream`);
- ``slam/``: the SLAM run of the replay (the run contract of :mod:`slamperf.slam.contract`),
  ``slam.log``, ``predictor.log``: what each side printed;
- ``score.json``: the alarm score of the model and of the baselines (with ground truth), or
  the backend's failure; ``timeline.png``/``.pdf``: the run on one time axis;
- ``monitor.json``: the run's record, written last: its presence says the run ended (its
  ``status`` says how). An interrupted run keeps ``stream.csv`` and has no ``monitor.json``.

The replay sends frame i to both sides when it falls due (``--rate``: at the sequence's
timestamps, at a fixed rate, or ``max``: the next frame as soon as both sides answered the
last). SLAM takes every frame (a lagging system lags); the predictor takes a frame only if it
is idle, else it skips it (``kept_up`` 0) and the last decision stays in force.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from slamperf import kitti
from slamperf.atomic import write_text
from slamperf.errors import DatasetError, InferenceError, LabelError, MonitorError, SlamError
from slamperf.frames import check_stereo_frames
from slamperf.monitor import feed
from slamperf.monitor.score import (
    alarm_probability,
    baseline_probabilities,
    features_probabilities,
    hold,
    score_alarms,
    score_ood,
)
from slamperf.monitor.stream import HEADS, STREAM, StreamWriter, read_stream
from slamperf.monitor.truth import Truth, read_truth
from slamperf.predict.model_io import ModelInfo
from slamperf.slam.backends import make_backend
from slamperf.slam.contract import read_status
from slamperf.train.config import InputKind
from slamperf.workers import sigint_to_parent_only

log = logging.getLogger(__name__)

SCORE = "score.json"
RECORD = "monitor.json"
TIMELINE = "timeline"
SLAM_RUN = "slam"
PREDICTOR_LOG = "predictor.log"
#: seconds a side may take to load (a vocabulary, an int8 export) before the replay starts
READY_TIMEOUT_S = 600.0
#: without a training table: how far the frames' aspect may be from the model input's
ASPECT_TOLERANCE = 0.15
#: the predictor's CPU priority below the monitor's (and SLAM's) by default: equal. A lower
#: priority (nice +10) starved the predictor of the core it needs within its frame, so it
#: skipped frames (docs/benchmarks.md, "Monitor beside SLAM")
PREDICTOR_NICE = 0


@dataclass(frozen=True)
class Rate:
    """When frame i falls due: ``hz`` None = at its timestamp; ``lockstep`` = ``max``."""

    hz: float | None = None
    lockstep: bool = False

    @classmethod
    def parse(cls, text: str) -> Rate:
        if text == "stamps":
            return cls()
        if text == "max":
            return cls(lockstep=True)
        try:
            hz = float(text)
        except ValueError:
            hz = float("nan")
        if not hz > 0 or math.isinf(hz):
            raise MonitorError(f"--rate {text}: expected frames per second > 0, stamps or max")
        return cls(hz=hz)

    def due(self, times: np.ndarray) -> np.ndarray:
        """(N,) seconds after the replay's start at which each frame is due (lockstep: 0)."""
        if self.lockstep:
            return np.zeros(len(times))
        if self.hz is None:
            return np.asarray(times, dtype=np.float64) - float(times[0])
        return np.arange(len(times)) / self.hz

    def describe(self) -> str:
        return "max" if self.lockstep else "stamps" if self.hz is None else f"{self.hz:g}"


@dataclass(frozen=True)
class AlarmRule:
    """Alarm when head ``head``'s P(class ≥ ``alarm_class``) ≥ ``prob``."""

    head: int = 0
    alarm_class: int | None = None  # None: the top class, K−1
    prob: float = 0.5

    def resolved(self, K: int) -> AlarmRule:
        k = K - 1 if self.alarm_class is None else self.alarm_class
        if not 1 <= k <= K - 1:
            raise MonitorError(
                f"--alarm-class {k}: the model has classes 0..{K - 1}; use 1..{K - 1}"
            )
        return AlarmRule(self.head, k, self.prob)

    @property
    def threshold(self) -> int:
        """``alarm_class`` of a :meth:`resolved` rule (the only kind that scores frames)."""
        assert self.alarm_class is not None, "AlarmRule.resolved(K) first"
        return self.alarm_class


@dataclass
class _Side:
    name: str
    process: Any
    conn: Connection
    where: str = ""  # what its own messages are about (the predictor: its model), if not said
    busy: int | None = None  # frame in flight (predictor)
    failure: str | None = None

    def recv(self) -> tuple[Any, ...]:
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            self.process.join(5)
            died = f"{self.name} process exited with code {self.process.exitcode}"
            return ("error", f"{self.where}: the {died}" if self.where else died)


@dataclass
class _Row:
    pred: tuple[np.ndarray, tuple[float, bool], float] | None = None  # probs, ood, ms
    skipped: bool = False
    slam: tuple[str, float | None] | None = None


@dataclass
class _Replay:
    """The running state of one replay (what the parent knows per frame)."""

    n: int
    rows: dict[int, _Row] = field(default_factory=dict)
    next_write: int = 0
    last_alarm: bool = False
    slam_outstanding: int = 0


def _check_input(seq: kitti.KittiSequence, kind: InputKind, truth: Truth | None) -> None:
    """Refuse a sequence without the sensors the predictor (a ``kind`` model) reads, or
    whose camera is not the one it was trained on."""
    if kind.lidar and not seq.velodyne:
        raise MonitorError(f"{seq.path}: no velodyne scans; the predictor is a {kind} model")
    if not kind.stereo:
        return  # a range image has no scale to mismatch: its projection comes with the model
    if not seq.image_0 or not seq.image_1:
        raise MonitorError(
            f"{seq.path}: no image_0/image_1 frames; the predictor is a {kind} model that "
            "reads stereo-camera pairs"
        )
    size = check_stereo_frames(seq)
    if truth is not None and truth.image_size is not None and truth.image_size != size:
        (h, w), (th, tw) = size, truth.image_size
        raise MonitorError(
            f"{seq.image_0[0]}: {w}x{h} pixels, but the model was trained on {tw}x{th} images "
            f"({truth.table}); it would see the scene at another scale"
        )


def _check_aspect(seq: kitti.KittiSequence, input_size: tuple[int, ...]) -> None:
    """Without the training images to compare with: the frames' shape must fit the input's."""
    height, width = kitti.load_image(seq.image_0[0]).shape
    ours, theirs = width / height, input_size[1] / input_size[0]
    if abs(ours / theirs - 1) > ASPECT_TOLERANCE:
        raise MonitorError(
            f"{seq.image_0[0]}: {width}x{height} pixels (aspect {ours:.2f}), but the model's "
            f"input is {input_size[1]}x{input_size[0]} (aspect {theirs:.2f}): not the camera "
            "it was trained for"
        )


def _start(ctx: Any, name: str, where: str, target: Any, *args: Any) -> _Side:
    parent, child = ctx.Pipe()
    process = ctx.Process(target=target, args=(child, *args), name=f"slamperf-monitor-{name}")
    process.start()
    child.close()
    return _Side(name, process, parent, where)


def _await_ready(side: _Side, context: str = "") -> dict[str, Any]:
    """The side's ``ready`` info; its failure to load as one line (``context`` first)."""
    if not side.conn.poll(READY_TIMEOUT_S):
        raise MonitorError(f"{side.where or side.name}: not ready after {READY_TIMEOUT_S:g} s")
    message = side.recv()
    if message[0] != "ready":
        raise (SlamError if side.name == "slam" else InferenceError)(f"{context}{message[1]}")
    return message[1]


def _stop(sides: Sequence[_Side], grace_s: float = 0.0) -> None:
    """End both processes: after ``grace_s`` seconds to exit by themselves, SIGTERM."""
    for side in sides:
        side.process.join(grace_s)
    for side in sides:
        if side.process.is_alive():
            side.process.terminate()
    for side in sides:
        side.process.join(10)
        side.conn.close()


def run_monitor(
    sequence: Path,
    backend: str,
    model: Path,
    out: Path,
    *,
    rate: Rate = Rate(),
    rule: AlarmRule = AlarmRule(),
    precision: str = "auto",
    table: Path | None = None,
    options: Mapping[str, Any] | None = None,
    observers: Sequence[Any] = (),
    seed: int = 0,
    predictor_nice: int = PREDICTOR_NICE,
    predictor_realtime: bool = False,
) -> dict[str, Any]:
    """Monitor ``backend`` on ``sequence`` with ``model``; write ``out`` (see the module).

    ``table``: the label table whose edges define the true classes (default: the run's
    ``train.table``; an exported model needs it for scoring and the size check).
    ``predictor_nice``: the predictor process's CPU priority below this one's (0: equal to
    SLAM's; :func:`feed.predictor_side` says why it is lower). ``predictor_realtime``: the
    predictor under the kernel's FIFO real-time policy (needs CAP_SYS_NICE or ``ulimit -r``),
    which keeps its latency at its own compute time beside a SLAM system that wants every
    core (docs/benchmarks.md, "Monitor beside SLAM"). Returns the
    ``monitor.json`` record. A backend that fails mid-run leaves the stream and a score
    recording the failure, then raises :class:`SlamError`.
    """
    seq = kitti.open_sequence(Path(sequence))
    table = table or _run_table(model)
    truth = read_truth(table, seq.sequence_id) if table is not None else None
    from slamperf.predict.predictor import model_input

    kind = model_input(model)
    _check_input(seq, kind, truth)
    options = dict(options or {})
    make_backend(backend, options).check(seq)
    if out.exists():
        shutil.rmtree(out)  # a previous monitor run (the output rule checked its kind)
    out.mkdir(parents=True)
    ctx = multiprocessing.get_context("spawn")
    with sigint_to_parent_only():
        slam = _start(
            ctx, "slam", "", feed.slam_side, backend, str(seq.path), str(out / SLAM_RUN), options
        )
        pred = _start(
            ctx, "predictor", str(model), feed.predictor_side, str(model), precision,
            str(table) if table else None, str(seq.path), str(out / PREDICTOR_LOG),
            predictor_nice, predictor_realtime,
        )  # fmt: skip
    sides = (slam, pred)
    started = time.time()
    try:
        info = _await_ready(pred)
        nice, realtime = info.pop("nice"), info.pop("realtime")
        _await_ready(slam, f"{backend} on {seq.path}: ")
        K = int(info["K"])
        if truth is not None and truth.K != K:
            raise MonitorError(f"{model}: K={K} classes but {truth.table} has K={truth.K}")
        rule = rule.resolved(K)
        if kind.stereo and (truth is None or truth.image_size is None):
            _check_aspect(seq, tuple(info["input_size"]))
        writer = StreamWriter(out / STREAM, K)
        try:
            _replay(seq, rate, rule, slam, pred, writer, feed.online(backend))
        except InferenceError as err:
            raise InferenceError(f"{err}; the stream so far is kept in {out / STREAM}") from err
        finally:
            writer.close()
        if slam.failure is None:
            _finish(slam, pred)
        else:
            pred.conn.send(None)
    except BaseException:
        _stop(sides)
        for leftover in out.glob(".slam-raw-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        raise
    _stop(sides, grace_s=10.0)
    record: dict[str, Any] = {
        "status": "complete" if slam.failure is None else "slam failed",
        "sequence": str(seq.path.resolve()),
        "backend": backend,
        "model": str(model),
        "precision": info.get("precision"),
        "predictor_nice": nice,
        "predictor_realtime": realtime,
        "model_info": {k: v for k, v in info.items() if k != "validation"},
        "rate": rate.describe(),
        "alarm": {"head": HEADS[rule.head], "class": rule.alarm_class, "prob": rule.prob},
        "wall_s": round(time.time() - started, 3),
        **_summary(out / STREAM),
        "slam_failure": slam.failure,
        "notes": [],
    }
    score, series = _score(seq, out, rule, truth, record, seed)
    files = [out / STREAM]
    if score is not None:
        write_text(out / SCORE, json.dumps(score, indent=1, sort_keys=True) + "\n")
        files.append(out / SCORE)
    from slamperf.monitor.timeline import plot_timeline

    status = out / SLAM_RUN / "status.csv"
    bad_from = None if truth is None else float(truth.edges[rule.head][rule.threshold - 1])
    files += plot_timeline(
        read_stream(out / STREAM),
        read_status(status) if status.is_file() else None,
        series,
        seq.path,
        rule,
        bad_from,
        out / TIMELINE,
    )
    write_text(out / RECORD, json.dumps(record, indent=1, sort_keys=True) + "\n")
    files.append(out / RECORD)
    for observer in observers:
        observer.on_monitor({**record, **(score or {})}, files)
    if slam.failure is not None:
        raise SlamError(
            f"{backend} on {seq.path}: {slam.failure}; the stream so far is kept in "
            f"{out / STREAM} and the failure recorded in {out / SCORE}"
        )
    return record


def _run_table(model: Path) -> Path | None:
    """The run's own label table, or None (an exported model, a run whose table is gone)."""
    from slamperf.predict.release import run_table

    if model.is_file() and model.suffix != ".pt":
        return None
    try:
        return run_table(model)
    except InferenceError as err:
        log.warning("%s", err)
        return None


def _replay(
    seq: kitti.KittiSequence,
    rate: Rate,
    rule: AlarmRule,
    slam: _Side,
    pred: _Side,
    writer: StreamWriter,
    online: bool,
) -> None:
    """Feed every frame to both sides at its due time; write rows in frame order."""
    n = len(seq)
    due = rate.due(seq.times)
    state = _Replay(n)
    start = time.perf_counter()
    i = 0
    while state.next_write < n:
        now = time.perf_counter() - start
        idle = pred.busy is None and state.slam_outstanding == 0
        if i < n and slam.failure is None and (now >= due[i] if not rate.lockstep else idle):
            row = state.rows.setdefault(i, _Row())
            if online:
                slam.conn.send(i)
                state.slam_outstanding += 1
            else:
                row.slam = (feed.PENDING, None)
            if pred.busy is None:
                pred.conn.send(i)
                pred.busy = i
            else:
                row.skipped = True
            i += 1
            continue
        if slam.failure is not None and pred.busy is None:
            break
        timeout = None if rate.lockstep or i >= n else max(0.0, due[i] - now)
        live = [pred.conn] + ([slam.conn] if slam.failure is None else [])
        for conn in wait(live, timeout if timeout is not None else 1.0):
            side = slam if conn is slam.conn else pred
            _receive(side, state, rule)
        _write_ready(state, seq, writer, rule)
    for f in range(state.next_write, i):  # after a SLAM failure: what the predictor answered
        row = state.rows[f]
        row.slam = row.slam or (feed.FAILED, None)
        row.skipped = row.skipped or row.pred is None
    _write_ready(state, seq, writer, rule, upto=i)


def _receive(side: _Side, state: _Replay, rule: AlarmRule) -> None:
    message = side.recv()
    kind = message[0]
    if kind == "slam":
        _, f, status, ms = message
        state.rows[f].slam = (status, ms)
        state.slam_outstanding -= 1
    elif kind == "pred":
        _, f, probs, ood, ms = message
        state.rows[f].pred = (probs, ood, ms)
        side.busy = None
    elif kind == "error" and side.name == "slam":
        side.failure = message[1]
        state.slam_outstanding = 0
    elif kind == "error":
        raise InferenceError(message[1])


def _write_ready(
    state: _Replay, seq: kitti.KittiSequence, writer: StreamWriter, rule: AlarmRule, upto: int = -1
) -> None:
    """Write every row, in order, whose both sides have answered (all up to ``upto``)."""
    while state.next_write < state.n:
        f = state.next_write
        row = state.rows.get(f)
        if row is None or row.slam is None or not (row.skipped or row.pred is not None):
            if f >= upto:
                return
            row = row or _Row(skipped=True, slam=(feed.FAILED, None))
        probs, ood, latency, prob = None, None, None, None
        if row.pred is not None and not row.skipped:
            probs, ood, latency = row.pred
            prob = float(alarm_probability(probs[rule.head][None], rule.threshold)[0])
            state.last_alarm = prob >= rule.prob
        status, slam_ms = row.slam or (feed.FAILED, None)
        writer.write(
            f, float(seq.times[f]), probs, prob, state.last_alarm, ood, status, slam_ms, latency
        )
        del state.rows[f]
        state.next_write += 1


def _finish(slam: _Side, pred: _Side) -> None:
    """End of sequence: both sides stop; the SLAM side writes its run (or fails doing so)."""
    pred.conn.send(None)
    slam.conn.send(None)
    while (message := slam.recv())[0] not in ("done", "error"):
        pass
    if message[0] == "error":
        slam.failure = message[1]


def _summary(stream: Path) -> dict[str, Any]:
    table = read_stream(stream)
    latency = table["latency_ms"].dropna().to_numpy()
    slam_ms = table["slam_ms"].dropna().to_numpy()
    return {
        "frames": len(table),
        "predicted": int(table["kept_up"].sum()),
        "skipped": int((table["kept_up"] == 0).sum()),
        "latency_ms_median": float(np.median(latency)) if len(latency) else None,
        "latency_ms_p99": float(np.percentile(latency, 99)) if len(latency) else None,
        "slam_frames_per_s": float(len(slam_ms) / (slam_ms.sum() / 1e3)) if slam_ms.sum() else None,
        "alarms": int(table["alarm"].sum()),
        "ood_flagged": int((table["ood_flag"] == 1).sum()),
    }


def _note(record: dict[str, Any], note: str) -> tuple[None, None]:
    print(f"slamperf monitor: note: {note}")
    record["notes"].append(note)
    return None, None


def _score(
    seq: kitti.KittiSequence,
    out: Path,
    rule: AlarmRule,
    truth: Truth | None,
    record: dict[str, Any],
    seed: int,
) -> tuple[dict[str, Any] | None, tuple[np.ndarray, np.ndarray] | None]:
    """The score (on a failed run: the failure) and the true (frames, RPE) of the alarm head;
    None (with a note in ``record``) where it cannot be scored."""
    if record["slam_failure"] is not None:
        failure = {"slam_failure": record["slam_failure"], "frames_streamed": record["frames"]}
        return failure, None
    if seq.poses is None:
        return _note(record, f"no ground truth ({seq.poses_path} absent): scoring skipped")
    if truth is None:
        return _note(record, "no label table for the class edges (give --table): scoring skipped")
    from slamperf.label.rpe import label_files

    component = ("rpe_t", "rpe_r")[rule.head]
    try:
        errors = label_files(
            seq.poses_path,
            out / SLAM_RUN / "trajectory.txt",
            out / SLAM_RUN / "status.csv",
            delta=truth.delta,
            anchor=truth.anchor,
        )
    except LabelError as err:
        return _note(record, f"the SLAM run cannot be labelled ({err}): scoring skipped")
    true_rpe = errors.rpe_t if rule.head == 0 else errors.rpe_r
    true_class = truth.classes(rule.head, true_rpe)
    table = read_stream(out / STREAM)
    K = truth.K
    head = HEADS[rule.head]
    answered = table["kept_up"].to_numpy() == 1
    frames, stamps = table["frame"].to_numpy(), table["stamp"].to_numpy()
    truth_args = (errors.frames, true_rpe, true_class, rule.threshold)
    scored = {
        "model": score_alarms(
            frames,
            stamps,
            table["alarm"].to_numpy(bool),
            table[f"expected_{head}"].to_numpy(),
            *truth_args,
        )
    }
    baselines = baseline_probabilities(truth.train_counts[rule.head], len(table), seed)
    info = ModelInfo.from_mapping(record["model_info"], record["model"])
    try:
        features = _features(seq, truth, rule, frames, info, seed)
        baselines["features"] = lambda: features
    except DatasetError as err:  # e.g. the training images moved: nothing to fit it on
        _note(record, f"no features baseline: {err}")
    for name, make in baselines.items():
        base = make()
        alarms = hold(alarm_probability(base, rule.threshold) >= rule.prob, answered)
        expected = np.where(answered, base @ np.arange(K), np.nan)
        scored[f"baseline.{name}"] = score_alarms(frames, stamps, alarms, expected, *truth_args)
    scored["ood"] = _score_ood(seq, table, record["model_info"].get("ood_threshold"), truth_args)
    status = read_status(out / SLAM_RUN / "status.csv")
    return {
        "component": component,
        "alarm": record["alarm"],
        "table": str(truth.table),
        "delta": truth.delta,
        "slam_lost_frames": int(status.lost.sum()),
        "slam_reinitialised_frames": int(status.reinitialised.sum()),
        **scored,
    }, (errors.frames, true_rpe)


class _Frames:
    """The stream's frames as the model reads them (a ``PairSource``): stereo pairs at its
    input size, range images of its projection, or both (a fused model's item)."""

    def __init__(self, seq: kitti.KittiSequence, frames: np.ndarray, info: ModelInfo) -> None:
        self.seq, self.frames, self.info = seq, frames, info

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> tuple[Any]:
        from slamperf.cache.range_image import project_scan
        from slamperf.train.data import load_pair

        f = int(self.frames[index])
        parts: list[np.ndarray] = []
        if self.info.kind.stereo:
            left, right = str(self.seq.image_0[f]), str(self.seq.image_1[f])
            parts.append(load_pair(left, right, self.info.input_size))
        if self.info.kind.lidar:
            parts.append(project_scan(self.seq.velodyne[f], self.info.projection))
        return (parts[0] if len(parts) == 1 else tuple(parts),)


def _features(
    seq: kitti.KittiSequence,
    truth: Truth,
    rule: AlarmRule,
    frames: np.ndarray,
    info: ModelInfo,
    seed: int,
) -> np.ndarray:
    """The features baseline's (n, K) probabilities per stream row: fitted on the training
    split's inputs, applied to the frames, both as the model reads them in training (pairs
    at its input size, range images of its projection)."""
    from slamperf.predict.release import input_dataset
    from slamperf.train.data import load_splits

    train = load_splits(truth.table, truth.K, truth.fold, columns=info.kind.columns).train
    train_y = train[f"class_{HEADS[rule.head]}"].to_numpy(np.int64)
    return features_probabilities(
        input_dataset(train, info),
        train_y,
        _Frames(seq, frames, info),
        truth.K,
        seed,
        info.kind,
        info.range_image,
    )


def _score_ood(
    seq: kitti.KittiSequence,
    table: pd.DataFrame,
    threshold: float | None,
    truth_args: tuple[np.ndarray, np.ndarray, np.ndarray, int],
) -> dict[str, Any]:
    """:func:`score_ood` of the stream, and where the sequence has ``conditions.csv`` the
    flag's AUROC and recall per condition, as ``evaluate`` reports them (answered frames)."""
    from slamperf.evaluate.evaluate import ood_metrics

    frames = table["frame"].to_numpy()
    scored = score_ood(frames, table["alarm"].to_numpy(bool), table["ood_flag"].to_numpy(),
                       *truth_args)  # fmt: skip
    answered = table["kept_up"].to_numpy() == 1
    if threshold is None or not answered.any():
        return scored  # a model without feature statistics flags nothing
    # ood_metrics finds the sequence folder (its conditions.csv) as the parent of the rows'
    # sensor folder: a lidar-only sequence's scans lie in the same layout
    sensor = seq.image_0 or seq.velodyne
    rows = pd.DataFrame(
        {"frame": frames[answered], "image_0": [str(sensor[f]) for f in frames[answered]]}
    )
    metrics = ood_metrics(rows, table["ood"].to_numpy(np.float64)[answered], float(threshold))
    return {**scored, **{k: v for k, v in metrics.items() if k != "flagged"}}
