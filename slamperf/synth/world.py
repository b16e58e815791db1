"""The procedural street world built around one trajectory.

The street follows the camera path: a road (lanes, markings), sidewalks, building facades
(windows, doors, shop fronts, ledges; varying setbacks and heights, side walls at gaps),
parked cars, trees and lamp posts, open plazas, oncoming traffic, and sky (the renderer's
background). Across the street's cross-section, lateral offsets are metres to the right of
the camera path (camera 0 drives in the centre of the right lane).

World stretches (:mod:`slamperf.synth.conditions`) change it: texture-poor stretches blank
the walls, road, cars and trees and thin the clutter a little (0.3 × strength); lidar
corridors are long unbroken flat walls and open fields grass without buildings, both without
clutter or traffic (anything left there is what a lidar odometer holds on to, or smears
into its map). Ordinary frontages carry 1.5 m pilasters: without relief across the
direction of travel, flat walls over a flat road make every street a lidar corridor (with
0.6 m, finer than KISS-ICP's 1 m voxels, it could not pick up the motion from rest).
Structure that would stand on any part of the path (crossings, loops, the inside of sharp
turns) is left out, so the camera never drives through a wall.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from slamperf.synth.conditions import Condition, Stretch, stretch_strength
from slamperf.synth.polygons import UP, PolygonBuilder, Polygons
from slamperf.synth.rig import CAMERA_HEIGHT
from slamperf.synth.textures import Material

STEP = 8.0  # metres between path samples (one street segment)
MARGIN = 100.0  # street built beyond the first/last pose, metres
VIEW_RADIUS = 75.0  # polygons whose centre is this close (plus their size) are drawn
ROAD = (-7.2, 4.5)  # road edges, lateral metres
CENTRE_LINE = -1.75
SIDEWALK = 2.5
ONCOMING_LANE = -3.5
PARKING = (3.5, -6.2)
CLEARANCE_BUILDING = 6.0
CLEARANCE_OBJECT = 2.4


@dataclass(frozen=True)
class StreetPath:
    """Centre-line samples every :data:`STEP` m: ``s`` (M,) arclength (negative before the
    start), ``ground`` (M, 3) road point under the camera, ``tangent``/``right`` (M, 3)
    horizontal unit vectors."""

    s: np.ndarray
    ground: np.ndarray
    tangent: np.ndarray
    right: np.ndarray

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground point, tangent and right vector at arclength ``s`` (linear interpolation)."""
        g = np.array([np.interp(s, self.s, self.ground[:, i]) for i in range(3)])
        t = np.array([np.interp(s, self.s, self.tangent[:, i]) for i in range(3)])
        t /= np.linalg.norm(t)
        return g, t, np.array([t[2], 0.0, -t[0]])


def street_path(poses: np.ndarray, arclength: np.ndarray) -> StreetPath:
    """Resample the camera path by arclength and extend it straight by :data:`MARGIN`."""
    pos = poses[:, :3, 3]
    keep = np.concatenate([[True], np.diff(arclength) > 1e-3])
    s_in, p_in = arclength[keep], pos[keep]
    s = np.arange(-MARGIN, arclength[-1] + MARGIN + STEP, STEP)

    def heading(pose: np.ndarray) -> np.ndarray:
        f = pose[:3, 2].copy()
        f[1] = 0.0
        return f / np.linalg.norm(f)

    p = np.stack([np.interp(s, s_in, p_in[:, i]) for i in range(3)], axis=1)
    before, after = s < 0, s > arclength[-1]
    p[before] = pos[0] + s[before, None] * heading(poses[0])
    p[after] = pos[-1] + (s[after, None] - arclength[-1]) * heading(poses[-1])
    tangent = np.gradient(p, axis=0)
    tangent[:, 1] = 0.0
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    right = np.stack([tangent[:, 2], np.zeros(len(s)), -tangent[:, 0]], axis=1)
    ground = p + np.array([0.0, CAMERA_HEIGHT, 0.0])
    return StreetPath(s, ground, tangent, right)


@dataclass(frozen=True)
class Vehicle:
    """A car moving along the path: arclength ``s0`` at t = 0, ``speed`` m/s along the path
    (negative: oncoming), ``lateral`` offset, ``size`` (length, width, height), intensity."""

    s0: float
    speed: float
    lateral: float
    size: tuple[float, float, float]
    base: float


class World:
    """Static polygons (with a spatial index) plus traffic; :meth:`visible` gives one frame's."""

    def __init__(
        self,
        path: StreetPath,
        static: Polygons,
        traffic: list[Vehicle],
        moving: np.ndarray,
        cam_s: np.ndarray,
        no_traffic: Sequence[tuple[float, float]] = (),
    ) -> None:
        self.path = path
        self.static = static
        centres = static.verts.mean(axis=1)
        self.radius = np.linalg.norm(static.verts - centres[:, None], axis=2).max(axis=1)
        self.tree = cKDTree(centres[:, [0, 2]])
        self.max_radius = float(self.radius.max()) if len(static) else 0.0
        self.centres = centres
        self.traffic = traffic
        self.moving = moving  # (N,) moving-objects strength per frame
        self.cam_s = cam_s  # (N,) camera arclength per frame
        self.no_traffic = list(no_traffic)  # (s0, s1) arclength spans without traffic

    def visible(self, frame: int, position: np.ndarray) -> Polygons:
        """Polygons near ``position`` (world, metres) at ``frame``: static + traffic."""
        idx = np.array(
            self.tree.query_ball_point(position[[0, 2]], VIEW_RADIUS + self.max_radius), dtype=int
        )
        if len(idx):
            dist = np.linalg.norm(self.centres[idx][:, [0, 2]] - position[[0, 2]], axis=1)
            idx = np.sort(idx[dist - self.radius[idx] < VIEW_RADIUS])
        b = PolygonBuilder()
        t = frame * 0.1
        s_cam = float(self.cam_s[frame])
        for car in self.traffic:
            s = car.s0 + car.speed * t
            if abs(s - s_cam) < VIEW_RADIUS and not any(a <= s < b for a, b in self.no_traffic):
                g, tan, right = self.path.at(s)
                b.box(
                    g + right * car.lateral,
                    tan,
                    car.size,
                    Material.VEHICLE,
                    (car.base, 1.0, car.size[2]),
                )
        m = float(self.moving[frame])
        if m > 0:
            # A convoy boxing the car in, moving with it: a truck closing in ahead in our
            # lane, from strength 0.3 a bus alongside, from 0.6 a truck close behind.
            g, tan, _ = self.path.at(s_cam + 3.0 + 20.0 * (1.0 - m) + 4.0)
            b.box(g, tan, (8.0, 2.5, 3.6), Material.TRUCK, (150.0, 1.0))
            if m > 0.3:
                g, tan, right = self.path.at(s_cam + 1.0 + 3.0 * np.sin(frame / 15.0))
                b.box(
                    g + right * ONCOMING_LANE, tan, (12.0, 2.5, 3.2), Material.TRUCK, (110.0, 1.0)
                )
            if m > 0.6:
                g, tan, _ = self.path.at(s_cam - 4.0 - 6.0 * (1.0 - m) - 4.0)
                b.box(g, tan, (8.0, 2.5, 3.6), Material.TRUCK, (175.0, 1.0))
        return Polygons.concat([self.static.take(idx), b.build()])


class _Builder:
    """Lays out one street; randomness from ``rng`` only, in a fixed order (determinism)."""

    def __init__(self, path: StreetPath, stretches: list[Stretch], rng: np.random.Generator):
        self.path = path
        self.rng = rng
        self.b = PolygonBuilder()
        mid = path.s[:-1] + STEP / 2
        self.poor = stretch_strength(stretches, Condition.TEXTURE_POOR, mid)
        self.corridor = stretch_strength(stretches, Condition.LIDAR_CORRIDOR, mid)
        self.open = stretch_strength(stretches, Condition.LIDAR_OPEN_FIELD, mid)
        dense = np.arange(path.s[0], path.s[-1], 1.0)
        self.path_tree = cKDTree(
            np.stack([np.interp(dense, path.s, path.ground[:, i]) for i in (0, 2)], axis=1)
        )

    def clear(self, points: np.ndarray, clearance: float) -> bool:
        """True when no (k, 3) point is within ``clearance`` m (horizontally) of the path."""
        d, _ = self.path_tree.query(np.asarray(points)[:, [0, 2]])
        return bool(np.all(d >= clearance))

    def lat(self, k: int, lateral: float) -> np.ndarray:
        return self.path.ground[k] + self.path.right[k] * lateral

    def strip(self, k: int, a: float, b: float, material: Material, params: tuple) -> None:
        """Ground strip between laterals a and b (either order) over segment k (two
        triangles: ground may bend)."""
        a, b = min(a, b), max(a, b)
        p = self.path
        c = [self.lat(k, a), self.lat(k, b), self.lat(k + 1, b), self.lat(k + 1, a)]
        origin = p.ground[k] - p.tangent[k] * p.s[k]
        self.b.quad(np.array(c[:3]), material, params, origin, p.right[k], p.tangent[k])
        self.b.quad(
            np.array([c[0], c[2], c[3]]), material, params, origin, p.right[k], p.tangent[k]
        )

    def wall(self, k0: int, k1: int, lateral: float, height: float, style: tuple) -> None:
        """Facade along segments k0..k1-1 at ``lateral`` (texture u = path arclength)."""
        p = self.path
        for k in range(k0, k1):
            a, b = self.lat(k, lateral), self.lat(k + 1, lateral)
            if not self.clear(np.array([a, b, (a + b) / 2]), CLEARANCE_BUILDING):
                continue
            up = UP * height
            origin = a - p.tangent[k] * p.s[k]
            prm = (style[0], style[1] * (1.0 - 0.95 * self.poor[k]), *style[2:])
            self.b.quad(
                np.array([a, b, b + up, a + up]), Material.FACADE, prm, origin, p.tangent[k], UP
            )

    def side_wall(self, k: int, lateral: float, side: int, height: float, style: tuple) -> None:
        """Wall across the street direction at sample k, from ``lateral`` 12 m outwards."""
        p = self.path
        a, b = self.lat(k, lateral), self.lat(k, lateral + side * 12.0)
        if not self.clear(np.linspace(a, b, 5), CLEARANCE_BUILDING):
            return
        axis = p.right[k] * side
        prm = (
            style[0] * 0.85,
            style[1] * (1.0 - 0.95 * self.poor[min(k, len(self.poor) - 1)]),
            *style[2:],
        )
        self.b.quad(
            np.array([a, b, b + UP * height, a + UP * height]), Material.FACADE, prm, a, axis, UP
        )

    def object(self, s: float, lateral: float, size: tuple, material: Material, prm: tuple) -> None:
        g, tan, right = self.path.at(s)
        base = g + right * lateral
        corners = np.array([base + tan * size[0] / 2, base - tan * size[0] / 2, base])
        if self.clear(corners, CLEARANCE_OBJECT + size[1] / 2 - 0.9):
            self.b.box(base, tan, size, material, prm)

    def style(self) -> tuple:
        r = self.rng
        return (
            float(r.uniform(110, 190)),
            1.0,
            float(r.uniform(2.2, 3.6)),
            float(r.uniform(2.8, 3.4)),
            float(r.uniform(3.0, 4.2)),
            float(r.uniform(0, 1000)),
        )

    def side(self, side: int) -> None:
        """Buildings, gaps, plazas, sidewalk furniture and parked cars along one side."""
        r, p = self.rng, self.path
        edge = ROAD[1] if side > 0 else ROAD[0]
        walk = edge + side * SIDEWALK
        n = len(p.s) - 1
        k = 0
        prev: tuple[float, float, tuple] | None = None  # (lateral, height, style) of last block
        while k < n:
            corridor, open_ = self.corridor[k] > 0, self.open[k] > 0
            if corridor:
                k1 = k + 1
                while k1 < n and self.corridor[k1] > 0:
                    k1 += 1
                st = self.style()
                self._block(k, k1, walk, side, 14.0, st, prev, relief=0.0)
                prev = (walk, 14.0, st)
                k = k1
                continue
            length = int(r.integers(1, 4))
            k1 = min(k + length, n)
            if open_:
                for j in range(k, k1):
                    self.strip(j, edge, edge + side * 40.0, Material.GRASS, (95.0, 1.0))
                if prev is not None:
                    self.side_wall(k, prev[0], side, prev[1], prev[2])
                prev = None
            elif r.random() < 0.2:
                for j in range(k, k1):
                    self.strip(j, edge, walk, Material.SIDEWALK, (150.0, 1.0))
                    self.strip(j, walk, walk + side * 16.0, Material.PLAZA, (120.0, 1.0))
                st = self.style()
                self.wall(k, k1, walk + side * 18.0, float(r.uniform(8, 14)), st)
                if prev is not None:
                    self.side_wall(k, prev[0], side, prev[1], prev[2])
                prev = None
            else:
                setback = float(r.choice([0.0, 0.0, r.uniform(0.5, 4.0)]))
                height = float(r.uniform(7, 22))
                st = self.style()
                lat = walk + side * setback
                self._block(k, k1, lat, side, height, st, prev)
                prev = (lat, height, st)
            k = k1
        self._furniture(side, edge, walk)

    def _block(self, k0, k1, lat, side, height, st, prev, relief: float = 1.5) -> None:
        """Building frontage over segments k0..k1 at ``lateral`` with pilasters standing
        ``relief`` metres out of the wall (none below 5 cm)."""
        edge = ROAD[1] if side > 0 else ROAD[0]
        walk = edge + side * SIDEWALK
        for j in range(k0, k1):
            d = 1.0 - 0.85 * self.poor[j]
            self.strip(j, edge, walk, Material.SIDEWALK, (150.0, d))
            if abs(lat - walk) > 0.05:
                self.strip(j, walk, lat, Material.PLAZA, (125.0, d))
        self.wall(k0, k1, lat, height, st)
        # Side walls where the frontage steps: at the start (against the previous block)
        # and always at the end of a block (the next may be a gap).
        if prev is None or abs(prev[0] - lat) > 0.05 or prev[1] != height:
            self.side_wall(k0, lat, side, height, st)
        self.side_wall(k1, lat, side, height, st)
        if relief < 0.05:
            return
        # Pilasters every two window bays: relief across the direction of travel, without
        # which a street of flat walls over flat ground is a lidar corridor everywhere
        # (every scan ring looks the same after moving along it).
        p = self.path
        bay = 2.0 * st[2]
        s = float(p.s[k0]) + bay * float(self.rng.uniform(0.2, 0.8))
        while s < float(p.s[min(k1, len(p.s) - 1)]) - 0.5:
            k = min(int((s - p.s[0]) // STEP), len(self.poor) - 1)
            col = (st[0] - 20.0, 1.0 - 0.85 * self.poor[k])
            self.object(s, lat - side * relief / 2, (0.7, relief, height), Material.PLAZA, col)
            s += bay

    def _furniture(self, side: int, edge: float, walk: float) -> None:
        r, p = self.rng, self.path
        for k in range((len(p.s) - 1) * 2):  # two 4 m slots per segment
            # Blank stretches thin the clutter a little and blank what is left (removing it
            # all would make them lidar corridors too).
            poor = float(self.poor[k // 2])
            lidar = max(self.corridor[k // 2], self.open[k // 2])
            # Corridors and fields keep none: a bollard every few tens of metres is enough
            # for ICP to hold on, and whatever is left is smeared into its map.
            calm = 1.0 if lidar > 0 else 0.3 * poor
            d = 1.0 - 0.9 * poor
            s = float(p.s[k // 2]) + (k % 2) * STEP / 2
            if r.random() < 0.4 and r.random() >= calm:
                size = (float(r.uniform(3.9, 4.8)), 1.8, float(r.uniform(1.4, 1.6)))
                lateral = PARKING[0] if side > 0 else PARKING[1]
                self.object(
                    s + float(r.uniform(0, STEP / 2)),
                    lateral,
                    size,
                    Material.VEHICLE,
                    (float(r.uniform(50, 210)), d, size[2]),
                )
            if r.random() < 0.6 and r.random() >= calm:
                # Bollards along the curb: near, upright, everywhere, as in real streets;
                # lidar odometry needs such relief close to the sensor.
                self.object(
                    s + float(r.uniform(0, STEP / 2)),
                    edge + side * 0.4,
                    (0.18, 0.18, 1.0),
                    Material.BARK,
                    (90.0, d),
                )
            if r.random() < 0.18 and r.random() >= calm:
                s_obj = s + float(r.uniform(0, STEP / 2))
                lateral = edge + side * 0.8
                if r.random() < 0.6:
                    self.object(s_obj, lateral, (0.35, 0.35, 3.0), Material.BARK, (70.0, d))
                    crown = float(r.uniform(2.4, 3.6))
                    g, tan, right = p.at(s_obj)
                    base = g + right * (lateral + side * 0.3) + UP * 2.6
                    if self.clear(base[None], CLEARANCE_OBJECT + crown / 2 - 0.9):
                        self.b.box(base, tan, (crown, crown, crown), Material.FOLIAGE, (80.0, d))
                else:
                    self.object(s_obj, lateral, (0.2, 0.2, 6.5), Material.BARK, (120.0, 1.0))

    def road(self) -> None:
        for k in range(len(self.path.s) - 1):
            d = 1.0 - 0.85 * self.poor[k]
            self.strip(k, ROAD[0], ROAD[1], Material.ROAD, (95.0, d, CENTRE_LINE))


def build_world(
    poses: np.ndarray,
    arclength: np.ndarray,
    stretches: list[Stretch],
    moving: np.ndarray,
    rng: np.random.Generator,
) -> World:
    """The street around ``poses`` (N, 4, 4) with ``arclength`` (N,), world ``stretches`` and
    the per-frame moving-objects strength ``moving`` (N,)."""
    path = street_path(poses, arclength)
    builder = _Builder(path, stretches, rng)
    builder.road()
    builder.side(+1)
    builder.side(-1)
    traffic = []
    s = float(path.s[0])
    duration = len(poses) * 0.1
    while s < path.s[-1] + 14.0 * duration:
        traffic.append(
            Vehicle(
                s,
                -float(rng.uniform(8, 14)),
                ONCOMING_LANE,
                (float(rng.uniform(3.9, 4.8)), 1.8, float(rng.uniform(1.4, 1.6))),
                float(rng.uniform(50, 210)),
            )
        )
        s += float(rng.uniform(40, 120))
    # Moving cars are the only structure a lidar stretch would have left (and it moves).
    lidar = (Condition.LIDAR_CORRIDOR, Condition.LIDAR_OPEN_FIELD)
    quiet = [(st.s0, st.s1) for st in stretches if st.condition in lidar]
    return World(path, builder.b.build(), traffic, moving, arclength, quiet)
