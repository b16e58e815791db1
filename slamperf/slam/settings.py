"""Typed backend options, and the ORB-SLAM stereo settings file written from ``calib.txt``.

Options come from the ``slam`` config section (or the CLI) as plain mappings; each backend
turns its own mapping into one of these frozen dataclasses, refusing unknown keys, so the
full resolved settings can be stored in ``run.json``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from slamperf.atomic import write_text
from slamperf.errors import SlamError
from slamperf.kitti import Calib

T = TypeVar("T")


def parse_options(cls: type[T], options: Mapping[str, Any], where: str) -> T:
    """Build dataclass ``cls`` from ``options``; unknown keys or wrong types are errors."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(options) - set(fields))
    if unknown:
        raise SlamError(f"{where}: unknown option(s) {unknown}; expected some of {sorted(fields)}")
    values = {}
    for name, value in options.items():
        default = getattr(cls, name, None)
        if isinstance(default, bool) and not isinstance(value, bool):
            raise SlamError(f"{where}.{name}: {value!r}, expected true or false")
        if isinstance(default, int | float) and not isinstance(default, bool):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise SlamError(f"{where}.{name}: {value!r}, expected a number")
            value = type(default)(value) if isinstance(default, float) else value
        values[name] = value
    return cls(**values)


@dataclasses.dataclass(frozen=True)
class OrbSlam3Options:
    """ORB-SLAM3 stereo options (feature extractor as in the KITTI examples)."""

    vocabulary: str = ""  # path; empty: $PYORBSLAM3_VOCAB, else an error
    n_features: int = 1200
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7
    th_depth: float = 35.0  # close/far point threshold, in baselines
    pace: bool = True  # feed frames no faster than their timestamps (as ORB-SLAM's examples)


@dataclasses.dataclass(frozen=True)
class KissIcpOptions:
    """KISS-ICP options; the voxel size must be set (None fails in its constructor)."""

    voxel_size: float = 1.0  # metres; KISS-ICP's own default is max_range / 100
    max_range: float = 100.0  # metres
    min_range: float = 0.0  # metres
    max_points_per_voxel: int = 20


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
