"""The PD heading law, its guards, and closed loops of a simulated unicycle in an image."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np
import pytest

from relay.config import ConfigError, load
from relay.control import (
    MAX_ALONG_RATIO,
    MIN_ALONG_RATIO,
    ControllerSettings,
    HeadingController,
    along_track_scale,
    foreshortening,
    pursuit_direction,
    scale_along,
    wrap_angle,
)
from relay.field import Field, GeodesicField, PotentialField

H, W = 480, 640
MS = 1_000_000  # ns per ms


def room(margin: int = 10) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    m[margin:H - margin, margin:W - margin] = 255
    return m


def furnished_room() -> np.ndarray:
    m = room()
    cv2.rectangle(m, (150, 120), (260, 200), 0, -1)  # a table
    cv2.rectangle(m, (380, 300), (470, 470), 0, -1)  # a cabinet against the wall
    cv2.circle(m, (480, 140), 35, 0, -1)  # a round table
    cv2.rectangle(m, (60, 330), (120, 390), 0, -1)  # a chair
    return m


P = ControllerSettings(kp=2.0, kd=0.0)  # proportional only


def open_field() -> PotentialField:
    """Exactly radial where walls are beyond the repulsion cutoff: known desired headings."""
    return PotentialField(room(), (500.0, 240.0))


# ----------------------------------------------------------------------------- PD law


def test_wrap_angle_range() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(1.5 * math.pi) == pytest.approx(-0.5 * math.pi)
    assert wrap_angle(-0.25) == pytest.approx(-0.25)
    assert wrap_angle(7 * math.pi + 0.1) == pytest.approx(-math.pi + 0.1)


def test_proportional_term_and_sign() -> None:
    f = open_field()
    c = HeadingController(P)
    # desired heading 0 (goal straight right); the robot points 0.3 rad clockwise in the
    # image (v down), so it must turn counter-clockwise seen from above: w > 0.
    cmd = c.step((100.0, 240.0), 0.3, 0, f)
    assert cmd.heading_error == pytest.approx(-0.3, abs=1e-3)
    assert cmd.w == pytest.approx(-1 * 2.0 * -0.3, abs=2e-3)
    flipped = HeadingController(ControllerSettings(kp=2.0, kd=0.0, image_yaw_sign=1))
    assert flipped.step((100.0, 240.0), 0.3, 0, f).w == pytest.approx(-0.6, abs=2e-3)


def test_derivative_uses_stamps_and_first_step_has_none() -> None:
    f = open_field()
    s = ControllerSettings(kp=2.0, kd=0.5, max_angular_speed=10.0)
    c = HeadingController(s)
    first = c.step((100.0, 240.0), 0.3, 1_000 * MS, f)
    assert first.w == pytest.approx(0.6, abs=2e-3)  # no D on the first step
    # error -0.3 -> -0.2 over 100 ms of stamps: rate +1 rad/s
    second = c.step((100.0, 240.0), 0.2, 1_100 * MS, f)
    assert second.w == pytest.approx(-(2.0 * -0.2 + 0.5 * 1.0), abs=5e-3)
    # same change over 50 ms: twice the rate
    third = c.step((100.0, 240.0), 0.1, 1_150 * MS, f)
    assert third.w == pytest.approx(-(2.0 * -0.1 + 0.5 * 2.0), abs=1e-2)


def test_equal_stale_and_gapped_stamps() -> None:
    f = open_field()
    s = ControllerSettings(kp=2.0, kd=0.5, max_angular_speed=10.0, max_dt_s=0.5)
    c = HeadingController(s)
    c.step((100.0, 240.0), 0.3, 1_000 * MS, f)
    same = c.step((100.0, 240.0), 0.1, 1_000 * MS, f)  # duplicate stamp: P only
    assert same.w == pytest.approx(0.2, abs=2e-3)
    stale = c.step((100.0, 240.0), -0.5, 900 * MS, f)  # older than the last: ignored
    assert stale.status == "stale"
    assert stale.w == same.w and stale.v == same.v
    gap = c.step((100.0, 240.0), 0.3, 2_000 * MS, f)  # 1 s gap > max_dt_s: no D
    assert gap.w == pytest.approx(0.6, abs=2e-3)


def test_wrap_around_at_pi() -> None:
    f = PotentialField(room(), (100.0, 240.0))  # goal to the left: desired heading pi
    c = HeadingController(ControllerSettings(kp=2.0, kd=0.5, max_angular_speed=10.0))
    a = c.step((500.0, 240.0), -math.pi + 0.05, 0, f)
    assert a.heading_error == pytest.approx(-0.05, abs=2e-3)
    b = c.step((500.0, 240.0), math.pi - 0.05, 100 * MS, f)  # crossed +-pi: tiny change
    assert b.heading_error == pytest.approx(0.05, abs=2e-3)
    assert b.w == pytest.approx(-(2.0 * 0.05 + 0.5 * 1.0), abs=2e-2)


def test_stop_within_goal_radius_and_unreachable() -> None:
    f = open_field()
    c = HeadingController(ControllerSettings(goal_radius_px=5.0))
    cmd = c.step((497.0, 243.0), 1.0, 0, f)
    assert cmd.reached and cmd.v == 0.0 and cmd.w == 0.0
    assert not c.step((490.0, 240.0), 1.0, MS, f).reached
    m = room()
    m[:, 318:322] = 0
    split = GeodesicField(m, (500.0, 240.0))
    out = HeadingController().step((100.0, 240.0), 0.0, 0, split)
    assert out.status == "unreachable" and out.v == 0.0 and out.w == 0.0


def test_guards_slow_down() -> None:
    f = open_field()
    s = ControllerSettings(linear_speed=0.2, turn_in_place_rad=1.0, slowdown_radius_px=60.0,
                           clearance_slowdown_px=20.0, min_speed_fraction=0.1)
    c = HeadingController(s)
    assert c.step((200.0, 240.0), 0.0, 0, f).v == pytest.approx(0.2)
    c.reset()
    turning = c.step((200.0, 240.0), 1.2, 0, f)  # error beyond the threshold
    assert turning.v == 0.0 and turning.status == "turning" and turning.w > 0
    c.reset()
    near = c.step((470.0, 240.0), 0.0, 0, f)  # 30 px from the goal: half speed
    assert near.v == pytest.approx(0.1, rel=0.02)
    c.reset()
    du, dv = f.direction(200.0, 15.0) or (1.0, 0.0)
    by_wall = c.step((200.0, 15.0), math.atan2(dv, du), 0, f)  # facing the desired way
    assert f.clearance(200.0, 15.0) == pytest.approx(6.0)
    assert by_wall.v == pytest.approx(0.2 * 6.0 / 20.0, rel=1e-3)
    plain = HeadingController(ControllerSettings(guard=False))
    assert plain.step((470.0, 240.0), 1.2, 0, f).v == pytest.approx(0.2)


def test_a_waypoint_is_passed_at_cruise_speed_but_still_reached() -> None:
    f = open_field()
    c = HeadingController(ControllerSettings(linear_speed=0.2, slowdown_radius_px=60.0))
    assert c.step((470.0, 240.0), 0.0, 0, f, through=True).v == pytest.approx(0.2)
    c.reset()
    assert c.step((470.0, 240.0), 0.0, 0, f).v == pytest.approx(0.1, rel=0.02)
    c.reset()
    at = c.step((498.0, 240.0), 0.0, 0, f, through=True)  # inside the goal radius
    assert at.status == "reached" and at.v == 0.0
    c.reset()  # the heading guard still turns it on the spot
    assert c.step((200.0, 240.0), 1.2, 0, f, through=True).v == 0.0


def test_small_heading_errors_keep_full_speed() -> None:
    f = open_field()
    c = HeadingController(ControllerSettings(linear_speed=0.2, full_speed_rad=0.35,
                                             turn_in_place_rad=1.0))
    desired = math.atan2(*reversed(f.direction(200.0, 240.0)))
    assert c.step((200.0, 240.0), desired - 0.3, 0, f).v == pytest.approx(0.2)
    c.reset()
    slowed = c.step((200.0, 240.0), desired - 0.6, 0, f).v
    expected = (math.cos(0.6) - math.cos(1.0)) / (math.cos(0.35) - math.cos(1.0))
    assert slowed == pytest.approx(0.2 * expected, rel=1e-3)


def test_braking_curve_from_the_robot_width() -> None:
    """35 px wide = 0.35 m: 100 px per metre. 10 px from the goal (7.5 px past the goal
    radius, 0.075 m) the base may still go at a*(sqrt(lag^2 + 2d/a) - lag) m/s."""
    f = open_field()
    s = ControllerSettings(linear_speed=0.3, braking_decel=0.3, latency_s=0.15,
                           goal_radius_px=2.5)
    c = HeadingController(s)
    near = c.step((490.0, 240.0), 0.0, 0, f, robot_width_px=35.0)
    expected = 0.3 * (math.sqrt(0.15**2 + 2 * 0.075 / 0.3) - 0.15)
    assert near.v == pytest.approx(expected, rel=1e-3)
    c.reset()
    assert c.step((400.0, 240.0), 0.0, 0, f, robot_width_px=35.0).v == pytest.approx(0.3)
    c.reset()  # the same spot seen at half the scale is twice as far in metres: faster
    assert c.step((490.0, 240.0), 0.0, 0, f, robot_width_px=17.5).v > near.v
    c.reset()  # no width (or braking off): the linear slow-down inside 60 px
    assert c.step((490.0, 240.0), 0.0, 0, f).v == pytest.approx(0.3 * 10 / 60, rel=1e-3)


def test_near_the_goal_the_turning_circle_must_pass_through_it() -> None:
    """100 px per metre, a 0.5 rad heading error. 20 px (0.2 m) from the goal the cruise
    speed turns on a circle (0.3 / 1.5 = 0.2 m) inside the one through the goal
    (0.2 / (2 sin 0.5) = 0.209 m): no cap. 10 px away the braking curve would allow
    0.209 m/s, but only 0.156 m/s turns tightly enough to pass through the goal."""
    f = open_field()
    s = ControllerSettings(linear_speed=0.3, max_angular_speed=1.5, braking_decel=0.5,
                           latency_s=0.15, goal_radius_px=2.5, full_speed_rad=0.6)
    for dist_px in (20.0, 10.0):
        braking = 0.5 * (math.sqrt(0.15**2 + 2 * (dist_px - 2.5) / 100 / 0.5) - 0.15)
        orbit = 1.5 * dist_px / 100 / (2 * math.sin(0.5))
        guarded = HeadingController(s).step((500.0 - dist_px, 240.0), -0.5, 0, f,
                                            robot_width_px=35.0)
        free = HeadingController(dataclasses.replace(s, orbit_guard=False)).step(
            (500.0 - dist_px, 240.0), -0.5, 0, f, robot_width_px=35.0)
        assert free.v == pytest.approx(min(0.3, braking), rel=1e-3)
        assert guarded.v == pytest.approx(min(0.3, braking, orbit), rel=1e-3)
    assert guarded.v < 0.8 * free.v  # at 10 px the circle, not the braking, sets the speed
    # Heading straight at the goal there is no circle to fit: the braking curve alone.
    straight = HeadingController(s).step((490.0, 240.0), 0.0, 0, f, robot_width_px=35.0)
    assert straight.v == pytest.approx(0.5 * (math.sqrt(0.15**2 + 2 * 0.075 / 0.5) - 0.15),
                                       rel=1e-3)


def test_braking_stops_an_accelerating_base_at_the_goal_sooner_than_the_linear_slowdown():
    """A base with a 0.6 m/s^2 limit, commands acting 50 ms late, detections at 10 Hz,
    driving 2 m straight at a goal: it stops inside 5 px either way, the braking curve in
    less time."""
    f = open_field()

    def drive(width: float | None) -> tuple[float, float]:
        c = HeadingController(ControllerSettings(linear_speed=0.3, goal_radius_px=2.5))
        u, v_now, v_cmd, t, pending = 300.0, 0.3, 0.3, 0.0, []
        while t < 60.0:
            if round(t * 1000) % 100 == 0:
                cmd = c.step((u, 240.0), 0.0, round(t * 1e9), f, robot_width_px=width)
                if cmd.reached:
                    pending.append((t + 0.05, 0.0))
                    break
                pending.append((t + 0.05, cmd.v))
            while pending and pending[0][0] <= t + 1e-9:
                v_cmd = pending.pop(0)[1]
            v_now += max(-0.6 * 0.01, min(0.6 * 0.01, v_cmd - v_now))
            u += v_now * 0.01 * 100.0  # 100 px per metre
            t += 0.01
        while v_now > 0 or pending:  # the stop acts, then the base brakes
            while pending and pending[0][0] <= t + 1e-9:
                v_cmd = pending.pop(0)[1]
            v_now = max(0.0, v_now - 0.6 * 0.01) if v_cmd == 0 else v_now
            u += v_now * 0.01 * 100.0
            t += 0.01
        return abs(u - 500.0), t

    braked_error, braked_s = drive(35.0)
    linear_error, linear_s = drive(None)
    assert braked_error <= 5.0 and linear_error <= 5.0
    assert braked_s < linear_s - 2.0


def test_scale_along_the_view_from_the_foreshortening() -> None:
    """100 px per metre across, k = 0.003 /px: 30 px per metre down the image; a diagonal
    image step is sqrt(cos^2/100^2 + sin^2/30^2) m per px."""
    assert scale_along(100.0, None, 1.0) == 100.0  # unknown: the width's scale
    assert scale_along(100.0, 0.003, 0.0) == pytest.approx(100.0)
    assert scale_along(100.0, 0.003, math.pi / 2) == pytest.approx(30.0)
    assert scale_along(100.0, 0.003, -math.pi / 2) == pytest.approx(30.0)
    diag = math.pi / 4
    assert scale_along(100.0, 0.003, diag) == pytest.approx(
        1 / math.hypot(math.cos(diag) / 100, math.sin(diag) / 30))
    # Bounded: never more than MAX_ALONG_RATIO, never less than MIN_ALONG_RATIO of across.
    assert scale_along(100.0, 1.0, math.pi / 2) == pytest.approx(MAX_ALONG_RATIO * 100)
    assert scale_along(100.0, 1e-9, math.pi / 2) == pytest.approx(MIN_ALONG_RATIO * 100)


@pytest.mark.parametrize("direction", [math.pi / 2, -1.2, 2.3, math.pi / 6 + 0.01])
def test_foreshortening_inverts_scale_along(direction: float) -> None:
    measured = scale_along(80.0, 0.004, direction)
    assert foreshortening(measured, direction, 80.0) == pytest.approx(0.004)


def test_foreshortening_refuses_what_a_measure_cannot_tell() -> None:
    assert foreshortening(50.0, 0.2, 100.0) is None  # mostly across: sin 0.2 < 0.5
    # Along pi/3 the cosine alone makes 1 px of image 0.5/100 m: no scale above 200.
    assert foreshortening(190.0, math.pi / 3, 100.0) is not None
    assert foreshortening(250.0, math.pi / 3, 100.0) is None
    assert foreshortening(0.0, math.pi / 2, 100.0) is None
    assert foreshortening(30.0, math.pi / 2, 0.0) is None


def test_along_track_scale_is_the_image_speed_over_the_speed() -> None:
    # 0.3 m/s showing as 9 px/s down the image (30 px per metre), 15 fps, 1 px noise.
    rng = np.random.default_rng(0)
    track = [(round(k / 15 * 1e9), (200 + rng.normal(0, 0.5), 100 + 9 * k / 15
                                     + rng.normal(0, 0.5))) for k in range(16)]
    scale, direction = along_track_scale(track, 0, 0.3)
    assert scale == pytest.approx(30.0, rel=0.1)
    assert direction == pytest.approx(math.pi / 2, abs=0.15)
    late = along_track_scale(track, round(0.5 * 1e9), 0.3)  # only the last half second
    assert late is not None and late[0] == pytest.approx(30.0, rel=0.2)
    assert along_track_scale(track[:2], 0, 0.3) is None  # too few centres
    still = [(stamp, (200.0, 100.0)) for stamp, _c in track]
    assert along_track_scale(still, 0, 0.3) is None  # no movement: noise would dominate
    assert along_track_scale(track, 0, 0.0) is None


def test_braking_down_the_image_uses_the_foreshortened_scale() -> None:
    """10 px above the goal, heading straight down at it, 100 px per metre across: on the
    width's scale 0.075 m to go past the goal radius; with k = 0.003 (30 px per metre down)
    0.25 m, so the base still goes at cruise speed. Across the image k changes nothing."""
    f = PotentialField(room(), (320.0, 250.0))
    s = ControllerSettings(linear_speed=0.3, braking_decel=0.5, latency_s=0.15,
                           goal_radius_px=2.5)
    c = HeadingController(s)
    width_only = c.step((320.0, 240.0), math.pi / 2, 0, f, robot_width_px=35.0)
    c.reset()
    learned = c.step((320.0, 240.0), math.pi / 2, 0, f, robot_width_px=35.0,
                     foreshortening=0.003)
    expected = 0.5 * (math.sqrt(0.15**2 + 2 * 0.075 / 0.5) - 0.15)
    assert width_only.v == pytest.approx(expected, rel=1e-3)
    assert learned.v == pytest.approx(0.3)
    across = PotentialField(room(), (330.0, 240.0))
    c.reset()
    a = c.step((320.0, 240.0), 0.0, 0, across, robot_width_px=35.0)
    c.reset()
    assert a.v == pytest.approx(expected, rel=1e-3)
    assert c.step((320.0, 240.0), 0.0, 0, across, robot_width_px=35.0,
                  foreshortening=0.003).v == pytest.approx(a.v)


def test_clearance_caps_the_sideways_swing_not_driving_along_a_wall() -> None:
    """6 px from a wall at 100 px per metre: along the wall the speed is not cut; with a
    0.8 rad heading error it is capped so that the swing of turning back (plus the drift
    over the latency) fits in the 0.06 m of clearance."""
    f = open_field()
    s = ControllerSettings(linear_speed=0.3, turn_in_place_rad=1.2, full_speed_rad=0.9,
                           max_angular_speed=1.5, latency_s=0.15)
    c = HeadingController(s)
    du, dv = f.direction(200.0, 15.0)
    along = math.atan2(dv, du)
    assert c.step((200.0, 15.0), along, 0, f, robot_width_px=35.0).v == pytest.approx(0.3)
    c.reset()
    swung = c.step((200.0, 15.0), along - 0.8, 0, f, robot_width_px=35.0)
    swing = (1 - math.cos(0.8)) / 1.5 + 0.15 * math.sin(0.8)
    assert swung.v == pytest.approx(0.06 / swing, rel=1e-2)
    assert swung.v < 0.3


def test_settings_validated_on_load() -> None:
    for bad in ({"kp": -1.0}, {"image_yaw_sign": 0}, {"goal_radius_px": 0.0},
                {"slowdown_radius_px": 2.0}, {"turn_in_place_rad": 4.0},
                {"min_speed_fraction": 0.0}, {"kp": 0.0, "kd": 0.0},
                {"full_speed_rad": 1.5}, {"robot_diameter_m": 0.0},
                {"braking_decel": -1.0}, {"pursuit_m": -0.1}, {"pursuit_keep": 1.5}):
        with pytest.raises(ConfigError):
            load(ControllerSettings, **bad)
    assert load(ControllerSettings, kp=3).kp == 3.0


# ---------------------------------------------------------------------- closed loops


@dataclass
class Run:
    path: np.ndarray  # (N, 2) image positions (px) of the robot centre, one per frame
    reached: bool
    steps: int


def simulate(field: Field, settings: ControllerSettings, start: tuple[float, float],
             image_heading: float, steps: int = 1200, dt: float = 0.1,
             px_per_m: float = 100.0, robot_width_px: float | None = None) -> Run:
    """A unicycle on the floor seen by a camera looking straight down: image = floor
    scaled by ``px_per_m`` with v pointing down (u = s*x, v = H - s*y), so image heading
    = -yaw. Perfect detections every ``dt`` s, stamped with simulated time; the robot's
    width in the image is given to the controller when ``robot_width_px`` is."""
    ctl = HeadingController(settings)
    x, y, yaw = start[0] / px_per_m, (H - start[1]) / px_per_m, -image_heading
    path = []
    for k in range(steps):
        u, v = x * px_per_m, H - y * px_per_m
        path.append((u, v))
        cmd = ctl.step((u, v), wrap_angle(-yaw), round(k * dt * 1e9), field,
                       robot_width_px=robot_width_px)
        if cmd.reached:
            return Run(np.array(path), True, k)
        x += cmd.v * math.cos(yaw) * dt
        y += cmd.v * math.sin(yaw) * dt
        yaw += cmd.w * dt
    return Run(np.array(path), False, steps)


def goal_distances(run: Run, goal: tuple[float, float]) -> np.ndarray:
    return np.hypot(run.path[:, 0] - goal[0], run.path[:, 1] - goal[1])


# The paper's orbit: the goal lies far from every obstacle, so the field is radial; the
# robot arrives 20 px beside it heading across (as after an overshoot); at constant speed
# its turning circle (0.3 m/s / 1.5 rad/s = 20 px) is too wide to ever close in.
GOAL = (320.0, 240.0)
ORBIT_START = (320.0, 220.0)
ORBIT = dict(linear_speed=0.3, max_angular_speed=1.5, goal_radius_px=4.0)


def test_paper_field_without_guard_orbits_the_goal() -> None:
    f = PotentialField(room(), GOAL)
    run = simulate(f, ControllerSettings(guard=False, **ORBIT), ORBIT_START, 0.0)
    d = goal_distances(run, GOAL)
    assert not run.reached
    assert d.min() > 5.0
    tail = d[200:]
    assert tail.min() > 10.0 and tail.max() < 40.0  # stays in an annulus
    ang = np.unwrap(np.arctan2(run.path[:, 1] - GOAL[1], run.path[:, 0] - GOAL[0]))
    assert abs(ang[-1] - ang[0]) > 10 * 2 * math.pi  # more than ten laps


@pytest.mark.parametrize("kind", ["potential", "geodesic"])
def test_guard_ends_the_orbit(kind: str) -> None:
    f = PotentialField(room(), GOAL) if kind == "potential" else GeodesicField(room(), GOAL)
    run = simulate(f, ControllerSettings(guard=True, **ORBIT), ORBIT_START, 0.0)
    assert run.reached
    assert goal_distances(run, GOAL)[-1] <= 5.0
    assert run.steps < 300


def test_wrong_yaw_sign_turns_away() -> None:
    f = GeodesicField(room(), GOAL)
    run = simulate(f, ControllerSettings(image_yaw_sign=1), (100.0, 100.0), 2.0, steps=400)
    assert not run.reached


def test_geodesic_and_guard_reach_20_random_goals_without_touching_obstacles() -> None:
    mask = furnished_room()
    clearance = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    rng = np.random.default_rng(7)
    candidates = np.argwhere(clearance >= 12.0)  # (row, col) with room for the robot
    for trial in range(20):
        (gr, gc), (sr, sc) = candidates[rng.choice(len(candidates), 2, replace=False)]
        goal, start = (float(gc), float(gr)), (float(sc), float(sr))
        f = GeodesicField(mask, goal)
        run = simulate(f, ControllerSettings(), start, float(rng.uniform(-math.pi, math.pi)),
                       steps=2000)
        assert run.reached, f"trial {trial}: {start} -> {goal} not reached"
        assert goal_distances(run, goal)[-1] <= 5.0
        cols = np.rint(run.path[:, 0]).astype(int)
        rows = np.rint(run.path[:, 1]).astype(int)
        assert (mask[rows, cols] == 255).all(), f"trial {trial} touched an obstacle"


def test_a_robot_just_off_the_image_drives_back_onto_it() -> None:
    free = np.full((H, W), 255, np.uint8)
    f = GeodesicField(free, (320.0, 240.0))
    c = HeadingController(ControllerSettings())
    # 1 px below the image (a box cut by the border): steer back up (-v) into the view.
    out = c.step((320.0, H + 0.5), -math.pi / 2, 0, f)
    assert out.status != "unreachable" and out.heading_error == pytest.approx(0.0, abs=0.05)
    # Beyond rejoin_px and half the robot's width, or with rejoining off: unreachable.
    assert c.step((320.0, H + 12.0), 0.0, 0, f, robot_width_px=10.0).status == "unreachable"
    assert c.step((320.0, H + 12.0), -math.pi / 2, 0, f,
                  robot_width_px=40.0).status != "unreachable"
    off = HeadingController(ControllerSettings(rejoin_px=0.0))
    assert off.step((320.0, H + 0.5), 0.0, 0, f).status == "unreachable"
    # On free floor of another component, next to a thin wall: still unreachable.
    m = room()
    m[:, 318:322] = 0
    split = GeodesicField(m, (500.0, 240.0))
    assert HeadingController().step((316.0, 240.0), 0.0, 0, split).status == "unreachable"


# ---------------------------------------------------------------------- pursuit


def l_corridor() -> np.ndarray:
    """An L: a corridor 80 px wide east from (20, 240), turning south at u = 360."""
    m = np.zeros((H, W), np.uint8)
    m[200:281, 20:401] = 255
    m[200:461, 320:401] = 255
    return m


L_GOAL = (360.0, 440.0)


def angle_between(a: tuple[float, float], b: tuple[float, float]) -> float:
    return abs(wrap_angle(math.atan2(a[1], a[0]) - math.atan2(b[1], b[0])))


def test_pursuit_turns_into_the_bend_before_reaching_it() -> None:
    f = GeodesicField(l_corridor(), L_GOAL)
    here = (250.0, 240.0)
    first = f.direction(*here)
    assert first is not None
    ahead = pursuit_direction(f, *here, first, 150.0, keep=0.5)
    assert math.hypot(*ahead) == pytest.approx(1.0)
    assert ahead[1] > first[1] + 0.1  # turned towards the bend (south, +v)
    # The straight way to the point it aims at stays in the corridor, clear of the corner.
    way = np.array(here) + np.linspace(0, 100, 51)[:, None] * np.array(ahead)
    assert (f.clearances(way) >= 5.0).all()
    # Keeping the path's whole clearance, it cuts the bend less.
    assert angle_between(pursuit_direction(f, *here, first, 150.0, keep=1.0), first) \
        < angle_between(ahead, first) - math.radians(2)
    # A look-ahead shorter than the way to the bend: the field's direction too.
    assert angle_between(pursuit_direction(f, *here, first, 20.0), first) < math.radians(3)


def test_pursuit_within_reach_of_the_goal_aims_at_it() -> None:
    f = GeodesicField(room(), (300.0, 240.0))
    here = (290.0, 250.0)
    ahead = pursuit_direction(f, *here, f.direction(*here), 100.0)
    assert ahead == pytest.approx((math.sqrt(0.5), -math.sqrt(0.5)), abs=1e-6)


def test_pursuit_cuts_the_bend_without_touching_the_walls() -> None:
    """Round the L at 0.3 m/s: steering 0.3 m ahead along the field's path the robot turns
    into the bend before it and drives a shorter way than steering along the field at the
    robot, and neither leaves the corridor."""
    mask = l_corridor()
    lengths = {}
    for pursuit in (0.0, 0.3):
        f = GeodesicField(mask, L_GOAL)
        run = simulate(f, ControllerSettings(linear_speed=0.3, pursuit_m=pursuit),
                       (60.0, 240.0), 0.0, robot_width_px=35.0)
        assert run.reached
        cols, rows = (np.rint(run.path[:, i]).astype(int) for i in (0, 1))
        assert (mask[rows, cols] == 255).all()
        lengths[pursuit] = float(np.hypot(*np.diff(run.path, axis=0).T).sum())
    assert lengths[0.3] < lengths[0.0] - 5.0  # px (450 with the look-ahead, 457 without)
    # Without the robot's width (no scale) the look-ahead is off: the same run as without.
    f = GeodesicField(mask, L_GOAL)
    same = simulate(f, ControllerSettings(linear_speed=0.3, pursuit_m=0.3), (60.0, 240.0),
                    0.0)
    plain = simulate(f, ControllerSettings(linear_speed=0.3), (60.0, 240.0), 0.0)
    assert np.array_equal(same.path, plain.path)
