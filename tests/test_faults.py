"""Faults a long run meets, each one real (docs/design.md, "Faults survived").

- the process SIGKILLed mid-epoch (no handler runs): the last checkpoint survives; the epoch
  in progress is redone on ``--resume`` with no epoch recorded twice;
- the MLflow tracking server (PostgreSQL backend) SIGKILLed and restarted while a grid
  point's training logs to it: briefly (the client's retries outlast it) and for longer than
  the client retries (the task fails in one line; its rerun resumes): every metric at every
  epoch, and every epoch's matrices, in the one run, once;
- the node's ``slurmd`` SIGKILLed under a running array and started again: every task
  completes, every point tracked once;
- the whole node lost (slurmd, slurmstepd, the tasks) for longer than ``SlurmdTimeout``:
  the tasks are requeued and resume from their checkpoints into the same runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Collection, Iterator
from pathlib import Path

import psutil
import pytest
import yaml
from test_tracking_concurrency import postgres_schema_uri  # noqa: F401  (a fixture)
from train_tables import make_table, tiny_config

from slamperf.cli import main
from slamperf.grid.expand import GridSpec, expand_grid
from slamperf.grid.manifest import ManifestRow, read_manifest, write_manifest
from slamperf.tracking.serve import ServerSpec, command, free_port, wait_healthy
from slamperf.tracking.store import init_store, migrate


def test_sigkill_mid_epoch_resumes_from_the_last_checkpoint(tmp_path: Path) -> None:
    table = make_table(tmp_path / "data", {"train": 32, "val": 8})
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"train": tiny_config(table, epochs=4)}))
    run = tmp_path / "run"
    history = run / "history.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "slamperf.cli", "train", "--config", str(config), "--out", str(run)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    deadline = time.monotonic() + 300
    while not (history.exists() and history.read_text().count("\n") >= 1):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first epoch did not finish in time"
        time.sleep(0.02)
    time.sleep(0.3)  # into the next epoch
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    done_before = [json.loads(line)["epoch"] for line in history.read_text().splitlines()]
    assert done_before and not (run / "result.json").exists()
    assert (run / "checkpoint.pt").is_file()
    assert main(["train", "--config", str(config), "--out", str(run), "--resume"]) == 0
    epochs = [json.loads(line)["epoch"] for line in history.read_text().splitlines()]
    assert epochs == [0, 1, 2, 3]  # each once: the killed epoch redone, none duplicated
    assert json.loads((run / "result.json").read_text())


class _Server:
    """``mlflow server`` on a fixed port that the test can SIGKILL and start again."""

    def __init__(self, spec: ServerSpec, log: Path) -> None:
        self.spec, self.log, self.proc = spec, log, None
        migrate(spec.backend_uri)

    def start(self) -> str:
        with self.log.open("ab") as sink:
            self.proc = subprocess.Popen(
                command(self.spec), stdout=sink, stderr=subprocess.STDOUT, start_new_session=True
            )
        wait_healthy(self.spec.url, 180, self.proc)
        return self.spec.url

    def kill(self) -> None:
        """SIGKILL the server and its workers: no handler, no clean shutdown."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=60)


@contextlib.contextmanager
def _killable_server(backend: str, tmp_path: Path) -> Iterator[_Server]:
    spec = ServerSpec(backend, tmp_path / "artifacts", port=free_port(), workers=1)
    server = _Server(spec, tmp_path / "server.log")
    server.start()
    try:
        yield server
    finally:
        server.kill()


def _grid_rows(tmp_path: Path, epochs: int) -> tuple[Path, list[ManifestRow]]:
    """Two grid points (two losses) of a tiny training, as ``grid expand`` writes them."""
    table = make_table(tmp_path / "data", {"train": 16, "val": 8})
    spec = GridSpec.from_dict(
        {"hypotheses": [{"name": "final", "product": {"train.loss.kind": ["ce", "emd2"]}}]}
    )
    study = {"study": {"name": "faults"}, "train": tiny_config(table, epochs=epochs)}
    points = expand_grid(spec, study)
    manifest = write_manifest(points, tmp_path / "grid" / "manifest.csv", tmp_path / "runs")
    return manifest, read_manifest(manifest).rows


def _train_task(manifest: Path, row: ManifestRow, env: dict[str, str]) -> subprocess.Popen:
    """``slamperf train --manifest`` for one row, as an array task or the train rule runs it."""
    argv = [sys.executable, "-m", "slamperf", "train", "--manifest", str(manifest),
            "--index", str(row.index)]  # fmt: skip
    return subprocess.Popen(
        argv, env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
    )  # fmt: skip


def _wait_for_epochs(row: ManifestRow, proc: subprocess.Popen, count: int) -> None:
    history = row.run_dir / "history.jsonl"
    deadline = time.monotonic() + 600
    while not (history.exists() and history.read_text().count("\n") >= count):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"epoch {count - 1} did not finish in time"
        time.sleep(0.05)


def _assert_logged_once(url: str, experiment_id: str, parent: str, row: ManifestRow) -> None:
    """One FINISHED run for the point; every epoch of history.jsonl in it once, nothing else."""
    from mlflow import MlflowClient

    client = MlflowClient(url)
    history = [json.loads(line) for line in (row.run_dir / "history.jsonl").read_text().split("\n")
               if line]  # fmt: skip
    epochs = [h["epoch"] for h in history]
    assert epochs == list(range(len(epochs))), epochs
    (run,) = client.search_runs([experiment_id], f"tags.`slamperf.config_hash` = '{row.id}'")
    assert run.info.status == "FINISHED"
    assert run.data.tags["mlflow.parentRunId"] == parent
    run_id = run.info.run_id
    for key in ("train.loss", "val.loss", "val.t.kappa", "val.r.mae"):
        logged = {m.step: m.value for m in client.get_metric_history(run_id, key)}
        assert len(client.get_metric_history(run_id, key)) == len(epochs), key  # none twice
        # the values training computed (history.jsonl), not just as many
        assert logged == pytest.approx({h["epoch"]: h[key] for h in history}), key
    files = {f.path for f in client.list_artifacts(run_id, "matrices")}
    assert files == {f"matrices/epoch_{e:04d}.json" for e in epochs} | {"matrices/final.json"}


@pytest.mark.slow
@pytest.mark.postgres
def test_tracking_server_killed_and_restarted_while_training_logs(
    tmp_path: Path,
    postgres_schema_uri: tuple[str, str, str],  # noqa: F811
) -> None:
    from slamperf.tracking.runs import start_launch_run

    backend, _, _ = postgres_schema_uri
    epochs = 3
    manifest, (brief, long) = _grid_rows(tmp_path, epochs)
    with _killable_server(backend, tmp_path) as server:
        url = server.spec.url
        info = init_store(url, "faults")
        parent = start_launch_run(url, info.experiment_id, {"grid": "faults"}).run_id
        env = {"SLAMPERF_MLFLOW_TRACKING_URI": url,
               "SLAMPERF_MLFLOW_EXPERIMENT_ID": info.experiment_id,
               "SLAMPERF_MLFLOW_PARENT_RUN_ID": parent}  # fmt: skip

        # 1. down for less than the client retries (MLflow's default, minutes): the task
        # waits in its retries, then carries on in the same process
        proc = _train_task(manifest, brief, env)
        _wait_for_epochs(brief, proc, 1)
        server.kill()
        time.sleep(2)
        server.start()
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err
        _assert_logged_once(url, info.experiment_id, parent, brief)

        # 2. down for longer than the client retries (none here): the task fails with one
        # line naming the server, and its rerun resumes from the checkpoint into the same run
        no_retries = {**env, "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0"}
        proc = _train_task(manifest, long, no_retries)
        _wait_for_epochs(long, proc, 1)
        server.kill()
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 2, err
        # the task's log lines (INFO), then the one line: no traceback
        assert "Traceback" not in err, err
        assert (
            err.strip()
            .splitlines()[-1]
            .startswith(f"slamperf train: error: tracking store {url}: ")
        ), err
        done = [json.loads(line)["epoch"] for line in
                (long.run_dir / "history.jsonl").read_text().splitlines()]  # fmt: skip
        assert done and len(done) < epochs and not long.result_path.exists()
        server.start()
        proc = _train_task(manifest, long, no_retries)
        _, err = proc.communicate(timeout=900)
        assert proc.returncode == 0, err
        _assert_logged_once(url, info.experiment_id, parent, long)


def _slurm_config() -> dict[str, str]:
    """``scontrol show config`` as key → value (where slurmd's pid file and config are)."""
    out = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True,
                         check=True, timeout=60).stdout  # fmt: skip
    pairs = (line.split("=", 1) for line in out.splitlines() if " = " in line)
    return {k.strip(): v.strip() for k, v in pairs}


def _alive(proc: psutil.Process) -> bool:
    """Running, not a zombie (a SIGKILLed daemon's parent may never reap it)."""
    try:
        return proc.is_running() and proc.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _slurmd(config: dict[str, str]) -> psutil.Process | None:
    """The node's running slurmd (its pid file names a live slurmd), else None."""
    try:
        proc = psutil.Process(int(Path(config["SlurmdPidFile"]).read_text().split()[0]))
        named = proc.name() == "slurmd"
    except (OSError, ValueError, IndexError, psutil.Error):
        return None
    return proc if named and _alive(proc) else None


def _start_slurmd(config: dict[str, str]) -> None:
    """Start the node's slurmd as tests/services/start.sh does (it daemonises)."""
    subprocess.run(["slurmd", "-f", config["SLURM_CONF"], "-N", "localhost"], check=True,
                   stdin=subprocess.DEVNULL, capture_output=True, timeout=120)  # fmt: skip


def _submit_grid(tmp_path: Path, manifest: Path, uri: str) -> subprocess.Popen:
    """``slamperf grid submit`` of the manifest, as a user runs it, polling every second."""
    cmd = [sys.executable, "-m", "slamperf", "grid", "submit", str(manifest),
           "--log-dir", str(tmp_path / "logs"),
           "--job-name", f"faults-{tmp_path.name[-10:]}", "--poll-seconds", "1",
           "--tracking-uri", uri,
           "--experiment", "faults", "--partition", os.environ.get("SLURM_PARTITION", "debug"),
           "--mem", "2G", "--cpus-per-task", "1", "--time", "20",
           f"--sbatch-arg=--chdir={tmp_path}", "--summary", str(tmp_path / "done.json")]  # fmt: skip
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _node_takes_jobs() -> bool:
    state = subprocess.run(["sinfo", "-h", "-N", "-n", "localhost", "-o", "%t"],
                           capture_output=True, text=True, timeout=60).stdout.strip()  # fmt: skip
    return state in {"idle", "mix", "alloc"}


def _sacct_tasks(job_id: str) -> dict[str, list[str]]:
    """Array task → the states of its attempts (``-D``: requeued attempts too), oldest first."""
    out = subprocess.run(
        ["sacct", "-X", "-D", "-n", "-P", "-j", job_id, "-o", "JobID,State"],
        capture_output=True, text=True, check=True, timeout=60,
    ).stdout  # fmt: skip
    tasks: dict[str, list[str]] = {}
    for line in out.splitlines():
        task, state = line.split("|")
        tasks.setdefault(task, []).append(state.split()[0])
    return tasks


@pytest.mark.slow
@pytest.mark.slurm
def test_slurmd_killed_during_an_array_task(tmp_path: Path) -> None:
    """SIGKILL of the node's slurmd while both array tasks train, then slurmd started again.

    The tasks run on under their slurmstepd and the new slurmd takes them up again; what
    must hold is the outcome: every task COMPLETED, every point's run FINISHED once, each
    epoch logged once. It takes the node's daemon away from every other job for a few
    seconds: nothing else should run on the cluster meanwhile.
    """
    from mlflow import MlflowClient

    from slamperf.tracking.store import sqlite_uri

    manifest, rows = _grid_rows(tmp_path, epochs=3)
    uri = sqlite_uri(tmp_path / "mlflow.db")
    proc = _submit_grid(tmp_path, manifest, uri)
    # both tasks running, one of them past its first epoch: kill slurmd under them
    deadline = time.monotonic() + 600
    while not any((r.run_dir / "history.jsonl").exists() for r in rows):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no task finished its first epoch"
        time.sleep(0.5)
    config = _slurm_config()
    slurmd = _slurmd(config)
    assert slurmd is not None, "slurmd is not running"
    slurmd.kill()
    time.sleep(5)
    _start_slurmd(config)
    while not _node_takes_jobs():
        assert time.monotonic() < deadline + 120, "the node did not come back"
        time.sleep(1)
    out, err = proc.communicate(timeout=1200)
    assert proc.returncode == 0, out + err
    job_id = json.loads((tmp_path / "done.json").read_text())["job_id"]
    tasks = _sacct_tasks(str(job_id))
    assert sorted(tasks) == [f"{job_id}_0", f"{job_id}_1"], tasks
    assert {states[-1] for states in tasks.values()} == {"COMPLETED"}, tasks
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name("faults").experiment_id
    (parent,) = client.search_runs([experiment], "tags.`slamperf.kind` = 'launch'")
    for row in rows:
        assert json.loads(row.result_path.read_text())["epochs"] == 3
        _assert_logged_once(uri, experiment, parent.info.run_id, row)


def _node_state() -> str:
    """The node's state as ``scontrol show node`` spells it (``IDLE``, ``DOWN+NOT_RESPONDING``)."""
    out = subprocess.run(["scontrol", "show", "node", "localhost"], capture_output=True,
                         text=True, timeout=60).stdout  # fmt: skip
    found = re.search(r"\bState=(\S+)", out)
    return found.group(1) if found else f"unknown ({out.strip() or 'no answer'})"


def _running_tasks(job_name: str) -> dict[str, str]:
    """Running array task (``JOB_i``) → its own job id, which names its ``slurmstepd``."""
    out = subprocess.run(["squeue", "-h", "-r", "-n", job_name, "-t", "RUNNING", "-o", "%i %A"],
                         capture_output=True, text=True, check=True, timeout=60).stdout  # fmt: skip
    return dict(line.split() for line in out.splitlines())


def _power_off_node(config: dict[str, str], job_ids: Collection[str]) -> int:
    """What a power cut does to the node: SIGKILL of slurmd, of the jobs' ``slurmstepd``
    (``slurmstepd: [<job id>.batch]``) and of every process under them, so nothing tells
    slurmctld anything; returns how many slurmstepd died.

    Only these jobs' processes: another job on the node is not this test's to kill.
    """
    slurmd = _slurmd(config)
    assert slurmd is not None, "slurmd is not running"
    victims, steps = [slurmd], 0
    for proc in psutil.process_iter(["cmdline"]):
        line = " ".join(proc.info["cmdline"] or ())
        if line.startswith("slurmstepd:") and any(f"[{job}." in line for job in job_ids):
            with contextlib.suppress(psutil.NoSuchProcess):
                victims += [proc, *proc.children(recursive=True)]
                steps += 1
    for proc in victims:  # slurmd first: it sees none of the rest go
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()
    deadline = time.monotonic() + 60
    while alive := [p.pid for p in victims if _alive(p)]:
        assert time.monotonic() < deadline, f"still alive after SIGKILL: {alive}"
        time.sleep(0.1)
    return steps


def _restore_node(config: dict[str, str]) -> None:
    """However a test ended: slurmd running and the node taking jobs (later tests need it).

    A node that came back DOWN or DRAINED although its slurmd answers is resumed by hand;
    ``ReturnToService=2`` makes that unneeded after a lost slurmd (seen), so it is the
    fallback, not the test's path.
    """
    if _slurmd(config) is None:
        _start_slurmd(config)
    deadline = time.monotonic() + 300
    while not _node_takes_jobs():
        state = _node_state()
        if ("DOWN" in state or "DRAIN" in state) and "NOT_RESPONDING" not in state:
            subprocess.run(["scontrol", "update", "NodeName=localhost", "State=RESUME"],
                           capture_output=True, timeout=60)  # fmt: skip
        assert time.monotonic() < deadline, f"node localhost is {state}, not back in service"
        time.sleep(2)


def _epochs_done(row: ManifestRow) -> int:
    history = row.run_dir / "history.jsonl"
    return history.read_text().count("\n") if history.exists() else 0


@pytest.mark.slow
@pytest.mark.slurm
def test_node_lost_for_longer_than_slurmd_timeout_during_an_array_task(tmp_path: Path) -> None:
    """The node lost under a 2-task array (slurmd, slurmstepd and the tasks SIGKILLed, as by a
    power cut) for longer than SlurmdTimeout, then slurmd started again.

    slurmctld marks the node DOWN and requeues both tasks (``array.sbatch``: ``--requeue``),
    accounting records the lost attempts as NODE_FAIL, and the node returns to service when
    its slurmd registers (``ReturnToService=2``). The requeued attempts must resume from their
    checkpoints (not from scratch) into the same MLflow runs, each epoch logged once, and
    ``grid submit`` must wait for them through the NODE_FAIL and exit 0. The node takes no
    job for about SlurmdTimeout + a ping and the requeue's start delay: nothing else should
    run on the cluster meanwhile.
    """
    from mlflow import MlflowClient

    from slamperf.tracking.store import sqlite_uri

    epochs = 4
    manifest, rows = _grid_rows(tmp_path, epochs)
    uri = sqlite_uri(tmp_path / "mlflow.db")
    config = _slurm_config()
    proc = _submit_grid(tmp_path, manifest, uri)
    try:
        # power off once every task has a checkpoint (one epoch done), or once one task is
        # half done (a slow sibling may still be in epoch 0: it then starts afresh)
        deadline = time.monotonic() + 600
        while not (all(_epochs_done(r) >= 1 for r in rows)
                   or any(_epochs_done(r) >= epochs // 2 for r in rows)):  # fmt: skip
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no task finished its first epoch in time"
            time.sleep(0.2)
        running = _running_tasks(f"faults-{tmp_path.name[-10:]}")
        assert _power_off_node(config, running.values()) == len(running) == 2, running
        lost_at = time.monotonic()
        done_before = {r.index: _epochs_done(r) for r in rows}
        assert any(0 < n < epochs for n in done_before.values()), done_before
        job_id = next(iter(running)).split("_")[0]
        client = MlflowClient(uri)
        experiment = client.get_experiment_by_name("faults").experiment_id
        run_ids = {r.index: run.info.run_id for r in rows for run in client.search_runs(
            [experiment], f"tags.`slamperf.config_hash` = '{r.id}'")}  # fmt: skip

        # slurmctld notices after SlurmdTimeout (+ up to a ping interval, + load): node DOWN,
        # each lost attempt NODE_FAIL and the task pending again; the launcher waits on
        deadline = time.monotonic() + 420
        while True:
            state, attempts = _node_state(), _sacct_tasks(job_id)
            if "DOWN" in state and all("NODE_FAIL" in attempts.get(t, ()) for t in running):
                break
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, f"node {state}, attempts {attempts}: no requeue"
            time.sleep(2)
        down_s = time.monotonic() - lost_at
        _start_slurmd(config)
        deadline = time.monotonic() + 180
        while not _node_takes_jobs():  # no scontrol needed: slurmd's registration is enough
            assert time.monotonic() < deadline, f"node {_node_state()} after slurmd restarted"
            time.sleep(1)
        out, err = proc.communicate(timeout=1200)
    finally:
        try:
            if proc.poll() is None:  # the launcher cancels its array on SIGTERM
                proc.terminate()
                proc.communicate(timeout=120)
        finally:
            _restore_node(config)
    assert proc.returncode == 0, out + err
    tasks = _sacct_tasks(job_id)
    assert sorted(tasks) == sorted(running), tasks
    for task, states in tasks.items():  # the lost attempt, then the one that completed
        assert states[0] == "NODE_FAIL" and states[-1] == "COMPLETED", (task, states, down_s)
    (parent,) = client.search_runs([experiment], "tags.`slamperf.kind` = 'launch'")
    for row in rows:
        assert json.loads(row.result_path.read_text())["epochs"] == epochs
        log = (tmp_path / "logs" / f"{job_id}_{row.index}.out").read_text()
        assert "restart 0" in log and "restart 1" in log, log
        resumed = [(Path(d), int(e)) for d, e in re.findall(r"resuming (\S+) at epoch (\d+)", log)]
        if done_before[row.index]:  # from its checkpoint, not from scratch (which logs no line)
            # the checkpoint is written just before history.jsonl: one epoch ahead at most
            (at,) = resumed
            assert at[0] == row.run_dir and 0 <= at[1] - done_before[row.index] <= 1, log
        _assert_logged_once(uri, experiment, parent.info.run_id, row)
        (run,) = client.search_runs([experiment], f"tags.`slamperf.config_hash` = '{row.id}'")
        if row.index in run_ids:  # the run of the lost attempt, continued by the requeued one
            assert run.info.run_id == run_ids[row.index]
        assert run.data.tags["slamperf.slurm_restart_count"] == "1", run.data.tags
