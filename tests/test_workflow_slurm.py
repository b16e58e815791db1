"""The shortened demo DAG end to end on the real SLURM cluster, and interruption recovery.

``snakemake --profile slurm`` (the project's profile, partition and sizes given on the
command line) runs every non-local rule as a SLURM job; the training grid is one array
job submitted by ``slamperf grid submit``. Slow on a shared 2-core machine: marked slow.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _config(tmp_path: Path, executor: str) -> Path:
    config = {
        "study": {"name": f"e2e{executor}", "seed": 0},
        "data": {"sequences": ["00", "01"], "synth": {"frames": 16}},
        "slam": {"backends": ["kiss-icp"], "runtime": "native", "timeout_s": 300},
        "labels": {"split": {"kind": "random", "val_fraction": 0.25}},
        "train": {
            "epochs": 1, "batch_size": 4, "device": "cpu", "threads": 1, "baselines": False,
            "model": {"pretrained": False, "input_size": [64, 192]},
            "freeze": {"schedule": "+conv5"},
        },
        "grid": {
            "executor": executor,
            "max_parallel": 2, "poll_seconds": 2,
            "hypotheses": [{"name": "final", "product": {"train.loss.kind": ["ce", "emd2"]},
                            "tags": {"experiment_group": "exp3"}}],
        },
        "resources": {"default": {"mem_mb": 1000, "runtime": 15, "cpus_per_task": 1},
                      "train": {"mem_mb": 2500, "runtime": 20}},
    }  # fmt: skip
    path = tmp_path / "study.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def _env() -> dict[str, str]:
    return {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}", "MLFLOW_DISABLE_TELEMETRY": "true"}


def _slurm_cmd(tmp_path: Path, config: Path) -> list[str]:
    partition = os.environ.get("SLURM_PARTITION", "debug")
    return [str(BIN / "snakemake"), "-s", str(REPO / "Snakefile"), "-d", str(tmp_path),
            "--profile", str(REPO / "slurm"), "--configfile", str(config), "--jobs", "2",
            "--default-resources", f"slurm_partition={partition}", "mem_mb=1000", "runtime=15",
            "cpus_per_task=1"]  # fmt: skip


def _run_through_slurm(tmp_path_factory, executor: str) -> Path:
    """The shortened demo DAG with ``grid.executor`` run through the SLURM profile."""
    tmp_path = tmp_path_factory.mktemp(f"slurm-demo-{executor}")
    cmd = _slurm_cmd(tmp_path, _config(tmp_path, executor))
    done = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=3000)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    return tmp_path


@pytest.fixture(scope="module")
def slurm_demo(tmp_path_factory) -> Path:
    """The shortened demo DAG run once through the SLURM profile; its working directory.

    The grid is one array job (``grid.executor: array``)."""
    return _run_through_slurm(tmp_path_factory, "array")


@pytest.fixture(scope="module")
def slurm_demo_jobs(tmp_path_factory) -> Path:
    """The same DAG with one SLURM ``train`` job per grid point (``grid.executor: jobs``)."""
    return _run_through_slurm(tmp_path_factory, "jobs")


@pytest.mark.slurm
def test_short_demo_through_the_slurm_profile(slurm_demo: Path) -> None:
    tmp_path = slurm_demo
    summary = (tmp_path / "results/summary/e2earray.txt").read_text()
    assert "MLflow store: sqlite:///" in summary and "fig5.png" in summary
    # every non-local rule ran as a SLURM job (synth, 2 x slam, label, split, cache, one
    # evaluate per grid point, figures), its log kept per rule by the profile; all of one
    # snakemake run, all COMPLETED in sacct
    logs = tmp_path / "results/logs/slurm"
    by_rule = {d.name: sorted(p.stem for p in d.rglob("*.log")) for d in logs.iterdir()}
    assert {k: len(v) for k, v in by_rule.items()} == {
        "rule_synth": 1, "rule_slam": 2, "rule_label": 1, "rule_split": 1, "rule_cache": 1,
        "rule_evaluate": 2, "rule_figures": 1}  # fmt: skip
    jobs = [j for ids in by_rule.values() for j in ids]
    states = _sacct(*jobs)
    assert sorted(states) == sorted(jobs), states
    assert {state for _, state in states.values()} == {"COMPLETED"}
    assert len({name for name, _ in states.values()}) == 1
    # the grid: ONE array job with two tasks, both completed
    array = json.loads((tmp_path / "results/grid/e2earray/done.json").read_text())["job_id"]
    tasks = _sacct(array)
    assert sorted(tasks) == [f"{array}_0", f"{array}_1"], tasks
    assert {state for _, state in tasks.values()} == {"COMPLETED"}
    assert {name for name, _ in tasks.values()} == {"e2earray-grid"}


@pytest.mark.slurm
def test_evaluations_land_in_the_training_runs(slurm_demo: Path) -> None:
    """Each point: trained from the cache, evaluated on val, numbers in its own MLflow run."""
    from mlflow import MlflowClient

    from slamperf.grid.manifest import read_manifest

    rows = read_manifest(slurm_demo / "results/grid/e2earray/manifest.csv").rows
    assert {r.load_config()["train"]["cache"] for r in rows} == {
        "results/cache/e2earray/kiss-icp/64x192"}  # fmt: skip
    client = MlflowClient(f"sqlite:///{slurm_demo}/results/mlflow/mlflow.db")
    exp = client.get_experiment_by_name("e2earray").experiment_id
    for row in rows:
        record = json.loads(
            (slurm_demo / f"results/eval/e2earray/{row.id}/evaluation.json").read_text()
        )
        result = json.loads(row.result_path.read_text())
        assert record["split"] == "val" and record["baselines_from"] == "computed"
        assert record["val.t.kappa"] == pytest.approx(result["val.t.kappa"], abs=1e-6)
        (run,) = client.search_runs([exp], f"tags.`slamperf.config_hash` = '{row.id}'")
        assert run.info.status == "FINISHED"
        assert run.data.metrics["eval.val.r.macro_f1"] == pytest.approx(record["val.r.macro_f1"])
        assert "eval.baseline.majority.val.t.accuracy" in run.data.metrics


@pytest.mark.slurm
@pytest.mark.parametrize("executor", ["array", "jobs"])
def test_every_point_is_a_child_of_its_launch(executor: str, request) -> None:
    """In the store after the run: one launch run, FINISHED; every point's run its child."""
    from mlflow import MlflowClient

    from slamperf.grid.manifest import read_manifest

    workdir = request.getfixturevalue("slurm_demo" if executor == "array" else "slurm_demo_jobs")
    study = f"e2e{executor}"
    rows = read_manifest(workdir / f"results/grid/{study}/manifest.csv").rows
    assert len(rows) == 2
    client = MlflowClient(f"sqlite:///{workdir}/results/mlflow/mlflow.db")
    exp = client.get_experiment_by_name(study).experiment_id
    by_kind: dict[str | None, list] = {}
    for run in client.search_runs([exp], max_results=1000):
        by_kind.setdefault(run.data.tags.get("slamperf.kind"), []).append(run)
    assert sorted(by_kind, key=str) == ["config", "launch"], {k: len(v) for k, v in by_kind.items()}
    (launch,) = by_kind["launch"]
    assert launch.info.status == "FINISHED"  # closed once every point was done
    points = by_kind["config"]
    assert sorted(r.data.tags["slamperf.config_hash"] for r in points) == sorted(
        r.id for r in rows
    )  # one run per point, none twice
    assert {r.data.tags.get("mlflow.parentRunId") for r in points} == {launch.info.run_id}
    assert {r.info.status for r in points} == {"FINISHED"}


@pytest.mark.slurm
def test_report_embeds_every_figure(slurm_demo: Path) -> None:
    """``snakemake --report`` after the run: one HTML file holding every figure the rules mark."""
    import base64

    config = slurm_demo / "study.yaml"
    report = slurm_demo / "report.html"
    cmd = [str(BIN / "snakemake"), "-s", str(REPO / "Snakefile"), "-d", str(slurm_demo),
           "--configfile", str(config), "--report", str(report)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    html = report.read_text()
    results = slurm_demo / "results"
    figures = [*sorted((results / "figures/e2earray").glob("*.png")),
               *sorted((results / "labels/e2earray").glob("*/plots/*.png")),
               *sorted((results / "eval/e2earray").glob("*/confusion.png"))]  # fmt: skip
    names = {p.name for p in figures}
    assert {"fig3.png", "fig4.png", "fig5.png", "fig6.png", "confusion.png"} <= names
    assert len(figures) >= 8
    for path in figures:
        # embedded as data: the report is one self-contained file
        assert base64.b64encode(path.read_bytes()).decode() in html, path
    for caption in ("rebuilt by ``slamperf figures``", "quantile classes", "held-out split"):
        assert caption.split("``")[0] in html
    # the compact results table (results.html) is in it too, embedded like the figures,
    # one row per configuration with its final val QWK as the store has it
    from mlflow import MlflowClient

    table = results / "figures/e2earray/results.html"
    assert base64.b64encode(table.read_bytes()).decode() in html
    page = table.read_text()
    assert "<th>val t QWK</th>" in page and "<th>val r QWK</th>" in page
    client = MlflowClient(f"sqlite:///{results}/mlflow/mlflow.db")
    exp = client.get_experiment_by_name("e2earray").experiment_id
    points = client.search_runs([exp], "tags.`slamperf.kind` = 'config'")
    assert len(points) == 2
    for run in points:
        row = re.search(rf"<tr><td>{re.escape(run.info.run_name)}</td>.*?</tr>", page)
        assert row, run.info.run_name
        kappa = f"{run.data.metrics['val.t.kappa']:.3f}"
        assert re.search(rf">(<b>)?{re.escape(kappa)}(</b>)?<", row.group(0)), (kappa, row)


def _sacct(*jobs: str) -> dict[str, tuple[str, str]]:
    """JobID → (JobName, State) in accounting."""
    out = subprocess.run(
        ["sacct", "-X", "-n", "-P", "-j", ",".join(jobs), "-o", "JobID,JobName,State"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    rows = [line.split("|") for line in out.splitlines()]
    return {r[0]: (r[1], r[2].split()[0]) for r in rows}


def _finished_slam(log: str) -> list[str]:
    """Outputs of the slam jobs snakemake reported finished (so recorded as complete)."""
    outputs = dict(
        re.findall(
            r"rule slam:\n(?:    .*\n)*?    output: (\S+)\n(?:    .*\n)*?    jobid: (\d+)", log
        )
    )
    by_job = {job: out for out, job in outputs.items()}
    return [by_job[j] for j in re.findall(r"Finished jobid: (\d+) \(Rule: slam\)", log)]


def test_interrupted_run_resumes_without_redoing_finished_slam(tmp_path: Path) -> None:
    config = _config(tmp_path, "jobs")
    cmd = [str(BIN / "snakemake"), "-s", str(REPO / "Snakefile"), "-d", str(tmp_path),
           "--configfile", str(config), "--cores", "1"]  # fmt: skip
    log = tmp_path / "first.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([*cmd, "--until", "label"], env=_env(), stdout=fh, stderr=fh,
                                start_new_session=True)  # fmt: skip
        deadline = time.monotonic() + 900
        while time.monotonic() < deadline and not _finished_slam(log.read_text()):
            assert proc.poll() is None, log.read_text()[-3000:]
            time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=120)
    finished = _finished_slam(log.read_text())
    assert finished, "no SLAM run finished before the interruption"
    stamps = {out: (tmp_path / out / "run.json").stat().st_mtime_ns for out in finished}
    dry = subprocess.run([*cmd, "-n", "--rerun-incomplete"], capture_output=True, text=True,
                         env=_env())  # fmt: skip
    assert dry.returncode == 0, dry.stderr
    for out in finished:
        assert f"output: {out}\n" not in dry.stdout
    again = subprocess.run([*cmd, "--rerun-incomplete", "--until", "label"], capture_output=True,
                           text=True, env=_env(), timeout=1800)  # fmt: skip
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert {out: (tmp_path / out / "run.json").stat().st_mtime_ns for out in finished} == stamps
    assert (tmp_path / "results/labels/e2ejobs/kiss-icp/table.parquet").is_file()
    for out in finished:
        assert f"output: {out}\n" not in again.stdout + again.stderr
