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


def make_backend(name: str, options: Mapping[str, Any] | None = None) -> Backend:
    """Instantiate backend ``name`` with its options; unknown names are an error."""
    try:
        cls = BACKENDS[name]
    except KeyError as err:
        raise SlamError(f"backend {name!r}: unknown; expected one of {sorted(BACKENDS)}") from err
    return cls(dict(options or {}))
