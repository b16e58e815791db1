"""The paper's own study config, for real: `configs/kitti.yaml` runs ORB-SLAM2 and A-LOAM in
their images unchanged, through labels, on a short synthetic root laid out as KITTI is.

Only the size is overridden, the way a user overrides a study (a second ``--configfile``):
two sequences instead of eleven and the container limits of this 2-core machine. The images
are the ones ``make images`` builds (``tests/slam_images.py`` rebuilds one only when its build
files changed). Snakemake stops after the label tables (``--until label``): training the
paper's 18-point grid is the SLURM tests' job, not this one's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
import yaml
from slam_images import build_image

from slamperf import kitti
from slamperf.slam.backends.loam import IMAGE as LOAM_IMAGE
from slamperf.slam.backends.orbslam2 import IMAGE as ORBSLAM2_IMAGE

pytestmark = [pytest.mark.containers, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
FRAMES = 100
SEQS = ("00", "01")


@pytest.fixture(scope="module")
def images() -> None:
    build_image("orbslam2")
    build_image("loam")


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two clean synthetic drives (stereo, Velodyne, calib, times, poses) in KITTI's layout."""
    out = tmp_path_factory.mktemp("kittiroot")
    cmd = [str(BIN / "slamperf"), "synth", "--out", str(out), "--sequences", str(len(SEQS)),
           "--frames", str(FRAMES), "--preset", "clean", "--no-progress"]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_kitti_config_runs_both_paper_systems_in_their_images_through_labels(
    images: None, root: Path, tmp_path: Path
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    for name in ("configs", "slurm"):
        (work / name).symlink_to(REPO / name)
    override = tmp_path / "small.yaml"
    override.write_text(
        yaml.safe_dump({"data": {"sequences": list(SEQS)}, "slam": {"cpus": 2, "memory": "4g"}})
    )
    cmd = [str(BIN / "snakemake"), "--snakefile", str(REPO / "Snakefile"), "--directory",
           str(work), "--cores", "2", "--configfile", "configs/kitti.yaml", str(override),
           "--config", f"kitti_root={root}", "--until", "label"]  # fmt: skip
    # the rules call `slamperf`: the venv's bin first, as on a user's activated venv
    env = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}"}
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=2400)
    assert proc.returncode == 0, proc.stderr[-4000:]
    study = work / "results"
    for backend, image in (("orbslam2", ORBSLAM2_IMAGE), ("loam", LOAM_IMAGE)):
        for seq in SEQS:
            run = json.loads((study / "slam/kitti-paper" / backend / seq / "run.json").read_text())
            # the study's own image names, unchanged by the override
            assert run["image"] == image and run["runtime"] == "podman", run
            assert run["exit_code"] == 0
        table = pd.read_parquet(study / "labels/kitti-paper" / backend / "table.parquet")
        assert set(table["sequence"].astype(str)) == set(SEQS), table["sequence"].unique()
        for seq in SEQS:
            rows = table[table["sequence"].astype(str) == seq]
            gt = kitti.read_poses(root / "poses" / f"{seq}.txt")
            # a label per consecutive pair both tracked: A-LOAM poses every scan, ORB-SLAM2
            # tracks nearly all of a clean drive
            minimum = len(gt) - 1 if backend == "loam" else 0.9 * (len(gt) - 1)
            assert minimum <= len(rows) <= len(gt) - 1, (backend, seq, len(rows))
            assert (rows["rpe_t"] >= 0).all()
