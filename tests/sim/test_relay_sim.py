"""The relay in the simulated office: planner + one controller per camera, in lockstep.

The in-process World steps like the simulator's fast clock (frames of every camera each
tick, commands acting after a latency); its truth becomes perfect detections (allowed in a
test, as in test_closed_loop.py: the operators only see Detection messages). The graph is
hand-made from points where the simulator shows two cameras seeing the whole robot; the
drivable masks are the simulator's. From office A (camera 7) to the meeting room (camera 4)
the route is 7 > 8 > 4. Camera 8 drops out (its detections stop, the graph service marks
it unavailable) while it is in control and camera 4 already sees the robot: the planner
re-plans from 4 and finishes there.
"""

from __future__ import annotations

import collections
import math

from edge.sim.world import World
from operators.controller import Controller, ControllerOperatorSettings
from operators.planner import Planner, PlannerOperatorSettings
from relay.drivable import save_mask
from relay.fakebus import OperatorHarness
from relay.keyexpr import intersects
from relay.keys import Keys
from relay.messages import (
    CameraGraph,
    CmdVel,
    Detection,
    Goal,
    GraphUpdate,
    HandoverEdge,
    Plan,
    Status,
)

K = Keys()
R = "tb2"
CAMS = ("4", "5", "7", "8")
LATENCY_NS = 50_000_000
# Floor points (m) where both cameras see the whole robot, far from obstacles (found by a
# scan of the default scenario; checked again below).
HANDOVERS = {("7", "8"): (3.05, 0.65), ("8", "4"): (7.3, 0.65), ("8", "5"): (8.3, 0.9),
             ("5", "4"): (7.3, -1.1)}
START = (3.4, -1.2, math.pi / 2)
TARGET = (7.9, -1.2)


def full_view(world: World, cam: str) -> bool:
    t = world.truth(cam)
    return t.visible and t.visible_fraction >= 0.999


def graph_of(world: World) -> CameraGraph:
    edges = []
    for (a, b), (x, y) in HANDOVERS.items():
        world.place_robot(x, y, 0.0)
        assert full_view(world, a) and full_view(world, b), (a, b)
        pa, pb = world.truth(a).center, world.truth(b).center
        edges += [HandoverEdge(a, b, pa, pb, 30), HandoverEdge(b, a, pb, pa, 30)]
    return CameraGraph(CAMS, tuple(edges), revision=1)


class Wires:
    """Every publication to every harness that subscribes, in order, like one router."""

    def __init__(self, harnesses):
        self.harnesses = harnesses
        self.log: list[tuple[int, str, object]] = []
        self.now_ns = 0

    def publish(self, key, msg):
        queue = collections.deque([(key, msg)])
        while queue:
            key, msg = queue.popleft()
            self.log.append((self.now_ns, key, msg))
            for h in self.harnesses:
                if any(intersects(s.key_expr, key) for s in h.ctx.subscriptions):
                    queue.extend(h.send(key, msg))

    def of(self, cls):
        return [(t, m) for t, _k, m in self.log if isinstance(m, cls)]


def test_relay_replans_when_the_camera_in_control_drops(default_scenario, tmp_path):
    world = World.from_scenario(default_scenario)
    graph = graph_of(world)
    world.place_robot(*TARGET, 0.0)
    assert full_view(world, "4")
    target_px = world.truth("4").center
    world.place_robot(*START)
    for cam in CAMS:
        save_mask(tmp_path / f"{cam}.png", world.drivable_mask(cam),
                  {"cam": cam, "prompt": [320, 400], "backend": "truth"})
    clock = lambda: world.time_ns / 1e9  # noqa: E731 - wall-clock checks follow the sim
    planner = Planner(PlannerOperatorSettings(robot=R), clock=clock)
    harnesses = [OperatorHarness(planner)]
    for cam in CAMS:
        harnesses.append(OperatorHarness(Controller(ControllerOperatorSettings(
            robot=R, cam=(cam,), mask_dir=str(tmp_path), wall_timeout_s=1e6), clock=clock)))
    wires = Wires(harnesses)
    wires.publish(K.graph_update(), GraphUpdate(graph))
    collisions = len(world.collisions)

    period_ns = round(1e9 / world.camera("7").fps)
    pending: list[tuple[int, CmdVel]] = []
    silent: set[str] = set()
    dropped_at = None
    seq = 0
    final = None
    end_ns = world.time_ns + 150_000_000_000
    goal_sent = False
    read = 0
    while final is None and world.time_ns < end_ns:
        wires.now_ns = world.time_ns
        x, y, _th = world.robot_pose()
        # Render the robot only for cameras whose image can hold it (the slow part).
        truths = {cam: world.truth(cam) if world.pixel_of(cam, x, y, occluded_ok=True)
                  else None for cam in CAMS}
        seen_by = {cam for cam, t in truths.items() if t is not None and t.visible}
        for cam, t in truths.items():
            if cam in silent:
                continue
            if t is None:
                wires.publish(K.detection(cam), Detection(cam, seq, world.time_ns, False))
                continue
            det = Detection(cam, seq, world.time_ns, bool(t.visible), t.bbox if t.visible
                            else None, tuple(map(float, t.center)) if t.visible else None,
                            float(t.heading_img) if t.visible and t.heading_img is not None
                            else None, 1.0 if t.visible else 0.0, 640, 480, "truth")
            wires.publish(K.detection(cam), det)
        seq += 1
        if not goal_sent:
            wires.publish(K.traverse(R), Goal(R, "4", *target_px, goal_id="trip",
                                              stamp_ns=world.time_ns))
            goal_sent = True
        active = planner.relay.active
        if dropped_at is None and active is not None and active.commanding == "8" \
                and "4" in seen_by:
            dropped_at = world.time_ns
            silent.add("8")
            wires.publish(K.graph_update(), GraphUpdate(CameraGraph(
                graph.nodes, graph.edges, revision=2, unavailable=("8",)), "8 offline"))
        for _t, _k, msg in wires.log[read:]:
            if isinstance(msg, Status) and msg.goal_id == "trip" and msg.state in (
                    "succeeded", "failed"):
                final = msg
            elif isinstance(msg, CmdVel):
                pending.append((world.time_ns + LATENCY_NS, msg))
        read = len(wires.log)
        frame_end = world.time_ns + period_ns
        while world.time_ns < frame_end:
            due = [c for ts, c in pending if ts <= world.time_ns]
            pending[:] = [(ts, c) for ts, c in pending if ts > world.time_ns]
            for c in due:
                world.set_command(c.v, c.w)
            world.step(0.01)

    statuses = [(m.state, m.cam, m.detail) for _t, m in wires.of(Status)
                if m.goal_id == "trip"]
    assert dropped_at is not None, statuses[-5:]
    assert final is not None and final.state == "succeeded", statuses[-5:]
    assert len(world.collisions) == collisions
    assert math.dist(world.truth("4").center, target_px) <= 5.0
    plans = [m.cameras for _t, m in wires.of(Plan)]
    assert plans[0] == ("7", "8", "4") and plans[-1] == ("4",)
    # 8 never commanded the robot after it dropped; one camera at a time throughout.
    assert all(t <= dropped_at for t, m in wires.of(CmdVel) if m.cam == "8")
    moving = [m.cam for _t, m in wires.of(CmdVel) if (m.v, m.w) != (0.0, 0.0)]
    order = [c for i, c in enumerate(moving) if i == 0 or moving[i - 1] != c]
    assert order == ["7", "8", "4"]
    outcome = planner.relay.outcomes[-1]
    assert outcome.replans == 1 and outcome.cameras == ("7", "8", "4")
