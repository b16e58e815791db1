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


#: ``slam`` keys that take one value for every backend or a mapping backend → value, so a
#: study can run ORB-SLAM3 natively beside ORB-SLAM2 in its container (issue 14)
PER_BACKEND = ("runtime", "timeout_s", "cpus", "memory", "min_coverage")


def setting(slam: Mapping[str, Any], key: str, backend: str) -> Any:
    """``slam[key]`` for ``backend``: the one value, or the backend's entry of the mapping
    (:func:`check_names` has made sure there is one)."""
    value = slam[key]
    return value[backend] if isinstance(value, Mapping) else value


def check_names(slam: Mapping[str, Any], where: str) -> None:
    """Refuse a ``slam`` section naming a backend this registry does not have, a per-backend
    mapping (:data:`PER_BACKEND`) that leaves out one of ``slam.backends``, or a container-only
    backend given the native runtime.

    The registry is the one list of backend names: the schema takes any string for
    ``slam.backends`` and the keys of ``slam.image`` and of each mapping, and this check names
    the bad one. A mapping may name backends the study does not run (a grid that varies
    ``slam.backends`` shares one).
    """
    from slamperf.slam.runtimes import Runtime

    backends = list(slam.get("backends") or ())
    unknown = [
        f"slam.backends[{i}]: {name!r}" for i, name in enumerate(backends) if name not in BACKENDS
    ]
    unknown += [f"slam.image.{name}" for name in slam.get("image") or {} if name not in BACKENDS]
    mappings = {key: slam[key] for key in PER_BACKEND if isinstance(slam.get(key), Mapping)}
    unknown += [
        f"slam.{key}.{name}"
        for key, value in mappings.items()
        for name in value
        if name not in BACKENDS
    ]
    if unknown:
        raise SlamError(
            f"{where}: {', '.join(unknown)}: not a SLAM backend; known: {', '.join(BACKENDS)}"
        )
    missing = [
        f"slam.{key}.{name}"
        for key, value in mappings.items()
        for name in backends
        if name not in value
    ]
    if missing:
        raise SlamError(
            f"{where}: {', '.join(missing)}: missing; a mapping gives every backend of "
            "slam.backends its value (or give one value for all)"
        )
    native = Runtime.NATIVE.value
    contained = [
        name
        for name in backends
        if setting({"runtime": native, **slam}, "runtime", name) == native
        and not BACKENDS[name].native
    ]
    if contained:
        at = "slam.runtime"
        if "runtime" in mappings:
            at = ", ".join(f"slam.runtime.{name}" for name in contained)
        others = ", ".join(r.value for r in Runtime if r is not Runtime.NATIVE)
        raise SlamError(
            f"{where}: {at}: native, but {', '.join(contained)} runs only in a container; "
            f"expected one of {others} (`slamperf slam backends`)"
        )


def make_backend(name: str, options: Mapping[str, Any] | None = None) -> Backend:
    """Instantiate backend ``name`` with its options; unknown names are an error."""
    try:
        cls = BACKENDS[name]
    except KeyError as err:
        raise SlamError(f"backend {name!r}: unknown; expected one of {sorted(BACKENDS)}") from err
    return cls(dict(options or {}))
