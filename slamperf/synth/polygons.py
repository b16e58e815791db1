"""Planar convex polygons: the one primitive of the synthetic world.

Every surface (road strip, facade, car side) is a planar quad or triangle (a triangle repeats
its last vertex). Besides its corners a polygon carries its plane ``n·X = offset``, a texture
frame (``origin``, unit ``axis_u``/``axis_v``: texture coordinates are metres along them), a
material, material parameters, a lidar reflectivity and a shading factor. All coordinates are
in the KITTI world frame (camera 0 of frame 0: x right, y down, z forward), metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slamperf.synth.textures import N_PARAMS, Material

#: Direction of the sun in the world frame (y down, so the sun is above: negative y).
SUN = np.array([0.45, -0.8, 0.4]) / np.linalg.norm([0.45, -0.8, 0.4])
UP = np.array([0.0, -1.0, 0.0])
#: Boxes at least this tall (m) get no top face: no sensor (≤ 1.73 m up) can see it.
TOP_VISIBLE_BELOW = 2.5


@dataclass(frozen=True)
class Polygons:
    """Q polygons. ``verts`` (Q, 4, 3); ``normal``, ``origin``, ``axis_u``, ``axis_v`` (Q, 3);
    ``offset``, ``reflect``, ``shade`` (Q,); ``material`` (Q,) int16; ``params`` (Q, N_PARAMS);
    ``solid`` (Q,) bool: a face of a closed box, normal pointing out, so it can be culled when
    seen from behind (a box never shows its back faces)."""

    verts: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    material: np.ndarray
    params: np.ndarray
    reflect: np.ndarray
    shade: np.ndarray
    solid: np.ndarray

    def __len__(self) -> int:
        return len(self.offset)

    def facing(self, viewpoint: np.ndarray) -> np.ndarray:
        """(Q,) bool: not a solid face seen from behind from ``viewpoint`` (3,), world."""
        return ~self.solid | (self.normal @ viewpoint - self.offset > 0)

    def take(self, index: np.ndarray) -> Polygons:
        """The polygons at ``index`` (a new object)."""
        return Polygons(**{k: getattr(self, k)[index] for k in _FIELDS})

    @staticmethod
    def concat(parts: list[Polygons]) -> Polygons:
        """All polygons of ``parts`` in order."""
        return Polygons(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in _FIELDS})


_FIELDS = (
    "verts",
    "normal",
    "offset",
    "origin",
    "axis_u",
    "axis_v",
    "material",
    "params",
    "reflect",
    "shade",
    "solid",
)

_REFLECT = {
    Material.ROAD: 0.22,
    Material.SIDEWALK: 0.3,
    Material.FACADE: 0.45,
    Material.GRASS: 0.35,
    Material.VEHICLE: 0.6,
    Material.TRUCK: 0.55,
    Material.BARK: 0.3,
    Material.FOLIAGE: 0.25,
    Material.PLAZA: 0.3,
}


@dataclass
class PolygonBuilder:
    """Collects polygons one at a time (world building is not the hot path) into arrays."""

    rows: list[tuple] = field(default_factory=list)

    def quad(
        self,
        corners: np.ndarray,
        material: Material,
        params: tuple[float, ...],
        origin: np.ndarray,
        axis_u: np.ndarray,
        axis_v: np.ndarray,
        solid: bool = False,
    ) -> None:
        """Add a planar polygon with (3 or 4, 3) ``corners`` in order around its boundary;
        its normal follows the right-hand rule over that order."""
        corners = np.asarray(corners, dtype=np.float64)
        if len(corners) == 3:
            corners = np.vstack([corners, corners[2:]])
        normal = np.cross(corners[2] - corners[0], corners[3] - corners[1])
        if np.linalg.norm(normal) < 1e-9:
            normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        normal = normal / np.linalg.norm(normal)
        prm = np.zeros(N_PARAMS)
        prm[: len(params)] = params
        shade = 0.6 + 0.4 * abs(float(normal @ SUN))
        self.rows.append(
            (
                corners,
                normal,
                float(normal @ corners.mean(axis=0)),
                origin,
                axis_u,
                axis_v,
                int(material),
                prm,
                _REFLECT[material],
                shade,
                solid,
            )
        )

    def box(
        self,
        base: np.ndarray,
        forward: np.ndarray,
        size: tuple[float, float, float],
        material: Material,
        params: tuple[float, ...],
    ) -> None:
        """Add the four sides and (when it can be seen) the top of a box standing on ``base``
        (the centre of its bottom).

        ``forward`` is a horizontal unit vector along the box's length; ``size`` is
        (length, width, height) in metres. Side textures run along the length (u) and up (v,
        height above the bottom), so a vehicle's window band sits at a fixed height.
        """
        length, width, height = size
        right = np.cross(UP, forward)
        right /= np.linalg.norm(right)
        up = UP * height
        hl, hw = forward * (length / 2), right * (width / 2)
        c = [base - hl - hw, base + hl - hw, base + hl + hw, base - hl + hw]  # bottom ring
        for i in range(4):
            a, b = c[i], c[(i + 1) % 4]
            axis = (b - a) / np.linalg.norm(b - a)
            # The ring's order makes every side's and the top's normal point out of the box.
            self.quad(np.array([a, b, b + up, a + up]), material, params, a, axis, UP, True)
        if height < TOP_VISIBLE_BELOW:
            top = np.array([p + up for p in c])
            self.quad(top, material, params, top[0], forward, right, True)

    def build(self) -> Polygons:
        """Arrays of everything added so far (an empty set has Q = 0)."""
        if not self.rows:
            z3 = np.zeros((0, 3))
            return Polygons(
                np.zeros((0, 4, 3)),
                z3,
                np.zeros(0),
                z3,
                z3,
                z3,
                np.zeros(0, np.int16),
                np.zeros((0, N_PARAMS)),
                np.zeros(0),
                np.zeros(0),
                np.zeros(0, bool),
            )
        cols = list(zip(*self.rows, strict=True))
        return Polygons(
            verts=np.stack(cols[0]),
            normal=np.stack(cols[1]),
            offset=np.array(cols[2]),
            origin=np.stack(cols[3]).astype(np.float64),
            axis_u=np.stack(cols[4]).astype(np.float64),
            axis_v=np.stack(cols[5]).astype(np.float64),
            material=np.array(cols[6], dtype=np.int16),
            params=np.stack(cols[7]),
            reflect=np.array(cols[8]),
            shade=np.array(cols[9]),
            solid=np.array(cols[10], dtype=bool),
        )
