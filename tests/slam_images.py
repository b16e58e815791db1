"""The SLAM images for container tests, as `make images` builds them (docker/build.sh).

A no-op when an image is up to date (CI builds them before pytest); on a fresh machine the
first test module that needs an image builds it.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def build_image(name: str, timeout_s: float = 3600) -> None:
    """Run ``docker/build.sh NAME`` (orbslam2, loam or project); fail the test on an error."""
    start = time.monotonic()
    proc = subprocess.run(
        ["bash", str(REPO / "docker" / "build.sh"), name],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    print(f"{name} image ready in {time.monotonic() - start:.0f} s")
