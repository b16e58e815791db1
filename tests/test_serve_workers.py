"""A tracking server's worker that cannot answer for a while is not killed by its supervisor.

``mlflow server`` runs uvicorn, whose supervisor pings each worker and kills one that does not
answer within ``--timeout-worker-healthcheck`` (5 s by default). On a loaded node a worker
starting up or busy with one long search misses that easily: the supervisor then killed and
replaced workers every few seconds for minutes, and a search of 108 runs took 486 s
(benchmarks/bench_scale.py ``--only large``). ``slamperf mlflow serve`` gives the workers
:data:`~slamperf.tracking.serve.WORKER_HEALTHCHECK_S`. Here a worker is stopped (SIGSTOP) for
8 s, longer than uvicorn's default: it must still be the same process afterwards, and the
server must answer.
"""

from __future__ import annotations

import contextlib
import re
import time
import urllib.request
from pathlib import Path

import psutil

from slamperf.tracking.serve import ServerSpec, running
from slamperf.tracking.store import sqlite_uri


def _workers(log: Path) -> list[int]:
    """Every worker process uvicorn has started so far, by the pid it logs for each.

    Not the supervisor's children: multiprocessing's resource tracker is one of them too.
    """
    return [int(pid) for pid in re.findall(r"Started server process \[(\d+)\]", log.read_text())]


def test_a_stopped_worker_is_not_replaced_within_the_healthcheck(tmp_path: Path) -> None:
    log = tmp_path / "server.log"
    spec = ServerSpec(sqlite_uri(tmp_path / "mlflow.db"), tmp_path / "artifacts", port=0)
    with running(spec, timeout=300, log=log) as url:
        deadline = time.monotonic() + 240  # both workers up, however loaded the machine
        while log.read_text().count("Application startup complete") < spec.workers:
            assert time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.5)
        workers = _workers(log)
        assert len(workers) == spec.workers, log.read_text()[-2000:]
        victim = psutil.Process(workers[0])
        victim.suspend()  # SIGSTOP
        try:
            time.sleep(8)  # uvicorn's default 5 s healthcheck would have killed it by now
        finally:
            with contextlib.suppress(psutil.NoSuchProcess):  # killed: the assert says so
                victim.resume()
        assert victim.is_running() and victim.status() != psutil.STATUS_ZOMBIE, "replaced"
        assert _workers(log) == workers, log.read_text()[-2000:]  # none replaced
        assert "died" not in log.read_text()
        with urllib.request.urlopen(f"{url}/health", timeout=60) as reply:
            assert reply.status == 200
