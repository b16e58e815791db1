"""One SLAM run end to end: check the input, run the job, collect, validate, write atomically.

The output directory appears only when complete. On failure (non-zero exit, timeout, output
that cannot be parsed or does not cover the sequence) a :class:`SlamError` quotes the tail of
the log, nothing is left at ``out``, and the log is kept beside it as ``<out>.failed-log.txt``
for diagnosis (a name no later stage reads).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import platform
import shutil
import sys
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from slamperf import kitti
from slamperf.atomic import atomic_dir
from slamperf.errors import SlamError
from slamperf.frames import check_stereo_frames
from slamperf.slam.backends import make_backend
from slamperf.slam.backends.base import (
    CONTAINER_INPUTS,
    CONTAINER_OUT,
    CONTAINER_SEQUENCE,
    TIMING_JSON,
    Job,
    JobPaths,
    Modality,
)
from slamperf.slam.contract import LOG, check_coverage, log_tail, write_run
from slamperf.slam.runtimes import (
    JobOutcome,
    Limits,
    Mount,
    Runtime,
    run_apptainer,
    run_docker,
    run_native,
)

log = logging.getLogger(__name__)

#: Image label with the version of the system an image was built from (it wins over the
#: backend's own ``version()``, which cannot see into the image).
VERSION_LABEL = "org.slamperf.version"


def run_slam(
    backend: str,
    sequence: Path,
    out: Path,
    *,
    runtime: Runtime = Runtime.NATIVE,
    image: str | None = None,
    options: Mapping[str, Any] | None = None,
    limits: Limits | None = None,
    min_coverage: float = 0.5,
    seed: int = 0,
    repeat: int = 1,
) -> dict[str, Any]:
    """Run ``backend`` on the sequence folder ``sequence`` and write the run into ``out``.

    ``min_coverage``: the fraction of frames that must have a pose for the run to count.
    ``repeat`` (1-based) and ``seed`` are recorded in ``run.json``: which of the ``slam.repeats``
    runs of this sequence x backend this is (repeats measure label noise).
    Returns the ``run.json`` record. Raises :class:`SlamError` (or ``KittiFormatError`` for a
    malformed sequence) with a message that names the problem.
    """
    limits = limits or Limits()
    seq = kitti.open_sequence(sequence)
    be = make_backend(backend, options)
    # where it can run first: a container-only backend's input errors are moot natively
    if runtime is Runtime.NATIVE and not be.native:
        raise SlamError(
            f"{backend}: runs only in a container; use --runtime podman|docker|apptainer"
        )
    if runtime is not Runtime.NATIVE and image is None:
        if runtime is Runtime.APPTAINER:
            raise SlamError(f"{backend}: --runtime apptainer needs --image FILE.sif")
        image = be.image
    be.check(seq)
    if be.modality is Modality.STEREO:
        check_stereo_frames(seq)  # a bad frame named here, not a native abort mid-run
    out = Path(out)
    failed_log = out.with_name(out.name + ".failed-log.txt")
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    with atomic_dir(out, overwrite=True) as tmp:
        raw = tmp / "raw"
        raw.mkdir()
        log_path = tmp / LOG
        inputs = be.inputs()
        if runtime is Runtime.NATIVE:
            paths = JobPaths(
                str(seq.path.resolve()),
                str(raw),
                {k: str(v.resolve()) for k, v in inputs.items()},
                sys.executable,
            )
        else:
            paths = JobPaths(
                CONTAINER_SEQUENCE, CONTAINER_OUT, {k: f"{CONTAINER_INPUTS}/{k}" for k in inputs}
            )
        job = be.job(seq, raw, paths)
        log_path.write_text(f"# slamperf slam: {backend} on {seq.path} ({runtime.value})\n")
        try:
            outcome = _launch(runtime, image, job, seq.path, raw, inputs, log_path, limits)
            if outcome.exit_code != 0:
                raise SlamError(
                    f"{backend} on {seq.path}: exited with code {outcome.exit_code}; log tail:\n"
                    f"{log_tail(log_path)}"
                )
            try:
                estimate = be.collect(raw, seq)
                check_coverage(estimate, min_coverage, f"{backend} on {seq.path}")
            except SlamError as err:
                raise SlamError(f"{err}; log tail:\n{log_tail(log_path)}") from err
        except BaseException:
            shutil.copyfile(log_path, failed_log)
            raise
        record = {
            "backend": backend,
            "version": outcome.labels.get(VERSION_LABEL) or be.version(),
            "runtime": runtime.value,
            "image": outcome.image,
            "image_digest": outcome.image_digest,
            "user": outcome.user,
            "settings": be.settings(),
            "limits": asdict(limits),
            "min_coverage": min_coverage,
            "seed": seed,
            "repeat": repeat,
            "sequence": str(seq.path.resolve()),
            "sequence_id": seq.sequence_id,
            "frames": len(seq),
            "frames_with_pose": int(len(estimate.frames)),
            "wall_s": round(outcome.wall_s, 3),
            "frames_per_s": round(len(seq) / outcome.wall_s, 3) if outcome.wall_s > 0 else None,
            "processing_frames_per_s": _processing_rate(raw),
            "exit_code": outcome.exit_code,
            "host": platform.node(),
            "python": platform.python_version(),
            "command": list(job.argv),
            "started": started,
        }
        write_run(tmp, estimate, seq.times, record)
    failed_log.unlink(missing_ok=True)
    log.info(
        "%s on %s: %d/%d frames with a pose, %.1f frames/s -> %s",
        backend,
        seq.path,
        record["frames_with_pose"],
        len(seq),
        record["frames_per_s"] or 0,
        out,
    )
    return record


def _processing_rate(raw: Path) -> float | None:
    """Frames/s of the job's own processing loop, when the job timed it (else None)."""
    path = raw / TIMING_JSON
    if not path.is_file():
        return None
    timing = json.loads(path.read_text())
    return round(timing["frames"] / timing["seconds"], 3) if timing["seconds"] > 0 else None


def _launch(
    runtime: Runtime,
    image: str | None,
    job: Job,
    seq_dir: Path,
    raw: Path,
    inputs: Mapping[str, Path],
    log_path: Path,
    limits: Limits,
) -> JobOutcome:
    if runtime is Runtime.NATIVE:
        return run_native(job, log_path, limits)
    assert image is not None
    mounts = [Mount(seq_dir, CONTAINER_SEQUENCE), Mount(raw, CONTAINER_OUT, read_only=False)]
    mounts += [Mount(p, f"{CONTAINER_INPUTS}/{k}") for k, p in inputs.items()]
    if runtime is Runtime.APPTAINER:
        return run_apptainer(image, job, mounts, log_path, limits)
    return run_docker(runtime, image, job, mounts, log_path, limits)
