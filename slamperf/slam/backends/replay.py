"""Replay an existing trajectory file (e.g. a user's earlier ORB-SLAM2 run) as a SLAM run.

Accepts 12-column KITTI files (row i is frame i, so they must have one row per frame, as
ORB-SLAM2's ``stereo_kitti`` writes) and 13-column frame-indexed files (any subset of frames).
The job copies the file into the raw directory, so a run records exactly what it replayed.
"""

from __future__ import annotations

import argparse
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from slamperf import kitti
from slamperf.errors import SlamError
from slamperf.kitti import KittiSequence
from slamperf.slam.backends.base import (
    PROJECT_IMAGE,
    Job,
    JobPaths,
    Modality,
    OptionsBackend,
    worker_job,
)
from slamperf.slam.contract import Estimate, states_from_mask

COPY = "replayed_trajectory.txt"


@dataclass(frozen=True)
class ReplayOptions:
    trajectory: str = ""  # path of the 12- or 13-column file


class Replay(OptionsBackend[ReplayOptions]):
    """``replay``: an existing trajectory file, aligned and checked like any other run."""

    name: ClassVar[str] = "replay"
    modality: ClassVar[Modality] = Modality.FILE
    native: ClassVar[bool] = True
    image: ClassVar[str] = PROJECT_IMAGE
    options_type = ReplayOptions
    options: ReplayOptions

    def __init__(self, options: Mapping[str, Any]) -> None:
        super().__init__(options)
        if not self.options.trajectory:
            raise SlamError(
                "slam.replay.trajectory: missing; expected the trajectory file to replay"
            )

    def settings(self) -> dict[str, Any]:
        return {"trajectory": str(Path(self.options.trajectory).resolve())}

    def version(self) -> str:
        return "replay 1"

    def check(self, seq: KittiSequence) -> None:
        path = Path(self.options.trajectory)
        if not path.is_file():
            raise SlamError(f"{path}: trajectory file to replay not found")

    def inputs(self) -> dict[str, Path]:
        return {"trajectory.txt": Path(self.options.trajectory)}

    @staticmethod
    def worker_arguments(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--trajectory", type=Path, required=True)

    @staticmethod
    def work(args: argparse.Namespace) -> None:
        copy(args.trajectory, args.out)

    def job(self, seq: KittiSequence, raw: Path, paths: JobPaths) -> Job:
        return worker_job(self.name, paths, "--trajectory", paths.inputs["trajectory.txt"])

    def collect(self, raw: Path, seq: KittiSequence) -> Estimate:
        path = raw / COPY
        frames, poses = kitti.read_indexed_poses(path)
        columns = len(path.read_text().split("\n", 1)[0].split())
        n = len(seq)
        if columns == 12 and len(frames) != n:
            raise SlamError(
                f"{self.options.trajectory}: 12-column trajectory with {len(frames)} rows for "
                f"{n} frames; a 12-column file must have one row per frame (use 13 columns, "
                "frame index first, for a subset)"
            )
        if len(frames) and frames[-1] >= n:
            raise SlamError(
                f"{self.options.trajectory}: frame {int(frames[-1])} but the sequence has {n} frames"
            )
        has = np.zeros(n, dtype=bool)
        has[frames] = True
        return Estimate(frames, poses, states_from_mask(has))


def copy(trajectory: Path, out: Path) -> None:
    """The job: copy the file to replay into the raw directory."""
    shutil.copyfile(trajectory, out / COPY)
    print(f"replay: copied {trajectory} ({sum(1 for _ in trajectory.open())} rows)")
