import math

import pytest

from edge.sim.world import World


@pytest.fixture
def world_with(make_room):
    return lambda **robot: World.from_scenario(make_room(**robot))


def test_straight_line_matches_kinematics_with_accel_phase(world_with):
    w = world_with(linear_accel=0.5)
    w.place_robot(1.0, 1.0, 0.0)
    w.set_command(0.3, 0.0)
    w.step(3.0)
    # 0.6 s ramp at 0.5 m/s^2 covers 0.09 m, then 2.4 s at 0.3 m/s.
    x, y, th = w.robot_pose()
    assert x == pytest.approx(1.0 + 0.09 + 0.72, abs=2e-3)
    assert y == pytest.approx(1.0, abs=1e-9) and th == pytest.approx(0.0, abs=1e-9)
    assert w.time_ns == 3_000_000_000


def test_arc_matches_unicycle(world_with):
    w = world_with(linear_accel=1e4, angular_accel=1e4)
    w.place_robot(2.0, 1.0, 0.0)
    v, om, t = 0.2, 0.5, 2.0
    w.set_command(v, om)
    w.step(t)
    x, y, th = w.robot_pose()
    assert th == pytest.approx(om * t, abs=1e-3)
    assert x == pytest.approx(2.0 + v / om * math.sin(om * t), abs=1e-3)
    assert y == pytest.approx(1.0 + v / om * (1 - math.cos(om * t)), abs=1e-3)


def test_acceleration_and_speed_limits(world_with):
    w = world_with(linear_accel=0.6, angular_accel=4.0, max_linear=0.3, max_angular=1.5)
    w.place_robot(1.0, 1.0, 0.0)
    w.set_command(5.0, 9.0)  # clipped to 0.3 m/s, 1.5 rad/s
    w.step(0.1)
    v, om = w.robot_velocity()
    assert v == pytest.approx(0.06) and om == pytest.approx(0.4)
    w.step(2.0)
    assert w.robot_velocity() == pytest.approx((0.3, 1.5))


def test_turning_in_place_keeps_position(world_with):
    w = world_with()
    w.place_robot(3.0, 1.5, 0.3)
    w.set_command(0.0, 1.0)
    w.step(2.0)
    x, y, th = w.robot_pose()
    assert (x, y) == (3.0, 1.5)
    # 0.25 s ramp at 4 rad/s^2; the 5 ms steps overshoot the continuous ramp by ~h*w/2.
    assert th == pytest.approx(0.3 + 2.0 - 0.125, abs=3e-3)


def test_driving_into_wall_records_one_collision_and_stops(world_with):
    w = world_with()
    w.place_robot(8.5, 1.5, 0.0)  # east wall inner face at x = 9.95
    w.set_command(0.3, 0.0)
    w.step(10.0)
    x, _, _ = w.robot_pose()
    assert 9.95 - 0.175 - 0.01 < x < 9.95 - 0.175
    assert w.robot_velocity() == (0.0, 0.0) or w.robot_velocity()[0] < 0.01
    assert len(w.collisions) == 1
    hit = w.collisions[0]
    assert hit.obstacle.startswith("wall[1]")
    assert 4e9 < hit.time_ns < 6e9
    w.step(2.0)
    assert w.robot_pose()[0] == x and len(w.collisions) == 1
    w.set_command(-0.2, 0.0)  # backing off is free
    w.step(1.0)
    assert w.robot_pose()[0] < x - 0.1


def test_furniture_collision_and_place_robot_rejects_overlap(world_with):
    w = world_with()
    with pytest.raises(ValueError, match="furniture:box"):
        w.place_robot(5.0, 3.6, 0.0)
    w.place_robot(3.5, 3.0, 0.0)
    w.set_command(0.3, 0.0)
    w.step(8.0)
    assert w.collisions and w.collisions[0].obstacle == "furniture:box"
    assert w.robot_pose()[0] == pytest.approx(4.5 - 0.175, abs=0.01)


def test_actuation_noise_is_seeded(make_room):
    def run(seed):
        w = World.from_scenario(make_room(noise_linear_std=0.02, noise_angular_std=0.05),
                                seed=seed)
        w.place_robot(2.0, 2.0, 0.0)
        w.set_command(0.25, 0.2)
        w.step(4.0)
        return w.robot_pose()

    assert run(1) == run(1)
    assert run(1) != run(2)
