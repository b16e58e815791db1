"""Velodyne scan of the world by exact ray casting against the visible polygons.

The beams form a 64 × A panorama (elevation × azimuth). A ray from the velodyne origin hits a
convex polygon with corners ``a_i`` exactly when it lies inside the cone they span: all
``dir·(a_i × a_{i+1})`` share one sign, and the plane is in front (range > 0). Each polygon
is tested only on the azimuth columns it can cover (the complement of the largest gap
between its corners' azimuths, or every column when it surrounds the sensor, as the road
under the car does), and a per-beam range buffer keeps the nearest hit. Ranges and
silhouettes are therefore exact; noise is added afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamperf.synth.polygons import Polygons
from slamperf.synth.raster import to_camera
from slamperf.synth.rig import LidarModel


@dataclass(frozen=True)
class Scan:
    """``points``: (N, 4) float32 x, y, z (velodyne frame, metres), reflectance in [0, 1];
    ``ids``: (N,) polygon index of each point."""

    points: np.ndarray
    ids: np.ndarray


def _columns(azimuth: np.ndarray, n_cols: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    """First and one-past-last column (Q,) each polygon can cover, from its corners'
    azimuths (Q, 4) in [0, 2π): the complement of the largest gap between them, or every
    column when no gap reaches π (the polygon surrounds the sensor's vertical axis). The
    range may wrap (start > end); the caller splits it."""
    srt = np.sort(azimuth, axis=1)
    gaps = np.diff(np.concatenate([srt, srt[:, :1] + 2 * np.pi], axis=1), axis=1)
    i = np.argmax(gaps, axis=1)
    rows = np.arange(len(srt))
    start = srt[rows, (i + 1) % srt.shape[1]]
    end = srt[rows, i]
    c0 = np.floor(start / step).astype(np.int64)
    c1 = np.minimum(np.ceil(end / step).astype(np.int64) + 1, n_cols)
    surround = gaps[rows, i] < np.pi
    return np.where(surround, 0, c0), np.where(surround, n_cols, c1)


class LidarRenderer:
    """Casts the 64 × A beams of ``model`` (beam-major order as ``model.directions()``)."""

    def __init__(self, model: LidarModel) -> None:
        self.model = model
        self.step = np.deg2rad(model.azimuth_step_deg)
        dirs = model.directions()
        self.n_cols = len(dirs) // 64
        self.dirs = dirs
        self.grid = np.ascontiguousarray(dirs.reshape(64, self.n_cols, 3).transpose(2, 0, 1))

    def scan(
        self,
        polys: Polygons,
        velo_from_world: np.ndarray,
        rng: np.random.Generator,
        range_noise: float,
        drop_density: float = 0.0,
    ) -> Scan:
        """Cast every beam from the pose ``velo_from_world`` (4, 4); Gaussian range noise of
        ``range_noise`` m; ``drop_density`` (1/m) loses returns as fog does, with
        probability ``1 − exp(−density·range)``."""
        verts, normal, offset = to_camera(polys, velo_from_world[:3, :3], velo_from_world[:3, 3])
        best = np.full((64, self.n_cols), np.inf)
        ids = np.full((64, self.n_cols), -1, dtype=np.int64)
        # Per polygon a (3, 5) matrix: the four edge normals a_i × a_{i+1} and the plane
        # normal, so one matmul gives every beam's edge functions and range denominator.
        edges = np.cross(verts, np.roll(verts, -1, axis=1))
        mats = np.concatenate([edges, normal[:, None, :]], axis=1)  # (Q, 5, 3)
        azimuth = np.mod(np.arctan2(verts[..., 1], verts[..., 0]), 2 * np.pi)
        first, last = _columns(azimuth, self.n_cols, self.step)
        near = np.linalg.norm(verts, axis=2).min(axis=1) < self.model.max_range + 10
        origin = -velo_from_world[:3, :3].T @ velo_from_world[:3, 3]
        cast = near & (np.abs(offset) > 1e-6) & polys.facing(origin)
        for q in np.flatnonzero(cast).tolist():
            c0, c1 = int(first[q]), int(last[q])
            spans = [(c0, c1)] if c0 < c1 else [(c0, self.n_cols), (0, c1)]
            for a, b in spans:
                g = self.grid[:, :, a:b]
                res = np.tensordot(mats[q], g, axes=1)  # (5, 64, b − a)
                lo = np.minimum(np.minimum(res[0], res[1]), np.minimum(res[2], res[3]))
                hi = np.maximum(np.maximum(res[0], res[1]), np.maximum(res[2], res[3]))
                inside = (lo >= 0) | (hi <= 0)
                with np.errstate(divide="ignore"):
                    r = offset[q] / res[4]
                best_v = best[:, a:b]
                upd = inside & (r > 0) & (r < best_v)
                best_v[upd] = r[upd]
                ids[:, a:b][upd] = q
        flat = np.flatnonzero(ids.reshape(-1) >= 0)
        hit = ids.reshape(-1)[flat]  # the polygon each return hit
        exact = best.reshape(-1)[flat]
        measured = exact + rng.standard_normal(len(exact)) * range_noise
        ok = (measured > self.model.min_range) & (measured < self.model.max_range)
        if drop_density > 0:
            ok &= rng.random(len(measured)) > 1.0 - np.exp(-drop_density * exact)
        refl = np.clip(polys.reflect[hit] + 0.05 * rng.standard_normal(len(hit)), 0.0, 1.0)
        pts = np.concatenate([self.dirs[flat] * measured[:, None], refl[:, None]], axis=1)[ok]
        return Scan(pts.astype(np.float32), hit[ok])
