"""Range-image projection of a Velodyne scan: the lidar network's input, in the sensor's layout.

A spinning multi-beam lidar (KITTI's Velodyne HDL-64E: 64 lasers, one revolution per scan)
samples a cylinder: rows are laser elevations, columns azimuths. Projecting the scan back
onto that cylinder gives a dense image a CNN can read, where a bird's-eye grid or the raw
point list would not be.

Row mapping (``rows`` rows, ``fov_up`` and ``fov_down`` in degrees, elevation
``e = asin(z / r)``, r = sqrt(x² + y² + z²) in metres, velodyne frame: x forward, y left,
z up)::

    row = floor((fov_up - e) / (fov_up - fov_down) * rows)      row 0 = top (fov_up)

so each row spans ``(fov_up - fov_down) / rows`` degrees and the lowest rows (the largest
row indices) hold the ground ring closest to the car. The HDL-64E's lasers cover about
+2° to -24.9° (the KITTI scans: 99.8 % of points in [-24.3°, +3.1°]); the schema default
``[+3°, -25°]`` keeps them with a margin. Its lasers are not evenly spaced (about 1/3°
apart in the upper block, 1/2° in the lower), so with uniform rows some rows get two lasers
and some none: that is why a real scan's valid fraction is well below 1 (see
``tests/test_cache_range_image.py`` for the measured figure).

Column mapping (``cols`` columns, azimuth ``a = atan2(y, x)`` in (-π, π])::

    col = floor((1 - a / π) / 2 * cols) mod cols

column 0 looks backwards (a = π), column ``cols / 2`` straight ahead (a = 0), and columns
increase clockwise seen from above (from the left of the car to its right), so the image
reads as a panorama. The first and last columns are neighbours (the azimuth wraps): the
lidar network pads circularly in that direction.

Channels (:data:`CHANNELS`), float32: range in metres, the KITTI reflectance in [0, 1],
and a valid mask (1 where a point landed). A pixel hit by several points keeps the nearest
(the surface the beam saw first); empty pixels are 0 in every channel. Points outside the
vertical field of view or the ``[min_range, max_range]`` interval are dropped.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slamperf.config import load_config
from slamperf.errors import DatasetError
from slamperf.kitti import load_velodyne

#: the range image's channels, in order
CHANNELS = ("range", "intensity", "valid")
#: where the schema holds the projection parameters and their defaults
SCHEMA, POINTER = "train", "/$defs/range_image"


@dataclass(frozen=True)
class RangeImageParams:
    """Everything that decides a range image; a lidar cache is valid only for equal params.

    No defaults here: they live once, in ``train.schema.json#/$defs/range_image``
    (:meth:`from_config` fills them in).
    """

    rows: int
    cols: int
    fov_up: float  # degrees, elevation of the top edge of row 0
    fov_down: float  # degrees, elevation of the bottom edge of the last row
    min_range: float  # metres; nearer points (the car itself) are dropped
    max_range: float  # metres

    @classmethod
    def from_config(cls, section: Mapping[str, Any] | None = None) -> RangeImageParams:
        """From a ``range_image`` config mapping (schema-checked, defaults filled in)."""
        checked = load_config(dict(section or {}), SCHEMA, pointer=POINTER, name="range_image")
        params = cls(
            rows=int(checked["rows"]),
            cols=int(checked["cols"]),
            fov_up=float(checked["fov_up"]),
            fov_down=float(checked["fov_down"]),
            min_range=float(checked["min_range"]),
            max_range=float(checked["max_range"]),
        )
        if params.fov_down >= params.fov_up or params.min_range >= params.max_range:
            raise DatasetError(
                f"range_image: needs fov_down < fov_up and min_range < max_range, got {params}"
            )
        return params

    @property
    def size(self) -> tuple[int, int]:
        """(height, width) = (rows, cols) of the image."""
        return self.rows, self.cols

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "channels": list(CHANNELS)}


def project(points: np.ndarray, params: RangeImageParams, where: str = "scan") -> np.ndarray:
    """(N, 4) x, y, z, reflectance -> (3, rows, cols) float32 range image (see module doc).

    ``where`` names the scan in errors (a file path). Vectorised: a 120k-point scan takes a
    few milliseconds on one thread (``benchmarks/bench_range_image.py``).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4 or len(points) == 0:
        raise DatasetError(f"{where}: points of shape {points.shape}, expected (N>0, 4)")
    if not np.isfinite(points).all():
        row = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise DatasetError(f"{where}: point {row} is not finite (NaN or inf coordinates)")
    # contiguous float32 columns: strided views of the (N, 4) rows cost several times more
    x, y, z, reflectance = np.ascontiguousarray(points.T, dtype=np.float32)
    rng = np.sqrt(x * x + y * y + z * z)
    rows, cols = params.rows, params.cols
    scale = rows / np.radians(params.fov_up - params.fov_down)
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_elev = np.clip(z / rng, -1.0, 1.0)
    row = (np.radians(params.fov_up) - np.arcsin(sin_elev)) * scale
    keep = (rng >= params.min_range) & (rng <= params.max_range) & (row >= 0) & (row < rows)
    # both are >= 0 where kept, so truncation is floor; azimuth -pi wraps to column 0
    col = ((1.0 - np.arctan2(y, x) * (1.0 / np.pi)) * (cols / 2.0)).astype(np.int64) % cols
    empty = rows * cols  # one extra slot collects the dropped points
    pixel = np.where(keep, row.astype(np.int64) * cols + col, empty)
    # nearest point per pixel: one minimum over (range bits << 32 | point index); positive
    # float32 bit patterns order as the floats do, so the minimum key is the nearest point
    key = (rng.view(np.int32).astype(np.int64) << 32) | np.arange(len(rng), dtype=np.int64)
    none = np.iinfo(np.int64).max
    best = np.full(empty + 1, none, np.int64)
    np.minimum.at(best, pixel, key)
    best = best[:empty]
    hit = np.flatnonzero(best != none)
    winner = best[hit] & 0xFFFFFFFF
    out = np.zeros((len(CHANNELS), empty), np.float32)
    out[0, hit] = rng[winner]
    out[1, hit] = reflectance[winner]
    out[2, hit] = 1.0
    return out.reshape(len(CHANNELS), rows, cols)


def project_scan(path: str | Path, params: RangeImageParams) -> np.ndarray:
    """Read one KITTI ``.bin`` scan and project it; errors name the file."""
    return project(load_velodyne(path), params, str(path))
