"""Conditions that make SLAM harder, scheduled along a sequence and recorded per frame.

A sequence gets non-overlapping *events* after a clean warm-up (SLAM systems need a few
good frames to initialise). Each event has one :class:`Condition`, a frame span, and a
strength in [0, 1] drawn from the seed (1 for lidar stretches: walls do not come in
strengths); its per-frame strength ramps in and out over a few
frames. Image and motion conditions act on the frames of the event; world conditions
(:data:`WORLD_CONDITIONS`) change the world along the stretch of road the event covers
(lidar ones reaching :data:`REACH_M` beyond it), and their recorded per-frame strength is
the mean strength over the road the sensors see (:data:`WINDOW_M`).

Why lidar stretches look the way they do (measured with the real KISS-ICP): where walls
and ground look the same from every position along the road, ICP cannot observe the motion
along it and keeps its constant-velocity prediction, pulled towards zero motion (beam hits
on surfaces parallel to the motion move with the sensor). A speed change there — the car
brakes in every lidar event — then becomes error. Once its estimate has stalled, it inserts
every scan into its local map at one wrong pose; any structure in view (clutter, traffic,
the street where the stretch began) becomes a smear along the road that matches every
later scan, so it stays stalled until that structure is out of its map. Hence: no clutter
or traffic in lidar stretches, walls reaching 60 m beyond the event (a few hundred returns
from 50–70 m away still anchor ICP), no stops where the lidar sees the stretch, the
stretch well away from the drive's start (an odometer that stalls before it has converged
never recovers), and a second brake where the car drives out (it re-locks onto the
returning structure only while it moves less per scan than its correspondence gate).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

WARMUP_FRAMES = 30
RAMP_FRAMES = 5
#: Sequences shorter than this get shorter gaps and events (see :func:`schedule`).
SHORT_FRAMES = 600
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


#: Conditions of the lidar's world (its stretch reaches beyond its frames, REACH_M).
LIDAR_CONDITIONS = frozenset({Condition.LIDAR_CORRIDOR, Condition.LIDAR_OPEN_FIELD})
#: Conditions that change neither the lidar's view nor the motion: they may share frames
#: with a lidar stretch's road (each sensor's hard frames stay its own).
IMAGE_ONLY = frozenset(
    {Condition.LOW_LIGHT, Condition.OVER_EXPOSURE, Condition.UNDER_EXPOSURE, Condition.MOTION_BLUR}
)
WORLD_CONDITIONS = frozenset(
    {Condition.TEXTURE_POOR, Condition.LIDAR_CORRIDOR, Condition.LIDAR_OPEN_FIELD}
)
#: Road (metres relative to the camera, along the path) whose world condition a frame's
#: sensors are exposed to, averaged into its recorded strength: the cameras look ahead; a
#: lidar odometer fails while the car is between the walls (or out in the field), so its
#: window is the road around the car.
WINDOW_M = {
    Condition.TEXTURE_POOR: (0.0, 30.0),
    Condition.LIDAR_CORRIDOR: (-10.0, 10.0),
    Condition.LIDAR_OPEN_FIELD: (-10.0, 10.0),
}
#: How far a world stretch reaches beyond its event's first and last frame (metres back,
#: ahead). The lidar sees all around, and a few hundred returns from structure 50–70 m
#: away (seen past the ends of a corridor) still anchor KISS-ICP, so a lidar stretch is
#: only degenerate that far from its ends.
REACH_M = {
    Condition.TEXTURE_POOR: (0.0, 30.0),
    Condition.LIDAR_CORRIDOR: (60.0, 60.0),
    Condition.LIDAR_OPEN_FIELD: (60.0, 60.0),
}
#: Lidar odometry needs some ordinary street to converge first, and a lidar stretch reaches
#: back before its first frame: a lidar event starts this far (metres) into the drive ...
LIDAR_START_M = 150.0
#: Road is measured on the drive before the car brakes in a lidar stretch, which then
#: takes up to this many metres more of the frames that follow.
BRAKE_SLACK_M = 20.0
#: ... and this much road away from other events, so recorded strengths do not overlap.
LIDAR_CLEAR_M = (
    REACH_M[Condition.LIDAR_CORRIDOR][1] - WINDOW_M[Condition.LIDAR_CORRIDOR][0] + BRAKE_SLACK_M
)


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


#: Frames a sequence goes on after the car has driven out of a lidar stretch (so the
#: odometer's recovery is in it).
LIDAR_AFTER = 25
#: The car keeps at least this speed (m/s) wherever its lidar sees a lidar stretch: a lidar
#: odometer that stops or starts where it cannot observe motion never recovers (its map
#: becomes a smear of scans taken at one wrong pose).
LIDAR_MIN_SPEED = 3.0


def _is_lidar(condition: Condition) -> bool:
    return condition in LIDAR_CONDITIONS


def schedule(
    n_frames: int,
    rng: np.random.Generator,
    order: list[Condition],
    arclength: np.ndarray | None = None,
) -> list[Event]:
    """Events for one sequence, conditions taken from ``order`` cyclically.

    Gaps of 15–40 frames and spans of 25–50 frames (half that, and a shorter warm-up, in
    sequences under :data:`SHORT_FRAMES` so a demo still shows several conditions); no event
    in the warm-up or the last 5 frames. A lidar corridor comes first (when ``order`` has
    one; else its first lidar condition), at the first place it fits, so every sequence long enough for one has a lidar stretch;
    camera conditions then fill the time around it in ``order``, and later lidar conditions
    take their turn in the cycle. A very short sequence (tests) may get none.
    With ``arclength`` (N,) metres travelled per frame (default: 1 m a frame), a lidar
    event starts :data:`LIDAR_START_M` into the drive, :data:`LIDAR_CLEAR_M` of road from
    other events, and only where the car keeps :data:`LIDAR_MIN_SPEED` over all the road its
    stretch reaches (:data:`REACH_M`).
    """
    short = n_frames < SHORT_FRAMES
    gaps, spans = ((6, 16), (12, 26)) if short else ((15, 41), (25, 51))
    s = np.arange(n_frames, dtype=np.float64) if arclength is None else arclength
    speed = np.diff(s, append=s[-1] + (s[-1] - s[-2] if n_frames > 1 else 1.0)) / 0.1
    last = n_frames - 5  # events end by here
    warmup = WARMUP_FRAMES * 2 // 3 if short else WARMUP_FRAMES

    def frame_at(metres: float) -> int:
        return int(np.searchsorted(s, metres))

    def zone(ev: Event) -> tuple[int, int]:
        """Frames a lidar event keeps other events out of (its road ± LIDAR_CLEAR_M)."""
        return frame_at(s[ev.start] - LIDAR_CLEAR_M), frame_at(s[ev.end - 1] + LIDAR_CLEAR_M)

    def free(a: int, b: int, events: list[Event], image_only: bool = False) -> bool:
        for ev in events:
            if _is_lidar(ev.condition) and image_only:
                lo, hi = ev.start, ev.end
            else:
                lo, hi = zone(ev) if _is_lidar(ev.condition) else (ev.start, ev.end)
            if a < hi and lo < b:
                return False
        return True

    def lidar_fits(start: int, span: int, events: list[Event]) -> bool:
        """A lidar event on frames start..start+span-1: clear of others, car moving."""
        back, ahead = REACH_M[Condition.LIDAR_CORRIDOR]
        end = start + span
        if end > last:
            return False
        far = max(s[end - 1], s[start] + MIN_STRETCH_M)  # see stretches()
        # The car drives out of it, and some way on, within the sequence.
        out = frame_at(far + ahead + BRAKE_SLACK_M)
        if start < frame_at(LIDAR_START_M) or out + LIDAR_AFTER > n_frames:
            return False
        reach = slice(frame_at(s[start] - back), out + 1)
        lo, hi = frame_at(s[start] - LIDAR_CLEAR_M), frame_at(far + LIDAR_CLEAR_M)
        return bool(speed[reach].min() >= LIDAR_MIN_SPEED) and free(lo, hi, events)

    def place_lidar(
        earliest: int, span: int, events: list[Event], within_m: float = np.inf
    ) -> int | None:
        """First start ≥ ``earliest`` (and within ``within_m`` of road) where a lidar event
        of ``span`` frames fits."""
        until = min(last, frame_at(s[min(earliest, n_frames - 1)] + within_m) + 1)
        return next((f for f in range(earliest, until) if lidar_fits(f, span, events)), None)

    def draw() -> tuple[int, int, float]:
        gap, span = int(rng.integers(*gaps)), int(rng.integers(*spans))
        return gap, span, float(np.round(rng.uniform(0.4, 1.0), 3))

    events: list[Event] = []
    # The corridor first: in an open field the distant street stays in view, and KISS-ICP,
    # once stalled there, smears it into its map and stays lost long after the field.
    lidar_order = sorted(
        (c for c in order if _is_lidar(c)), key=lambda c: c is not Condition.LIDAR_CORRIDOR
    )
    rest = list(order)
    if lidar_order and n_frames > 1:
        gap, span, strength = draw()
        start = place_lidar(warmup + gap, span, events)
        if start is not None:
            events.append(Event(lidar_order[0], start, start + span, 1.0))
            rest.remove(lidar_order[0])
            rest.append(lidar_order[0])  # its next turn comes after the other conditions
    # In frame order: at each place the first condition of the queue that fits there (image
    # conditions may share a lidar stretch's road) goes to the back of the queue; where none
    # fits, on past what blocks it. Conditions passed over keep their place in the queue.
    t = warmup
    while t < last:
        gap, span, strength = draw()
        start = t + gap
        for k, condition in enumerate(rest):
            at = start
            if _is_lidar(condition):
                # A lidar stretch needs clear road around it: it may wait for it a while.
                found = place_lidar(start, span, events, 2 * LIDAR_CLEAR_M)
                fits, at = found is not None, start if found is None else found
            else:
                fits = free(start, start + span, events, condition in IMAGE_ONLY)
            if fits and at + span <= last:
                # A lidar stretch is degenerate or not: its walls do not come in strengths.
                full = 1.0 if _is_lidar(condition) else strength
                events.append(Event(condition, at, at + span, full))
                rest.append(rest.pop(k))
                t = at + span
                break
        else:
            t = start  # nothing fits here (a lidar stretch's road, or the end): move on
    return sorted(events, key=lambda e: e.start)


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
            back, ahead = REACH_M[ev.condition]
            out.append(Stretch(ev.condition, s0 - back, s1 + ahead, ev.strength))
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
    """Recorded per-frame strength of each world condition: mean over its window (a lidar
    stretch: the whole time the car is in it, ramping over ±10 m at its ends)."""
    out = {}
    for c in WORLD_CONDITIONS:
        seen = arclength[:, None] + np.linspace(*WINDOW_M[c], 31)[None, :]
        out[c] = stretch_strength(items, c, seen).mean(axis=1)
    return out
