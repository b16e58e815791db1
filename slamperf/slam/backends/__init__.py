"""Explicit registry of SLAM backends: name → class implementing :class:`base.Backend`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from slamperf.errors import SlamError
from slamperf.slam.backends.base import Backend
from slamperf.slam.backends.kissicp import KissIcp
from slamperf.slam.backends.loam import Loam
from slamperf.slam.backends.orbslam2 import OrbSlam2
from slamperf.slam.backends.orbslam3 import OrbSlam3
from slamperf.slam.backends.replay import Replay

BACKENDS: dict[str, type[Backend]] = {
    OrbSlam3.name: OrbSlam3,
    KissIcp.name: KissIcp,
    Replay.name: Replay,
    OrbSlam2.name: OrbSlam2,
    Loam.name: Loam,
}


def check_names(slam: Mapping[str, Any], where: str) -> None:
    """Refuse a ``slam`` section naming a backend this registry does not have.

    The registry is the one list of backend names: the schema takes any string for
    ``slam.backends`` and the keys of ``slam.image``, and this check names the bad one.
    """
    problems = [
        f"slam.backends[{i}]: {name!r}"
        for i, name in enumerate(slam.get("backends") or ())
        if name not in BACKENDS
    ]
    problems += [f"slam.image.{name}" for name in slam.get("image") or {} if name not in BACKENDS]
    if problems:
        raise SlamError(
            f"{where}: {', '.join(problems)}: not a SLAM backend; known: {', '.join(BACKENDS)}"
        )


def make_backend(name: str, options: Mapping[str, Any] | None = None) -> Backend:
    """Instantiate backend ``name`` with its options; unknown names are an error."""
    try:
        cls = BACKENDS[name]
    except KeyError as err:
        raise SlamError(f"backend {name!r}: unknown; expected one of {sorted(BACKENDS)}") from err
    return cls(dict(options or {}))
