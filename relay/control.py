"""PD heading controller in image space: detection + field -> (v, w) for the robot base.

Per detection (centre ``(u, v)`` px, image heading ``atan2(dv, du)`` rad with ``u`` right and
``v`` down, capture ``stamp_ns``) the desired heading is the field's descent direction at the
centre; the heading error ``e = wrap(desired - heading)`` in (-pi, pi] drives a PD law on the
angular velocity while the linear velocity is constant (the paper's controller).

Sign: a camera looking down at the floor sees the floor as a rotated, scaled copy, but with
``v`` pointing down the image is *mirrored* relative to the usual counter-clockwise-positive
floor frame: a robot turning counter-clockwise seen from above (``w > 0``) turns clockwise in
``(u, v)`` (its image heading decreases). So ``d(image heading)/dt = image_yaw_sign * w`` with
``image_yaw_sign = -1`` for such a camera, and the law is ``w = image_yaw_sign * PD(e)``
(``sign**2 = 1``). A camera whose image is mirrored again (seen from below, through a mirror,
or flipped by the driver) needs ``+1``.

Derivatives use detection stamps only, never the wall clock: the first step, a step after a
gap longer than ``max_dt_s`` and a step with the same stamp as the last have no D term; a
stamp older than the last one is stale and returns the previous command unchanged.

Guards against the paper's failure modes (``guard=True``): linear speed scales with
``cos`` of the heading error down to 0 at ``turn_in_place_rad`` (turn on the spot), with the
distance to the goal (so the turning radius shrinks with the distance and the robot cannot
orbit the goal), and with the clearance near obstacles (no wide arcs into walls after an
overshoot). ``guard=False`` is the paper's constant-speed law.

With ``pursuit_m`` the desired heading is not the field's direction at the robot but the
direction to a point up to that far ahead along the field's path (:func:`pursuit_direction`,
pure pursuit on the field): a geodesic path turns sharply at the corner of a doorway, and
steering along it the robot meets the corner as a heading error of the corner's whole
angle, stops and turns there on the spot; steering at the point ahead it turns into the
corner while it drives. The straight way to that point must keep a share of the path's
own clearance, so the corner is cut only as far as the path keeps off it.

Both distance guards need the image scale where the robot is (px per metre). The camera is
not calibrated, but the robot is known: its detected width in px over its width in metres
(``robot_diameter_m``) is the local scale, perspective included. With a scale, the goal
approach is a braking curve: the fastest speed from which the base stops at the goal
radius, decelerating at ``braking_decel`` after ``latency_s`` (a frame period and the
command latency); and near obstacles the speed is capped so that the sideways swing of
correcting the heading error at ``max_angular_speed`` (plus the drift over the latency)
stays within the clearance. Driving along a wall with a small heading error is then not
slowed at all.

The width gives the scale *across* the view. Along it, towards or away from the camera, the
floor is foreshortened (often to a third), and a braking curve on the width's scale stops
the robot far too early there. For a camera over a flat floor (no roll) the scale down
the image is ``k * s**2`` where ``s`` is the scale across at that row: a pinhole at height
``H`` with focal length ``f`` has ``|dv/dD| = s**2 * H / f`` for a floor distance ``D``
along the view. So one number per camera, the *foreshortening* ``k`` (1/px), gives the
scale in any image direction (:func:`scale_along`), and the braking curve uses it in the
direction the robot heads. The in-camera controller learns ``k`` while the robot cruises
at a known speed (:func:`along_track_scale`: image speed over speed, then
:func:`foreshortening`). Without it the width's scale is used, as before. Without a
scale (or with ``braking_decel=0``) the speed scales down
linearly inside ``slowdown_radius_px`` of the goal and below ``clearance_slowdown_px`` of
clearance.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from relay.config import require_finite, setting
from relay.field import Field

__all__ = ["ControlCommand", "ControllerSettings", "HeadingController", "along_track_scale",
           "foreshortening", "pursuit_direction", "scale_along", "wrap_angle"]

Status = Literal["driving", "turning", "reached", "unreachable", "stale"]

#: a cruise measures the foreshortening only when it heads at least this much down or up
#: the image (|sin| of its image direction): across the view the scale is the width's
MIN_ALONG_SIN = 0.5
#: the scale down the image is at most this many times the scale across (a pinhole over a
#: flat floor: at most 1, the sine of the view's elevation; some slack for width errors),
#: and at least MIN_ALONG_RATIO times (a view more grazing than that would not see the
#: robot's floor; the bound keeps a bad measure from braking far too late)
MAX_ALONG_RATIO = 1.2
MIN_ALONG_RATIO = 0.15


def wrap_angle(a: float) -> float:
    """``a`` (rad) wrapped to (-pi, pi]."""
    w = math.fmod(a + math.pi, 2.0 * math.pi)
    if w <= 0.0:
        w += 2.0 * math.pi
    return w - math.pi


@dataclasses.dataclass(frozen=True)
class ControllerSettings:
    """Gains, speeds and radii of the heading controller (validated on construction)."""

    kp: float = setting(2.0, "proportional gain; rad/s of w per rad of heading error")
    kd: float = setting(0.1, "derivative gain; rad/s of w per rad/s of error rate (s)")
    linear_speed: float = setting(0.2, "cruise linear speed v; m/s")
    max_angular_speed: float = setting(1.5, "|w| limit of the base; rad/s")
    goal_radius_px: float = setting(
        2.5, "stop and report reached within this image distance; px (well inside a 5 px "
             "success radius: the detected centre is itself 1-3 px off the true one)")
    image_yaw_sign: int = setting(
        -1, "d(image heading)/dt per unit w: -1 for a camera looking down at the floor "
            "with v pointing down (see module docstring), +1 for a mirrored image")
    guard: bool = setting(True, "enable the slow-down guards (False = the paper's law)")
    slowdown_radius_px: float = setting(
        60.0, "inside this distance to the goal v scales down linearly; px")
    min_speed_fraction: float = setting(
        0.1, "floor of the goal and clearance slow-down factors (keeps the robot moving)")
    turn_in_place_rad: float = setting(
        1.0, "heading error (rad) at and above which v = 0 (turn on the spot)")
    full_speed_rad: float = setting(
        0.6, "heading errors (rad) up to this keep the full speed; v falls cos-shaped from "
             "here to 0 at turn_in_place_rad")
    clearance_slowdown_px: float = setting(
        20.0, "below this clearance to obstacles v scales down linearly; px (0 = off)")
    max_dt_s: float = setting(
        1.0, "stamp gap (s) beyond which the D term restarts (no derivative over gaps)")
    robot_diameter_m: float = setting(
        0.35, "the robot's width across (m; a Kobuki base: 0.35): with its width in the "
              "image it gives the local image scale")
    braking_decel: float = setting(
        0.5, "deceleration (m/s^2) the goal approach plans with, below the base's limit "
             "(Kobuki: about 0.6) so that scale errors do not overshoot; 0 = the linear "
             "slow-down inside slowdown_radius_px")
    latency_s: float = setting(
        0.15, "time (s) from a robot position to the command it gets acting: a frame "
              "period plus the command latency")
    orbit_guard: bool = setting(
        True, "near the goal, cap v so that the base turning at max_angular_speed can "
              "still pass through the goal with the heading error it has (needs the scale)")
    pursuit_m: float = setting(
        0.0, "steer towards the point this far ahead along the field's path (m, by the "
             "robot's width in the image) instead of along the field's direction at the "
             "robot, so that it turns into a bend before reaching it instead of stopping "
             "there and turning; 0 = off (needs the robot's width)")
    pursuit_keep: float = setting(
        0.5, "the straight way to that point keeps at least this share of the least "
             "clearance the path itself keeps up to it (a nearer point is taken otherwise)")
    rejoin_px: float = setting(
        8.0, "when the robot's pixel has no field direction (just off the planning mask or "
             "the image: a box cut by the border, detection noise at a wall), steer towards "
             "the nearest pixel that has one within this distance, or within half the "
             "robot's width if that is larger; px (0 = off: unreachable at once)")

    def __post_init__(self) -> None:
        require_finite(self, "linear_speed", "max_angular_speed", "goal_radius_px", "max_dt_s",
                       above=0)
        require_finite(self, "kp", "kd", "clearance_slowdown_px", "braking_decel", "latency_s",
                       "rejoin_px", at_least=0)
        require_finite(self, "robot_diameter_m", above=0)
        require_finite(self, "pursuit_m", at_least=0)
        if not 0 <= self.pursuit_keep <= 1:
            raise ValueError("pursuit_keep must be in [0, 1]")
        if self.kp == 0 and self.kd == 0:
            raise ValueError("kp and kd cannot both be 0")
        if self.image_yaw_sign not in (-1, 1):
            raise ValueError("image_yaw_sign must be -1 or +1")
        if not (math.isfinite(self.slowdown_radius_px)
                and self.slowdown_radius_px >= self.goal_radius_px):
            raise ValueError("slowdown_radius_px must be >= goal_radius_px")
        if not 0 < self.min_speed_fraction <= 1:
            raise ValueError("min_speed_fraction must be in (0, 1]")
        if not 0 < self.turn_in_place_rad <= math.pi:
            raise ValueError("turn_in_place_rad must be in (0, pi]")
        if not 0 <= self.full_speed_rad < self.turn_in_place_rad:
            raise ValueError("full_speed_rad must be in [0, turn_in_place_rad)")


@dataclasses.dataclass(frozen=True)
class ControlCommand:
    """One controller output: ``v`` (m/s), ``w`` (rad/s, counter-clockwise seen from above
    the floor positive) and what led to them (angles in rad, image convention)."""

    v: float
    w: float
    status: Status
    stamp_ns: int
    distance_px: float  # straight image distance to the goal
    heading_error: float | None = None  # wrap(desired - detected) in image space
    desired_heading: float | None = None  # atan2(dv, du) of the field's descent direction

    @property
    def reached(self) -> bool:
        return self.status == "reached"


def along_track_scale(track: Sequence[tuple[int, tuple[float, float]]], since_ns: int,
                      speed_m_s: float, min_px: float = 3.0) -> tuple[float, float] | None:
    """The image scale along the robot's way (px per metre) and that way's image direction
    (rad), from detected centres ``track`` ((stamp_ns, (u, v)), oldest first) since
    ``since_ns``, while the robot drove straight on at ``speed_m_s``: the least-squares
    image velocity over the speed. None with fewer than three centres, no time between
    them, or less than ``min_px`` of movement (noise would dominate)."""
    pts = [(stamp, c) for stamp, c in track if stamp >= since_ns]
    if len(pts) < 3 or speed_m_s <= 0:
        return None
    t = np.array([stamp for stamp, _c in pts], np.float64) * 1e-9
    uv = np.array([c for _stamp, c in pts], np.float64)
    t -= t.mean()
    var = float(t @ t)
    if var <= 0:
        return None
    vel = t @ (uv - uv.mean(0)) / var  # px/s, (2,)
    speed_px = float(np.hypot(*vel))
    if speed_px * (t[-1] - t[0]) < min_px:
        return None
    return speed_px / speed_m_s, math.atan2(vel[1], vel[0])


def scale_along(across_px_per_m: float, k: float | None, direction: float) -> float:
    """The image scale (px per metre) for floor motion that shows in the image in
    ``direction`` (rad), at a place where the scale across the view is
    ``across_px_per_m`` and the camera's foreshortening is ``k`` (1/px; None: unknown, the
    scale across is returned). The scale down the image is ``k * s**2``, bounded to
    ``MIN_ALONG_RATIO..MAX_ALONG_RATIO`` of ``s``; an image step ``(cos, sin)`` is
    ``cos/s`` across and ``sin/(k s**2)`` along on the floor."""
    s = across_px_per_m
    if k is None or not s > 0:
        return s
    down = min(MAX_ALONG_RATIO * s, max(MIN_ALONG_RATIO * s, k * s * s))
    c, n = math.cos(direction), math.sin(direction)
    return 1.0 / math.sqrt((c / s) ** 2 + (n / down) ** 2)


def foreshortening(measured_px_per_m: float, direction: float,
                   across_px_per_m: float) -> float | None:
    """The camera's foreshortening ``k`` (1/px, see :func:`scale_along`) from one scale
    measured along ``direction`` (rad) where the scale across is ``across_px_per_m``; None
    where the measure cannot tell it (motion mostly across the image, or a measure larger
    than the width's scale allows)."""
    s, n = across_px_per_m, math.sin(direction)
    if not (s > 0 and measured_px_per_m > 0) or abs(n) < MIN_ALONG_SIN:
        return None
    rest = 1.0 / measured_px_per_m ** 2 - (math.cos(direction) / s) ** 2
    if rest <= 0:
        return None
    return abs(n) / math.sqrt(rest) / (s * s)


def rejoin_direction(field: Field, u: float, v: float, radius_px: float
                     ) -> tuple[float, float] | None:
    """Unit vector from (u, v) towards the nearest pixel within ``radius_px`` that has a field
    direction (None if none has), for a robot whose detected centre lies just off the
    drivable region or the image: it drives back onto it instead of giving up. A robot on
    drivable floor of another component stays unreachable (the nearest pixel with a
    direction may be across a thin wall)."""
    if radius_px <= 0 or field.clearance(u, v) > 0:
        return None  # off, or on drivable floor the goal cannot be reached from
    r = math.ceil(radius_px)
    du, dv = (a.ravel() for a in np.meshgrid(np.arange(-r, r + 1.0), np.arange(-r, r + 1.0)))
    dist = np.hypot(du, dv)
    keep = (dist <= radius_px) & (dist > 0)
    points = np.stack([du[keep] + round(u), dv[keep] + round(v)], axis=1)
    ok = ~np.isnan(field.directions(points)[:, 0])
    if not ok.any():
        return None
    pu, pv = points[np.flatnonzero(ok)[np.argmin(dist[keep][ok])]]
    tu, tv = pu - u, pv - v
    n = math.hypot(tu, tv)  # >= 0.5: the pixels are whole steps from the robot's own
    return tu / n, tv / n


def pursuit_direction(field: Field, u: float, v: float, first: tuple[float, float],
                      lookahead_px: float, keep: float = 0.5) -> tuple[float, float]:
    """Unit vector from (u, v) towards the farthest point of the field's path ahead (traced
    from the field's direction ``first`` there, at most ``lookahead_px`` along it, ending at
    the goal or where the field has no direction) whose straight way from (u, v) stays on
    drivable pixels with at least ``keep`` times the least clearance the path keeps up to
    it; ``first`` where no point ahead qualifies. The path of a geodesic field is drawn
    taut round every bend: steering along it the robot meets a bend as a heading error of
    the bend's whole angle and stops there to turn; steering at a point ahead it turns
    into the bend while still driving. The path is traced in steps of an eighth of the
    look-ahead, at least 2 px (each step asks the field once)."""
    step_px = max(2.0, lookahead_px / 8)
    goal = np.array(field.goal, np.float64)
    here = np.array([u, v], np.float64)
    path = [here]
    direction = np.array(first, np.float64)
    for _ in range(max(1, math.ceil(lookahead_px / step_px))):
        if np.hypot(*(goal - path[-1])) <= 1.5 * step_px:  # no step ends beside it
            path.append(goal)
            break
        path.append(path[-1] + step_px * direction)
        nxt = field.direction(*path[-1])
        if nxt is None:
            break
        direction = np.array(nxt, np.float64)
    points = np.array(path[1:])
    least = np.minimum.accumulate(field.clearances(points))
    for i in range(len(points) - 1, -1, -1):  # the farthest first
        chord = points[i] - here
        n = max(2, math.ceil(np.hypot(*chord) / step_px) + 1)
        samples = here + np.linspace(0.0, 1.0, n)[:, None] * chord
        if (least[i] > 0 and (field.clearances(samples) >= keep * least[i]).all()):
            norm = float(np.hypot(*chord))
            return float(chord[0] / norm), float(chord[1] / norm)
    return first


class HeadingController:
    """Stateful PD law; one instance per robot and camera (state = last error and stamp)."""

    def __init__(self, settings: ControllerSettings | None = None) -> None:
        self.settings = settings or ControllerSettings()
        self._last_stamp: int | None = None
        self._last_error: float | None = None
        self._last: ControlCommand | None = None

    def reset(self) -> None:
        """Forget the derivative state (new target, new camera, robot re-acquired)."""
        self._last_stamp = self._last_error = self._last = None

    def step(self, center: tuple[float, float], heading: float, stamp_ns: int,
             field: Field, *, through: bool = False, clearance_bonus_px: float = 0.0,
             robot_width_px: float | None = None,
             foreshortening: float | None = None) -> ControlCommand:
        """Command for one detection at ``center`` (px) with image ``heading`` (rad).

        ``through``: the goal is a waypoint the robot passes (a handover point), so there is
        no slow-down towards it; it still reports ``reached`` (and stops) inside
        ``goal_radius_px`` if nobody takes over before. ``clearance_bonus_px`` is added to the
        field's clearance for the slow-down near obstacles: a field planned on a mask shrunk
        by a margin would otherwise count the margin twice. ``robot_width_px``: the robot's
        width in the image where it is (its box, or the install's measure at that row); it
        gives the scale of the braking curve and of the clearance cap (module docstring).
        ``foreshortening``: the camera's ``k`` (:func:`scale_along`), which turns that scale
        into the braking curve's, in the direction the robot is to head."""
        s = self.settings
        if self._last_stamp is not None and stamp_ns < self._last_stamp and self._last:
            return dataclasses.replace(self._last, status="stale")
        u, v = float(center[0]), float(center[1])
        dist = field.goal_distance(u, v)
        if dist <= s.goal_radius_px:
            return self._hold(ControlCommand(0.0, 0.0, "reached", stamp_ns, dist))
        direction = field.direction(u, v)
        if direction is None:  # outside the image or the mask, or not connected to the goal
            radius = max(s.rejoin_px, 0.5 * (robot_width_px or 0.0)) if s.rejoin_px else 0.0
            direction = rejoin_direction(field, u, v, radius)
        if direction is None:
            return self._hold(ControlCommand(0.0, 0.0, "unreachable", stamp_ns, dist))
        scale = (robot_width_px / s.robot_diameter_m
                 if robot_width_px is not None and robot_width_px > 0 else None)
        if s.pursuit_m > 0 and scale is not None and field.clearance(u, v) > 0:
            direction = pursuit_direction(field, u, v, direction, s.pursuit_m * scale,
                                          s.pursuit_keep)
        desired = math.atan2(direction[1], direction[0])
        error = wrap_angle(desired - heading)

        rate = 0.0
        if self._last_stamp is not None and self._last_error is not None:
            dt = (stamp_ns - self._last_stamp) * 1e-9
            if 0.0 < dt <= s.max_dt_s:  # equal stamps or a gap: no derivative this step
                rate = wrap_angle(error - self._last_error) / dt
        w = s.image_yaw_sign * (s.kp * error + s.kd * rate)
        w = max(-s.max_angular_speed, min(s.max_angular_speed, w))

        goal_scale = None if scale is None else scale_along(scale, foreshortening, desired)
        v_cmd = s.linear_speed * (self._speed_factor(
            error, math.inf if through else dist,
            field.clearance(u, v) + clearance_bonus_px, scale, goal_scale) if s.guard else 1.0)
        status: Status = "driving" if v_cmd > 0 else "turning"
        self._last_stamp, self._last_error = stamp_ns, error
        self._last = ControlCommand(v_cmd, w, status, stamp_ns, dist, error, desired)
        return self._last

    def _hold(self, cmd: ControlCommand) -> ControlCommand:
        self._last_stamp, self._last_error, self._last = cmd.stamp_ns, None, cmd
        return cmd

    def _speed_factor(self, error: float, dist: float, clearance: float,
                      scale: float | None = None, goal_scale: float | None = None) -> float:
        """Fraction of the cruise speed (0..1) from heading error, goal distance (px) and
        clearance (px); ``scale`` (px per metre at the robot, across the view) selects the
        braking curve and the swing cap over the linear slow-downs; ``goal_scale`` (default
        ``scale``) is the braking curve's, along the way to the goal."""
        goal_scale = scale if goal_scale is None else goal_scale
        s = self.settings
        c_thr = math.cos(s.turn_in_place_rad)
        # cos-shaped: 1 up to full_speed_rad, 0 at and beyond the turn-in-place threshold.
        heading = min(1.0, max(0.0, (math.cos(error) - c_thr)
                               / (math.cos(s.full_speed_rad) - c_thr))) \
            if s.turn_in_place_rad < math.pi else 0.5 * (1.0 + math.cos(error))
        if goal_scale is not None and s.braking_decel > 0:
            goal = self._braking_speed(max(0.0, dist - s.goal_radius_px) / goal_scale) \
                / s.linear_speed
            if math.isfinite(dist) and s.orbit_guard:
                # The circle the base turns on at full rate must pass through the goal,
                # radius v / w_max <= d / (2 |sin e|); faster, it circles the goal (where the
                # heading estimate is poor, far from the camera, for seconds).
                sin_e = abs(math.sin(error))
                if sin_e > 1e-6:
                    goal = min(goal, s.max_angular_speed * dist / goal_scale
                               / (2.0 * sin_e) / s.linear_speed)
        else:
            goal = dist / s.slowdown_radius_px
        near = 1.0
        if s.clearance_slowdown_px > 0:
            if scale is not None:
                # Sideways travel (m per m/s of v) while the heading error is corrected at
                # full turn rate, plus the drift over the latency.
                swing = ((1.0 - math.cos(error)) / s.max_angular_speed
                         + s.latency_s * abs(math.sin(error)))
                near = math.inf if swing <= 0 else clearance / scale / swing / s.linear_speed
            else:
                near = clearance / s.clearance_slowdown_px
        goal = max(s.min_speed_fraction, min(1.0, goal))
        near = max(s.min_speed_fraction, min(1.0, near))
        return heading * goal * near

    def _braking_speed(self, distance_m: float) -> float:
        """The highest speed (m/s) from which the base stops within ``distance_m``: it goes
        on for ``latency_s``, then decelerates at ``braking_decel``."""
        s = self.settings
        a, lag = s.braking_decel, s.latency_s
        return a * (math.sqrt(lag * lag + 2.0 * distance_m / a) - lag)
