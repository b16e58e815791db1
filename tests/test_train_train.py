"""Training end to end on a tiny table: contract, determinism, SIGTERM + resume, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from train_tables import TEST_SIZE, make_table, tiny_config

from slamperf.cache.cache import PreprocessParams, build_cache
from slamperf.cli import main
from slamperf.errors import ConfigError, DatasetError, TrainingError
from slamperf.train.train import REQUEUE_EXIT_CODE, StopFlag, train

REPO = Path(__file__).resolve().parents[1]
HEAD_METRICS = ["loss", "accuracy", "macro_f1", "kappa", "mae", "spearman"]


class Recorder:
    """A TrainingObserver that keeps what it is told."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple]] = []

    def on_start(self, config, run_dir) -> None:
        self.calls.append(("start", (config, run_dir)))

    def on_epoch_end(self, epoch, metrics, matrices) -> None:
        self.calls.append(("epoch", (epoch, dict(metrics), dict(matrices))))

    def on_end(self, result, model, input_example) -> None:
        self.calls.append(("end", (result, model, input_example)))


def _config(table: Path) -> dict:
    """Gradual unfreezing (stage changes inside the run) and augmentation (seeded draws)."""
    return tiny_config(
        table,
        epochs=2,
        freeze={"schedule": "gradual", "every": 1},
        augment={"brightness": 0.1, "contrast": 0.2, "gamma": 0.1, "mirror": True},
    )


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=False)["model"]


def _assert_same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory):
    """One uninterrupted run with baselines, observed."""
    root = tmp_path_factory.mktemp("learn")
    table = make_table(root / "data")
    recorder = Recorder()
    config = {**_config(table), "baselines": True}
    result = train(config, root / "run", observers=[recorder])
    return root, table, config, result, recorder


def test_observer_and_result_follow_the_contract(reference) -> None:
    root, _, _, result, recorder = reference
    kinds = [kind for kind, _ in recorder.calls]
    assert kinds == ["start", "epoch", "epoch", "end"]
    for epoch, (_, (number, metrics, matrices)) in enumerate(recorder.calls[1:3]):
        assert number == epoch
        for split in ("train", "val"):
            assert np.isfinite(metrics[f"{split}.loss"])
            for head in ("t", "r"):
                for name in HEAD_METRICS + [f"recall_c{k}" for k in range(5)]:
                    assert np.isfinite(metrics[f"{split}.{head}.{name}"]), (split, head, name)
                confusion = np.array(matrices[f"{split}.{head}.confusion"])
                assert confusion.shape == (5, 5) and confusion.sum() == (
                    16 if split == "train" else 8
                )
                agg = np.array(matrices[f"{split}.{head}.aggregated_probs"])
                np.testing.assert_allclose(agg.sum(1), 1.0, rtol=1e-6)
    result_, model, example = recorder.calls[-1][1]
    assert example.shape == (1, 2, *TEST_SIZE) and example.dtype == np.uint8
    assert model(torch.from_numpy(example)).shape == (1, 2, 5)
    on_disk = json.loads((root / "run" / "result.json").read_text())
    assert on_disk == json.loads(json.dumps(result)) == json.loads(json.dumps(result_))
    history = [json.loads(x) for x in (root / "run" / "history.jsonl").read_text().splitlines()]
    assert [h["stage"] for h in history] == ["new-only", "+fc-last"]
    assert history[-1]["val.t.kappa"] == result["val.t.kappa"]
    resolved = yaml.safe_load((root / "run" / "config.resolved.yaml").read_text())
    assert resolved["train"]["epochs"] == 2 and resolved["train"]["lrs"]["conv5"] == 1e-5
    assert recorder.calls[0][1][0] == resolved
    assert result["time"]["cpu_s"] > 0 and result["counts"] == {"train": 16, "val": 8}


def test_baselines_are_in_the_result(reference) -> None:
    _, _, _, result, _ = reference
    metrics = result
    for name in ("majority", "prior", "features"):
        for split in ("train", "val"):
            for head in ("t", "r"):
                assert f"baseline.{name}.{split}.{head}.kappa" in metrics
    # train frames 0..15 cycle classes 0..4: class 0 is the majority (4 of 16); val frames
    # 16..23 hold one class-0 frame (frame 20)
    assert metrics["baseline.majority.val.t.accuracy"] == pytest.approx(1 / 8)
    assert metrics["baseline.majority.val.t.recall_c0"] == 1.0
    assert metrics["baseline.majority.val.t.kappa"] == 0.0
    # texture contrast encodes class_t in the test images: the feature model finds it
    assert metrics["baseline.features.val.t.kappa"] > 0.8


def test_same_seed_same_weights_other_seed_other_weights(reference, tmp_path) -> None:
    root, table, config, _, _ = reference
    train({**config, "baselines": False}, tmp_path / "again")
    _assert_same(_weights(root / "run"), _weights(tmp_path / "again"))
    train({**config, "baselines": False, "seed": 4, "epochs": 1}, tmp_path / "other")
    other = _weights(tmp_path / "other")
    assert not torch.equal(other["head_t.weight"], _weights(root / "run")["head_t.weight"])


def test_sigterm_checkpoints_and_resume_ends_with_the_same_weights(reference, tmp_path) -> None:
    root, table, config, _, _ = reference
    config_file = tmp_path / "train.yaml"
    config_file.write_text(yaml.safe_dump({"train": {**config, "baselines": False}}))
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf", "-v", "train", "--config", str(config_file), "--out", str(run)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    history = run / "history.jsonl"
    deadline = time.monotonic() + 240
    while not (history.exists() and history.read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "first epoch did not finish in time"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)  # lands in epoch 1 (the last), or in its evaluation
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == REQUEUE_EXIT_CODE, err
    assert "rerun with --resume" in err
    assert not (run / "result.json").exists()
    stopped = torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert (stopped["epoch"], stopped["step"]) < (2, 0)
    with pytest.raises(TrainingError, match="pass --resume"):
        train({**config, "baselines": False}, run)
    result = train({**config, "baselines": False}, run, resume=True)
    _assert_same(_weights(root / "run"), _weights(run))
    assert result["val.t.kappa"] == reference[3]["val.t.kappa"]
    lines = history.read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [0, 1]
    # a finished run answers --resume with its result
    assert train({**config, "baselines": False}, run, resume=True) == result


def test_checkpoint_of_another_model_is_refused_before_training(reference, tmp_path) -> None:
    root, table, config, _, _ = reference
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(root / "run" / "checkpoint.pt", run / "checkpoint.pt")
    before = (run / "checkpoint.pt").stat().st_mtime_ns
    model = {**config["model"], "arch": "resnet18"}
    with pytest.raises(
        TrainingError, match=r"checkpoint has arch='alexnet' but the config asks for 'resnet18'"
    ):
        train({**config, "model": model}, run, resume=True)
    # K=6 on this 5-class table: since the table check runs first (fewer distinct classes
    # than declared is an error), that check refuses it, still before anything is written
    with pytest.raises(DatasetError, match=r"5 distinct class\(es\) .* expected all 6 \(K=6\)"):
        train({"labels": {"classes": 6}, "train": config}, run, resume=True)
    assert (run / "checkpoint.pt").stat().st_mtime_ns == before
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.pt"]


def test_bad_input_fails_before_anything_is_written(reference, tmp_path, monkeypatch) -> None:
    _, table, config, _, _ = reference
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-torch-home"))
    pretrained = {**config, "model": {**config["model"], "pretrained": True}}
    with pytest.raises(TrainingError, match=r"slamperf weights fetch --arch alexnet"):
        train(pretrained, tmp_path / "a")
    with pytest.raises(DatasetError, match=r"class 4 outside 0..3"):
        train({"labels": {"classes": 4}, "train": config}, tmp_path / "b")
    with pytest.raises(ConfigError, match=r"train.freeze.schedule: 'sometimes' is not one of"):
        train({**config, "freeze": {"schedule": "sometimes"}}, tmp_path / "c")
    with pytest.raises(ConfigError, match=r"train.lr: unknown key; did you mean 'lrs'\?"):
        train({**config, "lr": 0.1}, tmp_path / "d")
    with pytest.raises(ConfigError, match=r"mse goes with regression"):
        train({**config, "loss": {"kind": "mse"}}, tmp_path / "e")
    assert not any((tmp_path / d).exists() for d in "abcde")
    bad = tmp_path / "train.yaml"
    bad.write_text(yaml.safe_dump({"train": config}))
    assert main(["train", "--config", str(bad), "--table", str(tmp_path / "no.csv"), "--out", str(tmp_path / "f")]) == 2  # fmt: skip


def test_freezing_random_layers_warns_once_and_all_does_not(tmp_path, caplog) -> None:
    """A schedule that keeps randomly initialised layers frozen is allowed but warned about."""
    table = make_table(tmp_path / "data", {"train": 8, "val": 4})
    config = tiny_config(table, epochs=1, baselines=False, freeze={"schedule": "+conv5"})
    with caplog.at_level("WARNING", logger="slamperf.train.freezing"):
        train(config, tmp_path / "frozen")
    warned = [r.getMessage() for r in caplog.records if r.name == "slamperf.train.freezing"]
    assert warned == [
        "train.freeze.schedule '+conv5' freezes conv while model.pretrained is false: those "
        "layers keep their random initial weights; use schedule 'all' to train every layer"
    ]
    caplog.clear()
    with caplog.at_level("WARNING", logger="slamperf.train.freezing"):
        train({**config, "freeze": {"schedule": "all"}}, tmp_path / "all")
    assert not [r for r in caplog.records if r.name == "slamperf.train.freezing"]


def test_regression_formulation_trains_and_reports_class_metrics(tmp_path) -> None:
    table = make_table(tmp_path / "data", {"train": 12, "val": 6})
    config = tiny_config(
        table,
        epochs=1,
        model={"arch": "resnet18", "formulation": "regression", "pretrained": False, "input_size": list(TEST_SIZE)},
        loss={"kind": "mse", "head_weights": {"t": 1.0, "r": 0.5}},
        freeze={"schedule": "all"},
        optimizer={"name": "adam", "weight_decay": 0.0},
        workers=2,
    )  # fmt: skip
    metrics = train(config, tmp_path / "run")
    assert metrics["val.loss"] == pytest.approx(metrics["val.t.loss"] + 0.5 * metrics["val.r.loss"])
    assert 0 <= metrics["val.t.accuracy"] <= 1 and np.isfinite(metrics["val.t.kappa"])
    assert os.path.getsize(tmp_path / "run" / "checkpoint.pt") > 0


@pytest.mark.gpu
def test_cuda_with_mixed_precision_trains_and_resumes(tmp_path) -> None:
    table = make_table(tmp_path / "data")
    config = tiny_config(table, device="cuda", amp=True, epochs=2, freeze={"schedule": "all"})
    result = train(config, tmp_path / "run")
    assert np.isfinite(result["val.loss"])
    assert train(config, tmp_path / "run", resume=True) == result
    ckpt = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=False)
    assert ckpt["scaler"]["scale"] > 0  # the AMP scaler state is checkpointed


def test_the_default_network_learns_a_learnable_table(tmp_path) -> None:
    """From scratch (He init), SGD: training loss falls and validation beats chance."""
    table = make_table(tmp_path / "data", {"train": 16, "val": 8})
    lrs = dict.fromkeys(("new", "classifier", "conv5", "conv"), 1e-2)
    config = tiny_config(table, epochs=3, batch_size=8, freeze={"schedule": "all"}, lrs=lrs)
    train(config, tmp_path / "run")
    history = [json.loads(x) for x in (tmp_path / "run" / "history.jsonl").read_text().splitlines()]
    assert history[-1]["train.loss"] < history[0]["train.loss"] - 0.1
    assert max(h["val.t.kappa"] for h in history) > 0.3


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGUSR1])
def test_stop_signals_set_the_flag_and_handlers_come_back(signum) -> None:
    before = signal.getsignal(signum)
    flag = StopFlag()
    with flag.installed():
        os.kill(os.getpid(), signum)
        time.sleep(0.01)  # the handler runs between bytecodes of the main thread
        assert flag.signal == signum
    assert signal.getsignal(signum) is before


def _build_cache(table: Path, out: Path, size: tuple[int, int] = TEST_SIZE) -> Path:
    build_cache(table, out, PreprocessParams(size), workers=1)
    return out


def test_training_on_the_cache_gives_the_same_weights_as_from_pngs(
    reference, tmp_path, monkeypatch
) -> None:
    """Same pixels (INTER_AREA both ways), same batches, same augmentation draws: identical."""
    root, table, config, result, _ = reference
    cache = _build_cache(table, tmp_path / "cache")

    def no_decoding(*args: object) -> None:
        raise AssertionError(f"a PNG was decoded while training on the cache: {args}")

    monkeypatch.setattr(cv2, "imread", no_decoding)
    cached = train({**config, "baselines": False, "cache": str(cache)}, tmp_path / "run")
    _assert_same(_weights(root / "run"), _weights(tmp_path / "run"))
    for key in ("train.loss", "val.loss", "val.t.kappa", "val.r.accuracy"):
        assert cached[key] == result[key], key
    resolved = yaml.safe_load((tmp_path / "run" / "config.resolved.yaml").read_text())
    assert resolved["train"]["cache"] == str(cache)


def test_a_cache_that_does_not_fit_is_refused_before_anything_is_written(
    reference, tmp_path
) -> None:
    _, table, config, _, _ = reference
    config = {**config, "baselines": False}
    other_size = _build_cache(table, tmp_path / "other-size", (32, 96))
    with pytest.raises(TrainingError, match=r"train.cache .*other-size.* size=\[32, 96\], \[64, 192\] wanted"):  # fmt: skip
        train({**config, "cache": str(other_size)}, tmp_path / "a")
    truncated = _build_cache(table, tmp_path / "truncated")
    array = next((truncated / "01").glob("pairs-*.npy"))
    os.truncate(array, array.stat().st_size - 100)
    with pytest.raises(TrainingError, match=r"\(val split\).*truncated or damaged"):
        train({**config, "cache": str(truncated)}, tmp_path / "b")
    fewer = table.with_name("fewer.csv")
    frame = pd.read_csv(table, dtype={"sequence": str})
    frame[frame["frame"] != 5].to_csv(fewer, index=False)
    partial = _build_cache(fewer, tmp_path / "partial")
    with pytest.raises(TrainingError, match=r"frame 5 of sequence 00 \(row 5\) is not cached"):
        train({**config, "cache": str(partial)}, tmp_path / "c")
    with pytest.raises(TrainingError, match=r"no cache manifest"):
        train({**config, "cache": str(tmp_path / "absent")}, tmp_path / "d")
    assert not any((tmp_path / d).exists() for d in "abcd")
