"""The KITTI sensor rig: stereo cameras (P0–P3), the velodyne→cam-0 transform and the beam layout.

Frames: camera 0 is x right, y down, z forward (metres); the velodyne is x forward, y left,
z up. ``Tr`` maps velodyne points into camera 0 (``X_c0 = Tr @ X_velo``), as in KITTI's
``calib.txt``. Values are KITTI odometry sequence 00's published calibration, except the
stereo baseline, which is exactly 0.54 m.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from slamperf.kitti import Calib

#: KITTI full-resolution image size (sequences 00–02) and intrinsics, pixels.
FULL_WIDTH, FULL_HEIGHT = 1241, 376
FX, CX, CY = 718.856, 607.1928, 185.2157
BASELINE = 0.54
#: Colour-camera offsets of KITTI's P2/P3 (fourth column), kept for the calib file's form.
P2_T = np.array([45.38225, -0.1130887, 0.003779761])
P3_T = np.array([-337.2877, 2.369057, 0.004915215])
#: KITTI sequence 00 velodyne→cam-0 (3×4), metres.
TR_KITTI = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    ]
)
#: Camera-0 height above the road, metres (KITTI's camera sits at about 1.65 m).
CAMERA_HEIGHT = 1.65


class Resolution(enum.Enum):
    """Image resolution: KITTI's full 1241×376 or half (620×188, intrinsics scaled by 0.5)."""

    FULL = "full"
    HALF = "half"

    @property
    def scale(self) -> float:
        return 1.0 if self is Resolution.FULL else 0.5


def _orthonormal(m: np.ndarray) -> np.ndarray:
    """Nearest rotation to ``m`` (KITTI prints Tr with ~10 digits, so it is only nearly one)."""
    u, _, vt = np.linalg.svd(m)
    return u @ vt


@dataclass(frozen=True)
class Rig:
    """Image size and calibration of one resolution; ``calib`` is what ``calib.txt`` holds."""

    width: int
    height: int
    calib: Calib

    @property
    def fx(self) -> float:
        return self.calib.fx

    @property
    def fy(self) -> float:
        return self.calib.fy

    @property
    def cx(self) -> float:
        return self.calib.cx

    @property
    def cy(self) -> float:
        return self.calib.cy

    @property
    def baseline(self) -> float:
        return self.calib.baseline

    @property
    def tr(self) -> np.ndarray:
        """(4, 4) velodyne → camera 0."""
        assert self.calib.Tr is not None
        return self.calib.Tr


def make_rig(resolution: Resolution) -> Rig:
    """KITTI rig at ``resolution``; half resolution scales rows 0–1 of every P by 0.5."""
    s = resolution.scale
    k = np.array([[FX, 0.0, CX], [0.0, FX, CY], [0.0, 0.0, 1.0]])
    scale = np.diag([s, s, 1.0])
    p0 = scale @ np.hstack([k, np.zeros((3, 1))])
    p1 = p0.copy()
    p1[0, 3] = -p0[0, 0] * BASELINE
    p2 = scale @ np.hstack([k, P2_T[:, None]])
    p3 = scale @ np.hstack([k, P3_T[:, None]])
    tr = np.eye(4)
    tr[:3, :3] = _orthonormal(TR_KITTI[:, :3])
    tr[:3, 3] = TR_KITTI[:, 3]
    width = int(FULL_WIDTH * s)
    height = int(FULL_HEIGHT * s)
    return Rig(width, height, Calib(P0=p0, P1=p1, P2=p2, P3=p3, Tr=tr))


@dataclass(frozen=True)
class LidarModel:
    """HDL-64E-like beam layout: 64 elevations (degrees, +2 … −24.8) × azimuth steps.

    KITTI's HDL-64E fires about every 0.09° (4000 azimuths a turn); the default here is
    0.4° (900 azimuths, 57,600 beams) so a frame renders in well under 0.1 s; pass
    ``azimuth_step_deg=0.09`` for full density.
    """

    azimuth_step_deg: float = 0.4
    max_range: float = 120.0
    min_range: float = 2.5
    range_noise: float = 0.02

    def elevations_deg(self) -> np.ndarray:
        """(64,) beam elevations: 32 upper beams 1/3° apart from +2°, 32 lower to −24.8°."""
        upper = 2.0 - np.arange(32) * (10.33 / 31)
        lower = np.linspace(-8.83, -24.8, 32)
        return np.concatenate([upper, lower])

    def directions(self) -> np.ndarray:
        """(64·A, 3) unit beam directions in the velodyne frame, beam-major, azimuth 0 forward."""
        az = np.deg2rad(np.arange(0.0, 360.0, self.azimuth_step_deg))
        el = np.deg2rad(self.elevations_deg())
        ce, se = np.cos(el)[:, None], np.sin(el)[:, None]
        d = np.stack(
            [ce * np.cos(az)[None], ce * np.sin(az)[None], np.broadcast_to(se, (64, len(az)))],
            axis=-1,
        )
        return d.reshape(-1, 3)
