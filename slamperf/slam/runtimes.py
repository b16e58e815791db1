"""Where a job runs: a child process, or a container (docker / podman SDK, apptainer CLI).

Every runtime streams the job's stdout and stderr into ``log.txt`` as they come, enforces a
wall-clock timeout, and cleans up on every exit path (timeout, error, Ctrl-C): the child's
process group is killed, a container is removed. Containers get no network, the sequence and
extra inputs read-only, the raw output directory as the only writable mount, the image's non-root
``USER`` for a root caller (else the caller's user; see :class:`Limits`), and CPU/memory limits.
"""

from __future__ import annotations

import contextlib
import enum
import hashlib
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from slamperf.errors import SlamError
from slamperf.slam.backends.base import Job
from slamperf.slam.contract import log_tail


class Runtime(enum.Enum):
    """How a job is run."""

    NATIVE = "native"
    DOCKER = "docker"
    PODMAN = "podman"
    APPTAINER = "apptainer"


@dataclass(frozen=True)
class Limits:
    """Resource limits of one job. ``cpus``/``memory`` 0 or "" mean: no limit."""

    timeout_s: float = 3600.0
    cpus: float = 2.0
    memory: str = "8g"
    # "auto": a root caller runs the job as the image's USER when the image names a non-root
    # one (the project's and the stand-in images do), so nothing in the container runs as root
    # without need; any other caller runs it as itself, so the job reads what the caller can
    # read and its files belong to the caller. "image": always the image's USER; or "UID:GID".
    user: str = "auto"


@dataclass(frozen=True)
class Mount:
    """A bind mount: ``host`` path seen at ``target`` in the container."""

    host: Path
    target: str
    read_only: bool = True


@dataclass(frozen=True)
class JobOutcome:
    """How a job ended (exit code 0: success) and what ran it."""

    exit_code: int
    wall_s: float
    image: str | None = None
    image_digest: str | None = None
    user: str | None = None  # uid:gid (or name) the job ran as
    labels: Mapping[str, str] = field(default_factory=dict)  # the image's labels


class JobTimeout(SlamError):
    """The job ran past its timeout and was stopped."""


def _timeout_error(what: str, limits: Limits, log_path: Path) -> JobTimeout:
    return JobTimeout(
        f"{what}: stopped after the timeout of {limits.timeout_s:g} s; log tail:\n"
        f"{log_tail(log_path)}"
    )


# ------------------------------------------------------------------------------ native
def run_native(job: Job, log_path: Path, limits: Limits) -> JobOutcome:
    """Run ``job.argv`` as a child process in its own process group."""
    if not job.argv:
        raise SlamError("native runtime: the backend has no native command (needs an image)")
    env = os.environ | dict(job.env)
    start = time.perf_counter()
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            list(job.argv),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        try:
            code = proc.wait(timeout=limits.timeout_s)
        except subprocess.TimeoutExpired as err:
            _kill_group(proc)
            raise _timeout_error(f"native job {job.argv[:4]}", limits, log_path) from err
        except BaseException:
            _kill_group(proc)
            raise
    return JobOutcome(code, time.perf_counter() - start, user=_caller())


def _caller() -> str:
    return f"{os.getuid()}:{os.getgid()}"


def _kill_group(proc: subprocess.Popen[Any]) -> None:
    """Kill the job's whole process group and reap the child.

    A Ctrl-C that lands inside ``Popen.wait`` can leave Popen's internal wait lock taken, so a
    plain ``wait()`` here could block forever: wait with a timeout, then reap directly.
    """
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ChildProcessError):
            os.waitpid(proc.pid, 0)


# ------------------------------------------------------------------- docker / podman SDK
def docker_client(runtime: Runtime) -> Any:
    """A ``docker.DockerClient`` for the runtime: ``DOCKER_HOST`` (podman's socket here)."""
    import docker

    host = os.environ.get("DOCKER_HOST", "")
    if not host and runtime is Runtime.PODMAN:
        host = "unix:///run/podman/podman.sock"
    # The SDK's 60 s default for one API call is too short for a create or remove while the
    # engine is busy (several builds and runs on 2 cores); a run's own wait has its timeout.
    timeout = 300
    try:
        client = (
            docker.DockerClient(base_url=host, timeout=timeout)
            if host
            else docker.from_env(timeout=timeout)
        )
        client.version()
    except Exception as err:
        raise SlamError(
            f"{runtime.value}: no container engine at {host or 'the default socket'} ({err}); "
            "set DOCKER_HOST (tests: tests/services/start.sh writes it to .services/env)"
        ) from err
    return client


def container_user(limits: Limits, image_user: str) -> str:
    """The user a container runs as, from ``limits.user`` and the image's ``USER`` ("" = root)."""
    if limits.user == "auto":
        caller = _caller()
        return (
            image_user if _is_root(caller) and image_user and not _is_root(image_user) else caller
        )
    if limits.user == "image":
        return image_user or "0:0"
    return limits.user


def unreadable_for(user: str, mounts: Sequence[Mount]) -> tuple[Path, int] | None:
    """The first path under a read-only mount that ``user`` ("UID:GID") cannot read, and its mode.

    Checked by mode bits before a container starts, because a job that cannot open its input
    fails later with the system's own, often misleading, message ("Vocabulary file not found").
    A user given by name cannot be resolved on the host: nothing is checked (None).
    """
    uid_text, _, gid_text = user.partition(":")
    if not uid_text.isdigit() or (gid_text and not gid_text.isdigit()):
        return None
    uid, gid = int(uid_text), int(gid_text or -1)
    if uid == 0:
        return None

    def denied(path: Path) -> int | None:
        try:
            st = path.stat()
        except OSError:  # a dangling link: the job reports the missing file itself
            return None
        shift = 6 if st.st_uid == uid else 3 if st.st_gid == gid else 0
        need = (0o5 if path.is_dir() else 0o4) << shift
        return st.st_mode & 0o777 if st.st_mode & need != need else None

    for mount in (m for m in mounts if m.read_only):
        paths = [mount.host]
        if mount.host.is_dir():
            for root, dirs, files in os.walk(mount.host):
                paths += [Path(root, name) for name in dirs + files]
        for path in paths:
            mode = denied(path)
            if mode is not None:
                return path, mode
    return None


def _is_root(user: str) -> bool:
    return user.split(":")[0] in ("0", "root")


@contextlib.contextmanager
def _writable_for(path: Path, user: str) -> Iterator[None]:
    """Let another container user write ``path``; afterwards give the files back to us (root)."""
    if _is_root(user) or os.getuid() != 0:
        yield
        return
    os.chmod(path, 0o777)
    try:
        yield
    finally:
        os.chmod(path, 0o755)
        for root, dirs, files in os.walk(path):
            for name in dirs + files:
                with contextlib.suppress(OSError):
                    os.lchown(os.path.join(root, name), 0, 0)


def _pump(stream: Iterator[bytes], log: IO[bytes]) -> None:
    with contextlib.suppress(Exception):
        for chunk in stream:
            log.write(chunk)
            log.flush()


def run_docker(
    runtime: Runtime, image: str, job: Job, mounts: Sequence[Mount], log_path: Path, limits: Limits
) -> JobOutcome:
    """Run the job in a container through the docker SDK; the container is always removed."""
    import docker.errors
    import requests

    client = docker_client(runtime)
    try:
        img = client.images.get(image)
    except docker.errors.ImageNotFound as err:
        raise SlamError(
            f"{runtime.value}: image {image!r} not found (build it with `make images`, "
            "or pass --image)"
        ) from err
    digest = (img.attrs.get("RepoDigests") or [img.id])[0]
    user = container_user(limits, img.attrs.get("Config", {}).get("User") or "")
    if user != _caller() and (bad := unreadable_for(user, mounts)):
        raise SlamError(
            f"{runtime.value}: {bad[0]} has mode {bad[1]:04o}; the container user {user} cannot "
            "read it (use --user auto, the caller's ids, or make the inputs readable)"
        )
    writable = [m.host for m in mounts if not m.read_only]
    kwargs: dict[str, Any] = {
        "command": list(job.argv) or None,
        "environment": dict(job.env),
        "volumes": {
            str(m.host.resolve()): {"bind": m.target, "mode": "ro" if m.read_only else "rw"}
            for m in mounts
        },
        "network_mode": "none",
        "read_only": True,
        "tmpfs": {"/tmp": "rw,size=1g"},
        "labels": {"slamperf": "slam"},
        "detach": True,
        "user": user,
    }
    if limits.cpus:
        kwargs["nano_cpus"] = int(limits.cpus * 1e9)
    if limits.memory:
        kwargs["mem_limit"] = limits.memory
    start = time.perf_counter()
    container = None
    with contextlib.ExitStack() as stack:
        for path in writable:
            stack.enter_context(_writable_for(path, user))
        try:
            container = client.containers.create(image, **kwargs)
            container.start()
            with log_path.open("ab") as log:
                pump = threading.Thread(
                    target=_pump, args=(container.logs(stream=True, follow=True), log), daemon=True
                )
                pump.start()
                try:
                    result = container.wait(timeout=limits.timeout_s)
                except (
                    requests.exceptions.ReadTimeout,
                    requests.exceptions.ConnectionError,
                ) as err:
                    raise _timeout_error(f"{runtime.value} {image}", limits, log_path) from err
                pump.join(timeout=10)
            code = int(result.get("StatusCode", -1))
        except docker.errors.APIError as err:
            raise SlamError(f"{runtime.value}: running {image!r} failed: {err}") from err
        finally:
            if container is not None:
                # SIGKILL first: a forced remove stops the container with the engine's grace
                # period (podman: 10 s, more under load), which a job in PID 1 that ignores
                # SIGTERM always uses up; on Ctrl-C or a timeout nothing in it is worth keeping.
                with contextlib.suppress(Exception):
                    container.kill()
                with contextlib.suppress(Exception):
                    container.remove(force=True)
    labels = img.attrs.get("Config", {}).get("Labels") or {}
    return JobOutcome(code, time.perf_counter() - start, image, digest, user, labels)


# --------------------------------------------------------------------------- apptainer
APPTAINER_INSTALL = (
    "install Apptainer (https://apptainer.org/docs/admin/main/installation.html: the .deb/.rpm "
    "packages of its releases, or `module load apptainer` on an HPC cluster; it is not in "
    "Debian 12's archive nor on PyPI), or use --runtime podman|docker"
)


def apptainer_argv(
    exe: str, image: str, job: Job, mounts: Sequence[Mount], limits: Limits
) -> list[str]:
    """The ``apptainer exec|run`` command line of a job; pure, so it is tested without Apptainer.

    ``--containall`` (own PID/IPC namespaces, empty /tmp and $HOME, clean environment) and
    ``--no-home`` keep the host out; ``--net --network none`` leaves only loopback (the one
    network type unprivileged users may ask for); each mount is a ``--bind host:target:ro|rw``,
    the raw output directory the only ``rw`` one. The job runs as the calling user (Apptainer
    does not switch users). CPU/memory limits become ``--cpus``/``--memory`` (cgroups: needs
    cgroups v2 for unprivileged users; set them to 0/"" where a SLURM job's cgroup bounds it).
    An empty ``job.argv`` runs the image's own runscript (``run``), as the container-only
    backends' entrypoints do.
    """
    argv = [exe, "exec" if job.argv else "run", "--containall", "--no-home", "--cleanenv"]
    argv += ["--net", "--network", "none"]
    if limits.cpus:
        argv += ["--cpus", f"{limits.cpus:g}"]
    if limits.memory:
        argv += ["--memory", limits.memory]
    for m in mounts:
        argv += ["--bind", f"{m.host.resolve()}:{m.target}:{'ro' if m.read_only else 'rw'}"]
    for key, value in job.env.items():
        argv += ["--env", f"{key}={value}"]
    return [*argv, image, *job.argv]


def run_apptainer(
    image: str, job: Job, mounts: Sequence[Mount], log_path: Path, limits: Limits
) -> JobOutcome:
    """Run the job with ``apptainer exec`` (or ``run`` for the image's own entrypoint).

    ``image`` is a ``.sif`` file (its sha256 is recorded as the digest) or any URI Apptainer
    takes (``docker-daemon://…``, ``oras://…``; no digest recorded).
    """
    sif = Path(image)
    if "://" not in image and not sif.is_file():
        raise SlamError(f"apptainer runtime: image {image!r} not found (expected a .sif file)")
    exe = shutil.which("apptainer")
    if exe is None:
        raise SlamError(
            f"apptainer runtime: no `apptainer` executable on PATH; {APPTAINER_INSTALL}"
        )
    digest = None
    if sif.is_file():
        with sif.open("rb") as fh:
            digest = "sha256:" + hashlib.file_digest(fh, "sha256").hexdigest()
    argv = apptainer_argv(exe, image, job, mounts, limits)
    outcome = run_native(Job(tuple(argv)), log_path, limits)
    return JobOutcome(outcome.exit_code, outcome.wall_s, image, digest, _caller())
