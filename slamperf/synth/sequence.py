"""One synthetic sequence: trajectory + conditions + world, rendered frame by frame.

:class:`SequenceSim` holds everything decided up front from the seed (poses, events,
per-frame strengths, the world) and renders any frame on demand, so frames can be streamed
to disk one at a time (memory does not grow with the sequence length). Every random draw
comes from a generator seeded by (seed, sequence index, purpose[, frame]), which makes
frames independent of the order they are rendered in and the whole output reproducible.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slamperf.synth import trajectory as traj
from slamperf.synth.camera import View, render_view
from slamperf.synth.conditions import (
    IMAGE_ONLY,
    LIDAR_CONDITIONS,
    WORLD_CONDITIONS,
    Condition,
    Event,
    frame_strengths,
    schedule,
    stretch_strength,
    stretches,
    world_frame_strengths,
)
from slamperf.synth.lidar import LidarRenderer, Scan
from slamperf.synth.polygons import Polygons
from slamperf.synth.raster import Pinhole
from slamperf.synth.rig import LidarModel, Resolution, Rig, make_rig
from slamperf.synth.sensor import expose, fog_density
from slamperf.synth.world import World, build_world

#: The car also brakes within this many metres of a lidar stretch's far end (a junction):
#: an odometer that lost the motion along the stretch predicts ~zero motion, and only
#: matches the structure it drives back into while the car moves less per scan than its
#: correspondence gate (KISS-ICP: 3σ of its past model deviations, ~0.9 m here).
EXIT_BRAKE_M = 12.0
# Purposes mixed into the seed so each consumer of randomness has its own stream.
_TRAJECTORY, _EVENTS, _WORLD, _FRAME = 1, 2, 3, 4


@dataclass(frozen=True)
class Frame:
    """One rendered frame: 8-bit images (H, W), the scan and the noiseless views."""

    image_0: np.ndarray
    image_1: np.ndarray
    scan: Scan
    view_0: View
    view_1: View


def _rng(seed: int, index: int, *purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index, *purpose]))


class SequenceSim:
    """Sequence ``index`` of a run with ``seed``: ``n_frames`` frames, procedural trajectory
    unless ``trajectory`` (a KITTI poses file) is given; ``order`` cycles the conditions."""

    def __init__(
        self,
        seed: int,
        index: int,
        n_frames: int,
        resolution: Resolution,
        lidar: LidarModel,
        order: list[Condition],
        trajectory: Path | None = None,
    ) -> None:
        self.seed, self.index, self.n_frames = seed, index, n_frames
        self.rig: Rig = make_rig(resolution)
        self.pixel_scale = resolution.scale
        self.cam = Pinhole(
            self.rig.fx, self.rig.fy, self.rig.cx, self.rig.cy, self.rig.width, self.rig.height
        )
        through = False
        if trajectory is None:
            base = traj.procedural(n_frames, _rng(seed, index, _TRAJECTORY))
        else:
            base = traj.from_file(trajectory, n_frames)
        self.events: list[Event] = schedule(
            n_frames, _rng(seed, index, _EVENTS), order, traj.arclength(base)
        )
        if trajectory is None and not any(e.condition in LIDAR_CONDITIONS for e in self.events):
            # No room for a lidar stretch between the stops and turns: a through road.
            through = True
            base = traj.procedural(n_frames, _rng(seed, index, _TRAJECTORY), through=through)
            self.events = schedule(
                n_frames, _rng(seed, index, _EVENTS), order, traj.arclength(base)
            )
        if trajectory is None:
            # The same drive, but straight in corridors, braking hard in a lidar stretch's
            # event (an odometer blind along the stretch keeps the speed it had) and
            # again where the car drives out of it.
            s_base = traj.arclength(base)
            walls = stretches(self.events, s_base)
            straight = stretch_strength(walls, Condition.LIDAR_CORRIDOR, s_base) > 0
            brake = np.zeros(n_frames, bool)
            for ev in self.events:
                if ev.condition in LIDAR_CONDITIONS:
                    brake[ev.start : ev.end] = True
            for st in walls:
                if st.condition in LIDAR_CONDITIONS:
                    brake |= np.abs(s_base - st.s1) < EXIT_BRAKE_M
            base = traj.procedural(
                n_frames, _rng(seed, index, _TRAJECTORY), straight, brake, through
            )
            # Braking made the drive slower, so a lidar stretch's road takes more frames
            # than the schedule saw: conditions that touch the lidar or the motion give way.
            s_final = traj.arclength(base)
            seen = world_frame_strengths(stretches(self.events, s_final), s_final)
            walled = np.maximum(seen[Condition.LIDAR_CORRIDOR], seen[Condition.LIDAR_OPEN_FIELD])
            self.events = [
                e
                for e in self.events
                if e.condition in LIDAR_CONDITIONS | IMAGE_ONLY or not walled[e.start : e.end].any()
            ]
        strengths = frame_strengths(self.events, n_frames)
        self.poses = traj.shake(base, strengths[Condition.FAST_ROTATION])
        self.arclength = traj.arclength(self.poses)
        world_events = stretches(self.events, self.arclength)
        strengths.update(world_frame_strengths(world_events, self.arclength))
        self.strengths = strengths
        self.world: World = build_world(
            self.poses,
            self.arclength,
            world_events,
            strengths[Condition.MOVING_OBJECTS],
            _rng(seed, index, _WORLD),
        )
        self.lidar = LidarRenderer(lidar)
        self.velo_from_cam0 = np.linalg.inv(self.rig.tr)
        self.cam1_from_cam0 = np.eye(4)
        self.cam1_from_cam0[0, 3] = -self.rig.baseline

    def condition_table(self) -> np.ndarray:
        """(N, C) per-frame strengths, columns in :class:`Condition` order."""
        return np.stack([self.strengths[c] for c in Condition], axis=1)

    def render(
        self,
        frame: int,
        pose: np.ndarray | None = None,
        strengths: dict[Condition, float] | None = None,
    ) -> Frame:
        """Render ``frame``; ``pose`` (4, 4) camera-0 → world and ``strengths`` (image and
        lidar conditions; world ones are fixed in the world) override the frame's own."""
        pose = self.poses[frame] if pose is None else pose
        s = {c: float(self.strengths[c][frame]) for c in Condition}
        s.update(strengths or {})
        polys = self.world.visible(frame, pose[:3, 3])
        cam0_from_world = np.linalg.inv(pose)
        view_0 = render_view(polys, cam0_from_world, self.cam)
        view_1 = render_view(polys, self.cam1_from_cam0 @ cam0_from_world, self.cam)
        rng = _rng(self.seed, self.index, _FRAME, frame)
        angle = 0.35 * np.sin(frame / 9.0)
        # A fast swing also smears the image sideways, in proportion to the yaw rate.
        swing = s[Condition.FAST_ROTATION] * abs(np.cos(2 * np.pi * frame / traj.SHAKE_PERIOD))
        optics = dict(s)
        if 0.5 * swing > s[Condition.MOTION_BLUR]:
            optics[Condition.MOTION_BLUR], angle = 0.5 * swing, 0.0
        img0 = expose(view_0.image, view_0.depth, optics, rng, self.pixel_scale, angle)
        img1 = expose(view_1.image, view_1.depth, optics, rng, self.pixel_scale, angle)
        return Frame(img0, img1, self._scan(polys, cam0_from_world, s, rng), view_0, view_1)

    def scan(self, frame: int) -> Scan:
        """The velodyne scan of ``frame`` alone (the same points :meth:`render` gives), for
        lidar-only uses that need not pay for the images."""
        s = {c: float(self.strengths[c][frame]) for c in Condition}
        pose = self.poses[frame]
        polys = self.world.visible(frame, pose[:3, 3])
        rng = _rng(self.seed, self.index, _FRAME, frame)
        for _ in range(2):  # the two images' noise comes first in this stream (expose)
            rng.standard_normal((self.rig.height, self.rig.width), dtype=np.float32)
        return self._scan(polys, np.linalg.inv(pose), s, rng)

    def _scan(
        self,
        polys: Polygons,
        cam0_from_world: np.ndarray,
        s: dict[Condition, float],
        rng: np.random.Generator,
    ) -> Scan:
        return self.lidar.scan(
            polys,
            self.velo_from_cam0 @ cam0_from_world,
            rng,
            range_noise=self.lidar.model.range_noise + 0.12 * s[Condition.SENSOR_NOISE],
            drop_density=0.5 * fog_density(s[Condition.FOG]),
        )


__all__ = ["WORLD_CONDITIONS", "Frame", "SequenceSim"]
