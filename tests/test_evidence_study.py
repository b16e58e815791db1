"""The evidence study at CI size, run end to end by the real snakemake on the real Snakefile.

``snakemake --configfile configs/evidence.yaml configs/evidence-ci.yaml``: synthetic worlds,
ORB-SLAM3 repeats, labels and their noise, the leave-one-sequence-out folds, training with
the baselines, evaluation and ``slamperf figures --kind evidence`` from the MLflow store alone,
every stage the command the full study runs. The checks read what the run left against
references of their own: the label-noise figures recomputed by hand from the per-frame
classes, the table's CNN mean against the runs' held-out QWK read back through MLflow's own
client, the ceiling against ``noise.json``.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats
from test_workflow import REPO, SNAKEMAKE, _job_counts

STUDY = ("--configfile", "configs/evidence.yaml", "configs/evidence-ci.yaml")
# Generous: ~2 min on the quiet 2-core machine, 5-20 min under load (see
# configs/evidence-ci.yaml); a deadline, never an expectation.
DEADLINE_S = 2400
HEADS = {"t": "rpe_t", "r": "rpe_r"}
BASELINES = ("majority", "prior", "features")
BACKENDS = ("orbslam3", "kiss-icp")  # configs/evidence-ci.yaml; the first one's labels train

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> tuple[Path, str]:
    """The study run once into a fresh working directory; (that directory, snakemake's log)."""
    work = tmp_path_factory.mktemp("evidence-study")
    for name in ("configs", "slurm"):
        (work / name).symlink_to(REPO / name)
    env = dict(os.environ)
    # the rules' shell commands run `slamperf`: this interpreter's, whether or not its bin is
    # on PATH (CI runs .venv/bin/pytest without it)
    env["PATH"] = f"{SNAKEMAKE.parent}{os.pathsep}{env.get('PATH', '')}"
    # the workflow builds ORB-SLAM3's vocabulary from the sequences, as in CI
    env.pop("PYORBSLAM3_VOCAB", None)
    cmd = [str(SNAKEMAKE), "--nolock", "--cores", "2", "--snakefile", str(REPO / "Snakefile"),
           "--directory", str(work), *STUDY]  # fmt: skip
    done = subprocess.run(
        cmd, cwd=work, env=env, capture_output=True, text=True, timeout=DEADLINE_S
    )
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-6000:]
    return work, log


def test_every_stage_of_the_evidence_path_ran(study) -> None:
    """One job per stage, two repeats of each native backend on each of the two sequences,
    one training and one evaluation per fold; none of evidence.yaml's podman ORB-SLAM2."""
    work, log = study
    assert _job_counts(log) == {
        "synth": 1, "vocabulary": 1, "slam_images": 1, "slam": 8, "label": 2, "label_noise": 2,
        "split": 1, "cache": 1, "grid_expand": 1, "mlflow_init": 1, "grid_launch": 1,
        "train": 2, "evaluate": 2, "train_grid": 1, "figures": 1, "summary": 1, "all": 1,
    }  # fmt: skip
    runs = sorted(p.relative_to(work / "results/slam/evidence") for p in
                  (work / "results/slam/evidence").glob("*/*/r*/run.json"))  # fmt: skip
    assert [str(p) for p in runs] == [
        f"{backend}/{seq}/r{k}/run.json"
        for backend in ("kiss-icp", "orbslam3")
        for seq in ("00", "01")
        for k in (1, 2)
    ]
    assert (work / "results/summary/evidence.txt").is_file()


def _qwk(a: np.ndarray, b: np.ndarray, k: int) -> float:
    """Quadratic weighted kappa by hand: 1 - sum(w O) / sum(w E), w = (i - j)^2."""
    observed = np.zeros((k, k))
    np.add.at(observed, (a, b), 1)
    expected = np.outer(observed.sum(1), observed.sum(0)) / len(a)
    weights = np.subtract.outer(np.arange(k), np.arange(k)) ** 2
    return float(1 - (weights * observed).sum() / (weights * expected).sum())


@pytest.mark.parametrize("backend", BACKENDS)
def test_label_noise_of_the_two_repeats(study, backend: str) -> None:
    """Each backend's noise.json: its pairwise figures are in range and are the per-frame
    table's, the one pair (r1, r2) over every frame both labelled, QWK by hand, Spearman by
    scipy."""
    work, _ = study
    labels = work / f"results/labels/evidence/{backend}"
    report = json.loads((labels / "noise.json").read_text())
    frames = pd.read_parquet(labels / "noise.parquet")
    k = 5  # labels.classes of configs/evidence.yaml
    for head, component in HEADS.items():
        pairwise = report["all"]["pairwise"][component]
        for name, (low, high) in {"qwk": (-1, 1), "spearman": (-1, 1), "agreement": (0, 1)}.items():
            figure = pairwise[name]
            assert low <= figure["min"] <= figure["mean"] <= figure["max"] <= high, (name, figure)
            assert [pair[:2] for pair in figure["pairs"]] == [[1, 2]]
        both = frames[f"{component}_r1"].notna() & frames[f"{component}_r2"].notna()
        assert both.sum() >= 40  # most of the 2 x 29 label pairs
        c1, c2 = (frames.loc[both, f"class_{head}_r{r}"].to_numpy(np.int64) for r in (1, 2))
        v1, v2 = (frames.loc[both, f"{component}_r{r}"].to_numpy() for r in (1, 2))
        assert pairwise["qwk"]["mean"] == pytest.approx(_qwk(c1, c2, k), abs=1e-12)
        assert pairwise["agreement"]["mean"] == pytest.approx(np.mean(c1 == c2), abs=1e-12)
        rho = stats.spearmanr(v1, v2).statistic
        assert pairwise["spearman"]["mean"] == pytest.approx(rho, abs=1e-12)


def _finished_runs(work: Path):
    """The study's FINISHED configuration runs, read through MLflow's own client."""
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{work / 'results/mlflow/mlflow.db'}")
    experiment = client.get_experiment_by_name("evidence")
    runs = client.search_runs([experiment.experiment_id], "tags.`slamperf.kind` = 'config'")
    assert {r.info.status for r in runs} == {"FINISHED"}
    return runs


def test_one_finished_run_per_fold_and_seed_with_held_out_scores(study) -> None:
    """Folds 0 and 1 × seed 0, each evaluated on its held-out sequence (val of a loso fold)
    with the CNN's and every baseline's scores; the majority baseline predicts one class, so
    its QWK is 0; the label noise is logged with the label set."""
    work, _ = study
    runs = _finished_runs(work)
    assert sorted((r.data.params["train.fold"], r.data.params["train.seed"]) for r in runs) == [
        ("0", "0"), ("1", "0")]  # fmt: skip
    report = json.loads((work / "results/labels/evidence/orbslam3/noise.json").read_text())
    for run in runs:
        metrics = run.data.metrics
        assert run.data.tags["slamperf.evaluated_split"] == "val"
        assert run.data.tags["slamperf.split"] == "loso"
        for head, component in HEADS.items():
            for model in ("", *(f"baseline.{b}." for b in BASELINES)):
                assert -1 <= metrics[f"eval.{model}val.{head}.kappa"] <= 1
                assert 0 <= metrics[f"eval.{model}val.{head}.accuracy"] <= 1
            assert metrics[f"eval.baseline.majority.val.{head}.kappa"] == 0
            noise = report["all"]["pairwise"][component]["qwk"]["mean"]
            assert metrics[f"noise.{head}.qwk"] == pytest.approx(noise, abs=1e-12)


def _md_rows(table: str) -> dict[tuple[str, str], list[str]]:
    """evidence.md's rows as (model, head) -> the cells after them."""
    rows = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| ") and len(cells) == 7:
            rows[(cells[0], cells[1])] = cells[2:]
    return rows


def test_evidence_figure_and_table_from_the_store(study) -> None:
    """evidence.png/.pdf are written; the table's CNN mean QWK is the mean of the runs'
    held-out ``eval.val.{head}.kappa`` read independently through MLflow's client, every
    baseline has a row, and each backend's ceiling is its noise.json's pairwise QWK mean."""
    work, _ = study
    figures = work / "results/figures/evidence"
    assert (figures / "evidence.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (figures / "evidence.pdf").read_bytes()[:5] == b"%PDF-"
    runs = _finished_runs(work)
    summary = pd.read_csv(figures / "evidence.csv")
    rows = _md_rows((figures / "evidence.md").read_text())
    reports = {
        b: json.loads((work / f"results/labels/evidence/{b}/noise.json").read_text())
        for b in BACKENDS
    }
    for head, component in HEADS.items():
        logged = [r.data.metrics[f"eval.val.{head}.kappa"] for r in runs]
        cnn = summary[(summary["model"] == "cnn") & (summary["head"] == head)
                      & (summary["metric"] == "kappa")]  # fmt: skip
        assert len(cnn) == 1 and int(cnn["n"].iloc[0]) == len(runs) == 2
        assert float(cnn["mean"].iloc[0]) == pytest.approx(np.mean(logged), abs=1e-9)
        assert rows[("cnn", head)][0] == "2"
        assert rows[("cnn", head)][1].startswith(f"{np.mean(logged):.3f} [")
        for baseline in BASELINES:
            assert rows[(baseline, head)][0] == "2"
        # the trained labels' ceiling, then KISS-ICP's, a label set no point trains on
        ceilings = {b: r["all"]["pairwise"][component]["qwk"]["mean"] for b, r in reports.items()}
        assert rows[("label-noise ceiling", head)][1] == f"{ceilings['orbslam3']:.3f}"
        other = rows[("label-noise ceiling, kiss-icp labels", head)]
        assert other[1] == f"{ceilings['kiss-icp']:.3f}"
