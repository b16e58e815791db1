"""Render one grayscale camera view of the world: rasterise, then texture and light each pixel.

Texture coordinates are recovered per pixel from its depth: with ``X_cam = z·r``,
``r = [(u−cx)/fx, (v−cy)/fy, 1]``, a texture coordinate ``axis·(X_world − origin)`` is
``z·(R·axis)·r + axis·(C − origin)`` (C the camera centre), so each polygon needs 4
numbers per axis, gathered per pixel; all per-pixel work is float32 on the image grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slamperf.synth.polygons import Polygons
from slamperf.synth.raster import Pinhole, rasterize
from slamperf.synth.textures import shade_materials, sky


@dataclass(frozen=True)
class View:
    """``image``: (H, W) float32 intensity before sensor effects (0–255 scale, unclipped);
    ``depth``: (H, W) float64 metres along the optical axis (inf for sky); ``ids``: polygon
    index per pixel into the polygons given (−1 for sky)."""

    image: np.ndarray
    depth: np.ndarray
    ids: np.ndarray


def render_view(polys: Polygons, cam_from_world: np.ndarray, cam: Pinhole) -> View:
    """Render ``polys`` seen by ``cam`` at the (4, 4) pose ``cam_from_world`` (world → camera)."""
    rot, trans = cam_from_world[:3, :3], cam_from_world[:3, 3]
    centre = -rot.T @ trans
    shown = np.flatnonzero(polys.facing(centre))
    polys = polys.take(shown)
    raster = rasterize(polys, rot, trans, cam)
    hit = raster.ids >= 0
    q = np.where(hit, raster.ids, 0)
    xs = ((np.arange(cam.width) - cam.cx) / cam.fx).astype(np.float32)[None, :]
    ys = ((np.arange(cam.height) - cam.cy) / cam.fy).astype(np.float32)[:, None]
    depth = np.where(hit, 1.0 / np.where(hit, raster.invz, 1.0), np.inf)
    if len(polys):
        # Per polygon: R·axis_u, axis_u·(C − o), R·axis_v, axis_v·(C − o), R·n, shade.
        coef = np.concatenate(
            [
                polys.axis_u @ rot.T,
                np.einsum("ij,ij->i", polys.axis_u, centre - polys.origin)[:, None],
                polys.axis_v @ rot.T,
                np.einsum("ij,ij->i", polys.axis_v, centre - polys.origin)[:, None],
                polys.normal @ rot.T,
                polys.shade[:, None],
            ],
            axis=1,
        ).T.astype(np.float32)
        c = coef[:, q]  # (12, H, W), contiguous per coefficient
        z = np.where(hit, depth, 0.0).astype(np.float32)
        tu = z * (c[0] * xs + c[1] * ys + c[2]) + c[3]
        tv = z * (c[4] * xs + c[5] * ys + c[6]) + c[7]
        cos = np.abs(c[8] * xs + c[9] * ys + c[10]) / np.sqrt(xs * xs + ys * ys + 1)
        footprint = z / (np.float32(cam.fx) * np.maximum(cos, np.float32(0.1)))
        image = shade_materials(q, polys.material, polys.params, tu, tv, footprint) * c[11]
    else:
        image = np.zeros((cam.height, cam.width), np.float32)
    # Sky: world direction of each background pixel's ray (rows of rot: camera axes in world).
    rows, cols = np.nonzero(~hit)
    if len(rows):
        x, y = xs[0, cols], ys[rows, 0]
        d = np.stack([x, y, np.ones_like(x)], axis=1) @ rot.astype(np.float32)
        norm = np.sqrt((d * d).sum(axis=1))
        image[rows, cols] = sky(-d[:, 1] / norm, np.arctan2(d[:, 0], d[:, 2]))
    return View(image.astype(np.float32), depth, np.where(hit, shown[q], -1).astype(np.int32))
