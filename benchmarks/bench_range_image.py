"""Range-image projection of one HDL-64E scan (~120k points): target under 5 ms on one thread;
the lidar cache's training input against projecting each scan per item: target >= 10x.

The lidar cache projects every scan of a study once, and an online lidar predictor projects
each scan as it arrives, so the projection must stay a small part of a 100 ms scan period.
Figures: the best and median time of :func:`slamperf.cache.range_image.project` at 64x1024
and 64x2048, and their ratio to reading the same scan and taking each point's norm (a
baseline that scales with the machine's load the same way, so the ratio is comparable
across busy and idle runs). Uses the real KITTI scans in ../shared/data/kitti when present,
else a synthetic 64-ring scan of the same size.

The input comparison reads every frame of the bench world's label table
(``_trained_model.labelled_world``, synthetic scans) through
:class:`slamperf.train.data.LidarDataset` (decode + project per item, what training does
without ``train.lidar_cache``) and :class:`slamperf.cache.dataset.CachedLidarDataset`, each
twice (the second pass is timed, both from the page cache), at the default range image;
the cache's build time is reported beside the ratio.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread, as the target says

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_result  # noqa: E402
from _trained_model import labelled_world  # noqa: E402

from slamperf.cache.cache import LidarParams, build_cache  # noqa: E402
from slamperf.cache.dataset import CachedLidarDataset  # noqa: E402
from slamperf.cache.range_image import RangeImageParams, project  # noqa: E402
from slamperf.label.table import read_rows  # noqa: E402
from slamperf.train.data import LidarDataset  # noqa: E402

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti" / "velodyne_unposed"
REPEATS = 50


def synthetic(path: Path) -> Path:
    """64 rings from +2° to -24.8°, 1900 azimuths each, ranges 5-60 m (~122k points)."""
    rng = np.random.default_rng(0)
    elev = np.radians(np.linspace(2.0, -24.8, 64))[:, None]
    az = np.linspace(-np.pi, np.pi, 1900, endpoint=False)[None, :]
    r = rng.uniform(5.0, 60.0, (64, 1900))
    pts = np.stack(
        [r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev),
         rng.uniform(0, 1, (64, 1900))], axis=-1,
    )  # fmt: skip
    pts.reshape(-1, 4).astype("<f4").tofile(path)
    return path


def timings(fn: Callable[[], object]) -> tuple[float, float]:
    """(best, median) of REPEATS calls in milliseconds, after one warm-up."""
    fn()
    times = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * min(times), 1e3 * float(np.median(times))


def _read_all(dataset: LidarDataset | CachedLidarDataset) -> float:
    """Seconds to read every item of ``dataset`` once (after one untimed pass)."""
    n = len(dataset)
    for i in range(n):
        dataset[i]
    start = time.perf_counter()
    for i in range(n):
        dataset[i]
    return time.perf_counter() - start


def input_ratio(tmp: Path) -> dict[str, object]:
    """Per-item decode + projection vs the lidar cache, over the bench world's table."""
    table = labelled_world()
    frame = read_rows(table)
    params = RangeImageParams.from_config()
    start = time.perf_counter()
    build_cache(table, tmp / "lidar-cache", LidarParams(params), workers=1)
    build_s = time.perf_counter() - start
    direct = _read_all(LidarDataset(frame, params))
    cached = _read_all(CachedLidarDataset(frame, tmp / "lidar-cache", params, 5))
    return {
        "input_frames": len(frame),
        "input_range_image": [params.rows, params.cols],
        "input_per_item_ms": round(1e3 * direct / len(frame), 3),
        "input_cached_ms": round(1e3 * cached / len(frame), 4),
        "input_cached_speedup": round(direct / cached, 1),
        "input_cached_at_least_10x": direct / cached >= 10,
        "input_cache_build_s": round(build_s, 2),
    }


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        scans = sorted(REAL.glob("*.bin")) if REAL.is_dir() else []
        scan = scans[0] if scans else synthetic(Path(tmp) / "scan.bin")
        points = np.fromfile(scan, "<f4").reshape(-1, 4)
        base_best, base_median = timings(
            lambda: np.linalg.norm(np.fromfile(scan, "<f4").reshape(-1, 4)[:, :3], axis=1)
        )
        figures: dict[str, object] = {
            "scan": scan.name if scans else "synthetic",
            "points": len(points),
            "baseline_read_and_norm_ms_best": round(base_best, 3),
        }
        for cols in (1024, 2048):
            params = RangeImageParams.from_config({"cols": cols})
            best, median = timings(lambda params=params: project(points, params))
            figures[f"project_64x{cols}_ms_best"] = round(best, 3)
            figures[f"project_64x{cols}_ms_median"] = round(median, 3)
            figures[f"project_64x{cols}_vs_baseline"] = round(best / base_best, 2)
            figures[f"project_64x{cols}_under_5ms"] = best < 5.0
        figures.update(input_ratio(Path(tmp)))
        figures["load_average_1min"] = os.getloadavg()[0]
    write_result("range_image", figures)


if __name__ == "__main__":
    main()
