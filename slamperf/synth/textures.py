"""Procedural materials evaluated at surface points in texture coordinates (metres).

One fixed, tileable, band-limited noise table (built once from a fixed seed, so it is the
same for every world) is sampled with ``cv2.remap`` (bilinear, wrapping). Fine detail fades
out when a pixel's footprint exceeds its scale, which stands in for mip-mapping: without it
far surfaces alias into flicker that no real camera shows and that would confuse ORB.
Material parameters (``params`` columns) are documented per material in :data:`PARAMS`.
"""

from __future__ import annotations

import enum
import functools

import cv2
import numpy as np
import numpy.typing as npt

N_PARAMS = 6
#: params columns: 0 base intensity (0–255), 1 detail in [0, 1] (1 = full texture, 0 = blank),
#: 2–5 material specific (facade: window spacing u, v, ground-floor height, phase; vehicle:
#: height; road: lateral of the centre line).
PARAMS = ("base", "detail", "p0", "p1", "p2", "p3")
_TABLE = 512
_CHUNK = 4096


class Material(enum.IntEnum):
    """Surface kinds, each with its own procedural texture."""

    ROAD = 0
    SIDEWALK = 1
    FACADE = 2
    GRASS = 3
    VEHICLE = 4
    TRUCK = 5
    BARK = 6
    FOLIAGE = 7
    PLAZA = 8


@functools.cache
def noise_table() -> np.ndarray:
    """(512, 512) float32 tileable smooth noise, zero mean, unit std, features ≈ 3 texels."""
    rng = np.random.default_rng(20240611)
    white = rng.standard_normal((_TABLE, _TABLE))
    f = np.fft.fftfreq(_TABLE)
    r2 = f[:, None] ** 2 + f[None, :] ** 2
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-r2 * (2 * np.pi * 1.2) ** 2 / 2)))
    smooth = (smooth - smooth.mean()) / smooth.std()
    return smooth.astype(np.float32)


def noise(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear noise at texel coordinates ``u``, ``v`` (same 1-D or 2-D shape, any real
    values: ``cv2.remap`` wraps them onto the tileable table)."""
    shape = np.shape(u)
    mu = np.asarray(u, np.float32)
    mv = np.asarray(v, np.float32)
    if mu.ndim == 1:  # remap wants a 2-D map of at most 32767 columns
        n = len(mu)
        rows = -(-n // _CHUNK)
        pu = np.zeros(rows * _CHUNK, np.float32)
        pv = np.zeros(rows * _CHUNK, np.float32)
        pu[:n], pv[:n] = mu, mv
        mu, mv = pu.reshape(rows, _CHUNK), pv.reshape(rows, _CHUNK)
        if n == 0:
            return np.zeros(0, np.float32)
    out = cv2.remap(noise_table(), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[: int(np.prod(shape))].reshape(shape)


def fade(footprint: np.ndarray, scale: float) -> np.ndarray:
    """Weight of noise with texels of ``scale`` metres: 1, falling to 0 once the pixel
    footprint (metres) passes ~1.5 texels (the band limit of the table's ≈ 3-texel features)."""
    return np.clip(np.float32(2.5) - footprint * np.float32(1.0 / scale), 0.0, 1.0)


def cell_hash(a: npt.ArrayLike, b: npt.ArrayLike, c: npt.ArrayLike = 0.0) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell (a, b, c)."""
    ia = np.asarray(a).astype(np.int64)
    ib = np.asarray(b).astype(np.int64)
    ic = np.floor(np.asarray(c)).astype(np.int64)
    h = (ia * 73856093) ^ (ib * 19349663) ^ (ic * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / np.float32(65536.0)


#: Contrast (grey levels per unit noise) of the medium (0.3 m), fine (0.05 m) and coarse
#: (2 m) noise layers per material.
_LAYERS = np.zeros((len(Material), 3), np.float32)
_LAYERS[Material.ROAD] = (14, 10, 9)
_LAYERS[Material.SIDEWALK] = (4, 6, 5)
_LAYERS[Material.FACADE] = (12, 7, 6)
_LAYERS[Material.GRASS] = (18, 18, 14)
_LAYERS[Material.VEHICLE] = (6, 4, 0)
_LAYERS[Material.TRUCK] = (30, 20, 0)
_LAYERS[Material.BARK] = (18, 10, 0)
_LAYERS[Material.FOLIAGE] = (35, 25, 10)
_LAYERS[Material.PLAZA] = (12, 14, 8)


def _road(u, v, p, val):
    d = p[1]
    # Dashes (strong corners) only where the road is not blanked; edge lines stay.
    dash = (np.abs(u - p[2]) < 0.08) & (np.mod(v, 9.0) < 3.0) & (d > 0.5)
    edge = (np.abs(u - 4.3) < 0.08) | (np.abs(u + 7.0) < 0.08)
    return np.where(dash | edge, 190 + 25 * d, val)


def _sidewalk(u, v, p, val):
    base, d = p[0], p[1]
    grout = (np.mod(u, 0.5) < 0.03) | (np.mod(v, 0.5) < 0.03)
    tile = val + d * 20 * (cell_hash(u // 0.5, v // 0.5) - 0.5)
    return np.where(grout & (d > 0.2), base - 40 * d, tile)


def _facade(u, v, p, val):
    d, sx, sy, gf, phase = (p[i] for i in range(1, 6))
    uu = u + phase
    col, fu = np.divmod(uu, sx)
    fu = fu / sx
    row, fv = np.divmod(v - gf, sy)
    fv = fv / sy
    upper = v > gf
    has = upper & (cell_hash(col, row, phase) < d)
    win = has & (fu > 0.22) & (fu < 0.78) & (fv > 0.2) & (fv < 0.75)
    frame = has & (fu > 0.17) & (fu < 0.83) & (fv > 0.15) & (fv < 0.8) & ~win
    ledge = upper & (fv < 0.05) & (d > 0.3)
    glass = 30 + 60 * cell_hash(col, row, phase + 5)
    hd = cell_hash(col, -7, phase)
    door = ~upper & (fu > 0.32) & (fu < 0.68) & (v < 2.3) & (hd < 0.35 * d)
    shop = (
        ~upper & ~door & (fu > 0.1) & (fu < 0.9) & (v > 0.7) & (v < gf - 0.5) & (hd > 1 - 0.6 * d)
    )
    out = np.where(frame, val + 45, val)
    out = np.where(ledge, val - 30, out)
    out = np.where(win | shop, glass + 0.3 * (val - p[0]), out)
    return np.where(door, 45 + 20 * cell_hash(col, 3, phase), out)


def _vehicle(u, v, p, val):
    base, d, height = p[0], p[1], p[2]
    band = (v > 0.6 * height) & (v < 0.92 * height)
    glass = base - d * (base - 35) + 0.5 * (val - base)  # windows fade into the body when blank
    return np.where(band, glass, np.where(v < 0.3, base - d * (base - 28), val))


def _truck(u, v, p, val):
    return np.where(np.mod(v, 1.2) < 0.12, p[0] - 60, val)


_PATTERNS = {
    Material.ROAD: _road,
    Material.SIDEWALK: _sidewalk,
    Material.FACADE: _facade,
    Material.VEHICLE: _vehicle,
    Material.TRUCK: _truck,
}


def shade_materials(
    poly: np.ndarray,
    material: np.ndarray,
    params: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    footprint: np.ndarray,
) -> np.ndarray:
    """Intensity (0–255 scale, unclipped) of surface points, same shape as ``u``.

    ``poly``: index of each point's polygon; ``material`` (Q,) and ``params``
    (Q, N_PARAMS) per polygon; ``u``/``v`` texture coordinates in metres and ``footprint``
    metres seen by one pixel there (float32, the shape of ``poly``: 1-D or an image). The
    noise layers are evaluated for every point at once (cheap on an image grid), with their
    per-polygon contrast gathered in one go; the material patterns (markings, tiles,
    windows…) only on their own points.
    """
    layers = params[:, 1:2] * _LAYERS[material]  # detail × per-material contrast, (Q, 3)
    coef = np.concatenate([params[:, :1], layers], axis=1).T.astype(np.float32)[:, poly]
    val = (
        coef[0]
        + coef[1] * noise(u * np.float32(1 / 0.3), v * np.float32(1 / 0.3)) * fade(footprint, 0.3)
        + coef[2] * noise(u * np.float32(20.0) + 37, v * np.float32(20.0)) * fade(footprint, 0.05)
        + coef[3] * noise(u * np.float32(0.5) + 11, v * np.float32(0.5))
    )
    flat_q = poly.reshape(-1)
    flat_m = material[flat_q]
    flat_u, flat_v, flat_val = u.reshape(-1), v.reshape(-1), val.reshape(-1)
    for mat, pattern in _PATTERNS.items():
        sel = np.flatnonzero(flat_m == mat)
        if len(sel):
            prm = params[flat_q[sel]].T.astype(np.float32)
            flat_val[sel] = pattern(flat_u[sel], flat_v[sel], prm, flat_val[sel])
    return val


def sky(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    """Sky intensity for view directions: brighter towards the horizon, faint clouds."""
    clouds = noise(azimuth * np.float32(40.0), elevation * np.float32(80.0) + 100)
    return 215 - 70 * np.clip(elevation, 0, 1) + 10 * clouds
