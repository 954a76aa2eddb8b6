"""The robot edge operator: governing, watchdog, ordering, bad input, and the three backends."""

import math
import threading

import msgpack
import pytest
from support import run_relay

from edge.drivers.kobuki import KobukiDriver, KobukiError
from edge.drivers.ros2 import Twist, decode_twist
from edge.robot import MAX_DRIVER_FAILURES, BackendError, LogDriver, RobotEdge, RobotSettings
from relay import config, messages
from relay.fakebus import FakeBus, OperatorHarness
from relay.keys import Keys
from relay.messages import CmdVel
from relay.runtime import Runner

K = Keys()
KEY = K.cmd_vel("tb2")


def make(clock, **kw):
    settings = RobotSettings(**{"robot": "tb2", "backend": "log", **kw})
    edge = RobotEdge(settings, clock=clock.monotonic)
    return edge, OperatorHarness(edge)


class Commands:
    """CmdVel factory with increasing seq and stamps, like one camera's controller."""

    def __init__(self, cam: str = "3", stamp_ns: int = 10**9) -> None:
        self.cam, self.seq, self.stamp_ns = cam, 0, stamp_ns

    def __call__(self, v: float, w: float, robot: str = "tb2") -> CmdVel:
        cmd = CmdVel(robot=robot, v=v, w=w, stamp_ns=self.stamp_ns, seq=self.seq, cam=self.cam)
        self.seq += 1
        self.stamp_ns += 50_000_000
        return cmd


def test_a_command_within_limits_passes_through_and_nothing_is_published(clock):
    edge, h = make(clock)
    assert h.send(KEY, Commands()(0.2, 0.5)) == []
    assert h.tick() == []
    assert edge.driver.last == (0.2, 0.5)
    assert h.ctx.stats.get(KEY).handled == 1


@pytest.mark.parametrize(("vw", "expected"), [
    ((1.0, 0.5), (0.3, 0.15)),  # v over: both scaled, the turning radius kept
    ((0.1, -4.0), (0.025, -1.0)),  # w over
    ((-0.6, 0.0), (-0.3, 0.0)),
])
def test_an_over_limit_command_is_bounded(clock, vw, expected):
    edge, h = make(clock)
    h.send(KEY, Commands()(*vw))
    h.tick()
    assert edge.driver.last == pytest.approx(expected)


def test_acceleration_limit_ramps_per_tick(clock):
    edge, h = make(clock, max_linear_accel=1.0)  # 0.05 m/s per 50 ms tick
    cmds = Commands()
    h.send(KEY, cmds(0.3, 0.0))
    seen = []
    for _ in range(4):
        h.tick()
        seen.append(edge.driver.last[0])
        clock.advance(0.05)
        h.send(KEY, cmds(0.3, 0.0))  # keep the watchdog fed
    assert seen == pytest.approx([0.0, 0.05, 0.10, 0.15])


def test_watchdog_stops_once_after_the_timeout_and_a_new_command_resumes(clock):
    edge, h = make(clock)  # timeout_s 0.5
    cmds = Commands()
    h.send(KEY, cmds(0.2, 0.0))
    h.tick()
    clock.advance(0.49)
    h.tick()
    assert edge.driver.last == (0.2, 0.0)
    clock.advance(0.01)
    h.tick()
    assert edge.driver.last == (0.0, 0.0)
    assert edge.core.stops_sent == 1
    sent = edge.driver.sent
    for _ in range(5):  # stays stopped, without repeating the stop
        clock.advance(0.05)
        h.tick()
    assert edge.driver.sent == sent and edge.driver.last == (0.0, 0.0)
    h.send(KEY, cmds(0.1, 0.3))
    h.tick()
    assert edge.driver.last == (0.1, 0.3)
    clock.advance(0.5)
    h.tick()
    assert edge.core.stops_sent == 2 and edge.driver.last == (0.0, 0.0)


def test_the_base_is_stopped_at_start_before_any_command(clock):
    edge, h = make(clock)
    h.tick()
    assert edge.driver.last == (0.0, 0.0) and edge.core.stops_sent == 1


def test_stale_and_duplicate_commands_are_dropped(clock):
    edge, h = make(clock)
    cam3 = Commands("3")
    first, second = cam3(0.1, 0.0), cam3(0.2, 0.0)
    h.send(KEY, second)
    h.send(KEY, first)  # reordered: older than the one applied
    h.send(KEY, second)  # duplicate
    h.tick()
    assert edge.driver.last == (0.2, 0.0)
    # Camera 4 takes over with newer stamps; a late command of camera 3 is then dropped.
    cam4 = Commands("4", stamp_ns=second.stamp_ns + 10**6)
    h.send(KEY, cam4(0.05, 0.1))
    late = CmdVel(robot="tb2", v=0.3, w=0.0, stamp_ns=second.stamp_ns + 1, seq=99, cam="3")
    h.send(KEY, late)
    h.tick()
    assert edge.driver.last == (0.05, 0.1)
    assert (edge.core.applied, edge.core.stale) == (2, 3)
    # Stale commands do not feed the watchdog.
    clock.advance(0.3)
    h.send(KEY, late)
    clock.advance(0.2)
    h.tick()
    assert edge.driver.last == (0.0, 0.0)


def test_a_restarted_controller_is_obeyed_after_a_watchdog_trip(clock):
    edge, h = make(clock)
    h.send(KEY, Commands(stamp_ns=5 * 10**9)(0.2, 0.0))
    h.tick()
    clock.advance(0.5)
    h.tick()  # trip
    h.send(KEY, Commands(stamp_ns=0)(0.1, 0.0))  # fresh clock and seq
    h.tick()
    assert edge.driver.last == (0.1, 0.0)


def test_a_nan_command_cannot_even_be_decoded(clock):
    edge, h = make(clock)
    body = {"robot": "tb2", "v": math.nan, "w": 0.0, "stamp_ns": 1, "seq": 1, "cam": "3"}
    raw = msgpack.packb({"v": [messages.WIRE_MAJOR, messages.WIRE_MINOR], "t": "cmd_vel",
                         "d": body}, use_bin_type=True)
    assert h.send(KEY, raw) == []
    stats = h.ctx.stats.get(KEY)
    assert stats.decode_errors == 1 and "finite" in stats.last_error
    assert edge.core.applied == 0
    h.tick()
    assert edge.driver.last == (0.0, 0.0)


def test_a_command_for_another_robot_is_a_handler_error(clock):
    edge, h = make(clock)
    h.send(KEY, Commands()(0.2, 0.0, robot="other"))
    stats = h.ctx.stats.get(KEY)
    assert stats.handler_errors == 1 and "'other'" in stats.last_error
    assert edge.core.applied == 0
    # And another robot's key is not even subscribed.
    h.send(K.cmd_vel("other"), Commands()(0.2, 0.0, robot="other"))
    assert h.ctx.stats.get(K.cmd_vel("other")).handled == 0
    h.tick()
    assert edge.driver.last == (0.0, 0.0)


def test_on_stop_sends_a_final_stop_and_closes(clock):
    edge, h = make(clock)
    h.send(KEY, Commands()(0.2, 0.0))
    h.tick()
    assert edge.on_stop() == []
    assert edge.driver.last == (0.0, 0.0) and edge.driver.closed


@pytest.mark.parametrize(("changes", "match"), [
    ({"robot": ""}, "robot must be set"),
    ({"robot": "a b"}, "invalid robot id"),
    ({"backend": "roomba"}, "backend must be one of kobuki, ros2, sim, log"),
    ({"rate": 0.0}, r"rate must be in \(0, 1000\] Hz"),
    ({"max_linear": 0.0}, "max_linear must be a finite number > 0"),
    ({"max_angular_accel": -1.0}, "max_angular_accel must be >= 0"),
    ({"timeout_s": 0.01}, r"timeout_s \(0.01 s\) must be at least one control period"),
    ({"backend": "ros2", "topic": "/9bad"}, "topic '/9bad': token '9bad' is not a valid ROS 2"),
])
def test_settings_validation_is_clear(changes, match):
    with pytest.raises(ValueError, match=match):
        RobotSettings(**{"robot": "tb2", **changes})
    with pytest.raises(config.ConfigError, match=f"RobotSettings: {match}"):
        config.load(RobotSettings, **{"robot": "tb2", **changes})


class DeadBase(LogDriver):
    def send(self, v, w):
        raise KobukiError("write to Kobuki failed: [Errno 5] Input/output error")


def test_a_base_that_keeps_failing_makes_the_process_exit_1(clock):
    settings = RobotSettings(robot="tb2")
    edge = RobotEdge(settings, driver=DeadBase(), clock=clock.monotonic)
    h = OperatorHarness(edge)
    for _ in range(MAX_DRIVER_FAILURES - 1):
        h.tick()
    assert h.stop_code is None  # transient failures are counted, not fatal
    h.tick()
    assert h.stop_code == 1
    assert h.ctx.stats.get("timer:control").handler_errors == MAX_DRIVER_FAILURES


# --- kobuki ---------------------------------------------------------------------------------


def test_kobuki_backend_drives_the_fake_base_and_stops_on_the_watchdog(clock, fake_kobuki):
    edge, h = make(clock, backend="kobuki", port=fake_kobuki.port)
    assert isinstance(edge.driver, KobukiDriver)
    try:
        cmds = Commands()
        h.send(KEY, cmds(0.2, 0.0))
        h.tick()
        assert fake_kobuki.wait_for_commands(1) == [(200, 0)]  # straight: speed mm/s, radius 0
        h.send(KEY, cmds(0.2, 0.4))
        h.tick()
        assert fake_kobuki.wait_for_commands(2)[-1] == (246, 500)  # left arc
        clock.advance(0.5)
        h.tick()
        h.tick()  # no second stop for the same trip
    finally:
        edge.on_stop()  # the final stop, then the port is closed and the reader joined
    assert fake_kobuki.wait_for_commands(4) == [(200, 0), (246, 500), (0, 0), (0, 0)]


def test_kobuki_port_that_cannot_be_opened_is_a_backend_error(clock):
    with pytest.raises(BackendError, match="/nonexistent/tty") as info:
        make(clock, backend="kobuki", port="/nonexistent/tty")
    assert isinstance(info.value, OSError) and "\n" not in str(info.value)


# --- ros2 -----------------------------------------------------------------------------------


def test_ros2_backend_returns_cdr_twists_on_the_bridge_key(clock):
    edge, h = make(clock, backend="ros2", topic="/cmd_vel", namespace="/bot1")
    h.send(KEY, Commands()(1.0, 0.5))  # over the limit: governed to (0.3, 0.15)
    (key, payload), = h.tick()
    assert key == "bot1/cmd_vel"  # the bridge's key, not under the relay prefix
    assert isinstance(payload, bytes)
    twist = decode_twist(payload)
    assert twist.linear == pytest.approx((0.3, 0.0, 0.0))
    assert twist.angular == pytest.approx((0.0, 0.0, 0.15))
    clock.advance(0.5)
    (key, payload), = h.tick()
    assert decode_twist(payload) == Twist()  # the watchdog stop, once
    assert h.tick() == []
    (key, payload), = edge.on_stop()
    assert key == "bot1/cmd_vel" and decode_twist(payload) == Twist()


def test_ros2_bytes_pass_through_the_runner_unencoded(clock):
    bus = FakeBus()
    edge = RobotEdge(RobotSettings(robot="tb2", backend="ros2", rate=50.0), clock=clock.monotonic)
    runner = Runner(edge, bus, ident="t1", install_signals=False)
    thread = threading.Thread(target=runner.run, name="robot-runner")
    thread.start()
    try:
        assert runner.started.wait(10)
        bus.publish(KEY, messages.encode(Commands()(0.1, 0.2)), latest_only=False)
        # Wait (on the runner's own counters) for a Twist; the fake clock keeps it fresh.
        assert runner.stats.wait_for(lambda s: s.get("cmd_vel").published >= 2, 10)
    finally:
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()
    twists = [decode_twist(p) for k, p in bus.published if k == "cmd_vel"]
    assert Twist.planar(0.1, 0.2) in twists
    assert twists[-1] == Twist()  # the final stop from on_stop, published before the bus closed
    assert bus.closed


# --- start-up errors ------------------------------------------------------------------------


@pytest.mark.integration
def test_missing_serial_port_is_a_one_line_error_with_exit_2():
    proc = run_relay("run", "edge-robot", "--robot", "tb2", "--backend", "kobuki",
                     "--port", "/nonexistent/tty", timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("relay run edge-robot: error: ") and "/nonexistent/tty" in lines[0]


def test_log_driver_refuses_commands_after_close():
    driver = LogDriver()
    driver.close()
    with pytest.raises(RuntimeError, match="closed"):
        driver.send(0.1, 0.0)


def test_sim_backend_sends_governed_commands_to_the_simulator(clock):
    _edge, h = make(clock, backend="sim")
    h.send(KEY, Commands()(1.0, 0.5))  # governed to (0.3, 0.15)
    (key, payload), = h.tick()
    assert key == K.sim("robot", "tb2", "drive")
    drive = messages.decode(payload, messages.SimDrive)
    assert (drive.robot, drive.v, drive.w) == ("tb2", pytest.approx(0.3), pytest.approx(0.15))
    clock.advance(0.5)
    (key, payload), = h.tick()  # the watchdog stop
    assert messages.decode(payload, messages.SimDrive).v == 0.0
