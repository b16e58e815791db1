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


def project(
    points: np.ndarray,
    params: RangeImageParams,
    where: str = "scan",
    out: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 4) x, y, z, reflectance -> (3, rows, cols) float32 range image (see module doc).

    ``where`` names the scan in errors (a file path); ``out``: a C-contiguous (3, rows, cols)
    float32 array to write the image into (the predictor's input buffer), else a new one.
    Vectorised: a 120k-point scan takes about 2 ms on one thread
    (``benchmarks/bench_range_image.py``). Its cost is memory traffic more than arithmetic,
    hence the 32-bit pixel indices, the in-place steps and the final gather: every pixel
    reads its nearest point's values through one index array (an empty pixel the extra
    all-zero point ``N``) instead of three scatters into a zeroed image.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4 or len(points) == 0:
        raise DatasetError(f"{where}: points of shape {points.shape}, expected (N>0, 4)")
    if not np.isfinite(points).all():
        row = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise DatasetError(f"{where}: point {row} is not finite (NaN or inf coordinates)")
    n, rows, cols = len(points), params.rows, params.cols
    # contiguous float32 columns (strided views of the (N, 4) rows cost several times
    # more), and point n: range and reflectance 0, what an empty pixel gathers
    table = np.empty((4, n + 1), np.float32)
    table[:, :n] = points.T
    x, y, z = table[:3, :n]
    rng = np.empty(n + 1, np.float32)
    np.sqrt(x * x + y * y + z * z, out=rng[:n])
    rng[n] = table[3, n] = 0.0
    point_range = rng[:n]
    scale = rows / np.radians(params.fov_up - params.fov_down)
    with np.errstate(invalid="ignore", divide="ignore"):  # a point at the origin: NaN, dropped
        sin_elev = np.clip(z / point_range, -1.0, 1.0)
        row = (np.radians(params.fov_up) - np.arcsin(sin_elev)) * scale
        keep = (
            (point_range >= params.min_range)
            & (point_range <= params.max_range)
            & (row >= 0)
            & (row < rows)
        )
        pixel = row.astype(np.int32)  # >= 0 where kept, so truncation is floor
    azimuth = np.arctan2(y, x)
    azimuth *= 1.0 / np.pi
    np.subtract(1.0, azimuth, out=azimuth)
    azimuth *= cols / 2.0
    col = azimuth.astype(np.int32)  # in [0, cols]: azimuth -pi wraps to column 0
    np.subtract(col, cols, out=col, where=col >= cols)
    empty = rows * cols  # one extra slot collects the dropped points
    pixel *= cols
    pixel += col
    pixel[~keep] = empty
    # nearest point per pixel: one minimum over (range bits << 32 | point index); positive
    # float32 bit patterns order as the floats do, so the minimum key is the nearest point.
    # An empty pixel keeps ``none``, above every key (finite ranges are below 0x7F800000),
    # whose index is the zero point n.
    key = point_range.view(np.int32).astype(np.int64)
    key <<= 32
    key |= np.arange(n, dtype=np.int64)
    none = (0x7FFFFFFF << 32) | n
    best = np.full(empty + 1, none, np.int64)
    np.minimum.at(best, pixel, key)
    nearest = best[:empty]
    nearest &= 0xFFFFFFFF
    shape = (len(CHANNELS), rows, cols)
    if out is None:
        out = np.empty(shape, np.float32)
    elif out.shape != shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out: expected a C-contiguous {shape} float32 array")
    flat = out.reshape(len(CHANNELS), empty)
    np.take(rng, nearest, out=flat[0])
    np.take(table[3], nearest, out=flat[1])
    np.not_equal(nearest, n, out=flat[2])
    return out


def project_scan(path: str | Path, params: RangeImageParams) -> np.ndarray:
    """Read one KITTI ``.bin`` scan and project it; errors name the file."""
    return project(load_velodyne(path), params, str(path))
