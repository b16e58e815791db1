"""What every SLAM backend provides, and how a run of it is launched.

A run has two halves. The *job* runs the system, natively in a child process or inside a
container, reading the sequence and writing the system's raw output into a raw directory; a
crash there cannot take the caller down, and its stdout/stderr become ``log.txt``. Then
``collect`` (always on the host) parses that raw output and aligns it to frame indices.
Inside containers the sequence is mounted read-only at :data:`CONTAINER_SEQUENCE`, the raw
directory at :data:`CONTAINER_OUT` (the only writable mount), and extra input files (a
vocabulary) read-only under :data:`CONTAINER_INPUTS`.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Generic, Protocol, TypeVar

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.contract import Estimate
from slamperf.slam.settings import parse_options

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

#: A backend's options dataclass.
OptionsT = TypeVar("OptionsT", bound="DataclassInstance")

CONTAINER_SEQUENCE = "/data/sequence"
CONTAINER_OUT = "/out"
CONTAINER_INPUTS = "/data/inputs"
PROJECT_IMAGE = "localhost/slamperf:latest"  # the top-level Dockerfile's image
JOB_JSON = "job.json"  # written into the raw directory before the job starts
TIMING_JSON = "timing.json"  # written by a job that can time its own processing loop


def write_timing(out: Path, frames: int, seconds: float) -> None:
    """Record how long the processing loop took (without start-up, vocabulary loading)."""
    (out / TIMING_JSON).write_text(json.dumps({"frames": frames, "seconds": seconds}) + "\n")


def check_lidar_input(seq: KittiSequence, backend: str) -> None:
    """Refuse a sequence a lidar backend cannot run on: no scans, or no Tr to reach camera 0."""
    if not seq.velodyne:
        raise SlamError(f"{seq.path}: no velodyne folder; {backend} needs lidar scans")
    if seq.calib.Tr is None:
        raise SlamError(
            f"{seq.path / 'calib.txt'}: no Tr line (velodyne → camera 0); a lidar backend "
            "needs it to express poses in the camera-0 frame"
        )


def check_stereo_input(seq: KittiSequence, backend: str) -> None:
    """Refuse a sequence a stereo backend cannot run on: no left or no right images, or a
    first pair of two sizes (the systems assume one rectified size and fail obscurely)."""
    for name, frames in (("image_0", seq.image_0), ("image_1", seq.image_1)):
        if not frames:
            raise SlamError(f"{seq.path}: no {name} folder; {backend} needs stereo pairs")
    left, right = (kitti.load_image(p).shape for p in (seq.image_0[0], seq.image_1[0]))
    if left != right:
        raise SlamError(
            f"{seq.image_1[0]}: {right[1]}x{right[0]} pixels but {seq.image_0[0]} is "
            f"{left[1]}x{left[0]}; {backend} needs rectified stereo pairs of one size"
        )


class Modality(enum.Enum):
    """What a backend reads from the sequence."""

    STEREO = "stereo"
    LIDAR = "lidar"
    FILE = "file"


@dataclass(frozen=True)
class JobPaths:
    """Where the job sees its inputs: host paths natively, mount points in a container."""

    sequence: str
    out: str
    inputs: Mapping[str, str] = field(default_factory=dict)
    python: str = "python3"


@dataclass(frozen=True)
class Job:
    """A command for the runtime. ``argv`` empty means: run the image's own entrypoint."""

    argv: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=dict)


class Backend(Protocol):
    """A SLAM system behind the run contract (see :mod:`slamperf.slam.contract`)."""

    name: ClassVar[str]
    modality: ClassVar[Modality]
    native: ClassVar[bool]  # can run without a container on this machine
    image: ClassVar[str]  # the image `make images` builds for it (docker/build.sh)

    def __init__(self, options: Mapping[str, Any]) -> None: ...

    def settings(self) -> dict[str, Any]:
        """Full resolved options, stored in ``run.json``."""
        ...

    def version(self) -> str:
        """Version of the system (package version, or what the image declares)."""
        ...

    def check(self, seq: KittiSequence) -> None:
        """Refuse unusable input before anything is started (raises SlamperfError)."""
        ...

    def inputs(self) -> dict[str, Path]:
        """Extra host files the job reads (mounted read-only in containers)."""
        ...

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        """Prepare files in the host raw directory ``raw`` and return the command to run."""
        ...

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        """Parse the job's raw output and align it to the sequence's frames."""
        ...

    @staticmethod
    def worker_arguments(parser: argparse.ArgumentParser) -> None:
        """Add the flags its :func:`worker_job` passes to ``python -m slamperf.slam.worker``."""
        ...

    @staticmethod
    def work(args: argparse.Namespace) -> None:
        """The job itself, in ``slamperf.slam.worker``: run the system on ``args.sequence``
        and write its raw output into ``args.out`` (native backends only)."""
        ...


class OptionsBackend(Generic[OptionsT]):
    """The members most backends share: typed options parsed from ``slam.<name>``, settings.

    A backend subclasses this as ``OptionsBackend[ItsOptions]``, sets the :class:`Backend`
    class variables and ``options_type = ItsOptions`` (a frozen dataclass), and adds
    ``version``, ``check``, ``job``, ``collect``; it overrides ``settings``/``inputs`` where
    it has more to record or mount.
    """

    name: ClassVar[str]
    options_type: type[OptionsT]  # a class attribute (ClassVar cannot hold the type variable)

    def __init__(self, options: Mapping[str, Any]) -> None:
        self.options: OptionsT = parse_options(self.options_type, self.name, options)

    def settings(self) -> dict[str, Any]:
        return dataclasses.asdict(self.options)

    def inputs(self) -> dict[str, Path]:
        return {}

    @staticmethod
    def worker_arguments(parser: argparse.ArgumentParser) -> None:
        """None: a backend with its own image has no job in ``slamperf.slam.worker``."""

    @classmethod
    def work(cls, args: argparse.Namespace) -> None:
        raise SlamError(f"{cls.name}: runs in its own container image, not in the worker")


def worker_job(backend: str, paths: JobPaths, *args: str) -> Job:
    """The job of a backend that runs in ``slamperf.slam.worker`` (natively or in the image)."""
    argv = (paths.python, "-m", "slamperf.slam.worker", backend)
    return Job((*argv, "--sequence", paths.sequence, "--out", paths.out, *args))
