"""``slamperf monitor``: the real ORB-SLAM3 (and KISS-ICP, and ORB-SLAM2 in its container)
and a tiny trained model side by side on a short rendered sequence; alarm scores against a
hand computation, the baselines' against sklearn's, the out-of-distribution columns against
the predictor's own; Ctrl-C, a dying backend, a failing predictor and bad input each end in
what was written kept and one line."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.stats import spearmanr
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import precision_recall_fscore_support, roc_auc_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from slam_images import build_image
from slam_scene import write_sequence
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf import kitti
from slamperf.cli import main
from slamperf.label.quantiles import fit_edges
from slamperf.label.rpe import label_files
from slamperf.monitor.score import hold, score_alarms, score_ood
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor
from slamperf.slam.vocabulary import build_vocabulary, orb_descriptors
from slamperf.train.baselines import pair_features
from slamperf.train.data import load_pair
from slamperf.train.train import train

N_FRAMES = 40
K = 5


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A rendered stereo + lidar sequence (480x160, ground truth, conditions.csv), its
    vocabulary and a model trained one epoch on 480x160 pairs (the camera of the sequence)."""
    root = tmp_path_factory.mktemp("monitor")
    seq = write_sequence(root / "data", N_FRAMES)
    fog = np.clip((np.arange(N_FRAMES) - 20) / 5, 0, 1) * (np.arange(N_FRAMES) < 32)
    pd.DataFrame({"frame": np.arange(N_FRAMES), "fog": fog}).to_csv(
        seq / "conditions.csv", index=False
    )
    images = [kitti.load_image(p) for p in kitti.list_frames(seq, "image_0")[::3]]
    vocabulary = root / "voc.txt"
    build_vocabulary(orb_descriptors(images), vocabulary)
    table = make_table(root / "table", image_shape=(160, 480))
    train(tiny_config(table, epochs=1), root / "run")
    return {"root": root, "seq": seq, "vocabulary": vocabulary, "run": root / "run", "table": table}


def _argv(
    world: dict[str, Path],
    out: Path,
    *extra: str,
    seq: Path | None = None,
    backend: str = "orbslam3",
    model: Path | None = None,
) -> list[str]:
    vocabulary = ["--vocabulary", str(world["vocabulary"])] if "orbslam" in backend else []
    return [
        "monitor",
        "--sequence", str(seq or world["seq"]),
        "--backend", backend,
        "--model", str(model or world["run"]),
        *vocabulary,
        "--precision", "fp32",
        "--out", str(out),
        *extra,
    ]  # fmt: skip


def _features_alarms(
    world: dict[str, Path], kept: np.ndarray, alarm_class: int, prob: float
) -> tuple[np.ndarray, np.ndarray]:
    """The features baseline by hand: sklearn's logistic regression on the training pairs'
    image statistics at the model's input size, applied to the sequence's frames; (alarms
    held over the frames the model skipped, expected class (NaN there))."""
    rows = pd.read_csv(world["table"])
    train_rows = rows[rows["split"] == "train"]
    seq = world["seq"]
    frames = [seq / cam / f"{i:06d}.png" for i in range(N_FRAMES) for cam in ("image_0", "image_1")]
    pairs = {
        "train": list(zip(train_rows["image_0"], train_rows["image_1"], strict=True)),
        "stream": list(zip(frames[::2], frames[1::2], strict=True)),
    }
    train_x, frames_x = (
        pair_features([(load_pair(str(a), str(b), TEST_SIZE),) for a, b in pairs[name]])
        for name in ("train", "stream")
    )
    fitted = make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000, random_state=0))
    fitted.fit(train_x, train_rows["class_t"])
    probs = np.zeros((N_FRAMES, K))
    probs[:, fitted.classes_] = fitted.predict_proba(frames_x)
    alarms = hold(probs[:, alarm_class:].sum(axis=1) >= prob, kept)
    return alarms, np.where(kept, probs @ np.arange(K), np.nan)


def _one_line(capsys: pytest.CaptureFixture[str], *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("slamperf monitor: error: "), err
    assert "Traceback" not in err
    for word in words:
        assert word in err, err
    return err


def test_monitor_streams_scores_and_logs(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mlflow import MlflowClient

    from slamperf.tracking.runs import KIND_TAG, RunKind
    from slamperf.tracking.store import init_store
    from slamperf.tracking.tables import results_table

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    info = init_store(uri, "demo", tmp_path / "artifacts")
    run_id = (
        MlflowClient(uri)
        .create_run(info.experiment_id, tags={KIND_TAG: RunKind.CONFIG.value})
        .info.run_id
    )
    out = tmp_path / "mon"
    argv = _argv(world, out, "--rate", "20", "--alarm-class", "3", "--alarm-prob", "0.3")
    argv += ["--predictor-nice", "3", "--predictor-realtime"]  # CI runs as root
    argv += ["--tracking-uri", uri, "--experiment", "demo", "--run-id", run_id]
    assert main(argv) == 0, capsys.readouterr().err
    stream = pd.read_csv(out / "stream.csv", keep_default_na=False, na_values=[""])
    np.testing.assert_array_equal(stream["frame"], np.arange(N_FRAMES))  # one row per frame
    np.testing.assert_allclose(stream["stamp"], kitti.read_times(world["seq"] / "times.txt"))
    kept = stream["kept_up"].to_numpy() == 1
    assert kept.sum() + (~kept).sum() == N_FRAMES and kept[0]
    probs_t = stream[[f"p_t_{k}" for k in range(K)]].to_numpy()
    np.testing.assert_allclose(probs_t[kept].sum(axis=1), 1, atol=1e-5)
    assert np.isnan(probs_t[~kept]).all()
    np.testing.assert_allclose(stream["expected_t"][kept], probs_t[kept] @ np.arange(K), atol=1e-5)
    p_alarm = probs_t[:, 3:].sum(axis=1)  # P(class >= 3)
    np.testing.assert_allclose(stream["alarm_prob"][kept], p_alarm[kept], atol=1e-5)
    held, current = [], False
    for fresh, p in zip(kept, p_alarm, strict=True):
        current = bool(p >= 0.3) if fresh else current
        held.append(current)
    np.testing.assert_array_equal(stream["alarm"].to_numpy(bool), held)
    states = {"ok", "ok_klt", "lost", "recently_lost", "not_initialized", "system_not_ready"}
    assert set(stream["slam_state"]) <= states
    assert (stream["slam_state"] == "ok").mean() > 0.8  # ORB-SLAM3 tracks the rendered scene
    assert (stream["latency_ms"][kept] > 0).all() and (stream["slam_ms"] > 0).all()
    record = json.loads((out / "monitor.json").read_text())
    assert record["status"] == "complete" and record["frames"] == N_FRAMES
    assert record["skipped"] == int((~kept).sum())
    assert record["predictor_nice"] == min(19, os.nice(0) + 3)  # below SLAM's, as asked
    assert record["predictor_realtime"] is True
    np.testing.assert_allclose(
        record["latency_ms_p99"], np.percentile(stream["latency_ms"][kept], 99), rtol=1e-3
    )
    # the score's truth is the label stage's RPE of the replay's own SLAM run
    gt = world["seq"].parent.parent / "poses" / "00.txt"
    errors = label_files(gt, out / "slam" / "trajectory.txt", out / "slam" / "status.csv")
    rows = pd.read_csv(world["table"])
    train_rows = rows[rows["split"] == "train"]
    edges = np.quantile(train_rows["rpe_t"], np.arange(1, K) / K)
    true_class = np.searchsorted(edges, errors.rpe_t, side="right")
    np.testing.assert_allclose(fit_edges(train_rows["rpe_t"].to_numpy(), K, "t").edges, edges)
    score = json.loads((out / "score.json").read_text())
    labelled = stream.set_index("frame").loc[errors.frames]
    bad, alarm = true_class >= 3, labelled["alarm"].to_numpy(bool)
    assert score["model"]["frames_labelled"] == len(errors.frames)
    assert score["model"]["frames_bad"] == int(bad.sum())
    assert score["model"]["alarms"] == int(stream["alarm"].sum())
    assert score["model"]["false_alarms"] == int((alarm & ~bad).sum())
    answered = labelled["kept_up"].to_numpy() == 1
    rho = spearmanr(labelled["expected_t"][answered], errors.rpe_t[answered]).statistic
    np.testing.assert_allclose(score["model"]["spearman"], rho)
    assert {"baseline.majority", "baseline.prior", "baseline.features"} <= set(score)
    assert score["baseline.majority"]["spearman"] != score["baseline.majority"]["spearman"]  # NaN
    # the features baseline: fitted as training fits it, answering where the model answered
    f_alarms, f_expected = _features_alarms(world, kept, 3, 0.3)
    features = score["baseline.features"]
    labelled_rows = np.isin(np.arange(N_FRAMES), errors.frames)
    assert features["alarms"] == int(f_alarms.sum())
    assert features["false_alarms"] == int((f_alarms[labelled_rows] & ~bad).sum())
    f_answered = ~np.isnan(f_expected[labelled_rows])
    want = spearmanr(f_expected[labelled_rows][f_answered], errors.rpe_t[f_answered]).statistic
    np.testing.assert_allclose(features["spearman"], want, rtol=1e-6)
    # the out-of-distribution score and flag: the predictor's, per answered frame
    predictor = Predictor.load(world["run"], InferenceBackend.ONNXRUNTIME, Precision.FP32)
    images = [kitti.list_frames(world["seq"], cam) for cam in ("image_0", "image_1")]
    first = predictor.score(kitti.load_image(images[0][0]), kitti.load_image(images[1][0]))
    np.testing.assert_allclose(stream["ood"][0], first.ood, rtol=1e-4)
    ood = stream["ood"].to_numpy()
    assert np.isnan(ood[~kept]).all() and np.isnan(stream["ood_flag"][~kept]).all()
    assert predictor.ood_threshold is not None
    flag = ood[kept] > predictor.ood_threshold
    np.testing.assert_array_equal(stream["ood_flag"][kept].to_numpy(bool), flag)
    assert record["ood_flagged"] == int(flag.sum())
    # ... against the alarms and the truth, by hand; its AUROC for the fog frames (sklearn)
    alarm_all = stream["alarm"].to_numpy(bool)
    flagged = np.zeros(N_FRAMES, bool)
    flagged[kept] = flag
    clean = kept & ~flagged
    bad_all = np.zeros(N_FRAMES, bool)
    bad_all[errors.frames] = bad
    on = score["ood"]
    assert on["frames_answered"] == int(kept.sum()) and on["frames_flagged"] == int(flag.sum())
    for name, group in (("flagged", flagged), ("unflagged", clean)):  # an empty one: NaN
        alarm_share = (alarm_all & group).sum() / group.sum() if group.any() else np.nan
        assert on[f"alarm_share_{name}"] == pytest.approx(alarm_share, nan_ok=True)
        group = group & labelled_rows
        bad_share = (bad_all & group).sum() / group.sum() if group.any() else np.nan
        assert on[f"bad_share_{name}"] == pytest.approx(bad_share, nan_ok=True)
    fog = pd.read_csv(world["seq"] / "conditions.csv")["fog"].to_numpy()[kept]
    assert on["auroc.fog"] == pytest.approx(roc_auc_score(fog > 0, ood[kept]))
    assert on["flagged.fog"] == pytest.approx(flag[fog > 0].mean())
    for name in ("timeline.png", "timeline.pdf"):
        head = (out / name).read_bytes()[:4]
        assert head == (b"\x89PNG" if name.endswith("png") else b"%PDF")
    client = MlflowClient(uri)
    metrics = client.get_run(run_id).data.metrics
    np.testing.assert_allclose(metrics["monitor.skipped"], record["skipped"])
    assert "monitor.model.alarm_f1" in metrics and "monitor.baseline.prior.alarm_f1" in metrics
    logged = {Path(f.path).name for f in client.list_artifacts(run_id, "monitor")}
    assert logged >= {"stream.csv", "score.json", "timeline.png", "monitor.json"}
    # the study's results table has the alarm scores (in the run's split-free row)
    client.set_terminated(run_id)
    table = results_table(client, info.experiment_id).set_index("split")
    f1 = score["model"]["alarm_f1"]
    assert table.loc["all", "monitor.model.alarm_f1"] == pytest.approx(f1, nan_ok=True)
    assert table.loc["all", "monitor.skipped"] == record["skipped"]
    # a rerun replaces the previous monitor run
    assert main(_argv(world, out, "--rate", "max")) == 0
    assert len(pd.read_csv(out / "stream.csv")) == N_FRAMES
    assert (pd.read_csv(out / "stream.csv")["kept_up"] == 1).all()  # max: lock step


def test_alarm_scores_equal_a_hand_computation() -> None:
    """12 frames at 10 Hz, frame 5 unlabelled (SLAM had no pose), alarm class 4."""
    frames = np.arange(12)
    stamps = frames * 0.1
    alarms = np.array([0, 1, 1, 0, 0, 0, 0, 0, 0, 1, 1, 1], bool)
    true_frames = np.array([0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 11])
    true_class = np.array([0, 0, 4, 4, 0, 0, 0, 4, 4, 4, 0])
    true_rpe = np.array([1.0, 2, 9, 8, 3, 2, 1, 7, 9, 8, 2])
    expected = np.array([0.5, 1, 3.5, np.nan, 0.2, 0.1, 0.4, 1, 3, 3.9, 3.8, 1])
    got = score_alarms(frames, stamps, alarms, expected, true_frames, true_rpe, true_class, 4)
    # by hand: bad 2,3,8,9,10; alarms 1,2,9,10,11 -> TP 2,9,10; FP 1,11; FN 3,8
    assert (got["frames_labelled"], got["frames_bad"], got["alarms"]) == (11, 5, 5)
    assert got["alarm_precision"] == pytest.approx(3 / 5)
    assert got["alarm_recall"] == pytest.approx(3 / 5)
    assert got["alarm_f1"] == pytest.approx(0.6)
    # 1.2 s of stream (1.1 s of stamps + one 0.1 s interval) = 0.02 min; 2 false alarms
    assert got["false_alarms"] == 2 and got["false_alarms_per_min"] == pytest.approx(100)
    # stretch 2-3: the alarm at 1 came one frame ahead; stretch 8-10: nothing in 4..7
    assert got["stretches"] == [
        {"start": 2, "end": 3, "lead_frames": 1},
        {"start": 8, "end": 10, "lead_frames": None},
    ]
    assert (got["bad_stretches"], got["bad_stretches_missed"]) == (2, 1)
    assert got["lead_frames_mean"] == 1 and got["lead_frames_median"] == 1
    labelled = np.isin(frames, true_frames)
    p, r, f, _ = precision_recall_fscore_support(
        true_class >= 4, alarms[labelled], average="binary"
    )
    assert (got["alarm_precision"], got["alarm_recall"], got["alarm_f1"]) == pytest.approx(
        (p, r, f)
    )
    answered = ~np.isnan(expected[labelled])  # frame 3 was skipped by the predictor
    rho = spearmanr(expected[labelled][answered], true_rpe[answered]).statistic
    assert got["spearman"] == pytest.approx(rho)
    # the out-of-distribution flag (NaN: skipped) against the alarms and the truth:
    # answered all but 3 and 10; flagged 1, 2, 5, 8; unflagged 0, 4, 6, 7, 9, 11
    flag = np.array([0, 1, 1, np.nan, 0, 1, 0, 0, 1, 0, np.nan, 0])
    got = score_ood(frames, alarms, flag, true_frames, true_rpe, true_class, 4)
    assert (got["frames_answered"], got["frames_flagged"]) == (10, 4)
    assert got["alarm_share_flagged"] == pytest.approx(2 / 4)  # alarms at 1, 2
    assert got["alarm_share_unflagged"] == pytest.approx(2 / 6)  # at 9, 11
    assert got["bad_share_flagged"] == pytest.approx(2 / 3)  # labelled 1, 2, 8: bad 2, 8
    assert got["bad_share_unflagged"] == pytest.approx(1 / 6)  # bad: 9
    # a skipped frame keeps the decision in force
    np.testing.assert_array_equal(
        hold(np.array([1, 0, 0, 0, 1], bool), np.array([1, 0, 1, 0, 0], bool)),
        [True, True, False, False, False],
    )


def _rows(path: Path) -> int:
    try:
        return max(len(path.read_text().splitlines()) - 1, 0)
    except OSError:
        return 0


def _start(world: dict[str, Path], out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", *_argv(world, out, "--rate", "4")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip


def _wait_rows(proc: subprocess.Popen[str], stream: Path, rows: int) -> None:
    deadline = time.monotonic() + 240
    while _rows(stream) < rows:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the stream never grew"
        time.sleep(0.05)


def _group_gone(pgid: int) -> bool:
    for _ in range(100):
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def test_ctrl_c_keeps_the_stream(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "mon"
    proc = _start(world, out)
    _wait_rows(proc, out / "stream.csv", 4)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["slamperf monitor: interrupted"], err
    assert _group_gone(proc.pid), "a side process outlived the monitor"
    stream = pd.read_csv(out / "stream.csv")
    assert 4 <= len(stream) < N_FRAMES
    np.testing.assert_array_equal(stream["frame"], np.arange(len(stream)))
    assert not (out / "monitor.json").exists() and not (out / "slam").exists()
    assert not list(out.glob(".slam-raw-*"))


def _side(pid: int, library: str) -> int:
    """The monitor's child process that has ``library`` loaded."""
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        if library in Path(f"/proc/{child}/maps").read_text():
            return int(child)
    raise AssertionError(f"no child process has {library} loaded")


def _slam_side(pid: int) -> int:
    """The monitor's child process that has ORB-SLAM3 loaded."""
    return _side(pid, "orbslam3")


def test_a_backend_dying_mid_run_keeps_the_stream(world: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "mon"
    proc = _start(world, out)
    _wait_rows(proc, out / "stream.csv", 4)
    os.kill(_slam_side(proc.pid), signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    line = err.strip().splitlines()
    assert len(line) == 1 and line[0].startswith("slamperf monitor: error: orbslam3"), err
    assert "exited with code -9" in line[0] and "stream.csv" in line[0]
    stream = pd.read_csv(out / "stream.csv", keep_default_na=False)
    assert 4 <= len(stream) < N_FRAMES
    assert stream["slam_state"].iloc[0] == "ok"
    score = json.loads((out / "score.json").read_text())
    assert "exited with code -9" in score["slam_failure"]
    assert score["frames_streamed"] == len(stream)
    assert json.loads((out / "monitor.json").read_text())["status"] == "slam failed"
    assert _group_gone(proc.pid)


def test_a_sequence_without_ground_truth_is_streamed_not_scored(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    seq = tmp_path / "data" / "sequences" / "00"
    shutil.copytree(world["seq"], seq)  # no poses/00.txt beside it
    out = tmp_path / "mon"
    assert main(_argv(world, out, "--rate", "max", seq=seq)) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if "note:" in line]
    assert notes == [
        f"slamperf monitor: note: no ground truth ({tmp_path / 'data' / 'poses' / '00.txt'} "
        "absent): scoring skipped"
    ]
    assert len(pd.read_csv(out / "stream.csv")) == N_FRAMES
    assert not (out / "score.json").exists() and (out / "timeline.png").is_file()


def test_bad_input_is_one_line(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # a model trained on another camera (160x48 training images)
    other = make_table(tmp_path / "other", image_shape=(48, 160))
    assert main(_argv(world, tmp_path / "a", "--table", str(other))) == 2
    _one_line(capsys, "480x160 pixels", "160x48 images", str(other))
    assert not (tmp_path / "a").exists()
    # a sequence the stereo model cannot see: no right camera
    seq = tmp_path / "mono" / "sequences" / "00"
    shutil.copytree(world["seq"], seq)
    shutil.rmtree(seq / "image_1")
    assert main(_argv(world, tmp_path / "b", seq=seq)) == 2
    _one_line(capsys, str(seq), "stereo")
    # an output below a regular file cannot be written
    (tmp_path / "file").write_text("x")
    assert main(_argv(world, tmp_path / "file" / "out")) == 2
    _one_line(capsys, str(tmp_path / "file"))
    # a rate that is not one
    assert main(_argv(world, tmp_path / "c", "--rate", "fast")) == 2
    _one_line(capsys, "--rate fast")


def test_a_failing_predictor_is_one_line(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The predictor's own failure (here: a model file that is no ONNX model) is the model's
    path and the reason, as every other error: no side's name, no exception type."""
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"not a model")
    out = tmp_path / "mon"
    assert main(_argv(world, out, "--rate", "max", model=bad)) == 2
    err = _one_line(capsys, f"error: {bad}: not a readable ONNX model")
    assert "predictor:" not in err and "InferenceError" not in err
    assert not (out / "monitor.json").exists() and not (out / "slam").exists()


def test_a_refused_realtime_predictor_is_one_line(world: dict[str, Path], tmp_path: Path) -> None:
    """Without the privilege (root with every capability dropped, as ``setpriv`` leaves it,
    and the default real-time priority limit 0) the kernel refuses the FIFO policy: one
    line naming the flag and what would grant it, exit 2, nothing that looks finished."""
    out = tmp_path / "mon"
    argv = [sys.executable, "-m", "slamperf.cli", *_argv(world, out, "--predictor-realtime")]
    done = subprocess.run(
        ["setpriv", "--inh-caps=-all", "--bounding-set=-all", *argv],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr
    err = done.stderr.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("slamperf monitor: error: --predictor-realtime: the kernel refused")
    assert "CAP_SYS_NICE" in err and "ulimit -r" in err
    assert not (out / "monitor.json").exists() and not (out / "slam").exists()


def test_a_predictor_dying_mid_run_is_one_line(world: dict[str, Path], tmp_path: Path) -> None:
    """The predictor's process killed mid-run: one line naming the model and the stream kept,
    exit 2, nothing that looks finished."""
    out = tmp_path / "mon"
    proc = _start(world, out)
    _wait_rows(proc, out / "stream.csv", 4)
    os.kill(_side(proc.pid, "onnxruntime"), signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    assert err.strip().splitlines() == [
        f"slamperf monitor: error: {world['run']}: the predictor process exited with code -9; "
        f"the stream so far is kept in {out / 'stream.csv'}"
    ], err
    assert 4 <= len(pd.read_csv(out / "stream.csv")) < N_FRAMES
    assert not (out / "monitor.json").exists() and not (out / "slam").exists()
    assert _group_gone(proc.pid)


def test_monitor_beside_kiss_icp(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """KISS-ICP on the sequence's lidar scans, fed frame by frame, beside the stereo model."""
    out = tmp_path / "mon"
    assert main(_argv(world, out, "--rate", "max", backend="kiss-icp")) == 0, capsys.readouterr()
    stream = pd.read_csv(out / "stream.csv", keep_default_na=False, na_values=[""])
    np.testing.assert_array_equal(stream["frame"], np.arange(N_FRAMES))
    assert (stream["slam_state"] == "tracked").all() and (stream["slam_ms"] > 0).all()
    assert (stream["kept_up"] == 1).all()  # max: lock step
    run = json.loads((out / "slam" / "run.json").read_text())
    assert run["backend"] == "kiss-icp" and run["fed_by"] == "slamperf monitor"
    gt = world["seq"].parent.parent / "poses" / "00.txt"
    errors = label_files(gt, out / "slam" / "trajectory.txt", out / "slam" / "status.csv")
    assert np.median(errors.rpe_t) < 0.1  # it tracks the corridor (0.5 m steps)
    score = json.loads((out / "score.json").read_text())
    assert score["model"]["frames_labelled"] == len(errors.frames)
    assert {"baseline.majority", "baseline.prior", "baseline.features"} <= set(score)
    record = json.loads((out / "monitor.json").read_text())
    assert record["status"] == "complete" and record["backend"] == "kiss-icp"


@pytest.mark.containers
def test_monitor_beside_orbslam2_in_its_container(
    world: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A backend that runs as one job in its container: states ``pending`` live, the run's
    own states in ``slam/`` at the end."""
    build_image("orbslam2")  # a no-op when the image is up to date (CI builds it first)
    out = tmp_path / "mon"
    argv = _argv(world, out, "--rate", "max", backend="orbslam2")
    assert main(argv) == 0, capsys.readouterr()
    stream = pd.read_csv(out / "stream.csv", keep_default_na=False, na_values=[""])
    np.testing.assert_array_equal(stream["frame"], np.arange(N_FRAMES))
    assert (stream["slam_state"] == "pending").all() and stream["slam_ms"].isna().all()
    run = json.loads((out / "slam" / "run.json").read_text())
    assert run["backend"] == "orbslam2" and run["runtime"] == "podman" and run["exit_code"] == 0
    assert len(pd.read_csv(out / "slam" / "status.csv")) == N_FRAMES
    assert json.loads((out / "monitor.json").read_text())["status"] == "complete"
