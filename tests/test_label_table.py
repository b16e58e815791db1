"""The dataset table end to end: build, sidecar, re-split, plots, CLI and bad input."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pandas as pd
import pytest
from label_runs import drive, noisy, write_replay, write_sequence

from slamperf import kitti
from slamperf.cli import main
from slamperf.config import config_hash
from slamperf.errors import LabelError
from slamperf.label.labelset import LabelConfig
from slamperf.label.rpe import label_files
from slamperf.label.splits import SplitConfig, SplitKind
from slamperf.label.table import RunInput, build_table, read_table, resplit_table


@pytest.fixture
def world(tmp_path):
    """Three sequences (120, 80, 60 frames); sequence 01 lost frames 30-31."""
    root = tmp_path / "root"
    runs = []
    for k, (seq, n) in enumerate((("00", 120), ("01", 80), ("02", 60))):
        gt = drive(n, k)
        write_sequence(root, seq, gt, velodyne=seq != "02")
        has = np.ones(n, dtype=bool)
        states = ["tracked"] * n
        if seq == "01":
            has[[30, 31]] = False
            states[30] = states[31] = "lost"
        runs.append(write_replay(tmp_path / "runs" / seq, noisy(gt, 10 + k), has, states))
    return root, runs


def _leftovers(directory) -> list[str]:
    return [p.name for p in directory.iterdir() if p.name.startswith(".")]


def test_build_parquet_table_and_sidecar(world, tmp_path):
    root, runs = world
    out = tmp_path / "out" / "labels.parquet"
    cfg = LabelConfig(classes=4, split=SplitConfig(kind=SplitKind.RANDOM, seed=1))
    table, sidecar = build_table(root, runs, cfg, out)
    back, meta = read_table(out)
    assert list(back.columns) == [
        "sequence", "frame", "timestamp", "image_0", "image_1", "velodyne",
        "rpe_t", "rpe_r", "class_t", "class_r", "split",
    ]  # fmt: skip
    assert meta == json.loads(json.dumps(sidecar))
    assert len(back) == 119 + (79 - 3) + 59  # 01: pairs (29,30), (30,31), (31,32) have no label
    assert _leftovers(out.parent) == []
    one = back[back["sequence"] == "01"]
    assert not set(one["frame"]) & {29, 30, 31}
    ref = label_files(
        root / "poses" / "01.txt", runs[1].path / "trajectory.txt", runs[1].path / "status.csv"
    )
    np.testing.assert_array_equal(one["rpe_t"], ref.rpe_t)
    np.testing.assert_array_equal(one["frame"], ref.frames)
    row = back.iloc[5]
    assert row["image_1"] == str((root / "sequences" / "00" / "image_1" / "000005.png").resolve())
    assert row["timestamp"] == pytest.approx(0.5)
    assert back.loc[back["sequence"] == "02", "velodyne"].isna().all()
    assert back.loc[back["sequence"] == "00", "velodyne"].map(lambda p: p.endswith(".bin")).all()
    assert set(back["class_t"]) == {0, 1, 2, 3} and set(back["split"]) == {"train", "val"}
    fold = meta["split"]["folds"][0]
    train = back["split"] == "train"
    np.testing.assert_allclose(
        fold["edges"]["rpe_r"]["edges"], np.quantile(back.loc[train, "rpe_r"], [0.25, 0.5, 0.75])
    )
    assert (
        fold["class_counts"]["rpe_t"]["val"]
        == np.bincount(back.loc[~train, "class_t"], minlength=4).tolist()
    )
    assert fold["leakage"]["val"]["1"]["fraction"] > 0.5
    traj = runs[0].path / "trajectory.txt"
    run00 = meta["runs"]["00"]
    assert run00["sha256"]["trajectory.txt"] == hashlib.sha256(traj.read_bytes()).hexdigest()
    assert run00["run_json"] == {"backend": "replay", "sequence": "00"}
    assert run00["segments"]["n_segments"] > 0  # 120 m drive: 100 m segments exist
    assert meta["runs"]["01"]["labelled"] == 76 and meta["runs"]["01"]["frames"] == 80
    assert meta["config_hash"] == config_hash(cfg.as_dict())


def test_csv_table_matches_parquet(world, tmp_path):
    root, runs = world
    cfg = LabelConfig(split=SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("02",)))
    build_table(root, runs, cfg, tmp_path / "t.parquet")
    build_table(root, runs, cfg, tmp_path / "t.csv")
    back, meta = read_table(tmp_path / "t.csv")
    pq, _ = read_table(tmp_path / "t.parquet")
    # Text and parquet differ only in how missing paths are typed (NaN vs None).
    pd.testing.assert_frame_equal(back, pq, check_dtype=False, check_exact=False, rtol=1e-15)
    assert meta["split"]["folds"][0]["leakage"]["val"]["10"]["with_train_neighbour"] == 0


def test_resplit_recomputes_classes_from_new_train(world, tmp_path):
    root, runs = world
    first = tmp_path / "random.parquet"
    build_table(root, runs, LabelConfig(), first)
    loso = LabelConfig(split=SplitConfig(kind=SplitKind.LOSO))
    table, meta = resplit_table(first, loso, tmp_path / "loso.parquet")
    assert table["split"].tolist() == [{"00": 0, "01": 1, "02": 2}[s] for s in table["sequence"]]
    for fold in meta["split"]["folds"]:
        train = table["split"] != fold["index"]
        ref = np.quantile(table.loc[train, "rpe_t"], [0.2, 0.4, 0.6, 0.8])
        np.testing.assert_allclose(fold["edges"]["rpe_t"]["edges"], ref)
    assert meta["resplit_from"]["sha256"] == hashlib.sha256(first.read_bytes()).hexdigest()
    assert meta["runs"]["00"]["run_json"]["backend"] == "replay"
    back, _ = read_table(tmp_path / "loso.parquet")
    assert back["split"].dtype.kind == "i"
    with pytest.raises(LabelError, match=r"made with labels.delta = 1, config asks 2"):
        resplit_table(first, LabelConfig(delta=2), tmp_path / "d2.parquet")
    assert not (tmp_path / "d2.parquet").exists()


def _assert_refused(root, runs, cfg, out, match):
    with pytest.raises(LabelError, match=match):
        build_table(root, runs, cfg, out)
    assert not out.exists() and not out.with_suffix(".json").exists()
    assert _leftovers(out.parent) == [] if out.parent.exists() else True


def test_bad_input_writes_no_table(world, tmp_path):
    root, runs = world
    out = tmp_path / "bad" / "t.parquet"
    seq_split = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("07",))
    _assert_refused(
        root,
        runs,
        LabelConfig(split=seq_split),
        out,
        r"val_sequences: sequence\(s\) 07 do not exist",
    )
    _assert_refused(
        root,
        runs,
        LabelConfig(classes=500),
        out,
        r"rpe_t: K = 500 classes but the training split has only",
    )
    _assert_refused(root, runs + [runs[0]], LabelConfig(), out, "more than one run for sequence")
    _assert_refused(
        root, [RunInput("05", runs[0].path)], LabelConfig(), out, r"sequence 05: no ground truth"
    )
    _assert_refused(
        root,
        runs[:1],
        LabelConfig(split=SplitConfig(kind=SplitKind.LOSO)),
        out,
        "only one sequence",
    )
    _assert_refused(root, runs, LabelConfig(), tmp_path / "t.txt", r"must end in .parquet or .csv")

    status = runs[2].path / "status.csv"
    good = status.read_text()
    status.write_text(good.replace("\n3,0.30000000000000004,", "\n3,0.7,"))
    _assert_refused(
        root, runs, LabelConfig(), out, r"status.csv:5: timestamp 0.7 of frame 3 does not match"
    )
    status.write_text(
        good.replace("\n3,0.30000000000000004,tracked,1", "\n3,0.30000000000000004,tracked,0")
    )
    _assert_refused(
        root, runs, LabelConfig(), out, r"status.csv: does not match .*frame 3 has a trajectory row"
    )
    status.write_text("\n".join(good.splitlines()[:-5]) + "\n")
    _assert_refused(root, runs, LabelConfig(), out, r"55 status rows .* has 60 frames")
    status.write_text(good)

    traj = runs[0].path / "trajectory.txt"
    lines = traj.read_text().splitlines()
    lines[7] = " ".join(lines[7].split()[:5] + ["nan"] + lines[7].split()[6:])
    traj.write_text("\n".join(lines) + "\n")
    _assert_refused(
        root,
        runs,
        LabelConfig(),
        out,
        r"estimate: .*trajectory.txt:8: column 6: 'nan' is not finite",
    )
    (runs[0].path / "run.json").unlink()
    _assert_refused(
        root, runs, LabelConfig(), out, r"sequence 00: run directory .* has no run.json"
    )


def test_cli_rpe_build_split_plot(world, tmp_path, capsys):
    root, runs = world
    gt, traj = root / "poses" / "01.txt", runs[1].path / "trajectory.txt"
    out_csv = tmp_path / "rpe.csv"
    assert (
        main(
            [
                "label",
                "rpe",
                str(gt),
                str(traj),
                "--status",
                str(runs[1].path / "status.csv"),
                "--out",
                str(out_csv),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "pairs: 79, labelled: 76, unlabelled: 3" in text
    assert "rpe_t (m): mean" in text and "KITTI devkit segments" in text
    csv = pd.read_csv(out_csv)
    assert list(csv.columns) == ["frame", "rpe_t", "rpe_r"] and len(csv) == 76
    ref = label_files(gt, traj, runs[1].path / "status.csv")
    np.testing.assert_allclose(csv["rpe_t"], ref.rpe_t, rtol=1e-8)

    config = tmp_path / "study.yaml"
    config.write_text(
        "labels:\n  classes: 3\n  split:\n    kind: block\n    block_size: 20\n    guard: 10\n"
    )
    table = tmp_path / "block.parquet"
    plots = tmp_path / "plots"
    argv = [
        "label",
        "build",
        "--root",
        str(root),
        "--config",
        str(config),
        "--out",
        str(table),
        "--plots",
        str(plots),
    ]
    argv += ["--run", f"00={runs[0].path}", "--run", str(runs[1].path), "--run", str(runs[2].path)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "leakage: block split: no evaluation frame has a training frame within ±10" in text
    built, meta = read_table(table)
    assert "guard" in set(built["split"]) and meta["config"]["classes"] == 3
    for name in ("block_errors", "block_hist"):
        for suffix, magic in ((".png", b"\x89PNG"), (".pdf", b"%PDF")):
            assert (plots / f"{name}{suffix}").read_bytes()[:4] == magic

    resplit = tmp_path / "random.yaml"
    resplit.write_text("split:\n  kind: random\n  seed: 3\n")
    assert (
        main(["split", str(table), "--config", str(resplit), "--out", str(tmp_path / "r.csv")]) == 0
    )
    assert "nearly every frame leaks" in capsys.readouterr().out
    assert main(["label", "plot", str(tmp_path / "r.csv"), "--out", str(tmp_path / "p2")]) == 0
    assert (tmp_path / "p2" / "r_hist.pdf").exists()

    bad = tmp_path / "bad.yaml"
    bad.write_text("labels:\n  clases: 3\n")
    assert main(["split", str(table), "--config", str(bad), "--out", str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml: labels: clases: unknown key" in err and len(err.strip().splitlines()) == 1
    assert (
        main(
            ["label", "rpe", str(gt), str(tmp_path / "none.txt"), "--out", str(tmp_path / "y.csv")]
        )
        == 2
    )
    assert "none.txt: cannot read" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "y.csv").exists()


def test_error_plot_breaks_at_lost_frames_and_shades_conditions(world, tmp_path):
    """Sequence 01 lost frames 30-31, so pairs from 29 to 31 have no label: the line breaks
    between frames 28 and 32 and the gap is hatched; its fog (frames 10-19) is shaded."""
    from matplotlib.patches import Rectangle

    from slamperf.label.plots import UNLABELLED, errors_figure

    root, runs = world
    fog = np.zeros(80)
    fog[10:20] = np.linspace(0.5, 1.0, 10)
    rows = "\n".join(f"{i},{v:.4f},0.0000" for i, v in enumerate(fog))
    (root / "sequences/01/conditions.csv").write_text(f"frame,fog,sensor_noise\n{rows}\n")
    table, sidecar = build_table(root, runs, LabelConfig(), tmp_path / "t.parquet")
    fig = errors_figure(table, sidecar)
    axes = np.array(fig.axes).reshape(3, 2)
    for ax in axes[1]:  # sequence 01, both components
        (line,) = ax.lines[:1]
        x, y = line.get_xdata(), line.get_ydata()
        gap = int(np.flatnonzero(np.isnan(x))[0])
        assert (x[gap - 1], x[gap + 1]) == (28, 32) and np.isnan(y[gap])
        assert np.isnan(x).sum() == 1  # no other break
        boxes = [(p.get_x(), p.get_x() + p.get_width(), p.get_hatch()) for p in ax.patches
                 if isinstance(p, Rectangle)]  # fmt: skip
        # fog (sensor_noise is never on: no box), the unlabelled frames 29-31 and the last
        # frame (no pair after it), hatched
        assert sorted(boxes, key=lambda b: b[0]) == [
            (9.5, 19.5, None), (28.5, 31.5, "////"), (78.5, 79.5, "////")]  # fmt: skip
    for ax in axes[0]:  # sequence 00: every frame labelled but the last, no conditions file
        assert not np.isnan(ax.lines[0].get_xdata()).any()
        assert [p.get_x() for p in ax.patches] == [119 - 0.5]
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["fog", UNLABELLED]


def test_real_orbslam2_run_kitti00(kitti_root, tmp_path):
    """Real ORB-SLAM2 output as a replayed run of the first 300 frames of KITTI 00."""
    root = tmp_path / "root"
    gt = kitti.read_poses(kitti_root / "poses" / "00.txt")[:300]
    est = kitti.read_poses(kitti_root / "estimates" / "00_orbslam2_stereo.txt")[:300]
    write_sequence(root, "00", gt, velodyne=False)
    run = write_replay(tmp_path / "runs" / "00", est, np.ones(300, dtype=bool))
    cfg = LabelConfig(split=SplitConfig(kind=SplitKind.BLOCK, block_size=50, guard=10))
    table, meta = build_table(root, [run], cfg, tmp_path / "kitti00.parquet")
    assert len(table) == 299
    full = label_files(
        kitti_root / "poses" / "00.txt", kitti_root / "estimates" / "00_orbslam2_stereo.txt"
    )
    np.testing.assert_allclose(table["rpe_t"], full.rpe_t[:299], atol=1e-9)
    np.testing.assert_allclose(table["rpe_r"], full.rpe_r[:299], atol=1e-7)
    assert meta["runs"]["00"]["segments"]["n_segments"] > 0
    assert meta["split"]["folds"][0]["leakage"]["val"]["10"]["with_train_neighbour"] == 0


def test_unseen_condition_leaves_training_only(world, tmp_path):
    """labels.split.unseen: training frames under fog become 'unseen' (trained on by nothing),
    the held-out sequence keeps its fog frames; edges come from the remaining train rows."""
    from slamperf.train.data import load_splits

    root, runs = world
    fog = {"00": range(40, 60), "01": range(10, 20), "02": range(20, 30)}
    for seq, n in (("00", 120), ("01", 80), ("02", 60)):
        strength = np.isin(np.arange(n), list(fog[seq])) * 0.7
        pd.DataFrame({"frame": np.arange(n), "fog": strength, "blur": 0.0}).to_csv(
            root / "sequences" / seq / "conditions.csv", index=False
        )
    split = SplitConfig(kind=SplitKind.SEQUENCE, val_sequences=("02",), unseen=("fog",))
    out = tmp_path / "t.csv"
    table, meta = build_table(root, runs, LabelConfig(classes=4, split=split), out)
    under = np.array([f in fog[s] for s, f in zip(table["sequence"], table["frame"], strict=True)])
    held = (table["sequence"] == "02").to_numpy()
    np.testing.assert_array_equal(table["split"] == "unseen", under & ~held)
    np.testing.assert_array_equal(table["split"] == "val", held)  # fog frames included
    assert (held & under).sum() == 10
    train = (table["split"] == "train").to_numpy()
    fold = meta["split"]["folds"][0]
    np.testing.assert_allclose(
        fold["edges"]["rpe_t"]["edges"], np.quantile(table.loc[train, "rpe_t"], [0.25, 0.5, 0.75])
    )
    assert meta["split"]["config"]["split"]["unseen"] == ["fog"]
    splits = load_splits(out, 4)
    assert len(splits.train) == train.sum() and len(splits.val) == held.sum()
    assert not (
        splits.train["frame"].isin(range(40, 60)) & (splits.train["sequence"] == "00")
    ).any()
    # `slamperf split` re-splits the same way
    again, _ = resplit_table(out, LabelConfig(classes=4, split=split), tmp_path / "again.csv")
    np.testing.assert_array_equal(again["split"], table["split"])
    # without unseen the sidecar's split config is what it always was (split ids kept)
    assert "unseen" not in SplitConfig(kind=SplitKind.SEQUENCE).as_dict()
    # loso cannot mark frames unused; a sequence without conditions.csv is named
    loso = LabelConfig(split=SplitConfig(kind=SplitKind.LOSO, unseen=("fog",)))
    _assert_refused(root, runs, loso, tmp_path / "loso.csv", r"unseen: not with kind 'loso'")
    rain = LabelConfig(split=SplitConfig(kind=SplitKind.RANDOM, unseen=("rain",)))
    _assert_refused(root, runs, rain, tmp_path / "rain.csv", r"conditions.csv: no condition rain")
    (root / "sequences" / "01" / "conditions.csv").unlink()
    path = root / "sequences" / "01" / "conditions.csv"
    _assert_refused(root, runs, LabelConfig(split=split), tmp_path / "none.csv", str(path))
