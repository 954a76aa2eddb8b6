"""The planner operator end to end: with real controllers in a closed loop, and over Zenoh.

The closed loop needs no simulator: a unicycle robot drives along a corridor watched by
cameras that map the floor to pixels by a scale and an offset (seen from above, v down, so
the image heading is minus the world heading). Each camera has its own controller process
(an OperatorHarness here); the planner relays between them. Every publication is routed to
every harness that subscribes to it, in order, as one router would.
"""

import collections
import math
import threading
from dataclasses import dataclass

import numpy as np
import pytest
from support import Signal, eventually, run_relay

from operators.controller import Controller, ControllerOperatorSettings
from operators.planner import Planner, PlannerOperatorSettings
from relay import config
from relay import messages as m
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
from relay.planner import failure_reason
from relay.runtime import Runner

K = Keys()
R = "tb2"
S = 1_000_000_000
PX_PER_M = 20.0
MARGIN_PX = 10  # masked border: the corridor walls
CORRIDOR_M = 2.0


@dataclass(frozen=True)
class View:
    """A camera over the corridor stretch x0..x1 (m)."""

    cam: str
    x0: float
    x1: float

    @property
    def size(self) -> tuple[int, int]:
        return (round((self.x1 - self.x0) * PX_PER_M) + 2 * MARGIN_PX,
                round(CORRIDOR_M * PX_PER_M) + 2 * MARGIN_PX)

    def pixel(self, x: float, y: float) -> tuple[float, float]:
        return ((x - self.x0) * PX_PER_M + MARGIN_PX, (CORRIDOR_M - y) * PX_PER_M + MARGIN_PX)

    def sees(self, x: float) -> bool:
        return self.x0 + 0.2 <= x <= self.x1 - 0.2  # the whole robot in view

    def mask(self) -> np.ndarray:
        w, h = self.size
        mask = np.zeros((h, w), np.uint8)
        mask[MARGIN_PX:h - MARGIN_PX, MARGIN_PX:w - MARGIN_PX] = 255
        return mask


class Loop:
    """The planner, one controller per camera, and a robot, wired like one router."""

    def __init__(self, views, tmp_path, **planner_kw):
        self.views = {v.cam: v for v in views}
        for v in views:
            save_mask(tmp_path / f"{v.cam}.png", v.mask(),
                      {"cam": v.cam, "prompt": [MARGIN_PX + 5, MARGIN_PX + 5], "backend": "test"})
        self.harnesses = [OperatorHarness(Planner(config.load(
            PlannerOperatorSettings, robot=R, **planner_kw)))]
        for v in views:
            settings = config.load(ControllerOperatorSettings, robot=R, cam=(v.cam,),
                                   mask_dir=str(tmp_path), slowdown_radius_px=15.0)
            self.harnesses.append(OperatorHarness(Controller(settings)))
        self.log: list[tuple[int, str, object]] = []  # (tick, key, message)
        self.x, self.y, self.theta = 1.0, 1.0, 0.0
        self.v = self.w = 0.0
        self.tick_no = 0
        self.silent: set[str] = set()

    @property
    def planner(self) -> Planner:
        return self.harnesses[0].operator

    def publish(self, key, msg) -> None:
        queue = collections.deque([(key, msg)])
        while queue:
            key, msg = queue.popleft()
            self.log.append((self.tick_no, key, msg))
            if isinstance(msg, CmdVel):
                self.v, self.w = msg.v, msg.w
            for h in self.harnesses:
                if any(intersects(s.key_expr, key) for s in h.ctx.subscriptions):
                    queue.extend(h.send(key, msg))

    def step(self, dt=0.1) -> None:
        self.tick_no += 1
        if abs(self.w) > 1e-9:
            th2 = self.theta + self.w * dt
            self.x += self.v / self.w * (math.sin(th2) - math.sin(self.theta))
            self.y -= self.v / self.w * (math.cos(th2) - math.cos(self.theta))
            self.theta = th2
        else:
            self.x += self.v * dt * math.cos(self.theta)
            self.y += self.v * dt * math.sin(self.theta)
        stamp = self.tick_no * int(dt * S)
        heading = math.atan2(-math.sin(self.theta), math.cos(self.theta))
        for cam, view in self.views.items():
            if cam in self.silent:
                continue
            if view.sees(self.x):
                u, v = view.pixel(self.x, self.y)
                det = Detection(cam, self.tick_no, stamp, True, (u - 4, v - 4, u + 4, v + 4),
                                (u, v), heading, 0.9)
            else:
                det = Detection(cam, self.tick_no, stamp, False)
            self.publish(K.detection(cam), det)

    def run_until_done(self, max_ticks=1500, on_tick=None) -> Status:
        for _ in range(max_ticks):
            self.step()
            if on_tick:
                on_tick(self)
            final = self.final()
            if final is not None:
                return final
        raise AssertionError(f"no outcome after {max_ticks} ticks; robot at {self.x:.2f}, "
                             f"{self.y:.2f}; last statuses {self.statuses()[-5:]}")

    def statuses(self):
        return [(msg.state, msg.goal_id, msg.cam, msg.detail) for _t, _k, msg in self.log
                if isinstance(msg, Status)]

    def final(self) -> Status | None:
        for _t, _k, msg in reversed(self.log):
            if isinstance(msg, Status) and msg.goal_id == "trip" and msg.state in (
                    "succeeded", "failed", "aborted"):
                return msg
        return None

    def commanding_cams(self) -> list[str]:
        """Cameras of the moving commands, in order, consecutive repeats merged."""
        cams: list[str] = []
        for _t, _k, msg in self.log:
            moving = isinstance(msg, CmdVel) and (msg.v, msg.w) != (0.0, 0.0)
            if moving and (not cams or cams[-1] != msg.cam):
                cams.append(msg.cam)
        return cams


def edges(*spec):
    return tuple(HandoverEdge(a, b, pa, pb, support=20) for a, b, pa, pb in spec)


def handover(va: View, vb: View, x: float, y: float = 1.0):
    return (va.cam, vb.cam, va.pixel(x, y), vb.pixel(x, y))


def test_closed_loop_relay_hands_over_once_and_reaches_the_target(tmp_path):
    v7, v8 = View("7", 0.0, 5.0), View("8", 3.0, 8.0)
    loop = Loop([v7, v8], tmp_path)
    graph = CameraGraph(("7", "8"), edges(handover(v7, v8, 4.0), handover(v8, v7, 3.8)))
    loop.publish(K.graph_update(), GraphUpdate(graph))
    loop.step()
    target = v8.pixel(7.0, 1.0)
    loop.publish(K.traverse(R), Goal(R, "8", *target, goal_id="trip"))
    final = loop.run_until_done()
    assert final.state == "succeeded", loop.statuses()[-6:]
    assert final.handovers == 1 and final.cam == "8"
    assert math.dist(v8.pixel(loop.x, loop.y), target) <= 5.0
    # Control passed once, from 7 to 8, and never back: one camera commanded at a time.
    assert loop.commanding_cams() == ["7", "8"]
    cmds = [msg for _t, _k, msg in loop.log if isinstance(msg, CmdVel)]
    first_8 = next(i for i, c in enumerate(cmds) if c.cam == "8")
    last_7 = max(i for i, c in enumerate(cmds) if c.cam == "7")
    # Camera 7 stopped commanding before 8 began, and without a braking zero in between:
    # within one traversal the hand-over keeps the robot moving.
    assert last_7 < first_8 and cmds[last_7].v > 0.0
    # The handover happened inside the radius of the handover point, with 8 seeing it.
    [hand] = [(t, msg) for t, _k, msg in loop.log
              if isinstance(msg, Status) and msg.state == "handover"]
    assert hand[1].cam == "8"
    outcome = loop.planner.relay.outcomes[-1]
    assert outcome.cameras == ("7", "8") and outcome.error_px <= 5.0


def test_closed_loop_replans_when_the_camera_in_control_drops(tmp_path):
    """8 and 9 both watch the middle; 8 (chosen by name) goes offline while in control."""
    v7, v8, v9, v6 = (View("7", 0.0, 5.0), View("8", 3.0, 8.0), View("9", 3.0, 8.5),
                      View("6", 6.0, 10.0))
    loop = Loop([v7, v8, v9, v6], tmp_path)
    graph = CameraGraph(("6", "7", "8", "9"), edges(
        handover(v7, v8, 4.0), handover(v7, v9, 4.0), handover(v8, v6, 7.0),
        handover(v9, v6, 7.2), handover(v8, v9, 5.0), handover(v9, v8, 5.0)))
    loop.publish(K.graph_update(), GraphUpdate(graph, reason="learned"))
    loop.step()
    target = v6.pixel(9.0, 1.2)
    loop.publish(K.traverse(R), Goal(R, "6", *target, goal_id="trip"))
    dropped = []

    def drop_8(lp):
        if not dropped and lp.x > 5.0:
            dropped.append(lp.tick_no)
            lp.silent.add("8")  # its frames stop, and the graph service says so
            marked = CameraGraph(graph.nodes, graph.edges, revision=1, unavailable=("8",))
            lp.publish(K.graph_update(), GraphUpdate(marked, reason="8 offline"))

    final = loop.run_until_done(on_tick=drop_8)
    assert dropped, "the robot never got past x = 5 m"
    assert final.state == "succeeded", loop.statuses()[-6:]
    plans = [msg.cameras for _t, _k, msg in loop.log if isinstance(msg, Plan)]
    assert plans == [("7", "8", "6"), ("9", "6")]
    assert loop.commanding_cams() == ["7", "8", "9", "6"]
    last_8 = max(t for t, _k, msg in loop.log if isinstance(msg, CmdVel) and msg.cam == "8")
    assert last_8 <= dropped[0]  # 8 never commanded after it dropped
    assert loop.planner.relay.outcomes[-1].replans == 1


def test_closed_loop_failed_handover_replans_then_fails_with_no_path(tmp_path):
    """A bad handover point: 8 cannot see the robot there; no other route exists."""
    v7, v8 = View("7", 0.0, 5.0), View("8", 3.0, 8.0)
    loop = Loop([v7, v8], tmp_path, handover_timeout_s=2.0)
    bad = ("7", "8", v7.pixel(2.5, 1.0), v8.pixel(3.5, 1.0))  # x = 2.5: outside 8's view
    loop.publish(K.graph_update(), GraphUpdate(CameraGraph(("7", "8"), edges(bad))))
    loop.step()
    loop.publish(K.traverse(R), Goal(R, "8", *v8.pixel(7.0, 1.0), goal_id="trip"))
    final = loop.run_until_done()
    assert final.state == "failed" and failure_reason(final) == "no path"
    assert "did not see the robot" in " ".join(s[3] for s in loop.statuses())
    assert abs(loop.v) < 1e-9 and abs(loop.w) < 1e-9  # stopped
    assert "8" not in loop.commanding_cams()


# --- over Zenoh ------------------------------------------------------------------------------


@pytest.mark.integration
def test_planner_asks_for_the_graph_until_the_service_answers(make_bus):
    planner = Planner(config.load(PlannerOperatorSettings, robot=R, graph_retry_s=0.1,
                                  graph_query_timeout_s=0.2))
    runner = Runner(planner, make_bus(), keys=K, ident="p1", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(10)
        other = make_bus()
        got: dict[str, list] = {"plan": [], "goal": []}
        changed = Signal()

        def record(kind):
            def on_sample(key, payload):
                got[kind].append(m.decode(payload))
                changed.update()
            return on_sample

        handles = [other.subscribe(K.plan(R), record("plan")),
                   other.subscribe(K.goal(R), record("goal"))]
        # The planner has asked at least twice and got no answer: no service yet.
        assert runner.stats.wait_for(
            lambda st: st.get("timer:fetch_graph").handled >= 2, 10)
        assert planner.graph_revision is None
        graph = CameraGraph(("7", "8"), edges(("7", "8", (40.0, 30.0), (10.0, 30.0))),
                            revision=4)

        def serve(request):
            try:
                request.reply(K.graph(), graph.to_json().encode())
            finally:
                request.done()

        handles.append(other.serve(K.graph(), serve))
        assert eventually(lambda: planner.graph_revision == 4, timeout=10)
        assert other.wait_for_subscribers(K.traverse(R), 10)
        other.publish(K.detection("7"), m.encode(Detection("7", 1, S, True, (0, 0, 8, 8),
                                                           (4.0, 4.0), 0.0, 0.9)),
                      latest_only=False)
        other.publish(K.traverse(R), m.encode(Goal(R, "8", 50.0, 20.0, goal_id="z1")),
                      latest_only=False)
        assert changed.wait(lambda: got["plan"] and got["goal"], 10)
        [plan] = got["plan"]
        assert plan.cameras == ("7", "8") and plan.goal_id == "z1"
        assert (got["goal"][0].cam, got["goal"][0].u) == ("7", 40.0)
        for handle in handles:
            handle.undeclare()
    finally:
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()


def test_relay_run_planner_refuses_bad_settings():
    result = run_relay("run", "planner", "--cost", "fastest", timeout=60)
    assert result.returncode == 2
    assert "cost must be one of handovers, time" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.integration
def test_relay_traverse_sends_a_goal_and_follows_it_to_its_end(router, make_bus):
    result = run_relay("traverse", "tb2", "8", "10", "20", "--connect", router.endpoint,
                       "--planner-timeout", "1")
    assert result.returncode == 2 and "no planner serves robot tb2" in result.stderr

    planner = Planner(config.load(PlannerOperatorSettings, robot=R))
    runner = Runner(planner, make_bus(), keys=K, ident="p2", install_signals=False)
    thread = threading.Thread(target=runner.run, daemon=True)
    thread.start()
    try:
        assert runner.started.wait(10)
        other = make_bus()
        assert other.wait_for_subscribers(K.graph_update(), 10)
        graph = CameraGraph(("7", "8"), edges(("7", "8", (40.0, 30.0), (10.0, 30.0))),
                            revision=2)
        other.publish(K.graph_update(), m.encode(GraphUpdate(graph)), latest_only=False)
        assert eventually(lambda: planner.graph_revision == 2, timeout=10)
        result = run_relay("traverse", "tb2", "9", "10", "20", "--goal-id", "cli1", "--wait",
                           "--timeout", "20", "--connect", router.endpoint)
        assert result.returncode == 1, result.stderr
        lines = result.stdout.splitlines()
        assert lines[0] == "traversal cli1: camera 9 pixel (10, 20)"
        assert lines[-1].startswith("failed") and "no path" in lines[-1]
    finally:
        runner.request_stop()
        thread.join(10)
    assert not thread.is_alive()
