"""Conditions that make SLAM harder, scheduled along a sequence and recorded per frame.

A sequence gets non-overlapping *events* after a clean warm-up (SLAM systems need a few
good frames to initialise). Each event has one :class:`Condition`, a frame span, and a
strength in [0, 1] drawn from the seed; its per-frame strength ramps in and out over a few
frames. Image and motion conditions act on the frames of the event; world conditions
(:data:`WORLD_CONDITIONS`) change the world along the stretch of road the event covers, and
their recorded per-frame strength is the mean strength over the road the sensors see
(:data:`WINDOW_M`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

WARMUP_FRAMES = 30
RAMP_FRAMES = 5
#: A world stretch is at least this long, so an event during a stop still changes the world.
MIN_STRETCH_M = 40.0


class Condition(enum.Enum):
    """One column of ``conditions.csv``; the value is the column name."""

    TEXTURE_POOR = "texture_poor"  # blank walls, smooth road (world)
    FOG = "fog"
    LOW_LIGHT = "low_light"
    OVER_EXPOSURE = "over_exposure"
    UNDER_EXPOSURE = "under_exposure"
    MOTION_BLUR = "motion_blur"
    SENSOR_NOISE = "sensor_noise"
    FAST_ROTATION = "fast_rotation"  # camera shake / swerving (trajectory)
    MOVING_OBJECTS = "moving_objects"  # a truck and a bus filling the view (world, dynamic)
    LIDAR_CORRIDOR = "lidar_corridor"  # long unbroken parallel walls (world)
    LIDAR_OPEN_FIELD = "lidar_open_field"  # no buildings or objects, just ground (world)


WORLD_CONDITIONS = frozenset(
    {Condition.TEXTURE_POOR, Condition.LIDAR_CORRIDOR, Condition.LIDAR_OPEN_FIELD}
)
#: Road (metres relative to the camera, along the path) whose world condition a frame's
#: sensors are exposed to: the cameras look ahead; the lidar sees all around (structure
#: 45 m away still anchors ICP), so a lidar stretch also reaches that far beyond the
#: event's first and last frame.
WINDOW_M = {
    Condition.TEXTURE_POOR: (0.0, 30.0),
    Condition.LIDAR_CORRIDOR: (-45.0, 45.0),
    Condition.LIDAR_OPEN_FIELD: (-45.0, 45.0),
}
#: Lidar odometry needs some ordinary street to converge first, and a lidar stretch reaches
#: back before its first frame: a lidar event starts this far (metres) into the drive ...
LIDAR_START_M = 110.0
#: ... and this much road away from the previous/next event, so windows do not overlap.
LIDAR_CLEAR_M = 50.0


@dataclass(frozen=True)
class Event:
    """``condition`` on frames ``start`` ≤ f < ``end`` at peak ``strength``."""

    condition: Condition
    start: int
    end: int
    strength: float

    def profile(self, n_frames: int) -> np.ndarray:
        """(n_frames,) trapezoid: 0 outside, ``strength`` inside, linear ramps at the ends."""
        f = np.arange(n_frames, dtype=np.float64)
        ramp = np.minimum(f - self.start + 1, self.end - f) / RAMP_FRAMES
        return np.clip(ramp, 0.0, 1.0) * self.strength


def schedule(
    n_frames: int, rng: np.random.Generator, order: list[Condition],
    arclength: np.ndarray | None = None,
) -> list[Event]:  # fmt: skip
    """Events for one sequence, conditions taken from ``order`` cyclically.

    Gaps of 15–40 frames and spans of 25–50 frames (half that, and a shorter warm-up, in
    sequences under 300 frames so a short demo still shows several conditions); no event
    in the warm-up or the last 5 frames. A very short sequence (tests) may get none, and a
    lidar condition that does not fit is passed over for the next one.
    With ``arclength`` (N,) metres travelled per frame (default: 1 m a frame), a lidar
    event starts :data:`LIDAR_START_M` into the drive and :data:`LIDAR_CLEAR_M` of road
    from its neighbours, because its stretch reaches beyond its frames (:data:`WINDOW_M`).
    """
    short = n_frames < 300
    gaps, spans = ((6, 16), (12, 26)) if short else ((15, 41), (25, 51))
    s = np.arange(n_frames, dtype=np.float64) if arclength is None else arclength

    def frame_at(metres: float) -> int:
        return int(np.searchsorted(s, metres))

    events: list[Event] = []
    t = WARMUP_FRAMES * 2 // 3 if short else WARMUP_FRAMES
    i = 0
    prev_lidar = False
    while True:
        gap = int(rng.integers(*gaps))
        span = int(rng.integers(*spans))
        strength = float(np.round(rng.uniform(0.4, 1.0), 3))
        condition = order[i % len(order)]
        lidar = WINDOW_M.get(condition, (0.0, 0.0))[0] < 0
        start = t + gap
        if lidar:
            start = max(
                start, frame_at(LIDAR_START_M), frame_at(s[min(t, n_frames) - 1] + LIDAR_CLEAR_M)
            )
        elif prev_lidar:
            start = max(start, frame_at(s[min(t, n_frames) - 1] + LIDAR_CLEAR_M))
        if start + span > n_frames - 5:
            if lidar and t + gap + span <= n_frames - 5:
                i += 1  # no room for the lidar stretch here: the next condition instead
                continue
            return events
        events.append(Event(condition, start, start + span, strength))
        t = start + span
        prev_lidar = lidar
        i += 1


def frame_strengths(events: list[Event], n_frames: int) -> dict[Condition, np.ndarray]:
    """Per-frame strength of every image/motion condition (world ones are left at 0 here)."""
    out = {c: np.zeros(n_frames) for c in Condition}
    for ev in events:
        if ev.condition not in WORLD_CONDITIONS:
            out[ev.condition] = np.maximum(out[ev.condition], ev.profile(n_frames))
    return out


@dataclass(frozen=True)
class Stretch:
    """A world condition over arclength ``s0`` ≤ s < ``s1`` (metres) at ``strength``."""

    condition: Condition
    s0: float
    s1: float
    strength: float


def stretches(events: list[Event], arclength: np.ndarray) -> list[Stretch]:
    """World stretches of the world events; ``arclength`` (N,) metres travelled per frame."""
    out = []
    for ev in events:
        if ev.condition in WORLD_CONDITIONS:
            s0 = float(arclength[ev.start])
            s1 = max(float(arclength[ev.end - 1]), s0 + MIN_STRETCH_M)
            back, ahead = WINDOW_M[ev.condition]
            out.append(Stretch(ev.condition, s0 + back, s1 + max(ahead, -back), ev.strength))
    return out


def stretch_strength(items: list[Stretch], condition: Condition, s: np.ndarray) -> np.ndarray:
    """Strength of ``condition`` at arclengths ``s`` (any shape)."""
    out = np.zeros(np.shape(s))
    for st in items:
        if st.condition is condition:
            inside = (s >= st.s0) & (s < st.s1)
            out = np.where(inside, np.maximum(out, st.strength), out)
    return out


def world_frame_strengths(
    items: list[Stretch], arclength: np.ndarray
) -> dict[Condition, np.ndarray]:
    """Recorded per-frame strength of each world condition: mean over its window."""
    out = {}
    for c in WORLD_CONDITIONS:
        seen = arclength[:, None] + np.linspace(*WINDOW_M[c], 31)[None, :]
        out[c] = stretch_strength(items, c, seen).mean(axis=1)
    return out
