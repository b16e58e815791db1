"""``slamperf monitor`` with a lidar model: KISS-ICP and an exported lidar predictor side by
side on a short rendered sequence with scans and no cameras at all."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from lidar_scans import LIDAR_SIZE, add_scans
from slam_scene import write_sequence
from train_tables import make_table, tiny_config

from slamperf import kitti
from slamperf.cli import main
from slamperf.predict.export import ExportFormat
from slamperf.predict.predictor import InferenceBackend, Predictor
from slamperf.predict.release import ExportPrecision, export_release
from slamperf.train.train import train

N_FRAMES = 12
K = 5


def test_monitor_streams_scans_through_kiss_icp_and_a_lidar_export(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    seq = write_sequence(tmp_path / "data", N_FRAMES, lidar=True)
    cameras = tmp_path / "cameras" / "sequences" / "00"  # the same sequence without scans
    shutil.copytree(seq, cameras, ignore=shutil.ignore_patterns("velodyne"))
    for camera in ("image_0", "image_1"):  # neither side reads images
        shutil.rmtree(seq / camera)
    table = add_scans(make_table(tmp_path / "table", {"train": 8, "val": 4}))
    base = tiny_config(table)
    model = {**base["model"], "input": "lidar",
             "range_image": {"rows": LIDAR_SIZE[0], "cols": LIDAR_SIZE[1]}}  # fmt: skip
    train(tiny_config(table, model=model, epochs=1), tmp_path / "run")
    export = tmp_path / "lidar.onnx"
    export_release(tmp_path / "run", ExportFormat.ONNX, export, ExportPrecision.FP32)
    out = tmp_path / "mon"
    argv = ["monitor", "--sequence", str(seq), "--backend", "kiss-icp", "--model", str(export),
            "--table", str(table), "--rate", "max", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    stream = pd.read_csv(out / "stream.csv", keep_default_na=False, na_values=[""])
    np.testing.assert_array_equal(stream["frame"], np.arange(N_FRAMES))
    assert (stream["kept_up"] == 1).all()  # max: lock step, every frame answered
    assert (stream["slam_state"] == "tracked").all() and (stream["slam_ms"] > 0).all()
    # each row is the exported model's answer to that frame's scan
    predictor = Predictor.load(export, InferenceBackend.ONNXRUNTIME)
    scans = [kitti.load_velodyne(p) for p in kitti.list_frames(seq, "velodyne")]
    scored = [predictor.score(scan=scan) for scan in scans]
    want = np.stack([frame.probabilities for frame in scored])
    got = stream[[f"p_{h}_{k}" for h in "tr" for k in range(K)]].to_numpy().reshape(-1, 2, K)
    np.testing.assert_allclose(got, want, atol=1e-5)  # the stream keeps 6 significant digits
    record = json.loads((out / "monitor.json").read_text())
    assert record["status"] == "complete" and record["frames"] == N_FRAMES
    assert record["model_info"]["input"] == "lidar"
    assert record["model_info"]["range_image"]["cols"] == LIDAR_SIZE[1]
    score = json.loads((out / "score.json").read_text())  # ground truth + table: scored
    assert score["model"]["frames_labelled"] > 0 and (out / "slam" / "trajectory.txt").is_file()
    # the features baseline of a lidar model: the scans' range-image features
    assert score["baseline.features"]["frames_labelled"] == score["model"]["frames_labelled"]
    assert not [n for n in record["notes"] if "features" in n], record["notes"]
    np.testing.assert_allclose(stream["ood"], [frame.ood for frame in scored], rtol=1e-4)
    # a sequence without scans: one line naming it and what the model reads
    capsys.readouterr()  # the first run's progress bars
    argv[argv.index(str(seq))] = str(cameras)
    assert main([*argv[:-1], str(tmp_path / "mon2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(cameras) in err, err
    assert "no velodyne scans; the predictor is a lidar model" in err
    assert not (tmp_path / "mon2").exists()
