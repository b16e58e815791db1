"""Label noise across repeated SLAM runs, and labels aggregated over repeats (median).

Figures are checked against hand computation (a 4-frame, 3-repeat example worked out on
paper), numpy's median and percentiles, and two identical replays (noise exactly 0).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from label_runs import drive, noisy, write_replay, write_sequence

from slamperf.cli import main
from slamperf.errors import LabelError
from slamperf.label.labelset import Aggregate, LabelConfig
from slamperf.label.noise import frame_noise, label_noise, pairwise
from slamperf.label.quantiles import ClassEdges
from slamperf.label.rpe import label_files
from slamperf.label.splits import SplitConfig, SplitKind
from slamperf.label.table import build_table


def _edges(component: str, edge: float) -> ClassEdges:
    return ClassEdges(component, 2, np.array([edge]), (0, 0))


#: the hand-made example: rpe_t of frames 0-3 in three repeats; repeat 3 has no label at 3
HAND = [[1.0, 2.0, 3.0, 4.0], [1.0, 3.0, 3.0, 4.0], [2.0, 2.0, 1.0]]


def _hand_table() -> pd.DataFrame:
    repeats = [
        pd.DataFrame({"frame": np.arange(len(v)), "rpe_t": v, "rpe_r": 2 * np.array(v)})
        for v in HAND
    ]
    edges = {"rpe_t": _edges("rpe_t", 2.5), "rpe_r": _edges("rpe_r", 5.0)}
    return frame_noise("00", repeats, edges)


def test_per_frame_dispersion_and_agreement_by_hand() -> None:
    table = _hand_table()
    assert table["labelled"].tolist() == [3, 3, 3, 2]
    # frame 0: [1, 1, 2]; 1: [2, 3, 2]; 2: [3, 3, 1]; 3: [4, 4]
    third, four_thirds = math.sqrt(1 / 3), math.sqrt(4 / 3)
    np.testing.assert_allclose(table["rpe_t_std"], [third, third, four_thirds, 0], rtol=1e-15)
    np.testing.assert_allclose(table["rpe_r_std"], 2 * table["rpe_t_std"], rtol=1e-15)
    assert table["rpe_t_iqr"].tolist() == [0.5, 0.5, 1.0, 0.0]
    assert table["rpe_t_min"].tolist() == [1, 2, 1, 4]
    assert table["rpe_t_max"].tolist() == [2, 3, 3, 4]
    # classes (edge 2.5): r1 0 0 1 1, r2 0 1 1 1, r3 0 0 0 -
    assert table["class_t_r3"].tolist()[:3] == [0, 0, 0] and pd.isna(table["class_t_r3"][3])
    np.testing.assert_allclose(table["class_t_agreement"], [1, 1 / 3, 1 / 3, 1], rtol=1e-15)
    assert table["class_r_agreement"].equals(table["class_t_agreement"])


def test_pairwise_agreement_kappa_and_spearman_by_hand() -> None:
    figures = pairwise(_hand_table(), 3, 2)
    for component in ("rpe_t", "rpe_r"):
        got = figures[component]
        # pair (1, 2) on frames 0-3, pairs with 3 on frames 0-2
        agreement = [[1, 2, 3 / 4], [1, 3, 2 / 3], [2, 3, 1 / 3]]
        np.testing.assert_allclose(got["agreement"]["pairs"], agreement, rtol=1e-15)
        assert got["agreement"]["min"] == pytest.approx(1 / 3)
        assert got["agreement"]["max"] == pytest.approx(3 / 4)
        assert got["agreement"]["mean"] == pytest.approx((3 / 4 + 2 / 3 + 1 / 3) / 3)
        # QWK by hand: 1 - sum(w O) / sum(w E), w = (i - j)^2: 1 - 1/2, 1 - 1/1, 1 - 2/2
        np.testing.assert_allclose(
            got["qwk"]["pairs"], [[1, 2, 0.5], [1, 3, 0.0], [2, 3, 0.0]], atol=1e-15
        )
        assert got["qwk"]["mean"] == pytest.approx(1 / 6)
        # Spearman: Pearson of the ranks (ties share the mean rank)
        rho = [math.sqrt(0.9), -1.5 / math.sqrt(3), -0.5]
        np.testing.assert_allclose([r for *_, r in got["spearman"]["pairs"]], rho, rtol=1e-12)
        assert got["spearman"]["mean"] == pytest.approx(sum(rho) / 3)
        assert got["spearman"]["min"] == pytest.approx(-1.5 / math.sqrt(3))


@pytest.fixture
def repeats(tmp_path):
    """Two sequences (40, 30 frames); repeats 1 and 2 identical, repeat 3 noisier and
    lost frames 10-12 of sequence 00."""
    root = tmp_path / "root"
    runs = {}
    for k, (seq, n) in enumerate((("00", 40), ("01", 30))):
        gt = drive(n, k)
        write_sequence(root, seq, gt, velodyne=False)
        est = noisy(gt, 10 + k)
        for r in (1, 2, 3):
            has = np.ones(n, dtype=bool)
            if r == 3 and seq == "00":
                has[10:13] = False
            run_est = est if r < 3 else noisy(gt, 20 + k)
            run = write_replay(tmp_path / "runs" / seq / f"r{r}", run_est, has, sequence=seq)
            runs.setdefault(r, []).append(run)
    return root, runs


def test_two_identical_replays_have_no_noise(repeats, tmp_path) -> None:
    root, runs = repeats
    out = tmp_path / "noise" / "noise.json"
    both = [run for pair in zip(runs[1], runs[2], strict=True) for run in pair]
    table, report = label_noise(root, both, LabelConfig(classes=4), out)
    assert report["deterministic"] is True and report["repeats"] == 2
    for component in ("rpe_t", "rpe_r"):
        assert (table[f"{component}_std"] == 0).all()
        assert (table[f"{component}_iqr"] == 0).all()
        assert (table[f"{component}_max"] == table[f"{component}_min"]).all()
        pairs = report["all"]["pairwise"][component]
        assert pairs["agreement"] == {"mean": 1.0, "min": 1.0, "max": 1.0, "pairs": [[1, 2, 1.0]]}
        assert pairs["qwk"]["mean"] == 1.0
        assert pairs["spearman"]["mean"] == pytest.approx(1.0, abs=1e-12)
        per_frame = report["all"]["per_frame"][component]
        assert per_frame["std"]["max"] == 0 and per_frame["class_agreement"]["mean"] == 1
    assert (table[["class_t_agreement", "class_r_agreement"]] == 1).all().all()
    assert report["all"]["frames"] == {
        "labelled_by_any": 39 + 29,
        "labelled_by_all": 39 + 29,
        "per_repeat": [68, 68],
    }
    assert pd.read_parquet(out.with_suffix(".parquet")).equals(table)
    assert json.loads(out.read_text()) == report


def test_three_repeats_against_numpy(repeats, tmp_path) -> None:
    root, runs = repeats
    given = [run for seq in zip(*runs.values(), strict=True) for run in seq]
    table, report = label_noise(root, given, LabelConfig(classes=3), tmp_path / "n.json")
    assert report["deterministic"] is False
    seq00 = table[table["sequence"] == "00"].set_index("frame")
    ref = [label_files(root / "poses" / "00.txt", r.path / "trajectory.txt", r.path / "status.csv")
           for r in (runs[1][0], runs[2][0], runs[3][0])]  # fmt: skip
    # repeat 3 lost frames 10-12: pairs (9,10) .. (12,13) have no label in it
    assert set(ref[0].frames) - set(ref[2].frames) == {9, 10, 11, 12}
    assert seq00.loc[[9, 10, 11, 12], "labelled"].tolist() == [2] * 4
    assert seq00["rpe_t_r3"].isna().sum() == 4
    values = np.stack([r.rpe_t for r in ref[:2]] + [seq00["rpe_t_r3"].to_numpy()])
    full = ~np.isnan(values).any(axis=0)
    q1, q3 = np.percentile(values[:, full], [25, 75], axis=0)
    np.testing.assert_allclose(seq00["rpe_t_iqr"][full], q3 - q1, rtol=1e-12)
    np.testing.assert_allclose(
        seq00["rpe_t_std"][full], np.std(values[:, full], axis=0, ddof=1), rtol=1e-12
    )
    # identical repeats 1 and 2 agree on every frame; repeat 3 does not
    pairs = report["sequences"]["00"]["pairwise"]["rpe_t"]["agreement"]["pairs"]
    assert pairs[0] == [1, 2, 1.0] and pairs[1][2] < 1
    assert report["sequences"]["00"]["frames"]["per_repeat"] == [39, 39, 35]


def test_noise_cli_writes_report_table_and_plots(repeats, tmp_path, capsys) -> None:
    root, runs = repeats
    out = tmp_path / "labels" / "noise.json"
    flags = [
        f"--run={r.sequence}={r.path}" for seq in zip(*runs.values(), strict=True) for r in seq
    ]
    argv = ["label", "noise", "--root", str(root), *flags, "--out", str(out)]
    argv += ["--plots", str(tmp_path / "labels" / "noise_plots")]
    for _ in range(2):  # the second run replaces the first's outputs
        assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "rpe_t: repeat vs repeat agreement" in printed and "qwk" in printed
    assert sorted(p.name for p in (tmp_path / "labels").iterdir()) == [
        "noise.json", "noise.parquet", "noise_plots"]  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "labels" / "noise_plots").iterdir()) == [
        "noise_noise.pdf", "noise_noise.png"]  # fmt: skip


def test_noise_refuses_unequal_or_single_repeats(repeats, tmp_path, capsys) -> None:
    root, runs = repeats
    with pytest.raises(LabelError, match=r"at least 2\) of repeated runs, got \{'00': 1"):
        label_noise(root, runs[1], LabelConfig(), tmp_path / "n.json")
    uneven = [*runs[1], *runs[2][:1]]
    argv = ["label", "noise", "--root", str(root), "--out", str(tmp_path / "n.json")]
    argv += [f"--run={r.sequence}={r.path}" for r in uneven]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "{'00': 2, '01': 1}" in err
    assert not (tmp_path / "n.json").exists()


def test_aggregate_median_is_the_numpy_median_of_the_repeats_that_labelled(
    repeats, tmp_path
) -> None:
    """A frame gets the median over the repeats that labelled it when more than half did."""
    root, runs = repeats
    given = [run for seq in zip(*runs.values(), strict=True) for run in seq]
    cfg = LabelConfig(aggregate=Aggregate.MEDIAN, split=SplitConfig(kind=SplitKind.RANDOM))
    table, sidecar = build_table(root, given, cfg, tmp_path / "median.parquet")
    assert sidecar["config"]["aggregate"] == "median"
    assert [len(e["repeats"]) for e in sidecar["runs"].values()] == [3, 3]
    for seq, n in (("00", 40), ("01", 30)):
        refs = [label_files(root / "poses" / f"{seq}.txt", r.path / "trajectory.txt",
                            r.path / "status.csv") for r in (runs[k][int(seq)] for k in (1, 2, 3))]  # fmt: skip
        part = table[table["sequence"] == seq].set_index("frame")
        assert part.index.tolist() == list(range(n - 1))  # 2 of 3 labelled 9-12: kept
        for frame in part.index:
            for column in ("rpe_t", "rpe_r"):
                got = [getattr(r, column)[r.frames == frame] for r in refs]
                assert part.loc[frame, column] == np.median(np.concatenate(got))


def test_aggregate_median_drops_frames_half_the_repeats_lost(repeats, tmp_path) -> None:
    root, runs = repeats
    two = [runs[1][0], runs[3][0]]  # sequence 00: repeat 3 has no label at 9-12
    cfg = LabelConfig(aggregate=Aggregate.MEDIAN, split=SplitConfig(kind=SplitKind.RANDOM))
    table, _ = build_table(root, two, cfg, tmp_path / "median.parquet")
    assert set(range(39)) - set(table["frame"]) == {9, 10, 11, 12}
    refs = [label_files(root / "poses" / "00.txt", r.path / "trajectory.txt",
                        r.path / "status.csv") for r in two]  # fmt: skip
    keep = np.isin(refs[0].frames, refs[1].frames)
    np.testing.assert_array_equal(
        table["rpe_t"], np.median(np.stack([refs[0].rpe_t[keep], refs[1].rpe_t]), axis=0)
    )


def test_aggregate_first_refuses_several_runs_of_a_sequence(repeats, tmp_path) -> None:
    root, runs = repeats
    with pytest.raises(
        LabelError, match="labels.aggregate is 'first'.*set labels.aggregate: median"
    ):
        build_table(root, [runs[1][0], runs[2][0]], LabelConfig(), tmp_path / "t.parquet")
    assert not (tmp_path / "t.parquet").exists()
    # and the config hash of a table made the first way is that of before aggregate existed
    assert "aggregate" not in LabelConfig().as_dict()
