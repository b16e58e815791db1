"""Range-image projection: hand-placed points, the real KITTI scans, and bad scans."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from slamperf.cache.range_image import RangeImageParams, project, project_scan
from slamperf.errors import ConfigError, DatasetError, KittiFormatError

#: 64 x 256, +3° .. -25°: rows 28/64 = 0.4375° high, columns 360/256 = 1.40625° wide
SMALL = {"rows": 64, "cols": 256, "fov_up": 3.0, "fov_down": -25.0}


def _point(r: float, elev_deg: float, az_deg: float, reflectance: float) -> list[float]:
    e, a = math.radians(elev_deg), math.radians(az_deg)
    return [
        r * math.cos(e) * math.cos(a),
        r * math.cos(e) * math.sin(a),
        r * math.sin(e),
        reflectance,
    ]


def test_schema_defaults_are_the_hdl64e_layout() -> None:
    p = RangeImageParams.from_config({})
    assert (p.rows, p.cols, p.fov_up, p.fov_down) == (64, 1024, 3.0, -25.0)
    with pytest.raises(ConfigError, match="range_image: rows"):
        RangeImageParams.from_config({"rows": 0})
    with pytest.raises(DatasetError, match="fov_down < fov_up"):
        RangeImageParams.from_config({"fov_up": -30.0})


def test_hand_placed_points_land_in_the_computed_pixels() -> None:
    params = RangeImageParams.from_config(SMALL)
    points = np.array(
        [
            # elevation 0: row floor(3 / 0.4375) = floor(6.857) = 6; ahead: col 128
            _point(10.0, 0.0, 0.0, 0.25),
            # left (azimuth +90°): col floor((1 - 0.5) / 2 * 256) = 64
            _point(5.0, 0.0, 90.0, 0.5),
            # behind, y = -0.0 (azimuth -180°): col floor(256) mod 256 = 0
            [-7.0, -0.0, 0.0, 0.75],
            # -20°, front right (-40°): row floor(23 / 0.4375) = 52,
            # col floor((1 + 40/180) / 2 * 256) = floor(156.44) = 156
            _point(6.0, -20.0, -40.0, 0.125),
            # the same pixel, farther: the nearer point above must win
            _point(9.0, -20.1, -40.2, 0.875),
            # outside the field of view (+10°), too near (0.5 m), too far (200 m): dropped
            _point(10.0, 10.0, 0.0, 1.0),
            _point(0.5, 0.0, 30.0, 1.0),
            _point(200.0, 0.0, 30.0, 1.0),
            [0.0, 0.0, 0.0, 1.0],  # at the sensor itself: no elevation, dropped without a warning
        ],
        np.float32,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        image = project(points, params)
    assert image.shape == (3, 64, 256) and image.dtype == np.float32
    expected = {
        (6, 128): (10.0, 0.25),
        (6, 64): (5.0, 0.5),
        (6, 0): (7.0, 0.75),
        (52, 156): (6.0, 0.125),
    }
    assert {tuple(map(int, p)) for p in np.argwhere(image[2] == 1)} == set(expected)
    for (row, col), (rng, refl) in expected.items():
        assert image[0, row, col] == pytest.approx(rng, rel=1e-6)
        assert image[1, row, col] == refl
    assert image[:, image[2] == 0].max() == 0  # empty pixels are 0 in every channel
    # into a caller's buffer (the predictor's input), every pixel overwritten
    buffer = np.full((3, 64, 256), 9.0, np.float32)
    assert project(points, params, out=buffer) is buffer
    assert np.array_equal(buffer, image)
    with pytest.raises(ValueError, match="C-contiguous"):
        project(points, params, out=np.zeros((3, 256, 64), np.float32).transpose(0, 2, 1))


def _reference(points: np.ndarray, rows: int, cols: int) -> pd.Series:
    """Nearest range per (row, col) by float64 histogram edges and a pandas group-by."""
    x, y, z = (points[:, i].astype(np.float64) for i in range(3))
    rng = np.sqrt(x**2 + y**2 + z**2)
    elev = np.degrees(np.arctan2(z, np.hypot(x, y)))
    az = np.degrees(np.arctan2(y, x))
    row = np.digitize(elev, np.linspace(3.0, -25.0, rows + 1)) - 1  # edges descending
    col = (np.digitize(-az, np.linspace(-180.0, 180.0, cols + 1)) - 1) % cols
    ok = (row >= 0) & (row < rows) & (rng >= 1.0) & (rng <= 120.0)
    frame = pd.DataFrame({"row": row[ok], "col": col[ok], "range": rng[ok]})
    return frame.groupby(["row", "col"])["range"].min()


@pytest.mark.parametrize("cols, low, high", [(1024, 0.78, 0.80), (2048, 0.75, 0.77)])
def test_real_kitti_scans(kitti_root: Path, cols: int, low: float, high: float) -> None:
    """KITTI HDL-64E scans: valid fraction 0.785-0.790 at 64x1024 and 0.753-0.759 at
    64x2048 over the six samples (uneven laser spacing leaves rows half empty, see the module
    doc); the lowest rows see the ground about 1.73 m below the sensor, a few metres away."""
    params = RangeImageParams.from_config({"cols": cols})
    scans = sorted((kitti_root / "velodyne_unposed").glob("*.bin"))
    assert len(scans) == 6
    for scan in scans:
        image = project_scan(scan, params)
        assert low <= image[2].mean() <= high, scan
        reference = _reference(np.fromfile(scan, "<f4").reshape(-1, 4), 64, cols)
        got = image[0][image[2] == 1]
        # the same pixels up to points on a bin edge (float32 vs float64 angles)
        assert abs(len(got) - len(reference)) <= 0.002 * len(reference)
        mine = pd.Series(got, pd.MultiIndex.from_arrays(np.nonzero(image[2] == 1)))
        both = reference.index.intersection(mine.index)
        close = np.isclose(mine[both].to_numpy(), reference[both].to_numpy(), rtol=1e-5)
        assert close.mean() > 0.998
        # the lowest 8 rows: ground, seen 4-8 m away; height = range * sin(row-centre elev)
        centre = np.radians(3.0 - (np.arange(56, 64) + 0.5) * 28.0 / 64)
        valid = image[2, 56:] == 1
        height = (image[0, 56:] * np.sin(centre)[:, None])[valid]
        assert -2.0 < np.median(height) < -1.5
        assert 4.0 < np.median(image[0, 56:][valid]) < 8.0


def test_bad_scans_name_the_file(tmp_path: Path) -> None:
    params = RangeImageParams.from_config(SMALL)
    odd = tmp_path / "odd.bin"
    odd.write_bytes(b"\0" * 20)
    with pytest.raises(
        KittiFormatError, match=r"odd\.bin: 20 bytes, expected a non-zero multiple of 16"
    ):
        project_scan(odd, params)
    empty = tmp_path / "empty.bin"
    empty.write_bytes(b"")
    with pytest.raises(KittiFormatError, match=r"empty\.bin: 0 bytes"):
        project_scan(empty, params)
    bad = tmp_path / "nan.bin"
    np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0], [1, np.inf, 0, 0]], "<f4").tofile(bad)
    with pytest.raises(KittiFormatError, match=r"nan\.bin: point 1 is not finite"):
        project_scan(bad, params)
    with pytest.raises(DatasetError, match=r"^mem: point 2 is not finite"):
        project(
            np.array([[1, 2, 3, 0], [1, 2, 3, 0], [0, 0, np.inf, 0]], np.float32), params, "mem"
        )
    with pytest.raises(DatasetError, match=r"mem: points of shape \(0, 4\)"):
        project(np.zeros((0, 4), np.float32), params, "mem")
