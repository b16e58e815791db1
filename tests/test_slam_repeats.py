"""Repeated real SLAM runs (``slam run --repeat``) and their label noise.

ORB-SLAM3's threads race, so two runs of one sequence may differ; whether they do on a
24-frame rendered corridor is measured, not assumed: the test passes either way and says
which it saw. KISS-ICP has no randomness: its repeats must agree on every class.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from slam_scene import write_sequence

from slamperf import kitti
from slamperf.cli import main
from slamperf.label.labelset import LabelConfig
from slamperf.label.noise import label_noise
from slamperf.label.table import RunInput
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors

N_FRAMES = 24


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered stereo + lidar corridor (480 x 160, 24 frames) with ground truth."""
    return write_sequence(tmp_path_factory.mktemp("scene"), N_FRAMES)


def _repeats(backend: str, scene: Path, out: Path, n: int, *flags: str) -> list[RunInput]:
    runs = []
    for k in range(1, n + 1):
        run = out / backend / "00" / f"r{k}"
        argv = ["slam", "run", "--backend", backend, "--sequence", str(scene), "--out", str(run)]
        assert main([*argv, "--seed", str(6 + k), "--repeat", str(k), *flags]) == 0
        runs.append(RunInput("00", run))
    return runs


def test_orbslam3_repeats_are_independent_runs(scene: Path, tmp_path: Path, capsys) -> None:
    images = [kitti.load_image(p) for p in kitti.list_frames(scene, "image_0")[::2]]
    vocabulary = build_vocabulary(orb_descriptors(images), tmp_path / "voc.txt").path
    runs = _repeats("orbslam3", scene, tmp_path, 2, "--vocabulary", str(vocabulary))
    infos = [json.loads((r.path / "run.json").read_text()) for r in runs]
    assert [(i["repeat"], i["seed"]) for i in infos] == [(1, 7), (2, 8)]
    assert infos[0]["started"] <= infos[1]["started"]
    table, report = label_noise(scene.parent.parent, runs, LabelConfig(classes=3),
                                tmp_path / "noise.json")  # fmt: skip
    differ = int((table["rpe_t_r1"] != table["rpe_t_r2"]).sum())
    assert report["deterministic"] is (differ == 0)
    with capsys.disabled():
        if differ:
            print(f"\norbslam3: {differ} of {len(table)} frames' rpe_t differ between 2 repeats")
        else:
            print(f"\norbslam3: deterministic on this {N_FRAMES}-frame input (2 repeats equal)")
    if differ:
        assert report["all"]["per_frame"]["rpe_t"]["std"]["max"] > 0


def test_kiss_icp_repeats_agree(scene: Path, tmp_path: Path) -> None:
    """KISS-ICP has no randomness, but its registration sums over threads (TBB) in whatever
    order they finish: repeats differ by floating-point rounding only (measured here: at most
    ~4e-15 in a pose). The report says whether they were bit-identical (``deterministic``)
    rather than rounding it away, and a frame changes class only where its value sits on a
    class edge (quantile edges fall on pooled values, so a 1e-15 difference can flip one)."""
    runs = _repeats("kiss-icp", scene, tmp_path, 2)
    table, report = label_noise(scene.parent.parent, runs, LabelConfig(classes=3),
                                tmp_path / "noise.json")  # fmt: skip
    poses = [np.loadtxt(r.path / "trajectory.txt") for r in runs]
    assert report["deterministic"] is bool(np.array_equal(poses[0], poses[1]))
    assert np.abs(poses[0] - poses[1]).max() < 1e-9
    for component, classes in (("rpe_t", "class_t"), ("rpe_r", "class_r")):
        assert report["all"]["per_frame"][component]["std"]["max"] < 1e-9
        flipped = table[table[f"{classes}_r1"] != table[f"{classes}_r2"]]
        edges = np.array(report["edges"][component]["edges"])
        gap = np.abs(flipped[f"{component}_r1"].to_numpy()[:, None] - edges).min(axis=1)
        assert (gap < 1e-9).all(), flipped
        assert len(flipped) <= 1  # one value per edge at most sits on it
