"""Write synthetic sequences in the KITTI odometry layout, one complete sequence at a time.

``synthesize(out, spec)`` plans the sequences (:func:`plan`), then for each renders the
frames one by one straight into a temporary folder next to ``out/sequences/XX`` (frames are
never held in memory), writes ``calib.txt``, ``times.txt``, ``conditions.csv`` and, last,
``synth.json``, writes ``out/poses/XX.txt``, and renames the folder into place. An interrupted
run therefore leaves no sequence folder at all (only a hidden ``.XX.*.tmp`` that the next
run removes). A sequence folder that already exists is kept when its ``synth.json`` records
the same generation spec (a rerun resumes) and refused otherwise.
"""

from __future__ import annotations

import enum
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import cv2
import numpy as np
import threadpoolctl
from tqdm import tqdm

from slamperf import __version__
from slamperf.atomic import atomic_dir, write_text
from slamperf.errors import KittiFormatError, SynthError
from slamperf.kitti import Sensor, read_poses, write_calib, write_poses, write_times, write_velodyne
from slamperf.synth.conditions import Condition
from slamperf.synth.rig import LidarModel, Resolution
from slamperf.synth.sequence import SequenceSim
from slamperf.synth.trajectory import DT
from slamperf.workers import sigint_to_parent_only

log = logging.getLogger(__name__)

#: Bumped whenever the same spec would render different files.
SYNTH_FORMAT = 2
#: Frames per sequence of the demo preset: room for a lidar stretch (it starts 150 m into
#: the drive and reaches 60 m either side) besides several camera conditions.
DEMO_FRAMES = 400
#: Frames per sequence of KITTI odometry 00–10 (their ground-truth lengths).
KITTI_LENGTHS = (4541, 1101, 4661, 801, 271, 2761, 1101, 1101, 4071, 1591, 1201)
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class Preset(enum.Enum):
    """``demo``: 3 sequences × :data:`DEMO_FRAMES` frames by default; ``kitti-like``: 11 sequences with
    KITTI 00–10's lengths (and their real trajectories when a poses folder is given);
    ``clean``: drives through the same procedural street with no condition at all, the control a SLAM system should
    track from end to end (a failure there is the system's or its set-up's, not the world's)."""

    DEMO = "demo"
    KITTI_LIKE = "kitti-like"
    CLEAN = "clean"


EnumT = TypeVar("EnumT", bound=enum.Enum)


def parse_enum(kind: type[EnumT], value: str, what: str) -> EnumT:
    """``kind(value)`` or a :class:`SynthError` listing the accepted values."""
    try:
        return kind(value)
    except ValueError:
        allowed = ", ".join(m.value for m in kind)
        raise SynthError(f"{what} {value!r}: unknown, expected one of {allowed}") from None


@dataclass(frozen=True)
class SynthSpec:
    """What to generate. ``sequences``/``frames`` None take the preset's defaults;
    ``trajectory`` is a KITTI poses file every sequence follows; ``poses_dir`` a folder of
    KITTI ground truth ``XX.txt`` the kitti-like preset follows when the files are there."""

    sequences: int | None = None
    frames: int | None = None
    seed: int = 0
    resolution: Resolution = Resolution.HALF
    preset: Preset = Preset.DEMO
    trajectory: Path | None = None
    poses_dir: Path | None = None
    azimuth_step_deg: float = LidarModel.azimuth_step_deg


@dataclass(frozen=True)
class SequencePlan:
    """Sequence ``index`` (folder ``sequence_id``): ``frames`` frames along ``trajectory``
    (None: procedural)."""

    index: int
    sequence_id: str
    frames: int
    trajectory: Path | None


def plan(spec: SynthSpec) -> list[SequencePlan]:
    """Check ``spec`` and list the sequences it asks for; :class:`SynthError` when it cannot."""
    kitti = spec.preset is Preset.KITTI_LIKE
    n_seq = spec.sequences if spec.sequences is not None else (11 if kitti else 3)
    if not 1 <= n_seq <= (11 if kitti else 100):
        limit = "11 (KITTI 00–10)" if kitti else "100 (two-digit ids)"
        raise SynthError(f"--sequences {n_seq}: expected 1 to {limit}")
    if spec.frames is not None and spec.frames < 1:
        raise SynthError(f"--frames {spec.frames}: expected at least 1 frame per sequence")
    if not 0.05 <= spec.azimuth_step_deg <= 2.0:
        raise SynthError(f"lidar azimuth step {spec.azimuth_step_deg}°: expected 0.05 to 2")
    if spec.seed < 0:
        raise SynthError(f"--seed {spec.seed}: expected a non-negative integer")
    if spec.trajectory is not None and not Path(spec.trajectory).is_file():
        raise SynthError(f"--trajectory {spec.trajectory}: no such file")
    plans = []
    for i in range(n_seq):
        traj = spec.trajectory
        if kitti and traj is None and spec.poses_dir is not None:
            candidate = Path(spec.poses_dir) / f"{i:02d}.txt"
            traj = candidate if candidate.is_file() else None
        if spec.frames is not None:
            frames = spec.frames
        elif traj is not None:
            frames = _count_poses(traj)
        else:
            frames = KITTI_LENGTHS[i] if kitti else DEMO_FRAMES
        plans.append(SequencePlan(i, f"{i:02d}", frames, traj))
    return plans


def _count_poses(path: Path) -> int:
    try:
        return len(read_poses(path))
    except KittiFormatError as err:
        raise SynthError(f"trajectory {path}: cannot use as a trajectory: {err}") from err


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def sequence_spec(spec: SynthSpec, p: SequencePlan) -> dict:
    """What determines a sequence's files (recorded in ``synth.json``, compared on reruns)."""
    trajectory = None
    if p.trajectory is not None:
        trajectory = {"file": Path(p.trajectory).name, "sha256": _sha256(Path(p.trajectory))}
    return {
        "format": SYNTH_FORMAT,
        "seed": spec.seed,
        "sequence": p.index,
        "frames": p.frames,
        "resolution": spec.resolution.value,
        "preset": spec.preset.value,
        "trajectory": trajectory,
        "lidar_azimuth_step_deg": spec.azimuth_step_deg,
    }


def condition_order(seed: int, index: int, frames: int) -> list[Condition]:
    """Conditions in the order sequence ``index`` uses them: one seeded permutation for the
    run, rotated per sequence by about the number of events a sequence of ``frames`` gets,
    so a few short sequences together still cover many conditions."""
    perm = np.random.default_rng([seed, 0xC0FFEE]).permutation(len(Condition))
    order = [list(Condition)[int(k)] for k in perm]
    per_sequence = max(1, frames // (40 if frames < 300 else 60))
    shift = (index * per_sequence) % len(order)
    return order[shift:] + order[:shift]


#: Worker processes at most by default: rendering scales to about this many before the
#: per-process start-up (spawn imports, the pickled world) outweighs it.
MAX_DEFAULT_WORKERS = 8
#: Frames per worker below which another process costs more to start than it saves.
FRAMES_PER_WORKER = 16


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity, or SLURM's ``SLURM_CPUS_PER_TASK``
    when smaller (a cluster without CPU binding still gives the job only that many)."""
    cores = len(os.sched_getaffinity(0))
    slurm = os.environ.get("SLURM_CPUS_PER_TASK", "")
    if slurm.isdigit() and int(slurm) > 0:
        cores = min(cores, int(slurm))
    return cores


def default_workers(frames: int) -> int:
    """Workers for a sequence of ``frames`` when none are asked for: one per available core,
    at most :data:`MAX_DEFAULT_WORKERS`, and no more than one per :data:`FRAMES_PER_WORKER`
    frames (a handful of frames is faster in this process than in a fresh pool)."""
    return max(1, min(available_cores(), MAX_DEFAULT_WORKERS, frames // FRAMES_PER_WORKER))


def _check_existing(seq_dir: Path, wanted: dict) -> bool:
    """True when ``seq_dir`` is a finished sequence of ``wanted``; refuse a different one."""
    meta = seq_dir / "synth.json"
    if not meta.is_file():
        raise SynthError(
            f"{seq_dir}: already exists and was not made by slamperf synth (no synth.json); "
            "choose another --out or remove it"
        )
    try:
        have = json.loads(meta.read_text())["spec"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise SynthError(
            f"{meta}: unreadable ({err}); remove {seq_dir} or choose another --out"
        ) from err
    if have != wanted:
        diff = ", ".join(
            f"{k}: {have.get(k)!r} there, {wanted.get(k)!r} asked"
            for k in sorted(set(have) | set(wanted))
            if have.get(k) != wanted.get(k)
        )
        raise SynthError(
            f"{seq_dir}: already holds a different synthetic sequence ({diff}); "
            "choose another --out or remove it"
        )
    return True


def _frame_name(sensor: Sensor, frame: int) -> str:
    return f"{sensor.value}/{frame:06d}{sensor.suffix}"


# The sequence being written (set in this process, or in each worker by _init_worker).
_SIM: SequenceSim | None = None


def _write_frame(job: tuple[Path, int]) -> int:
    """Render frame ``f`` of :data:`_SIM` and write its PNGs and scan under ``folder``."""
    folder, f = job
    assert _SIM is not None
    frame = _SIM.render(f)
    for sensor, image in ((Sensor.IMAGE_0, frame.image_0), (Sensor.IMAGE_1, frame.image_1)):
        path = folder / _frame_name(sensor, f)
        if not cv2.imwrite(str(path), image, _PNG):
            raise SynthError(f"{path}: could not write the PNG")
    write_velodyne(folder / _frame_name(Sensor.VELODYNE, f), frame.scan.points)
    return f


def _init_worker(sim: SequenceSim) -> None:
    """Worker set-up: the sequence to render, and one thread each (the processes already
    use the cores; nested BLAS/OpenCV threads only contend)."""
    global _SIM
    _SIM = sim
    cv2.setNumThreads(1)
    threadpoolctl.threadpool_limits(1)


def _write_frames(sim: SequenceSim, folder: Path, bar: tqdm, workers: int) -> None:
    """All frames of ``sim`` into ``folder``, in ``workers`` processes (frames are
    independent: each has its own seeded random stream, so the files do not depend on it)."""
    global _SIM
    _SIM = sim
    try:
        jobs = [(folder, f) for f in range(sim.n_frames)]
        if workers <= 1:
            for job in jobs:
                _write_frame(job)
                bar.update()
            return
        # spawn, not fork: a forked child of a process whose OpenCV/BLAS thread pools have
        # run can deadlock on a lock some other thread held at the fork.
        ctx = multiprocessing.get_context("spawn")
        with sigint_to_parent_only():  # Ctrl-C: one line from the parent, none from workers
            pool = ctx.Pool(workers, initializer=_init_worker, initargs=(sim,))
        with pool:
            for _ in pool.imap_unordered(_write_frame, jobs, chunksize=4):
                bar.update()
    finally:
        _SIM = None


def write_sequence(
    root: Path,
    spec: SynthSpec,
    p: SequencePlan,
    progress: bool = True,
    workers: int | None = None,
) -> Path:
    """Render and write one sequence under ``root``; returns ``root/sequences/XX``.
    ``workers`` None: :func:`default_workers`."""
    seq_root = root / "sequences"
    seq_dir = seq_root / p.sequence_id
    wanted = sequence_spec(spec, p)
    if seq_dir.exists() and _check_existing(seq_dir, wanted):
        log.info("%s: already complete, kept", seq_dir)
        return seq_dir
    for stale in seq_root.glob(f".{p.sequence_id}.*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    lidar = LidarModel(azimuth_step_deg=spec.azimuth_step_deg)
    sim = SequenceSim(
        spec.seed,
        p.index,
        p.frames,
        spec.resolution,
        lidar,
        [] if spec.preset is Preset.CLEAN else condition_order(spec.seed, p.index, p.frames),
        p.trajectory,
    )
    with atomic_dir(seq_dir) as tmp:
        for sensor in Sensor:
            (tmp / sensor.value).mkdir()
        with tqdm(
            total=p.frames, desc=f"synth {p.sequence_id}", unit="frame", disable=not progress
        ) as bar:
            _write_frames(sim, tmp, bar, workers or default_workers(p.frames))
        write_calib(tmp / "calib.txt", sim.rig.calib)
        write_times(tmp / "times.txt", np.round(np.arange(p.frames) * DT, 6))
        table = sim.condition_table()
        header = "frame," + ",".join(c.value for c in Condition)
        rows = (f"{f}," + ",".join(f"{x:.4f}" for x in row) for f, row in enumerate(table))
        write_text(tmp / "conditions.csv", header + "\n" + "\n".join(rows) + "\n")
        meta = {
            "generator": "slamperf synth",
            "version": __version__,
            "spec": wanted,
            "arguments": {
                "sequences": spec.sequences,
                "frames": spec.frames,
                "seed": spec.seed,
                "resolution": spec.resolution.value,
                "preset": spec.preset.value,
                "trajectory": None if spec.trajectory is None else str(spec.trajectory),
                "poses_dir": None if spec.poses_dir is None else str(spec.poses_dir),
            },
            "lidar": {
                "azimuth_step_deg": lidar.azimuth_step_deg,
                "beams": 64,
                "elevation_deg": [2.0, -24.8],
                "max_range_m": lidar.max_range,
                "range_noise_m": lidar.range_noise,
                "note": "HDL-64E fires every ~0.09°; the default step is decimated for speed",
            },
            "conditions": [c.value for c in Condition],
            "events": [
                {
                    "condition": e.condition.value,
                    "start": e.start,
                    "end": e.end,
                    "strength": e.strength,
                }
                for e in sim.events
            ],
        }
        write_text(tmp / "synth.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
        # Temporary files are created private; a sequence is data for others (containers).
        tmp.chmod(0o755)
        for path in tmp.rglob("*"):
            path.chmod(0o755 if path.is_dir() else 0o644)
        # Ground truth goes in before the folder appears: a visible sequence is complete.
        write_poses(root / "poses" / f"{p.sequence_id}.txt", sim.poses)
    return seq_dir


def synthesize(
    out: str | os.PathLike[str],
    spec: SynthSpec,
    preview: bool = False,
    progress: bool = True,
    workers: int | None = None,
) -> list[Path]:
    """Write every sequence of ``spec`` under ``out`` (KITTI layout); returns their folders.

    With ``preview`` also writes ``out/preview/XX.png`` contact sheets. ``workers`` > 1
    renders frames in that many worker processes (same files, faster on several cores);
    None takes :func:`default_workers` per sequence (one per available core).
    """
    if workers is not None and workers < 1:
        raise SynthError(f"--workers {workers}: expected at least 1")
    root = Path(out)
    plans = plan(spec)
    if root.exists() and not root.is_dir():
        raise SynthError(f"--out {root}: exists and is not a directory")
    done = []
    for p in plans:
        seq_dir = write_sequence(root, spec, p, progress, workers)
        if preview:
            from slamperf.synth.preview import write_preview

            write_preview(seq_dir, root / "preview" / f"{p.sequence_id}.png")
        done.append(seq_dir)
    return done
