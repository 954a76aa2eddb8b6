"""The simulator process logic: frames, commands, watchdog, collisions, the fast clock."""

import math

import pytest

from edge.sim.world import World
from edge.sim_node import SimNode, SimSettings
from relay import messages as m
from relay.config import ConfigError, load
from relay.fakebus import OperatorHarness
from relay.keys import Keys

K = Keys()


class FakeWall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def node(scenario, clock=None, **settings):
    settings.setdefault("clock", "fast")
    world = World.from_scenario(scenario, settings.get("seed"))
    sim = SimNode(SimSettings(**settings), world=world, wall_clock=clock or FakeWall())
    return sim, OperatorHarness(sim)


def cmd(seq, v, w=0.0, stamp=0, cam="c"):
    return m.CmdVel("tb2", v, w, stamp, seq, cam)


def truths(outputs):
    return [msg for key, msg in outputs if key == K.sim("truth")]


def test_first_tick_publishes_frames_and_truth(make_room):
    _sim, h = node(make_room())
    out = h.tick("pump_fast")
    [frame] = [msg for key, msg in out if key == K.frame("c")]
    assert (frame.seq, frame.stamp_ns, frame.width, frame.height) == (0, 0, 640, 480)
    assert frame.jpeg[:2] == b"\xff\xd8"
    [truth] = truths(out)
    assert truth.cams[0].cam == "c" and truth.pose[:2] == pytest.approx((2.0, 1.5))
    out = h.tick("pump_fast")
    assert [msg.seq for key, msg in out if key == K.frame("c")] == [1]
    assert truths(out)[0].stamp_ns == 100_000_000  # 10 fps


def test_open_loop_drive_then_watchdog_stop(make_room):
    sim, h = node(make_room())  # noise-free robot, start (2, 1.5) facing +x
    h.tick("pump_fast")
    for i in range(20):  # 2 s of commands at 10 Hz
        h.send(K.cmd_vel("tb2"), cmd(i, 0.2))
        h.tick("pump_fast")
    x_moving = sim.world.robot_pose()[0]
    # 0.05 s latency, 1/3 s ramp at 0.6 m/s^2: distance = 0.2 * (2 - 0.05 - 1/6)
    assert x_moving - 2.0 == pytest.approx(0.2 * (2.0 - 0.05 - 1 / 6), abs=0.02)
    assert sim.world.robot_pose()[1] == pytest.approx(1.5, abs=1e-6)
    for _ in range(10):  # 1 s with no commands: the watchdog stops the base
        h.tick("pump_fast")
    assert sim.world.robot_velocity() == (0.0, 0.0)
    x_stopped = sim.world.robot_pose()[0]
    # 0.5 s watchdog at 0.2 m/s, then an immediate stop order, decelerating at 0.6 m/s^2
    assert 0.09 < x_stopped - x_moving < 0.2 * 0.5 + 0.2**2 / (2 * 0.6) + 0.04
    h.tick("pump_fast")
    assert sim.world.robot_pose()[0] == x_stopped


def test_turning_in_place_keeps_position(make_room):
    sim, h = node(make_room())
    h.tick("pump_fast")
    for i in range(15):
        h.send(K.cmd_vel("tb2"), cmd(i, 0.0, 1.0))
        h.tick("pump_fast")
    x, y, theta = sim.world.robot_pose()
    assert (x, y) == pytest.approx((2.0, 1.5), abs=1e-9)
    assert abs(theta) > 0.8


def test_collision_is_recorded_published_and_stops_the_base(make_room):
    sim, h = node(make_room(), start=(1.0, 1.5, 180.0))  # facing the wall at x = 0
    h.tick("pump_fast")
    out = []
    for i in range(40):
        h.send(K.cmd_vel("tb2"), cmd(i, 0.3))
        out += h.tick("pump_fast")
    hits = [msg for key, msg in out if key == K.sim("collision")]
    assert len(hits) == 1 and hits[0].obstacle.startswith("wall")
    x = sim.world.robot_pose()[0]
    assert 0.175 < x < 0.26  # the footprint stops at the wall's face (0.05 m)
    assert truths(out)[-1].collisions == 1
    assert sim.world.robot_velocity()[0] == 0.0


def test_limits_stale_and_foreign_commands(make_room):
    sim, h = node(make_room())
    h.tick("pump_fast")
    h.send(K.cmd_vel("tb2"), cmd(5, 9.0))  # far above 0.3 m/s
    for _ in range(20):
        h.tick("pump_fast")
        h.send(K.cmd_vel("tb2"), cmd(5 + _ + 1, 9.0))
    assert sim.world.robot_velocity()[0] == pytest.approx(0.3)
    stale = sim.edge_core.stale
    h.send(K.cmd_vel("tb2"), cmd(1, 0.0))  # older seq from the same controller: ignored
    h.tick("pump_fast")
    assert sim.edge_core.stale == stale + 1
    h.send(K.cmd_vel("tb2"), m.CmdVel("other", 0.0, 0.0, 0, 100, "c"))
    assert h.ctx.stats.get(K.cmd_vel("tb2")).handler_errors == 1


def test_same_seed_same_trajectory_and_frames(make_room):
    scenario = make_room(noise_linear_std=0.01, noise_angular_std=0.02)

    def run(seed):
        _sim, h = node(scenario, seed=seed)
        h.tick("pump_fast")
        out = []
        for i in range(15):
            h.send(K.cmd_vel("tb2"), cmd(i, 0.25, 0.4 * math.sin(i)))
            out += h.tick("pump_fast")
        return ([t.pose for t in truths(out)],
                [msg.jpeg for key, msg in out if key == K.frame("c")])

    poses_a, frames_a = run(7)
    poses_b, frames_b = run(7)
    assert poses_a == poses_b and frames_a == frames_b
    poses_c, _ = run(8)
    assert poses_c != poses_a


def test_fast_clock_waits_for_detections_and_commands(make_room):
    wall = FakeWall()
    sim, h = node(make_room(), clock=wall)
    h.ctx.has_subscribers = lambda key: True  # a detector is listening to every camera
    sim.detected_cams.add("c")  # ... and answering (as on_start finds it)
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [0]
    assert h.tick("pump_fast") == []  # waiting for the detection of frame 0
    h.send(K.detection("c"), m.Detection("c", 0, 0, seen=False))
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [1]
    # The robot is now being driven from camera c: each tick also waits for its command.
    h.send(K.status("tb2"), m.Status("tb2", 0, "driving", cam="c"))
    h.send(K.cmd_vel("tb2"), cmd(0, 0.1, stamp=100_000_000))
    h.send(K.detection("c"), m.Detection("c", 1, 100_000_000, seen=False))
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [2]
    h.send(K.detection("c"), m.Detection("c", 2, 200_000_000, seen=False))
    assert h.tick("pump_fast") == []  # detection in, command for t = 0.2 s still missing
    h.send(K.cmd_vel("tb2"), cmd(1, 0.1, stamp=200_000_000))
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [3]
    # Nobody answers frame 3: after step_timeout_s of wall time the simulator goes on.
    assert h.tick("pump_fast") == []
    wall.t += 2.5
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [4]
    assert sim.lockstep_timeouts == 1
    # Camera c's detector is presumed gone: frame 4 is not awaited, until it answers again.
    h.send(K.cmd_vel("tb2"), cmd(2, 0.1, stamp=400_000_000))
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [5]
    h.send(K.detection("c"), m.Detection("c", 5, 500_000_000, seen=False))
    h.send(K.cmd_vel("tb2"), cmd(3, 0.1, stamp=500_000_000))
    assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [6]
    assert h.tick("pump_fast") == []  # awaited again


def test_a_silent_frame_subscriber_costs_one_timeout_at_most(make_room):
    wall = FakeWall()
    sim, h = node(make_room(), clock=wall)
    h.ctx.has_subscribers = lambda key: True  # e.g. a viewer that never sends detections
    sim.detected_cams.add("c")
    h.tick("pump_fast")
    assert h.tick("pump_fast") == []
    wall.t += 2.5
    for seq in (1, 2, 3):
        assert [msg.seq for k, msg in h.tick("pump_fast") if k == K.frame("c")] == [seq]
    assert sim.lockstep_timeouts == 1


def test_a_restarted_controller_is_obeyed_after_the_watchdog(make_room):
    sim, h = node(make_room())
    h.tick("pump_fast")
    for i in range(5):
        h.send(K.cmd_vel("tb2"), cmd(100 + i, 0.2, stamp=10**9 + i))
        h.tick("pump_fast")
    for _ in range(8):  # the controller dies: the watchdog stops the base
        h.tick("pump_fast")
    assert sim.world.robot_velocity() == (0.0, 0.0)
    x = sim.world.robot_pose()[0]
    for i in range(5):  # it restarts with seq and stamps from zero
        h.send(K.cmd_vel("tb2"), cmd(i, 0.2, stamp=i))
        h.tick("pump_fast")
    assert sim.world.robot_pose()[0] > x + 0.02


def test_duration_stops_the_process(make_room):
    _sim, h = node(make_room(), duration_s=0.35)
    for _ in range(10):
        h.tick("pump_fast")
        if h.stop_code is not None:
            break
    assert h.stop_code == 0


@pytest.mark.parametrize("field, value, error", [
    ("clock", "slow", "clock must be one of"),
    ("robot", "a/b", "invalid robot id"),
    ("watchdog_s", 0.0, "must be > 0"),
    ("start", (1.0, 2.0), "three numbers"),
])
def test_bad_settings(field, value, error):
    with pytest.raises(ConfigError, match=error):
        load(SimSettings, **{field: value})


def test_unknown_scenario_and_camera(make_room):
    with pytest.raises(ValueError, match="neither a file nor a shipped scenario"):
        SimNode(SimSettings(scenario="atlantis"))
    with pytest.raises(ValueError, match="unknown camera"):
        SimNode(SimSettings(cameras=("zz",)), world=World.from_scenario(make_room()))


def test_realtime_clock_follows_the_wall_clock_with_command_latency(make_room):
    wall = FakeWall()
    world = World.from_scenario(make_room())
    sim = SimNode(SimSettings(clock="realtime", command_latency_s=0.2), world=world,
                  wall_clock=wall)
    h = OperatorHarness(sim)
    out = h.tick("pump_realtime")  # t = 0: the first frame
    assert [msg.seq for k, msg in out if k == K.frame("c")] == [0]
    h.send(K.cmd_vel("tb2"), cmd(0, 0.3))
    wall.t += 0.25
    out = h.tick("pump_realtime")
    assert [msg.stamp_ns for k, msg in out if k == K.frame("c")] == [100_000_000, 200_000_000]
    assert sim.world.time_ns == 250_000_000
    # The command arrived at t = 0 and acts from t = 0.2 s: 0.05 s of ramp at 0.6 m/s^2.
    assert sim.world.robot_pose()[0] - 2.0 == pytest.approx(0.5 * 0.6 * 0.05**2, abs=2e-4)
    wall.t += 0.04
    out = h.tick("pump_realtime")  # no frame falls due before t = 0.3 s
    assert [k for k, _ in out if k == K.frame("c")] == [] and sim.world.time_ns == 290_000_000


def test_an_external_robot_edge_drives_the_simulated_base(make_room):
    wall = FakeWall()
    sim = SimNode(SimSettings(clock="realtime", robot_edge="external", command_latency_s=0.0),
                  world=World.from_scenario(make_room()), wall_clock=wall)
    h = OperatorHarness(sim)
    assert next(s.key_expr for s in h.ctx.subscriptions) == K.sim("robot", "tb2", "drive")
    h.tick("pump_realtime")
    for i in range(10):  # 1 s of governed commands from the edge at 10 Hz
        h.send(K.sim("robot", "tb2", "drive"), m.SimDrive("tb2", 0.2, 0.0, i))
        wall.t += 0.1
        h.tick("pump_realtime")
    moved = sim.world.robot_pose()[0] - 2.0
    assert moved > 0.1
    wall.t += 1.0  # the edge went quiet: the simulator's own watchdog stops the base
    h.tick("pump_realtime")
    wall.t += 1.0
    h.tick("pump_realtime")
    assert sim.world.robot_velocity() == (0.0, 0.0)
    with pytest.raises(ConfigError, match="needs clock realtime"):
        load(SimSettings, robot_edge="external", clock="fast")


def test_fast_clock_publishes_a_tick_a_frame_per_pump_the_camera_in_control_first():
    # Each pump renders and publishes one frame, so a detector works on the first while the
    # simulator renders the next; the camera in control comes first (its detection and the
    # command it leads to are what the tick waits for longest). Physics waits for the tick.
    from edge.sim.scenario import load_scenario

    sim, h = node(load_scenario("default"))
    cams = list(sim.cams)
    assert len(cams) == 6
    ticks: list[list[tuple[str, int]]] = []
    for tick in range(2):
        if tick == 1:  # the robot is now driven from the fourth camera
            h.send(K.status("tb2"), m.Status("tb2", 0, "driving", cam=cams[3]))
        frames = []
        for pump in range(len(cams)):
            out = h.tick("pump_fast")
            [(cam, stamp)] = [(msg.cam, msg.stamp_ns) for key, msg in out
                              if isinstance(msg, m.Frame) and key == K.frame(msg.cam)]
            frames.append((cam, stamp))
            assert sim.world.time_ns == stamp  # no physics inside a tick
            # The tick's truth comes with its last frame, in the cameras' own order.
            assert len(truths(out)) == (1 if pump == len(cams) - 1 else 0)
        assert [c.cam for c in truths(out)[0].cams] == cams
        ticks.append(frames)
    assert [c for c, _ in ticks[0]] == cams
    assert [c for c, _ in ticks[1]] == [cams[3]] + [c for c in cams if c != cams[3]]
    assert {s for _, s in ticks[0]} == {0} and {s for _, s in ticks[1]} == {100_000_000}
