"""Typed backend options, and the ORB-SLAM stereo settings file written from ``calib.txt``.

Options come from the ``slam`` config section (or the CLI) as plain mappings; each backend's
mapping is validated against its part of ``slam.schema.json`` (``slam.<backend>``: unknown
keys and wrong types refused, defaults filled in) and turned into one of these frozen
dataclasses, so the full resolved settings can be stored in ``run.json``. The defaults are
written once, in the schema; the dataclasses read theirs from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from slamperf.atomic import write_text
from slamperf.config import load_config
from slamperf.errors import SlamError
from slamperf.kitti import Calib

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


def backend_section(backend: str, options: Mapping[str, Any]) -> dict[str, Any]:
    """``options`` checked against the schema of ``slam.<backend>``, defaults filled in."""
    where = ("slam", backend)
    return load_config(
        options, "slam", pointer=f"/properties/{backend}", prefix=where, name="options"
    )


def parse_options(cls: type[T], backend: str, options: Mapping[str, Any]) -> T:
    """Dataclass ``cls`` from ``backend``'s ``options``, validated (ConfigError names the key).

    Numbers the schema takes as ``number`` become floats where ``cls`` says float (an
    integer in YAML is a valid number).
    """
    values = backend_section(backend, options)
    for f in dataclasses.fields(cls):
        if f.type in (float, "float") and isinstance(values.get(f.name), int):
            values[f.name] = float(values[f.name])
    return cls(**values)


_ORBSLAM3 = backend_section("orbslam3", {})
_KISS_ICP = backend_section("kiss-icp", {})


@dataclasses.dataclass(frozen=True)
class OrbSlam3Options:
    """ORB-SLAM3 stereo options (feature extractor as in the KITTI examples)."""

    vocabulary: str = ""  # path; empty: $PYORBSLAM3_VOCAB, else an error
    n_features: int = _ORBSLAM3["n_features"]
    scale_factor: float = _ORBSLAM3["scale_factor"]
    n_levels: int = _ORBSLAM3["n_levels"]
    ini_th_fast: int = _ORBSLAM3["ini_th_fast"]
    min_th_fast: int = _ORBSLAM3["min_th_fast"]
    th_depth: float = _ORBSLAM3["th_depth"]  # close/far point threshold, in baselines
    pace: bool = _ORBSLAM3["pace"]  # feed frames no faster than their timestamps


@dataclasses.dataclass(frozen=True)
class KissIcpOptions:
    """KISS-ICP options; the voxel size must be set (None fails in its constructor)."""

    voxel_size: float = _KISS_ICP["voxel_size"]  # metres; KISS-ICP's own: max_range / 100
    max_range: float = _KISS_ICP["max_range"]  # metres
    min_range: float = _KISS_ICP["min_range"]  # metres
    max_points_per_voxel: int = _KISS_ICP["max_points_per_voxel"]


def write_orbslam_settings(
    path: Path, calib: Calib, width: int, height: int, fps: float, opts: OrbSlam3Options
) -> None:
    """Write an old-style (ORB-SLAM2 key names) stereo settings file for rectified images.

    KITTI images are rectified, so distortion is zero; ``Camera.bf`` is fx times the baseline
    in metres (from P1), which ORB-SLAM uses to turn disparity into depth.
    """
    if not np.isfinite(calib.baseline) or calib.baseline <= 0:
        raise SlamError(
            f"calib: stereo baseline {calib.baseline!r} m from P1; expected > 0 (P1[0,3] = -fx*b)"
        )
    values = {
        "Camera.type": '"PinHole"',
        "Camera.fx": calib.fx,
        "Camera.fy": calib.fy,
        "Camera.cx": calib.cx,
        "Camera.cy": calib.cy,
        "Camera.k1": 0.0,
        "Camera.k2": 0.0,
        "Camera.p1": 0.0,
        "Camera.p2": 0.0,
        "Camera.width": int(width),
        "Camera.height": int(height),
        "Camera.fps": float(fps),
        "Camera.bf": calib.fx * calib.baseline,
        "Camera.RGB": 1,
        "ThDepth": opts.th_depth,
        "ORBextractor.nFeatures": opts.n_features,
        "ORBextractor.scaleFactor": opts.scale_factor,
        "ORBextractor.nLevels": opts.n_levels,
        "ORBextractor.iniThFAST": opts.ini_th_fast,
        "ORBextractor.minThFAST": opts.min_th_fast,
        "Viewer.KeyFrameSize": 0.6,
        "Viewer.KeyFrameLineWidth": 2.0,
        "Viewer.GraphLineWidth": 1.0,
        "Viewer.PointSize": 2.0,
        "Viewer.CameraSize": 0.7,
        "Viewer.CameraLineWidth": 3.0,
        "Viewer.ViewpointX": 0.0,
        "Viewer.ViewpointY": -100.0,
        "Viewer.ViewpointZ": -0.1,
        "Viewer.ViewpointF": 2000.0,
    }
    lines = ["%YAML:1.0"]
    for key, value in values.items():
        text = repr(float(value)) if isinstance(value, float) else str(value)
        lines.append(f"{key}: {text}")
    write_text(path, "\n".join(lines) + "\n")
