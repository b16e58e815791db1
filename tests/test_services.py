"""The real services from tests/services/start.sh do what later stages rely on.

SLURM: batch and array jobs run and accounting (``sacct``) reports their final states
with ``<job>_<task>`` ids, as on the Alliance clusters. Containers: podman's Docker API,
driven through the ``docker`` SDK, runs the local base image with a read-only and a
writable bind mount and no network. PostgreSQL: the MLflow test database takes queries.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from pathlib import Path

import pytest

SACCT_WAIT_S = 60


def _sbatch(tmp_path: Path, *args: str) -> str:
    """Submit and return the job id; callers wait through accounting (:func:`_sacct_states`)."""
    partition = os.environ.get("SLURM_PARTITION", "")
    cmd = ["sbatch", "--parsable", f"--chdir={tmp_path}", "--time=2", "--mem=100M"]
    if partition:
        cmd.append(f"--partition={partition}")
    done = subprocess.run(cmd + list(args), capture_output=True, text=True, timeout=60)
    job_id = done.stdout.strip().split(";")[0]
    assert job_id.isdigit(), f"sbatch printed {done.stdout!r}, stderr {done.stderr!r}"
    return job_id


def _sacct_states(job_id: str, expected: dict[str, tuple[str, str]]) -> dict[str, tuple[str, str]]:
    """JobID -> (State, ExitCode) from accounting, once it shows ``expected`` or time is up.

    slurmctld hands a job's start and end to slurmdbd as separate messages, so a read between
    them can show a final state without the exit code yet: poll until the record matches and
    return the last read otherwise, for the caller's assertion to show.
    """
    deadline = time.monotonic() + SACCT_WAIT_S
    while True:
        out = subprocess.run(
            ["sacct", "-j", job_id, "-X", "-n", "-P", "-o", "JobID,State,ExitCode"],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout
        rows = {}
        for line in out.splitlines():
            jid, state, code = line.split("|")
            rows[jid] = (state.split()[0], code)
        if rows == expected or time.monotonic() > deadline:
            return rows
        time.sleep(0.5)


@pytest.mark.slurm
def test_batch_job_is_accounted_completed(tmp_path: Path) -> None:
    job_id = _sbatch(tmp_path, "--output=job.out", "--wrap", "echo ran $SLURM_JOB_ID")
    expected = {job_id: ("COMPLETED", "0:0")}
    assert _sacct_states(job_id, expected) == expected
    assert (tmp_path / "job.out").read_text().split() == ["ran", job_id]


def _controller_log(job_id: str) -> list[str]:
    """slurmctld's log lines about one job (where a job that ended oddly says why)."""
    out = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True,
                         check=True, timeout=60).stdout  # fmt: skip
    (path,) = [line.split("=", 1)[1].strip() for line in out.splitlines()
               if line.startswith("SlurmctldLogFile")]  # fmt: skip
    pattern = re.compile(rf"JobId={job_id}\b")
    return [line for line in Path(path).read_text().splitlines() if pattern.search(line)]


@pytest.mark.slurm
def test_failed_job_is_accounted_failed_with_its_exit_code(tmp_path: Path) -> None:
    """Accounting carries the script's own exit code.

    One CI run read FAILED 0:0 once; its cause was not kept. Besides waiting out a read
    between slurmdbd's messages (:func:`_sacct_states`): a job whose script slurmctld never saw
    exit (no ``WEXITSTATUS`` in its log) says nothing about accounting, so that case is
    submitted once more with the controller's lines printed; a script that did exit 3 and is
    accounted otherwise fails here with those lines.
    """
    for attempt in (1, 2):
        job_id = _sbatch(tmp_path, f"--output=job{attempt}.out", "--wrap", "exit 3")
        expected = {job_id: ("FAILED", "3:0")}
        states = _sacct_states(job_id, expected)
        if states == expected:
            return
        lines = _controller_log(job_id)
        ran = any("WEXITSTATUS" in line for line in lines)
        assert not ran and attempt == 1, f"sacct {states}; slurmctld: {lines}"
        print(f"job {job_id}: sacct {states} and its script never ran: {lines}")


@pytest.mark.slurm
def test_array_job_tasks_are_accounted_with_task_ids(tmp_path: Path) -> None:
    job_id = _sbatch(
        tmp_path, "--array=0-2", "--output=task_%a.out", "--wrap", "echo $SLURM_ARRAY_TASK_ID"
    )
    expected = {f"{job_id}_{task}": ("COMPLETED", "0:0") for task in range(3)}
    assert _sacct_states(job_id, expected) == expected
    for task in range(3):
        assert (tmp_path / f"task_{task}.out").read_text().strip() == str(task)


@pytest.mark.containers
def test_container_runs_base_image_with_mounts_and_no_network(tmp_path: Path) -> None:
    import docker

    inputs, outputs = tmp_path / "in", tmp_path / "out"
    inputs.mkdir()
    outputs.mkdir()
    (inputs / "message.txt").write_text("hello slamperf\n")
    script = (
        "tr a-z A-Z < /in/message.txt > /out/upper.txt; "
        "if touch /in/forbidden 2>/dev/null; then echo rw; else echo ro; fi > /out/in_mode.txt; "
        "ls /sys/class/net > /out/net.txt; "
        "exit 7"
    )
    client = docker.DockerClient(base_url=os.environ["DOCKER_HOST"])
    container = client.containers.run(
        os.environ.get("SLAMPERF_BASE_IMAGE", "localhost/slamperf-base:bookworm"),
        ["sh", "-c", script],
        volumes={
            str(inputs): {"bind": "/in", "mode": "ro"},
            str(outputs): {"bind": "/out", "mode": "rw"},
        },
        network_mode="none",
        detach=True,
    )
    try:
        result = container.wait(timeout=60)
        container.reload()
        network_mode = container.attrs["HostConfig"]["NetworkMode"]
    finally:
        container.remove(force=True)
        client.close()

    assert result["StatusCode"] == 7
    assert (outputs / "upper.txt").read_text() == "HELLO SLAMPERF\n"
    assert (outputs / "in_mode.txt").read_text().strip() == "ro"
    assert not (inputs / "forbidden").exists()
    assert (outputs / "net.txt").read_text().split() == ["lo"]
    assert network_mode == "none"


@pytest.mark.postgres
def test_postgres_answers_queries_in_the_mlflow_test_database() -> None:
    import psycopg

    uri = os.environ["SLAMPERF_TEST_POSTGRES_URI"].replace("postgresql+psycopg://", "postgresql://")
    with psycopg.connect(uri, connect_timeout=10) as conn:
        database, user = conn.execute("SELECT current_database(), current_user").fetchone()
        conn.execute("CREATE TEMPORARY TABLE t (x integer)")
        conn.execute("INSERT INTO t SELECT generate_series(1, 100)")
        (total,) = conn.execute("SELECT sum(x) FROM t").fetchone()
    assert (database, user) == ("mlflow_test", "slamperf")
    assert total == 5050
