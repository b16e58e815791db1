"""``slamperf grid submit`` against the real single-node SLURM cluster (marker ``slurm``).

The tasks here run a small script instead of training (training has its own tests): it
reads its manifest row by ``SLURM_ARRAY_TASK_ID`` and writes the row's result file, or
fails for the indices listed in ``FAIL_INDICES``. What is under test is the launcher:
one array job, accounting, failure reports, reruns, cancellation, MaxArraySize.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from slamperf.errors import WorkflowError
from slamperf.grid.expand import GridSpec, expand_grid
from slamperf.grid.manifest import read_manifest, write_manifest
from slamperf.grid.slurm import array_states, max_array_size
from slamperf.grid.submit import SubmitOptions, submit_grid

pytestmark = pytest.mark.slurm

TASK = r"""#!/bin/bash
#SBATCH --requeue
set -euo pipefail
exec "$SLAMPERF_PYTHON" - <<'PY'
import json, os, sys, time
from slamperf.atomic import write_text
from slamperf.grid.manifest import read_manifest
index = int(os.environ["SLURM_ARRAY_TASK_ID"])
row = read_manifest(os.environ["SLAMPERF_MANIFEST"]).row(index)
print(f"task {index} row {row.id}", flush=True)
time.sleep(float(os.environ.get("TASK_SLEEP", "0")))
if str(index) in os.environ.get("FAIL_INDICES", "").split(","):
    print(f"task {index}: failing on purpose", file=sys.stderr)
    sys.exit(3)
write_text(row.result_path, json.dumps({"index": index, "job": os.environ["SLURM_JOB_ID"]}))
PY
"""


def _manifest(tmp_path: Path, n: int) -> Path:
    spec = GridSpec.from_dict({"product": {"study.seed": list(range(n))}})
    points = expand_grid(spec, {"study": {"name": "slurmtest"}})
    return write_manifest(points, tmp_path / "grid" / "manifest.csv", tmp_path / "runs")


def _options(tmp_path: Path, **kw) -> SubmitOptions:
    template = tmp_path / "task.sbatch"
    template.write_text(TASK)
    partition = os.environ.get("SLURM_PARTITION", "debug")
    return SubmitOptions(
        template=template,
        log_dir=tmp_path / "logs",
        max_parallel=2,
        job_name=f"gridtest-{tmp_path.name[-12:]}",
        sbatch_args=(
            f"--partition={partition}",
            "--mem=300M",
            "--cpus-per-task=1",
            f"--chdir={tmp_path}",
            "--time=5",
        ),  # fmt: skip
        poll_seconds=1.0,
        **kw,
    )


def test_one_array_failure_kept_named_and_rerun_submits_only_it(tmp_path, monkeypatch) -> None:
    manifest = _manifest(tmp_path, 4)
    options = _options(tmp_path)
    monkeypatch.setenv("FAIL_INDICES", "2")
    with pytest.raises(WorkflowError) as err:
        submit_grid(manifest, options)
    message = str(err.value)
    rows = read_manifest(manifest).rows
    assert "1 of 4 task(s)" in message
    assert f"index 2 id {rows[2].id}" in message and "FAILED (exit 3:0)" in message
    job_id = message.split("array job ")[1].split()[0]
    log = tmp_path / "logs" / f"{job_id}_2.out"
    assert f"log: {log}" in message
    assert "failing on purpose" in log.read_text()
    # one array job with four tasks in accounting, others' results kept
    states = array_states(job_id)
    assert sorted(states) == [0, 1, 2, 3]
    assert {i: s.state.value for i, s in states.items()} == {
        0: "COMPLETED", 1: "COMPLETED", 2: "FAILED", 3: "COMPLETED"}  # fmt: skip
    sacct = subprocess.run(["sacct", "-X", "-n", "-P", "-j", job_id, "-o", "JobID"],
                           capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    assert sorted(sacct) == [f"{job_id}_{i}" for i in range(4)]
    for i in (0, 1, 3):
        assert json.loads(rows[i].result_path.read_text())["index"] == i
    assert not rows[2].result_path.exists()

    monkeypatch.delenv("FAIL_INDICES")
    report = submit_grid(manifest, options)
    assert report.submitted == [2]
    assert report.already_done == [0, 1, 3]
    assert report.job_id != job_id and not report.failed
    assert json.loads(rows[2].result_path.read_text())["index"] == 2
    assert sorted(array_states(report.job_id)) == [2]
    # nothing left: a third call submits nothing
    again = submit_grid(manifest, options)
    assert again.job_id is None and again.submitted == []


def test_array_larger_than_max_array_size_refused_before_submission(tmp_path) -> None:
    limit = max_array_size()
    n = limit + 1
    folder = tmp_path / "big"
    folder.mkdir()
    frame = pd.DataFrame({"index": range(n), "id": [f"{i:016x}" for i in range(n)],
                          "hypothesis": "h", "config": "c.yaml",
                          "run_dir": [f"runs/{i}" for i in range(n)]})  # fmt: skip
    frame.to_csv(folder / "manifest.csv", index=False)
    options = _options(tmp_path)
    with pytest.raises(WorkflowError, match=rf"needs index {n - 1}.*MaxArraySize is {limit}"):
        submit_grid(folder / "manifest.csv", options)
    queued = subprocess.run(["squeue", "-h", "-n", options.job_name], capture_output=True,
                            text=True, check=True).stdout  # fmt: skip
    assert queued.strip() == ""


def test_sigterm_cancels_the_array_and_exits_nonzero(tmp_path) -> None:
    manifest = _manifest(tmp_path, 3)
    options = _options(tmp_path)
    cmd = [sys.executable, "-m", "slamperf", "grid", "submit", str(manifest),
           "--template", str(options.template), "--log-dir", str(options.log_dir),
           "--max-parallel", "1", "--job-name", options.job_name, "--poll-seconds", "1",
           *[f"--sbatch-arg={a}" for a in options.sbatch_args]]  # fmt: skip
    env = {**os.environ, "TASK_SLEEP": "120"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    job_id = None
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and job_id is None:
        out = subprocess.run(["squeue", "-h", "-n", options.job_name, "-t", "RUNNING",
                              "-o", "%F"], capture_output=True, text=True).stdout.split()  # fmt: skip
        job_id = out[0] if out else None
        time.sleep(0.5)
    assert job_id, "the array never started"
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert f"interrupted by SIGTERM; cancelled array job {job_id}" in stderr
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        states = array_states(job_id)
        if states and all(s.state.final for s in states.values()):
            break
        time.sleep(1)
    assert states and {s.state.value for s in states.values()} == {"CANCELLED"}
    assert read_manifest(manifest).missing() == list(read_manifest(manifest).rows)
