"""Pre-flight check of the SLAM container images, before any SLAM job is started.

A missing image would otherwise surface only when the first SLAM job of a backend runs
(on a cluster: after queueing). The workflow's ``slam_images`` rule runs this once, on the
submit host, for every backend that has an image, and every SLAM job waits for it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from slamperf.errors import SlamError
from slamperf.slam.runtimes import Runtime, docker_client


def check_images(runtime: Runtime, images: Mapping[str, str]) -> dict[str, str]:
    """Backend → image id (container engines) or absolute .sif path (apptainer).

    Raises :class:`SlamError` naming every backend whose image is missing.
    """
    if runtime is Runtime.NATIVE or not images:
        return {}
    found: dict[str, str] = {}
    missing: list[str] = []
    if runtime is Runtime.APPTAINER:
        for backend, image in images.items():
            path = Path(image)
            if path.is_file():
                found[backend] = str(path.resolve())
            else:
                missing.append(f"{backend}: {image} (no such .sif file)")
    else:
        import docker.errors

        client = docker_client(runtime)
        for backend, image in images.items():
            try:
                found[backend] = client.images.get(image).id
            except docker.errors.ImageNotFound:
                missing.append(f"{backend}: {image}")
    if missing:
        raise SlamError(
            f"{runtime.value}: image(s) not found (build them first, see docker/): "
            + "; ".join(missing)
        )
    return found
