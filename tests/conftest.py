"""Shared fixtures and the service-marker policy.

Tests marked ``slurm``, ``containers``, ``postgres`` or ``browser`` need a real
service (started by ``tests/services/start.sh``). Outside CI they skip with a reason
when the service is absent; in CI (``CI=true``) a missing service is a failure.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_KITTI = REPO_ROOT.parent / "shared" / "data" / "kitti"
SERVICES_ENV = REPO_ROOT / ".services" / "env"
IN_CI = os.environ.get("CI", "").lower() == "true"


def _load_services_env() -> None:
    """Pick up socket paths etc. written by tests/services/start.sh."""
    if SERVICES_ENV.exists():
        for line in SERVICES_ENV.read_text().splitlines():
            if "=" in line and not line.startswith("#"):
                key, value = line.split("=", 1)
                os.environ.setdefault(key.strip(), value.strip())


_load_services_env()


def _ok(cmd: list[str]) -> bool:
    if shutil.which(cmd[0]) is None:
        return False
    try:
        return subprocess.run(cmd, capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _slurm_up() -> bool:
    """A node that takes jobs (not down/drained/not responding) and accounting that answers."""
    if shutil.which("sinfo") is None:
        return False
    try:
        nodes = subprocess.run(
            ["sinfo", "-h", "-N", "-t", "idle,mix,alloc", "-o", "%N %t"],
            capture_output=True,
            text=True,
            timeout=20,
        ).stdout.splitlines()
    except (OSError, subprocess.TimeoutExpired):
        return False
    responding = [n for n in nodes if n.strip() and not n.rstrip().endswith(("*", "~", "#"))]
    return bool(responding) and _ok(["sacct", "-n", "-X", "-S", "now"])


def _containers_up() -> bool:
    host = os.environ.get("DOCKER_HOST", "")
    if not host.startswith("unix://") or not Path(host.removeprefix("unix://")).exists():
        return False
    try:
        import docker

        docker.DockerClient(base_url=host).version()
    except Exception:
        return False
    return True


def _postgres_up() -> bool:
    return bool(os.environ.get("SLAMPERF_TEST_POSTGRES_URI")) and _ok(
        [
            "pg_isready",
            "-h",
            "127.0.0.1",
            "-p",
            os.environ.get("SLAMPERF_TEST_POSTGRES_PORT", "5432"),
        ]
    )


def _browser_up() -> bool:
    return shutil.which("chromium") is not None


_CHECKS = {
    "slurm": _slurm_up,
    "containers": _containers_up,
    "postgres": _postgres_up,
    "browser": _browser_up,
    "gpu": lambda: _ok(["nvidia-smi"]),
}
_STATE: dict[str, bool] = {}


def pytest_runtest_setup(item: pytest.Item) -> None:
    for name, check in _CHECKS.items():
        if item.get_closest_marker(name) is None:
            continue
        if name not in _STATE:
            _STATE[name] = check()
        if _STATE[name]:
            continue
        reason = f"service '{name}' is not available (start it with tests/services/start.sh)"
        if IN_CI and name != "gpu":
            pytest.fail(f"CI=true: {reason}", pytrace=False)
        pytest.skip(reason)


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The real KITTI samples in ../shared/data/kitti (see its README).

    Outside CI a checkout without them skips these tests; CI always has ``../shared`` beside
    the clone, so there their absence is a failure, not a silent skip.
    """
    if not SHARED_KITTI.is_dir():
        reason = f"real KITTI samples not found at {SHARED_KITTI}"
        if IN_CI:
            pytest.fail(f"CI=true: {reason}", pytrace=False)
        pytest.skip(reason)
    return SHARED_KITTI
