"""Z-buffered rasterisation of planar polygons into a pinhole camera: polygon id + inverse depth.

For a plane ``n_c·X = d_c`` in camera coordinates the inverse depth of the pixel (u, v) is
affine in (u, v): ``1/z = (n_c·[(u−cx)/fx, (v−cy)/fy, 1]) / d_c``. So each polygon costs one
OpenCV polygon fill for its coverage mask plus one affine expression over its bounding box;
depth is exact (no interpolation error), which the geometry test relies on. Pixel (u, v)
integer coordinates are pixel centres, as KITTI's projection matrices assume.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slamperf.synth.polygons import Polygons

_SHIFT = 4  # sub-pixel bits for cv2.fillConvexPoly


@dataclass(frozen=True)
class Pinhole:
    """Intrinsics (pixels) and image size of a camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


@dataclass(frozen=True)
class Raster:
    """``ids``: (H, W) int32 index into the rasterised :class:`Polygons` (−1: nothing hit);
    ``invz``: (H, W) float64 inverse depth along the optical axis, 1/m (0 where nothing)."""

    ids: np.ndarray
    invz: np.ndarray


def to_camera(polys: Polygons, rot: np.ndarray, trans: np.ndarray) -> tuple[np.ndarray, ...]:
    """Corners (Q, 4, 3) and planes (normal (Q, 3), offset (Q,)) in a camera with
    ``X_cam = rot @ X_world + trans``."""
    verts = polys.verts @ rot.T + trans
    normal = polys.normal @ rot.T
    offset = polys.offset + normal @ trans
    return verts, normal, offset


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman clip of a (k, 3) polygon to z ≥ near; may return < 3 points."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)


def rasterize(
    polys: Polygons, rot: np.ndarray, trans: np.ndarray, cam: Pinhole, near: float = 0.3
) -> Raster:
    """Nearest polygon and its inverse depth at every pixel of ``cam`` posed at (rot, trans)."""
    w, h = cam.width, cam.height
    ids = np.full((h, w), -1, dtype=np.int32)
    invz = np.zeros((h, w), dtype=np.float64)
    if len(polys) == 0:
        return Raster(ids, invz)
    verts, normal, offset = to_camera(polys, rot, trans)
    z = verts[..., 2]
    zsafe = np.maximum(z, near)
    u = cam.fx * verts[..., 0] / zsafe + cam.cx
    v = cam.fy * verts[..., 1] / zsafe + cam.cy
    front = z.min(axis=1) >= near
    # Cull: behind, edge-on (plane through the centre), or wholly outside the image.
    keep = (z.max(axis=1) >= near) & (np.abs(offset) > 1e-6)
    outside = (u.max(1) < -0.5) | (u.min(1) > w - 0.5) | (v.max(1) < -0.5) | (v.min(1) > h - 0.5)
    keep &= ~(front & outside)
    us = np.arange(w, dtype=np.float64)
    vs = np.arange(h, dtype=np.float64)
    # invz = A·u + B·v + C per polygon.
    a_coef = normal[:, 0] / (cam.fx * offset)
    b_coef = normal[:, 1] / (cam.fy * offset)
    c_coef = (
        normal[:, 2] - normal[:, 0] * cam.cx / cam.fx - normal[:, 1] * cam.cy / cam.fy
    ) / offset
    pts_all = np.round(np.stack([u, v], axis=-1) * (1 << _SHIFT)).astype(np.int64)
    lo = np.floor(np.stack([u.min(1), v.min(1)], axis=1)).astype(np.int64)
    hi = np.ceil(np.stack([u.max(1), v.max(1)], axis=1)).astype(np.int64) + 1
    mask = np.zeros((h, w), dtype=np.uint8)
    for q in np.flatnonzero(keep).tolist():
        if front[q]:
            pts = pts_all[q]
            x0, y0 = max(int(lo[q, 0]), 0), max(int(lo[q, 1]), 0)
            x1, y1 = min(int(hi[q, 0]), w), min(int(hi[q, 1]), h)
        else:
            clipped = _clip_near(verts[q], near)
            if len(clipped) < 3:
                continue
            cu = cam.fx * clipped[:, 0] / clipped[:, 2] + cam.cx
            cv = cam.fy * clipped[:, 1] / clipped[:, 2] + cam.cy
            x0, x1 = max(int(np.floor(cu.min())), 0), min(int(np.ceil(cu.max())) + 1, w)
            y0, y1 = max(int(np.floor(cv.min())), 0), min(int(np.ceil(cv.max())) + 1, h)
            pts = np.round(np.stack([cu, cv], axis=1) * (1 << _SHIFT)).astype(np.int64)
        if x0 >= x1 or y0 >= y1:
            continue
        # Vertices just past the near plane project far out; keep OpenCV's fixed point in range.
        cv2.fillConvexPoly(
            mask, np.clip(pts, -(1 << 28), 1 << 28).astype(np.int32), 1, cv2.LINE_8, _SHIFT
        )
        cover = mask[y0:y1, x0:x1]
        sub = a_coef[q] * us[None, x0:x1] + b_coef[q] * vs[y0:y1, None] + c_coef[q]
        zb = invz[y0:y1, x0:x1]
        upd = (cover > 0) & (sub > zb)
        cover[:] = 0
        zb[upd] = sub[upd]
        ids[y0:y1, x0:x1][upd] = q
    return Raster(ids, invz)
