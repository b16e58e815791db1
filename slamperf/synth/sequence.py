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
    WINDOW_M,
    WORLD_CONDITIONS,
    Condition,
    Event,
    frame_strengths,
    schedule,
    stretches,
    world_frame_strengths,
)
from slamperf.synth.lidar import LidarRenderer, Scan
from slamperf.synth.raster import Pinhole
from slamperf.synth.rig import LidarModel, Resolution, Rig, make_rig
from slamperf.synth.sensor import expose, fog_density
from slamperf.synth.world import World, build_world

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


def _corridor_frames(events: list[Event], arclength: np.ndarray) -> np.ndarray:
    """(N,) bool: frames whose lidar sees a corridor stretch (its window around the event)."""
    out = np.zeros(len(arclength), bool)
    back, ahead = WINDOW_M[Condition.LIDAR_CORRIDOR]
    for ev in events:
        if ev.condition is Condition.LIDAR_CORRIDOR:
            s0, s1 = arclength[ev.start] + back, arclength[ev.end - 1] + ahead
            out |= (arclength >= s0) & (arclength <= s1)
    return out


def _rng(seed: int, index: int, *purpose: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, index, *purpose]))


class SequenceSim:
    """Sequence ``index`` of a run with ``seed``: ``n_frames`` frames, procedural trajectory
    unless ``trajectory`` (a KITTI poses file) is given; ``order`` cycles the conditions."""

    def __init__(
        self, seed: int, index: int, n_frames: int, resolution: Resolution,
        lidar: LidarModel, order: list[Condition], trajectory: Path | None = None,
    ) -> None:  # fmt: skip
        self.seed, self.index, self.n_frames = seed, index, n_frames
        self.rig: Rig = make_rig(resolution)
        self.pixel_scale = resolution.scale
        self.cam = Pinhole(
            self.rig.fx, self.rig.fy, self.rig.cx, self.rig.cy, self.rig.width, self.rig.height
        )
        if trajectory is None:
            base = traj.procedural(n_frames, _rng(seed, index, _TRAJECTORY))
        else:
            base = traj.from_file(trajectory, n_frames)
        self.events: list[Event] = schedule(
            n_frames, _rng(seed, index, _EVENTS), order, traj.arclength(base)
        )
        if trajectory is None:
            # Same drive (same speeds, so the same schedule), straight through corridors.
            straight = _corridor_frames(self.events, traj.arclength(base))
            base = traj.procedural(n_frames, _rng(seed, index, _TRAJECTORY), straight)
        strengths = frame_strengths(self.events, n_frames)
        self.poses = traj.shake(base, strengths[Condition.FAST_ROTATION])
        self.arclength = traj.arclength(self.poses)
        world_events = stretches(self.events, self.arclength)
        strengths.update(world_frame_strengths(world_events, self.arclength))
        self.strengths = strengths
        self.world: World = build_world(
            self.poses, self.arclength, world_events, strengths[Condition.MOVING_OBJECTS],
            _rng(seed, index, _WORLD),
        )  # fmt: skip
        self.lidar = LidarRenderer(lidar)
        self.velo_from_cam0 = np.linalg.inv(self.rig.tr)
        self.cam1_from_cam0 = np.eye(4)
        self.cam1_from_cam0[0, 3] = -self.rig.baseline

    def condition_table(self) -> np.ndarray:
        """(N, C) per-frame strengths, columns in :class:`Condition` order."""
        return np.stack([self.strengths[c] for c in Condition], axis=1)

    def render(
        self, frame: int, pose: np.ndarray | None = None,
        strengths: dict[Condition, float] | None = None,
    ) -> Frame:  # fmt: skip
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
        scan = self.lidar.scan(
            polys, self.velo_from_cam0 @ cam0_from_world, rng,
            range_noise=self.lidar.model.range_noise + 0.12 * s[Condition.SENSOR_NOISE],
            drop_density=0.5 * fog_density(s[Condition.FOG]),
        )  # fmt: skip
        return Frame(img0, img1, scan, view_0, view_1)


__all__ = ["WORLD_CONDITIONS", "Frame", "SequenceSim"]
