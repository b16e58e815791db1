"""A real training grid through SLURM: SIGTERM mid-training → requeue → same MLflow run.

The task is the project's own ``slamperf/grid/array.sbatch`` running ``slamperf train --manifest``
(training from slamperf.train, logging through slamperf.tracking), on a tiny label table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from train_tables import make_table, tiny_config

from slamperf.grid.expand import GridSpec, expand_grid
from slamperf.grid.manifest import read_manifest, write_manifest

pytestmark = [pytest.mark.slurm, pytest.mark.slow]


def _sacct_attempts(job_id: str, index: int) -> list[str]:
    out = subprocess.run(
        ["sacct", "-X", "-D", "-n", "-P", "-j", f"{job_id}_{index}", "-o", "JobID,State"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return [line.split("|")[1].split()[0] for line in out.split()]


def test_sigterm_requeues_and_resumes_into_the_same_mlflow_run(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data", splits={"train": 24, "val": 8})
    train = tiny_config(table, epochs=5)
    spec = GridSpec.from_dict(
        {"hypotheses": [{"name": "final", "tags": {"experiment_group": "exp3"}}]}
    )
    points = expand_grid(spec, {"study": {"name": "faulttest"}, "train": train})
    manifest = write_manifest(points, tmp_path / "grid" / "manifest.csv", tmp_path / "runs")
    row = read_manifest(manifest).rows[0]
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    partition = os.environ.get("SLURM_PARTITION", "debug")
    cmd = [sys.executable, "-m", "slamperf", "grid", "submit", str(manifest),
           "--log-dir", str(tmp_path / "logs"),
           "--job-name", f"fault-{tmp_path.name[-10:]}", "--poll-seconds", "1",
           "--tracking-uri", uri, "--experiment", "faulttest", "--partition", partition,
           "--mem", "3G", "--cpus-per-task", "1", "--time", "20",
           f"--sbatch-arg=--chdir={tmp_path}", "--summary", str(tmp_path / "done.json")]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait for the first epoch's checkpoint, then signal the running task as SLURM would
    deadline = time.monotonic() + 300
    history = row.run_dir / "history.jsonl"
    while time.monotonic() < deadline and not history.exists():
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.5)
    assert history.exists(), "training never finished its first epoch"
    squeue = subprocess.run(["squeue", "-h", "-n", f"fault-{tmp_path.name[-10:]}", "-o", "%F"],
                            capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    job_id = squeue[0]
    subprocess.run(["scancel", "--batch", "--signal=TERM", f"{job_id}_0"], check=True)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, out + err
    log = (tmp_path / "logs" / f"{job_id}_0.out").read_text()
    assert "restart 0" in log and "restart 1" in log, log
    assert "interrupted after checkpoint; requeueing" in log
    assert _sacct_attempts(job_id, 0)[-1] == "COMPLETED"
    result = json.loads(row.result_path.read_text())
    assert result["epochs"] == 5
    epochs = [json.loads(line)["epoch"] for line in history.read_text().splitlines()]
    assert epochs == sorted(set(epochs)) and len(epochs) == 5

    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name("faulttest")
    runs = client.search_runs([experiment.experiment_id],
                              filter_string=f"tags.`slamperf.config_hash` = '{row.id}'")  # fmt: skip
    assert len(runs) == 1, [r.info.run_id for r in runs]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.tags["slamperf.experiment_group"] == "exp3"
    assert run.data.tags["mlflow.parentRunId"]
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "val.loss")]
    assert sorted(steps) == sorted(set(steps)) and len(steps) == 5
