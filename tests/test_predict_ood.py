"""Out-of-distribution score: fitted after training, exposed per frame by the predictor and
its exports, and it separates frames unlike the training data from held-out ones.

A tiny real training run (train_tables: textured grey stereo pairs) fits the feature
statistics on its train split and the threshold on val; the reference score is recomputed
here with numpy from the network's own penultimate features.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from sklearn.metrics import roc_auc_score
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf.predict.export import ExportFormat, read_info
from slamperf.predict.model_io import load_trained
from slamperf.predict.predictor import InferenceBackend, Predictor
from slamperf.predict.release import ExportPrecision, export_release
from slamperf.train import checkpoint
from slamperf.train.data import load_pair
from slamperf.train.train import train


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("ood")
    table = make_table(tmp / "data", {"train": 16, "val": 8}, image_shape=(64, 192))
    result = train(tiny_config(table, epochs=2), tmp / "run")
    return {"dir": tmp, "run": tmp / "run", "table": table, "result": result}


def _pairs(table: Path, split: str) -> np.ndarray:
    frame = pd.read_csv(table)
    frame = frame[frame.split == split]
    return np.stack(
        [load_pair(a, b, TEST_SIZE) for a, b in zip(frame.image_0, frame.image_1, strict=True)]
    )


def _odd_frames() -> np.ndarray:
    """Obviously out of distribution: blank (black, mid-grey, white), a smooth ramp, a coarse
    checkerboard, salt-and-pepper noise; (N, 2, H, W) uint8 at the input size."""
    h, w = TEST_SIZE
    rng = np.random.default_rng(5)
    ramp = np.tile(np.linspace(0, 255, w), (h, 1))
    checker = ((np.indices((h, w)) // 16).sum(0) % 2) * 255.0
    images = [np.full((h, w), v, float) for v in (0, 128, 255)] + [ramp, checker]
    images += [rng.choice([0.0, 255.0], (h, w)) for _ in range(3)]
    return np.stack([[im, im] for im in images]).astype(np.uint8)


def test_training_saves_the_feature_statistics_and_a_val_threshold(run: dict) -> None:
    ckpt = checkpoint.load(run["run"] / "checkpoint.pt", run["result"]["model"])
    ood = ckpt["calibration"]["ood"]
    net, info = load_trained(run["run"])
    with torch.no_grad():
        train_f = net.features(torch.from_numpy(_pairs(run["table"], "train"))).double().numpy()
        val_f = net.features(torch.from_numpy(_pairs(run["table"], "val"))).double().numpy()
    # numpy's own mean / variance of the training features, with the documented floor
    var = train_f.var(axis=0)
    np.testing.assert_allclose(ood["mean"], train_f.mean(axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ood["scale"], np.sqrt(var + 1e-2 * var.mean()), rtol=1e-5)
    scale = np.sqrt(var + 1e-2 * var.mean())
    val_scores = (((val_f - train_f.mean(axis=0)) / scale) ** 2).mean(axis=1)
    assert ood["threshold"] == pytest.approx(np.quantile(val_scores, 0.95), rel=1e-4)
    assert info.ood_threshold == pytest.approx(ood["threshold"])
    # result.json reports the threshold, not 4096-wide vectors
    reported = run["result"]["calibration"]["ood"]
    assert reported["threshold"] == ood["threshold"] and "mean" not in reported
    # the predictor's score is that distance, frame by frame
    eager = Predictor.load(run["run"], InferenceBackend.EAGER)
    _, scores = eager.score_pairs(_pairs(run["table"], "val"))
    np.testing.assert_allclose(scores, val_scores, rtol=1e-4)


def test_the_score_separates_odd_frames_from_held_out_ones(run: dict) -> None:
    eager = Predictor.load(run["run"], InferenceBackend.EAGER)
    _, held_out = eager.score_pairs(_pairs(run["table"], "val"))
    _, odd = eager.score_pairs(_odd_frames())
    truth = np.r_[np.zeros(len(held_out)), np.ones(len(odd))]
    auroc = roc_auc_score(truth, np.r_[held_out, odd])
    print(f"AUROC {auroc:.3f}; val {np.round(held_out, 2)}; odd {np.round(odd, 2)}")
    assert auroc >= 0.95
    assert eager.flags(odd).mean() >= 0.75 and eager.flags(held_out).mean() <= 0.25
    # one frame through the online path: score and flag beside the probabilities
    left = cv2.resize(np.full((90, 280), 255, np.uint8), TEST_SIZE[::-1])
    frame = eager.score(left, left)
    assert frame.probabilities.shape == (2, 5)
    assert frame.out_of_distribution == (frame.ood > eager.ood_threshold)


@pytest.mark.parametrize(
    ("fmt", "backend", "name"),
    [
        (ExportFormat.ONNX, InferenceBackend.ONNXRUNTIME, "model.onnx"),
        (ExportFormat.TORCHSCRIPT, InferenceBackend.TORCHSCRIPT, "model.ts"),
    ],
)
def test_exports_give_the_same_score_and_threshold(
    run: dict, fmt: ExportFormat, backend: InferenceBackend, name: str
) -> None:
    pairs = np.concatenate([_pairs(run["table"], "val"), _odd_frames()])
    eager = Predictor.load(run["run"], InferenceBackend.EAGER)
    want_p, want = eager.score_pairs(pairs)
    out = run["dir"] / name
    export_release(run["run"], fmt, out, ExportPrecision.FP32)
    assert read_info(out)[1].ood_threshold == eager.ood_threshold
    loaded = Predictor.load(out, backend)
    got_p, got = loaded.score_pairs(pairs)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    assert np.abs(got_p - want_p).max() <= 1e-5
    assert (loaded.flags(got) == eager.flags(want)).all()


def test_evaluate_scores_the_flag_on_frames_of_an_unseen_condition(run: dict) -> None:
    """The held-out-condition experiment at CI size: the model never saw fog; half of the
    held-out frames get it (washed out towards white, as synth's fog does at depth), and
    conditions.csv says which. evaluate's AUROC must be sklearn's on the predictor's scores."""
    from slamperf.evaluate.evaluate import evaluate_run

    foggy_root = run["dir"] / "foggy"
    frame = pd.read_csv(run["table"])
    (foggy_root / "images").mkdir(parents=True)
    val = frame.split == "val"
    fog = np.zeros(len(frame))
    fog[frame.index[val][:4]] = 1.0
    for side in ("image_0", "image_1"):
        for i, path in enumerate(frame[side]):
            image = cv2.imread(path, cv2.IMREAD_GRAYSCALE).astype(float)
            if fog[i]:
                image = 0.3 * image + 0.7 * 230
            new = foggy_root / "images" / Path(path).name
            cv2.imwrite(str(new), image.round().astype(np.uint8))
            frame.loc[i, side] = str(new)
    table = foggy_root / "labels.csv"
    frame.to_csv(table, index=False)
    # the images' folder's parent is the "sequence" folder the evaluation looks in
    conditions = pd.DataFrame({"frame": frame.frame, "fog": fog, "blur": 0.0})
    conditions.to_csv(foggy_root / "conditions.csv", index=False)
    record = evaluate_run(run["run"], run["dir"] / "eval-fog", table=table).record
    eager = Predictor.load(run["run"], InferenceBackend.EAGER)
    _, scores = eager.score_pairs(_pairs(table, "val"))
    want = roc_auc_score(fog[val.to_numpy()] > 0, scores)
    print(f"fog AUROC {want:.3f}; scores {np.round(scores, 2)}")
    assert record["val.ood.auroc.fog"] == pytest.approx(want, abs=1e-9)
    assert want >= 0.9  # unseen fog stands out
    flags = eager.flags(scores)
    assert record["val.ood.flagged"] == pytest.approx(flags.mean())
    assert record["val.ood.flagged.fog"] == pytest.approx(flags[:4].mean())
    assert "val.ood.auroc.blur" not in record  # no blurred frame: nothing to rank
