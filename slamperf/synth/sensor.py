"""Camera sensor effects: fog, exposure, low light, motion blur and noise, then 8-bit output.

Applied to the rendered intensity (0–255 scale) of one camera, in the order light meets a
sensor: fog (by depth), scene-to-sensor gain (low light, under/over-exposure), optics
(a slight blur that also anti-aliases edges), motion blur, noise, clipping and rounding.
Strengths are in [0, 1]; ``pixel_scale`` is 1 at full and 0.5 at half resolution so blur
lengths are the same angle at both.
"""

from __future__ import annotations

import cv2
import numpy as np

from slamperf.synth.conditions import Condition

FOG_INTENSITY = 170.0
FOG_DENSITY = 0.25  # 1/m at strength 1: contrast halves every ~2.8 m
BASE_NOISE = 1.2  # grey levels of read noise on every frame


def fog_density(strength: float) -> float:
    """Extinction coefficient (1/m) of fog of ``strength``; also used for lidar dropouts."""
    return FOG_DENSITY * strength


def expose(
    image: np.ndarray,
    depth: np.ndarray,
    strengths: dict[Condition, float],
    rng: np.random.Generator,
    pixel_scale: float,
    blur_angle: float,
) -> np.ndarray:
    """(H, W) uint8 image from (H, W) float32 intensity and depth (metres, inf for sky)."""
    img = image
    fog = strengths[Condition.FOG]
    if fog > 0:
        keep = np.exp(-fog_density(fog) * np.minimum(depth, 1e4)).astype(np.float32)
        img = img * keep + FOG_INTENSITY * (1.0 - keep)
    over = strengths[Condition.OVER_EXPOSURE]
    gain = (
        (1.0 - 0.9 * strengths[Condition.LOW_LIGHT])
        * (1.0 - 0.8 * strengths[Condition.UNDER_EXPOSURE])
        * (1.0 + 5.0 * over)
    )
    # Over-exposure also lifts the blacks (flare), so all but the darkest surfaces clip.
    img = img * np.float32(gain) + np.float32(60.0 * over)
    img = cv2.GaussianBlur(img, (0, 0), 0.7 * pixel_scale * 2)
    length = int(round(44.0 * pixel_scale * strengths[Condition.MOTION_BLUR]))
    if length >= 2:
        kernel = np.zeros((length, length), np.float32)
        c = (length - 1) / 2
        dx, dy = np.cos(blur_angle) * c, np.sin(blur_angle) * c
        cv2.line(kernel, (round(c - dx), round(c - dy)), (round(c + dx), round(c + dy)), 1.0, 1)
        img = cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)
    sigma = (
        BASE_NOISE + 22.0 * strengths[Condition.SENSOR_NOISE] + 5.0 * strengths[Condition.LOW_LIGHT]
    )
    img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(sigma)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
