"""A causal per-camera heading track that undoes front/back confusions of the estimator.

The orientation estimator reads the robot's heading from one crop. Its typical large
error is a front/back confusion (the answer 180 deg off: the far robot is a few dozen
pixels, and the red forward triangle and blue rear mast are then little more than two
blobs). A robot cannot turn half a turn between two frames, so a track of the heading
over time tells such a flip from a real change:

* The track keeps the last heading and its stamp. Its prediction for a new frame is that
  heading; a change is plausible when it is at most ``max_turn_rate * dt`` plus the
  estimator's usual error (``tolerance_deg``).
* Once the track is *confident* (``confirm_frames`` consecutive consistent frames, each
  within ``max_gap_s`` of the last), a measurement about 180 deg off the prediction (within
  the same plausible change of the opposite direction) is taken as a flip and turned
  around, provided the estimator itself gave the opposite direction some probability
  (``min_opposite_mass``: its bin distribution, when the caller has it). Any other
  implausible jump is limited to the plausible change (the robot cannot have turned more).
* The track *re-locks* on the measurements when they disagree with it for
  ``relock_frames`` frames in a row (the track was the wrong one, e.g. it started on a
  flipped frame), and it *resets* after a gap of more than ``max_gap_s`` without a
  measurement (robot unseen), or when the stamps go backwards (a camera restart): the
  next measurement then starts a new, not yet confident track.
* With the robot's image centres (``center`` in :meth:`HeadingTrack.update`) the track
  also uses the direction of motion, as the install's walk labels do: a line fitted to
  the centres of the last ``motion_window_s`` gives it when the robot moved at least
  ``min_motion_px`` in that time. The robot drives forwards (the relay's controller and
  the install walk do), so that direction settles front/back outright. The published
  heading is then a blend of the (front/back-corrected) estimate and the motion direction,
  ``motion_weight`` of the way towards the motion for a near robot (box at least
  ``large_box_px`` tall), ``motion_weight_small`` for a far one (at most ``small_box_px``),
  linear between, when the two are within ``motion_gate_deg``; else the motion direction
  alone. Neither cue is the better one everywhere: the estimate is sharper where the
  estimator is good (near robots, many pixels; the fitted direction lags while the robot
  turns), the motion where it is not (far robots, parts of the view the install's walk did
  not reach); their errors are largely independent, so the blend beats either alone on
  held-out frames (``benchmarks/eval_detector.py``, ``benchmarks/eval_track.py``). A robot
  standing or turning in place gives no motion direction and is tracked from the estimator
  alone, as
  above.

Pure logic: no transport, no torch. Angles are radians (image heading, atan2(dv, du)),
stamps seconds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from relay.config import require_finite, setting


def wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class HeadingTrackSettings:
    max_turn_rate: float = setting(
        3.0, "fastest plausible change of the image heading, rad/s (the base turns at "
             "<= 1.5 rad/s; perspective makes the image heading turn faster near the edges)")
    tolerance_deg: float = setting(
        30.0, "per-frame error of the estimator allowed on top of the turn (deg)")
    confirm_frames: int = setting(
        3, "consecutive consistent frames before the track corrects flips")
    relock_frames: int = setting(
        4, "consecutive frames disagreeing with the track before it follows them instead")
    max_gap_s: float = setting(
        1.0, "the track resets when the robot was not measured for longer than this (s)")
    min_opposite_mass: float = setting(
        0.0, "flip only if the estimator gave the opposite direction at least this "
             "probability (0: always; needs the bin distribution)")
    motion_window_s: float = setting(
        0.6, "centres of this last stretch of time give the direction of motion (s; "
             "0: no motion cue)")
    min_motion_px: float = setting(
        2.0, "the direction of motion counts once the robot moved this far in the window "
             "(px)")
    motion_gate_deg: float = setting(
        45.0, "while moving, an estimate further than this from the direction of motion "
              "is replaced by that direction (deg)")
    motion_weight: float = setting(
        0.15, "while moving, an estimate within the gate is moved this share of the way "
              "towards the direction of motion (0: the estimate, 1: the motion), for a "
              "robot whose box is at least large_box_px tall, or of unknown size")
    motion_weight_small: float = setting(
        0.65, "the same share for a robot whose box is at most small_box_px tall (far: "
              "the estimator reads it from fewer pixels); linear in the box height between")
    small_box_px: float = setting(35.0, "box height (px) taken as small; the defaults suit "
                                        "640x480 cameras")
    large_box_px: float = setting(55.0, "box height (px) taken as large")

    def __post_init__(self) -> None:
        require_finite(self, "max_turn_rate", "max_gap_s", above=0)
        require_finite(self, "tolerance_deg")
        if not 0 < self.tolerance_deg < 90:
            raise ValueError(f"tolerance_deg must be in (0, 90), got {self.tolerance_deg}")
        require_finite(self, "min_opposite_mass")
        if not 0 <= self.min_opposite_mass <= 1:
            raise ValueError(f"min_opposite_mass must be in [0, 1], got "
                             f"{self.min_opposite_mass}")
        for name in ("motion_weight", "motion_weight_small"):
            require_finite(self, name)
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        require_finite(self, "small_box_px", "large_box_px", above=0)
        if self.small_box_px >= self.large_box_px:
            raise ValueError(f"small_box_px ({self.small_box_px}) must be below large_box_px "
                             f"({self.large_box_px})")
        require_finite(self, "motion_window_s", at_least=0)
        require_finite(self, "min_motion_px", above=0)
        if not 0 < self.motion_gate_deg <= 90:
            raise ValueError(f"motion_gate_deg must be in (0, 90], got {self.motion_gate_deg}")
        for name in ("confirm_frames", "relock_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class TrackedHeading:
    heading: float  # rad, what to publish
    measured: float  # rad, the estimator's per-frame heading
    action: str  # "new" (track started), "follow", "flip", "limit", "relock" or "motion"
    confident: bool  # whether the track was confident before this frame


class HeadingTrack:
    """One camera's heading track; :meth:`update` once per frame with a heading."""

    def __init__(self, settings: HeadingTrackSettings | None = None) -> None:
        self.settings = settings or HeadingTrackSettings()
        self.reset()

    def reset(self) -> None:
        self.heading: float | None = None
        self.stamp: float | None = None
        self.consistent = 0  # consecutive frames that agreed with the track
        self.disagree = 0  # consecutive frames that did not
        self.centres: deque[tuple[float, float, float]] = deque()  # (stamp, u, v)

    @property
    def confident(self) -> bool:
        return self.heading is not None and self.consistent >= self.settings.confirm_frames

    def update(self, stamp: float, measured: float, opposite_mass: float | None = None,
               center: tuple[float, float] | None = None,
               box_height: float | None = None) -> TrackedHeading:
        """Feed one measurement (stamp s, heading rad; ``opposite_mass``: the estimator's
        probability for the direction opposite ``measured``, None if unknown; ``center``:
        the robot's image centre, px, None if unknown; ``box_height``: its box's height,
        px, None if unknown)."""
        if not (math.isfinite(stamp) and math.isfinite(measured)):
            raise ValueError(f"heading track: stamp {stamp} and heading {measured} must be "
                             "finite")
        if center is not None and not all(math.isfinite(c) for c in center):
            raise ValueError(f"heading track: centre {center} must be finite")
        if box_height is not None and not (math.isfinite(box_height) and box_height >= 0):
            raise ValueError(f"heading track: box height {box_height} must be finite, >= 0")
        s = self.settings
        measured = wrap(measured)
        restart = (self.heading is None or self.stamp is None or stamp < self.stamp
                   or stamp - self.stamp > s.max_gap_s)
        if restart:
            self.reset()
        direction = self._motion(stamp, center)
        if direction is not None:
            return self._with_motion(stamp, measured, direction, self.weight(box_height))
        if restart:
            return self._accept(stamp, measured, "new", False, consistent=1)
        assert self.heading is not None and self.stamp is not None
        confident = self.confident
        allowed = s.max_turn_rate * (stamp - self.stamp) + math.radians(s.tolerance_deg)
        change = wrap(measured - self.heading)
        if abs(change) <= allowed:
            return self._accept(stamp, measured, "follow", confident, self.consistent + 1)
        if not confident:  # nothing to hold against it yet: start over from here
            return self._accept(stamp, measured, "new", False, consistent=1)
        self.disagree += 1
        if self.disagree >= s.relock_frames:  # the track, not the estimator, was wrong
            return self._accept(stamp, measured, "relock", confident, consistent=1)
        flipped = wrap(measured + math.pi)
        mass_ok = opposite_mass is None or opposite_mass >= s.min_opposite_mass
        if abs(wrap(flipped - self.heading)) <= allowed and mass_ok:
            out, action = flipped, "flip"
        else:  # no plausible turn explains it: turn the track as far as it could have
            out, action = wrap(self.heading + math.copysign(allowed, change)), "limit"
        self.heading, self.stamp = out, stamp
        return TrackedHeading(out, measured, action, confident)

    def _motion(self, stamp: float, center: tuple[float, float] | None) -> float | None:
        """Direction (rad) of the motion over the window, None if it moved too little."""
        s = self.settings
        if center is None or s.motion_window_s <= 0:
            return None
        self.centres.append((stamp, float(center[0]), float(center[1])))
        while self.centres[0][0] < stamp - s.motion_window_s:
            self.centres.popleft()
        if len(self.centres) < 3:
            return None
        t, u, v = (list(x) for x in zip(*self.centres, strict=True))
        tm, um, vm = sum(t) / len(t), sum(u) / len(u), sum(v) / len(v)
        stt = sum((ti - tm) ** 2 for ti in t)
        if stt <= 0:
            return None
        vu = sum((ti - tm) * (ui - um) for ti, ui in zip(t, u, strict=True)) / stt
        vv = sum((ti - tm) * (vi - vm) for ti, vi in zip(t, v, strict=True)) / stt
        speed = math.hypot(vu, vv)  # px/s
        if speed * (t[-1] - t[0]) < s.min_motion_px:
            return None
        return math.atan2(vv, vu)

    def weight(self, box_height: float | None) -> float:
        """The share towards the motion for a robot of this box height (px; None: unknown,
        taken as large)."""
        s = self.settings
        if box_height is None or box_height >= s.large_box_px:
            return s.motion_weight
        if box_height <= s.small_box_px:
            return s.motion_weight_small
        frac = (s.large_box_px - box_height) / (s.large_box_px - s.small_box_px)
        return s.motion_weight + frac * (s.motion_weight_small - s.motion_weight)

    def _with_motion(self, stamp: float, measured: float, direction: float, weight: float
                     ) -> TrackedHeading:
        """The estimate, front/back settled by the motion and blended with it (``weight``
        of the way to it), or the motion direction."""
        s = self.settings
        front = measured if abs(wrap(measured - direction)) <= math.pi / 2 else wrap(
            measured + math.pi)
        off = wrap(front - direction)
        out = (wrap(direction + (1 - weight) * off)
               if abs(off) <= math.radians(s.motion_gate_deg) else direction)
        confident = self.confident
        self.heading, self.stamp = out, stamp
        # The motion confirms the track: it may correct flips once the robot stops.
        self.consistent, self.disagree = self.consistent + 1, 0
        return TrackedHeading(out, measured, "motion", confident)

    def _accept(self, stamp: float, measured: float, action: str, confident: bool,
                consistent: int) -> TrackedHeading:
        """Take the measurement as the track's heading."""
        self.heading, self.stamp = measured, stamp
        self.consistent, self.disagree = consistent, 0
        return TrackedHeading(measured, measured, action, confident)
