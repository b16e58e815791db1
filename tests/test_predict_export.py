"""``slamperf export`` and ``slamperf cache build`` from the command line; int8 vs fp32 report."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml
from predict_tables import make_table

from slamperf.cli import main
from slamperf.errors import InferenceError
from slamperf.label.table import read_rows
from slamperf.predict.export import ExportFormat, read_info, read_validation
from slamperf.predict.model_io import load_trained
from slamperf.predict.predictor import InferenceBackend, Precision, Predictor
from slamperf.predict.quantize import RULE, NegligibleRule, compare
from slamperf.predict.release import (
    ExportPrecision,
    VariantUnavailable,
    build_variant,
    choose,
    labelled_splits,
)
from slamperf.train import checkpoint
from slamperf.train.config import Arch, Conv1Init, Formulation
from slamperf.train.data import load_pair
from slamperf.train.model import build_model

SIZE = (64, 192)


def _save_run(run: Path, arch: Arch, gain: float = 400) -> Path:
    torch.manual_seed(2)
    net = build_model(arch, 5, Formulation.CLASSIFICATION, Conv1Init.RANDOM, None)
    with torch.no_grad():  # confident heads, as after training
        net.head_t.weight.mul_(gain)
        net.head_r.weight.mul_(gain)
    identity = {"arch": arch.value, "K": 5, "formulation": "classification",
                "input_size": list(SIZE)}  # fmt: skip
    checkpoint.save(run / "checkpoint.pt", {"model": net.state_dict(), "identity": identity})
    return run


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("export")
    table = make_table(root / "data", {"00": 6, "01": 10}, shape=(70, 210))
    return {"root": root, "table": table, "run": _save_run(root / "run", Arch.ALEXNET)}


def test_cache_build_cli(world: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    out = world["root"] / "cache"
    args = ["cache", "build", "--table", str(world["table"]), "--out", str(out), "--size", "64x192"]
    assert main(args) == 0
    assert "00: 6 decoded, 0 reused" in capsys.readouterr().out
    assert main(args) == 0
    assert "01: 0 decoded, 10 reused" in capsys.readouterr().out
    assert main([*args[:-1], "64"]) == 2
    assert "expected HEIGHTxWIDTH" in capsys.readouterr().err


def test_export_auto_int8_reports_the_metric_change(
    world: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    out = world["root"] / "auto.ts"
    code = main(["export", "--model", str(world["run"]), "--format", "torchscript", "--out",
                 str(out), "--precision", "auto", "--table", str(world["table"])])  # fmt: skip
    assert code == 0
    summary = json.loads((world["root"] / "auto.json").read_text())
    assert list(summary["quantization"]) == ["int8"]  # TorchScript's only int8 variant
    report = summary["quantization"]["int8"]
    assert report["frames"] == 10 and report["rule"] == RULE.as_dict()
    deltas = [abs(v) for v in report["delta"].values()]
    assert len(deltas) == 6  # accuracy, macro_f1, kappa for each head
    bounds = report["rule"]["max_abs_delta"]
    passes = min(report["agreement"].values()) >= RULE.min_agreement and all(
        abs(v) <= bounds[k.split(".")[1]] + 1e-9 for k, v in report["delta"].items()
    )
    assert report["negligible"] == passes == (not report["failures"])
    assert summary["precision"] == ("int8" if report["negligible"] else "fp32")
    assert read_info(out)[1].precision == summary["precision"]
    assert 0 < report["max_abs_prob_diff"] < 0.5
    recorded = read_validation(out)  # the measurement travels inside the exported file
    assert recorded["quantization"] == summary["quantization"]
    assert recorded["precision"] == summary["precision"] and recorded["asked"] == "auto"


def test_export_onnx_int8_from_cache(world: dict[str, Path]) -> None:
    cache = world["root"] / "cache64"
    assert main(["cache", "build", "--table", str(world["table"]), "--out", str(cache),
                 "--size", "64x192"]) == 0  # fmt: skip
    # at this size export folds the pooling into AlexNet's first fully connected layer,
    # which leaves 1280 x 4096 weights to quantise instead of 9216 x 4096
    run = _save_run(world["root"] / "alexnet-gain3", Arch.ALEXNET, gain=3)
    out = world["root"] / "int8.onnx"
    assert main(["export", "--model", str(run), "--format", "onnx", "--out", str(out),
                 "--precision", "int8", "--table", str(world["table"]), "--cache", str(cache)]) == 0  # fmt: skip
    summary = json.loads(out.with_suffix(".json").read_text())
    assert summary["precision"] == "int8" and read_info(out)[1].precision == "int8"
    ops = {node.op_type for node in onnx.load(str(out)).graph.node}
    assert {"DynamicQuantizeLinear", "MatMulInteger"} <= ops
    int8 = Predictor.load(out, InferenceBackend.ONNXRUNTIME, Precision.INT8, threads=1)
    fp32 = Predictor.load(run, InferenceBackend.EAGER)
    rng = np.random.default_rng(0)
    pairs = rng.integers(0, 256, (3, 2, *SIZE), dtype=np.uint8)
    diff = np.abs(int8.predict_pairs(pairs) - fp32.predict_pairs(pairs)).max()
    assert 0 < diff < 0.2  # quantised: close, but not the fp32 numbers


def test_export_onnx_auto_tries_static_int8_first(world: dict[str, Path]) -> None:
    run = world["root"] / "resnet"
    if not run.exists():
        _save_run(run, Arch.RESNET18, gain=3)
    out = world["root"] / "auto.onnx"
    assert main(["export", "--model", str(run), "--format", "onnx", "--out", str(out),
                 "--precision", "auto", "--table", str(world["table"])]) == 0  # fmt: skip
    summary = json.loads(out.with_suffix(".json").read_text())
    tried = summary["quantization"]
    assert next(iter(tried)) == "int8-static" and summary["calibration_frames"] == 6
    first_ok = tried["int8-static"]["negligible"]
    assert summary["precision"] == "int8-static" if first_ok else "int8" in tried
    loaded = Predictor.load(out, InferenceBackend.ONNXRUNTIME)  # runs at the file's own precision
    assert loaded.info.precision == summary["precision"]
    if summary["precision"] == "int8-static":
        ops = [node.op_type for node in onnx.load(str(out)).graph.node]
        assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    frame = read_rows(world["table"])
    pairs = np.stack([load_pair(frame["image_0"][i], frame["image_1"][i], SIZE) for i in (7, 12)])
    fp32 = Predictor.load(run, InferenceBackend.EAGER).predict_pairs(pairs)
    got = loaded.predict_pairs(pairs)
    assert np.abs(got - fp32).max() < 0.2
    levels = np.unique(np.round(got * 255, 3))  # probabilities are not rounded to 1/255 steps
    assert not np.allclose(levels, np.round(levels))


def test_export_refuses_a_cache_of_another_size(
    world: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    cache = world["root"] / "cache32"
    assert main(["cache", "build", "--table", str(world["table"]), "--out", str(cache),
                 "--size", "32x96"]) == 0  # fmt: skip
    code = main(["export", "--model", str(world["run"]), "--format", "torchscript", "--out",
                 str(world["root"] / "x.ts"), "--precision", "int8", "--table",
                 str(world["table"]), "--cache", str(cache)])  # fmt: skip
    assert code == 2
    assert "cache built with size=[32, 96], [64, 192] wanted" in capsys.readouterr().err
    assert not (world["root"] / "x.ts").exists()
    assert main(["export", "--model", str(world["run"]), "--format", "onnx", "--out",
                 str(world["root"] / "y.onnx"), "--precision", "auto"]) == 2  # fmt: skip
    assert "--precision auto needs --table" in capsys.readouterr().err
    assert main(["export", "--model", str(world["run"]), "--format", "torchscript", "--out",
                 str(world["root"] / "y.ts"), "--precision", "int8-static", "--table",
                 str(world["table"])]) == 2  # fmt: skip
    assert "int8-static is an ONNX Runtime variant" in capsys.readouterr().err


def test_compare_counts_metric_changes() -> None:
    truth = np.array([[0, 0], [1, 1], [2, 2], [3, 3]])
    exact = np.eye(4)[truth]  # (4, 2, 4): perfect predictions
    same = compare(truth, exact, exact, K=4)
    assert same.negligible() and same.agreement == {"t": 1.0, "r": 1.0}
    worse = exact.copy()
    worse[0, 0] = np.eye(4)[1]  # one translational prediction moves to the neighbour class
    report = compare(truth, exact, worse, K=4)
    assert report.deltas["t.accuracy"] == pytest.approx(-0.25)
    assert report.deltas["r.accuracy"] == 0.0
    assert report.agreement == {"t": pytest.approx(3 / 4), "r": 1.0}
    assert not report.negligible()
    assert RULE.failures(report)[0] == "t agreement 0.7500 < 0.99"


def _flipped(n: int, flips: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n frames, classes 0..4 in turn, all right in fp32; ``flips`` t-head frames move +1."""
    truth = np.stack([np.arange(n) % 5, np.arange(n) % 5], axis=1)
    fp32 = np.eye(5)[truth] * 0.9 + 0.02
    int8 = fp32.copy()
    for i in range(flips):
        int8[i, 0] = np.eye(5)[(truth[i, 0] + 1) % 5] * 0.9 + 0.02
    return truth, fp32, int8


def test_rule_reads_changes_at_the_resolution_of_the_validation_set() -> None:
    """One frame is 1/n: on 200 frames one flip passes and three fail; on 50, one fails."""
    one = compare(*_flipped(200, 1), K=5)
    assert one.agreement["t"] == 0.995 and one.deltas["t.accuracy"] == pytest.approx(-0.005)
    assert one.negligible(), RULE.failures(one)
    three = compare(*_flipped(200, 3), K=5)
    assert not three.negligible()
    assert RULE.failures(three)[0] == "t agreement 0.9850 < 0.99"
    assert "|delta t.accuracy| 0.0150 > 0.01" in RULE.failures(three)
    small = compare(*_flipped(50, 1), K=5)
    assert not small.negligible()
    lax = NegligibleRule(min_agreement=0.9, max_delta=0.1, max_delta_macro_f1=0.1)
    assert small.negligible(lax) and small.as_dict(lax)["negligible"]
    assert small.as_dict()["failures"] == RULE.failures(small)


def test_auto_skips_a_variant_that_fails_the_rule(world: dict[str, Path]) -> None:
    """Fastest first; a static int8 calibrated on black frames (activation ranges far too
    narrow for real frames) fails the rule and is passed over for dynamic int8."""
    run = world["root"] / "alexnet-gain3"
    if not run.exists():
        _save_run(run, Arch.ALEXNET, gain=3)
    net, info = load_trained(run)
    _, val = labelled_splits(world["table"], info, None)
    fp32 = build_variant(net, info, ExportFormat.ONNX, ExportPrecision.FP32, None)
    black = np.zeros((4, 2, *SIZE), np.uint8)
    bad = partial(build_variant, net, info, ExportFormat.ONNX, ExportPrecision.INT8_STATIC, black)
    good = partial(build_variant, net, info, ExportFormat.ONNX, ExportPrecision.INT8, None)
    chosen, reports = choose(fp32, [bad, good], val)
    assert list(reports) == ["int8-static", "int8"]
    assert reports["int8-static"]["failures"] and not reports["int8-static"]["negligible"]
    assert reports["int8"]["negligible"] and chosen.info.precision == "int8"
    alone, tried = choose(fp32, [bad], val)  # nothing passes: fp32
    assert alone is fp32 and not tried["int8-static"]["negligible"]


def test_predictor_auto_measures_on_the_runs_own_table(world: dict[str, Path]) -> None:
    run = world["root"] / "resnet"
    if not run.exists():
        _save_run(run, Arch.RESNET18, gain=3)
    with pytest.raises(InferenceError, match="config.resolved.yaml: cannot read train.table"):
        Predictor.load(run, InferenceBackend.ONNXRUNTIME, Precision.AUTO)
    config = run / "config.resolved.yaml"
    config.write_text(yaml.safe_dump({"train": {"table": str(world["root"] / "gone.csv")}}))
    with pytest.raises(InferenceError, match="gone.csv does not exist; give the table"):
        Predictor.load(run, InferenceBackend.ONNXRUNTIME, Precision.AUTO)
    config.write_text(yaml.safe_dump({"train": {"table": str(world["table"])}}))
    auto = Predictor.load(run, InferenceBackend.ONNXRUNTIME, Precision.AUTO, threads=1)
    assert auto.validation["asked"] == "auto" and auto.validation["table"] == str(world["table"])
    assert auto.info.precision == auto.validation["precision"] != "fp32"
    assert auto.validation["quantization"][auto.info.precision]["negligible"]
    assert Predictor.load(run, InferenceBackend.EAGER, Precision.AUTO).info.precision == "fp32"


def test_dynamic_int8_keeps_heads_and_pooling_fp32_and_skips_resnets(
    world: dict[str, Path],
) -> None:
    """Dynamic int8 quantises only the backbone's fully connected layers: AlexNet's two
    (the heads stay fp32); a ResNet has none, so auto records it as skipped, not as a
    "passing" int8 file that is really fp32."""
    net, info = load_trained(world["run"])
    graph = build_variant(net, info, ExportFormat.ONNX, ExportPrecision.INT8, None).artefact
    quantised = [n.name for n in graph.graph.node if n.op_type == "MatMulInteger"]
    assert len(quantised) == 2 and all("/classifier/" in name for name in quantised)
    heads = [n for n in graph.graph.node if n.name.startswith(("/head_t/", "/head_r/"))]
    assert heads and {n.op_type for n in heads} <= {"Gemm", "MatMul", "Add"}  # fp32 ops
    run = _save_run(world["root"] / "resnet-skip", Arch.RESNET18, gain=3)
    net, info = load_trained(run)
    with pytest.raises(VariantUnavailable, match="int8.*none besides its heads"):
        build_variant(net, info, ExportFormat.ONNX, ExportPrecision.INT8, None)
    _, val = labelled_splits(world["table"], info, None)
    fp32 = build_variant(net, info, ExportFormat.ONNX, ExportPrecision.FP32, None)
    dynamic = partial(build_variant, net, info, ExportFormat.ONNX, ExportPrecision.INT8, None)
    chosen, reports = choose(fp32, [dynamic], val)
    assert chosen is fp32 and "none besides its heads" in reports["int8"]["skipped"]
