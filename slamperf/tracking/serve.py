"""Run an MLflow tracking server (or UI) for a cluster's tasks and for people.

On a cluster many tasks must never write one SQLite file on a network filesystem, so tasks
log over HTTP to one server whose backend is PostgreSQL (or SQLite on a local disk of the
server's node) and whose artifacts live on the shared filesystem (``--artifacts-destination``;
the server proxies uploads, so tasks need no direct access). It binds to 127.0.0.1 unless
told otherwise: people reach it through an SSH tunnel (docs/mlflow.md).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import slamperf.tracking  # noqa: F401  (offline environment for the server too)
from slamperf.errors import TrackingError
from slamperf.tracking.store import migrate


class StoreBackend(StrEnum):
    """StoreBackend stores ``slamperf mlflow serve`` supports."""

    SQLITE = "sqlite"
    POSTGRESQL = "postgresql"


def backend_of(uri: str) -> StoreBackend:
    """``sqlite:///…`` → SQLITE, ``postgresql[+driver]://…`` → POSTGRESQL, else an error."""
    scheme = uri.split(":", 1)[0].split("+", 1)[0]
    try:
        return StoreBackend(scheme)
    except ValueError as err:
        raise TrackingError(
            f"backend store {uri!r}: scheme {scheme!r}; expected sqlite:/// or postgresql://"
        ) from err


@dataclass(frozen=True)
class ServerSpec:
    """Where the server keeps its data and where it listens."""

    backend_uri: str
    artifacts: Path
    host: str = "127.0.0.1"
    port: int = 5000
    workers: int = 2
    ui_only: bool = False  # ``mlflow ui`` instead of ``mlflow server`` (same app, local use)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"


#: Seconds uvicorn's supervisor waits for a worker to answer its healthcheck before it kills
#: and replaces it. Its default, 5 s, is shorter than a worker takes to start on a loaded node
#: or to answer one search of a thousand runs: on the 2-core VM at load 10-20 the supervisor
#: killed a worker every 6 s for minutes (each replacement killed before it finished
#: starting), and a search of 108 runs took 486 s instead of ~10 s (benchmarks/bench_scale.py
#: ``--only large``). A worker that is really hung is still replaced, after this long.
WORKER_HEALTHCHECK_S = 120


def command(spec: ServerSpec) -> list[str]:
    """The ``mlflow server``/``mlflow ui`` command line for ``spec``."""
    backend_of(spec.backend_uri)
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "ui" if spec.ui_only else "server",
        "--backend-store-uri",
        spec.backend_uri,
        "--artifacts-destination",
        Path(spec.artifacts).resolve().as_uri(),
        "--host",
        spec.host,
        "--port",
        str(spec.port),
    ]
    if not spec.ui_only:
        cmd += ["--workers", str(spec.workers)]
        cmd += ["--uvicorn-opts", f"--timeout-worker-healthcheck {WORKER_HEALTHCHECK_S}"]
    return cmd


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (for tests and ``--port 0``)."""
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def wait_healthy(url: str, timeout: float, process: subprocess.Popen | None = None) -> None:
    """Poll ``/health`` until the server answers ``OK``; fail early if it exits."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise TrackingError(f"mlflow server at {url} exited with code {process.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=5) as reply:
                if reply.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise TrackingError(f"mlflow server at {url} did not answer /health within {timeout:.0f} s")


def _prepare(spec: ServerSpec) -> ServerSpec:
    if spec.port == 0:
        spec = ServerSpec(**{**spec.__dict__, "port": free_port(spec.host)})
    Path(spec.artifacts).mkdir(parents=True, exist_ok=True)
    # Migrate once here, so that gunicorn/uvicorn workers do not race the migration.
    migrate(spec.backend_uri)
    return spec


@contextlib.contextmanager
def running(spec: ServerSpec, *, timeout: float = 120, log: Path | None = None) -> Iterator[str]:
    """Start the server in the background, yield its URL once healthy, stop it afterwards."""
    spec = _prepare(spec)
    sink = open(log, "ab") if log else None  # noqa: SIM115 (closed below)
    process = subprocess.Popen(
        command(spec),
        stdout=subprocess.DEVNULL if sink is None else sink,
        stderr=subprocess.STDOUT,
        env=dict(os.environ),
        start_new_session=True,  # its workers form one process group we can stop together
    )
    try:
        wait_healthy(spec.url, timeout, process)
        yield spec.url
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait()
        if sink is not None:
            sink.close()


def serve(spec: ServerSpec) -> int:
    """Run the server in the foreground until interrupted; return its exit code."""
    spec = _prepare(spec)
    print(f"MLflow {'UI' if spec.ui_only else 'tracking server'} on {spec.url}", flush=True)
    return subprocess.call(command(spec))
