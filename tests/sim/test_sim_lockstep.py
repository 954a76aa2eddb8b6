"""The fast clock over a real router: lockstep with a pipeline, reproducible trajectories."""

import math
import threading

import pytest

from edge.sim.world import World
from edge.sim_node import SimNode, SimSettings
from relay import messages as m
from relay.keys import Keys
from relay.runtime import Runner

pytestmark = pytest.mark.integration
K = Keys()
# Engagement counts from the tick after the status arrives (see edge/sim_node.py).
LEAD_FRAMES = 1


class ScriptedController:
    """Answers every frame of camera c with a detection and a command, like a pipeline."""

    def __init__(self, bus):
        self.bus = bus
        self.poses: list[tuple[float, float, float]] = []
        self.frames: list[int] = []
        # Not on Zenoh's receive thread: this callback publishes.
        bus.subscribe(K.frame("c"), self.on_frame, direct=False)
        bus.subscribe(K.sim("truth"), self.on_truth)

    def on_frame(self, key, payload):
        frame = m.decode(payload, m.Frame)
        self.frames.append(frame.seq)
        if frame.seq == 0:  # engage some frames before the first command, as a planner does
            self.bus.publish(K.status("tb2"), m.encode(
                m.Status("tb2", frame.stamp_ns, "driving", cam="c")), latest_only=False)
        self.bus.publish(K.detection("c"), m.encode(
            m.Detection("c", frame.seq, frame.stamp_ns, seen=False)), latest_only=False)
        if frame.seq < LEAD_FRAMES:
            return
        self.bus.publish(K.cmd_vel("tb2"), m.encode(
            m.CmdVel("tb2", 0.25, 0.6 * math.sin(frame.seq / 3), frame.stamp_ns, frame.seq,
                     "c")), latest_only=False)

    def on_truth(self, key, payload):
        self.poses.append(m.decode(payload, m.SimTruth).pose)


def run_once(make_bus, scenario):
    controller = ScriptedController(make_bus())
    sim = SimNode(SimSettings(clock="fast", duration_s=3.0, seed=11),
                  world=World.from_scenario(scenario, 11))
    sim_bus = make_bus()
    # Start only once the controller's subscriptions have reached the router.
    assert sim_bus.wait_for_subscribers(K.frame("c"), 10)
    assert sim_bus.wait_for_subscribers(K.sim("truth"), 10)
    runner = Runner(sim, sim_bus, keys=K, ident="sim", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive()
    controller.bus.close()  # the next run must not reach this controller
    return sim, controller


def test_fast_clock_is_lockstep_and_reproducible(make_bus, make_room):
    scenario = make_room(noise_linear_std=0.01, noise_angular_std=0.02)
    sim_a, a = run_once(make_bus, scenario)
    sim_b, b = run_once(make_bus, scenario)
    assert sim_a.lockstep_timeouts == 0 and sim_b.lockstep_timeouts == 0
    assert a.frames == list(range(30))  # every frame of 3 s at 10 fps, none skipped
    assert len(a.poses) == 30 and a.poses == b.poses
    assert math.dist(a.poses[0][:2], a.poses[-1][:2]) > 0.4  # it really drove


def test_an_edge_robot_process_can_drive_the_simulated_base(make_bus, make_room):
    """`edge-robot --backend sim` in front of `sim --robot-edge external`, over a router."""
    from support import Signal

    from edge.robot import RobotEdge, RobotSettings

    sim = SimNode(SimSettings(clock="realtime", robot_edge="external"),
                  world=World.from_scenario(make_room()))
    edge = RobotEdge(RobotSettings(robot="tb2", backend="sim"))
    runners = [Runner(sim, make_bus(), keys=K, ident="sim", install_signals=False),
               Runner(edge, make_bus(), keys=K, ident="edge", install_signals=False)]
    threads = [threading.Thread(target=r.run, daemon=True) for r in runners]
    for t in threads:
        t.start()
    watcher = make_bus()
    poses: list[tuple[float, float, float]] = []
    moved = Signal()
    watcher.subscribe(K.sim("truth"), lambda k, p: (
        poses.append(m.decode(p, m.SimTruth).pose), moved.update()))
    try:
        pub = make_bus()
        assert pub.wait_for_subscribers(K.cmd_vel("tb2"), 10)
        seq = 0

        def far_enough():
            return bool(poses) and poses[-1][0] > 2.05

        while not moved.wait(far_enough, timeout=0.1) and seq < 100:  # 10 Hz commands
            pub.publish(K.cmd_vel("tb2"), m.encode(m.CmdVel("tb2", 0.3, 0.0, seq, seq, "c")),
                        latest_only=False)
            seq += 1
        assert far_enough(), poses[-1:]
    finally:
        for r in runners:
            r.request_stop()
        for t in threads:
            t.join(10)
