"""``slamperf grid submit`` against the real single-node SLURM cluster (marker ``slurm``).

The tasks here run a small script instead of training (training has its own tests): it
reads its manifest row (``SLURM_ARRAY_TASK_ID`` + ``SLAMPERF_INDEX_OFFSET``) and writes the
row's result file, or fails for the indices listed in ``FAIL_INDICES``. What is under test
is the launcher: one array job, accounting, failure reports, reruns, cancellation, and a grid
larger than MaxArraySize split into several arrays.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from slamperf.errors import WorkflowError
from slamperf.grid.expand import GridSpec, expand_grid
from slamperf.grid.manifest import read_manifest, write_manifest
from slamperf.grid.slurm import array_states
from slamperf.grid.submit import SubmitOptions, Tracking, submit_grid

pytestmark = pytest.mark.slurm

TASK = r"""#!/bin/bash
#SBATCH --requeue
set -euo pipefail
exec "$SLAMPERF_PYTHON" - <<'PY'
import json, os, sys, time
from slamperf.atomic import write_text
from slamperf.grid.manifest import read_manifest
from slamperf.grid.submit import array_task_row
index = array_task_row(os.environ)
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
    """The test's TASK as template, unless ``kw`` names one (or the package's, by default)."""
    if "template" not in kw:
        kw["template"] = tmp_path / "task.sbatch"
        kw["template"].write_text(TASK)
    elif kw["template"] is None:
        del kw["template"]
    partition = os.environ.get("SLURM_PARTITION", "debug")
    return SubmitOptions(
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


#: Stands in for python in the project's own array.sbatch (``$SLAMPERF_PYTHON -m slamperf
#: train --manifest M``): no interpreter start per task, so 50 tasks take seconds. The row is
#: the task id plus the chunk's offset, the contract the template's tasks rely on.
FAKE_PYTHON = r"""#!/bin/bash
set -euo pipefail
row=$((SLURM_ARRAY_TASK_ID + SLAMPERF_INDEX_OFFSET))
start=$(date +%s.%N)
sleep 0.3
run_dir=$(awk -F, -v r="$row" 'NR > 1 && $1 == r {print $5}' "$SLAMPERF_MANIFEST")
cd "$(dirname "$SLAMPERF_MANIFEST")"
mkdir -p "$run_dir"
echo "{\"row\": $row, \"job\": \"${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}\"}" >"$run_dir/result.json"
echo "$row ${SLURM_ARRAY_JOB_ID} ${SLURM_ARRAY_TASK_ID} $start $(date +%s.%N)" >>"$RAN_LOG"
"""


def test_grid_larger_than_max_array_size_runs_as_chained_arrays(tmp_path, monkeypatch) -> None:
    """50 points, MaxArraySize 11: 5 arrays (as 5,000 would be with 1,001), one parent run,
    every point run once, never more than --max-parallel tasks at once, reruns only what is
    missing; the template is the package's own, found from an unrelated working directory.

    The limit is given to the launcher (``SubmitOptions.max_array_size``), not set in the
    cluster: slurmctld 22.05 takes a lowered MaxArraySize on ``scontrol reconfigure`` but
    keeps the value of its first array submission afterwards (raising it back needs a
    restart), which would leave the shared cluster at 11. Accounting shows the task ids
    the arrays really had, all below 11.
    """
    manifest = _manifest(tmp_path, 50)
    rows = read_manifest(manifest).rows
    fake = tmp_path / "fake-python"
    fake.write_text(FAKE_PYTHON)
    fake.chmod(0o755)
    ran = tmp_path / "ran.log"
    monkeypatch.setenv("RAN_LOG", str(ran))
    monkeypatch.chdir(tmp_path)  # no slurm/ folder here
    # the package's own template; the cluster's limit as if it were 11
    options = _options(tmp_path, python=str(fake), template=None, max_array_size=11)
    tracking = Tracking(f"sqlite:///{tmp_path / 'mlflow.db'}", "bigtest")
    report = submit_grid(manifest, options, tracking)

    assert len(report.job_ids) == 5 and not report.failed
    lines = [line.split() for line in ran.read_text().splitlines()]
    assert sorted(int(f[0]) for f in lines) == list(range(50))  # every row once
    for row in rows:
        assert json.loads(row.result_path.read_text())["row"] == row.index
    # accounting: 5 arrays, task ids 0..10 only, 50 tasks in all
    sacct = subprocess.run(["sacct", "-X", "-n", "-P", "-j", report.job_id, "-o", "JobID,State"],
                           capture_output=True, text=True, check=True).stdout.split()  # fmt: skip
    tasks = [line.split("|")[0].split("_") for line in sacct]
    assert len(tasks) == 50 and {job for job, _ in tasks} == set(report.job_ids)
    assert {int(task) for _, task in tasks} == set(range(11))
    assert all(line.endswith("|COMPLETED") for line in sacct)
    # --max-parallel 2 across chunks: at most 2 intervals overlap at any moment
    events = sorted([(float(f[3]), 1) for f in lines] + [(float(f[4]), -1) for f in lines])
    running = peak = 0
    for _, step in events:
        running += step
        peak = max(peak, running)
    assert peak <= 2
    # one parent run for the launch
    from mlflow import MlflowClient

    client = MlflowClient(tracking_uri=tracking.uri)
    experiment = client.get_experiment_by_name("bigtest").experiment_id
    launches = client.search_runs([experiment], "tags.`slamperf.kind` = 'launch'")
    assert [r.info.run_id for r in launches] == [report.parent_run_id]

    # a rerun submits only the missing rows, under the same parent run
    for i in (5, 27, 49):
        rows[i].result_path.unlink()
    again = submit_grid(manifest, options, tracking)
    assert again.submitted == [5, 27, 49] and len(again.job_ids) == 3
    assert again.parent_run_id == report.parent_run_id
    assert sorted(int(line.split()[0]) for line in ran.read_text().splitlines()[50:]) == [5, 27, 49]
    assert len(client.search_runs([experiment], "tags.`slamperf.kind` = 'launch'")) == 1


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
