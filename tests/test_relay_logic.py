"""The relay's decisions, through the planner operator on the fake bus (no network).

The graph: 7 -> 5 -> 4 and 7 -> 8 -> 4 (two handovers either way; 5 wins the tie by name).
Detections, the controllers' statuses and graph updates are fed by hand with message stamps.
"""

import dataclasses
import math

import pytest

from operators.planner import Planner, PlannerOperatorSettings
from relay import config
from relay.fakebus import OperatorHarness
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

K = Keys()
R = "tb2"
S = 1_000_000_000
POINTS = {("7", "5"): (100.0, 50.0), ("7", "8"): (20.0, 50.0), ("5", "4"): (60.0, 10.0),
          ("8", "4"): (60.0, 90.0), ("5", "7"): (5.0, 5.0), ("8", "7"): (6.0, 6.0),
          ("4", "5"): (7.0, 7.0), ("4", "8"): (8.0, 8.0)}
TARGET = (30.0, 40.0)


def graph(revision=1, unavailable=()):
    edges = tuple(HandoverEdge(a, b, px, (0.0, 0.0), support=10) for (a, b), px in
                  POINTS.items())
    return CameraGraph(nodes=("4", "5", "7", "8"), edges=edges, revision=revision,
                       unavailable=tuple(unavailable))


class Clock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self):
        return self.now


def make(tmp_path=None, clock=None, **kw):
    if tmp_path is not None:
        kw["times_file"] = str(tmp_path / "times.json")
    settings = config.load(PlannerOperatorSettings, robot=R, **kw)
    return OperatorHarness(Planner(settings, clock=clock or Clock()))


def det(cam, t, center=None):
    if center is None:
        return Detection(cam=cam, seq=int(t * 10), stamp_ns=int(t * S), seen=False)
    u, v = center
    return Detection(cam=cam, seq=int(t * 10), stamp_ns=int(t * S), seen=True,
                     bbox=(u - 5, v - 5, u + 5, v + 5), center=center, heading=0.0, score=0.9)


def ack(h, t):
    """Answer the newest step like its controller would ("driving", its goal id)."""
    steps = [g for g in of(h.outputs, Goal) if g.cam]
    acked = h.__dict__.setdefault("acked", set())
    if steps and steps[-1].goal_id not in acked:
        acked.add(steps[-1].goal_id)
        return h.send(K.status(R), Status(R, int(t * S), "driving", steps[-1].goal_id,
                                          steps[-1].cam))
    return []


def see(h, t, answer=True, **centers):
    """Detections of every camera at time t: seen where a centre is given (keys c4, c5...);
    then the controller of a new step answers it (unless ``answer`` is False)."""
    out = []
    for cam in ("4", "5", "7", "8"):
        out += h.send(K.detection(cam), det(cam, t, centers.get(f"c{cam}")))
    return out + (ack(h, t) if answer else [])


def of(out, cls):
    return [m for _, m in out if isinstance(m, cls)]


def statuses(out):
    return [(m.state, m.cam, m.handovers) for m in of(out, Status)]


def controller_says(h, state, t, detail=""):
    """The camera in control's controller reports on the step it was given."""
    sub = [m for m in of(h.outputs, Goal)][-1]
    return h.send(K.status(R), Status(R, int(t * S), state, sub.goal_id, sub.cam,
                                      detail=detail))


def start(h, t=1.0, at=(50.0, 50.0)):
    h.send(K.graph_update(), GraphUpdate(graph()))
    see(h, t, c7=at)
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=int(t * S)))
    return out + ack(h, t)


def test_goal_before_graph_waits_then_plans_from_the_camera_that_sees_the_robot():
    h = make()
    see(h, 1.0, c7=(50.0, 50.0))
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1"))
    assert [m.detail for m in of(out, Status)] == [
        "goal: pixel (30.0, 40.0) in camera 4", "waiting for the camera graph"]
    out = h.send(K.graph_update(), GraphUpdate(graph()))
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "5", "4") and plan.goal_id == "g1" and plan.cost == 2
    assert [(s.u, s.v, s.next_cam) for s in plan.steps] == [
        (100.0, 50.0, "5"), (60.0, 10.0, "4"), (30.0, 40.0, None)]
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v, goal.through) == ("7", 100.0, 50.0, True)
    assert goal.goal_id.startswith("g1#")
    assert [k for k, m in out if isinstance(m, Goal)] == [K.goal(R)]  # to the controllers
    assert statuses(out) == [("driving", "7", 0)]


def test_goals_on_the_controllers_key_are_not_traversals():
    h = make()
    h.send(K.graph_update(), GraphUpdate(graph()))
    assert h.send(K.goal(R), Goal(R, "4", 1.0, 2.0)) == []


#: Camera 7's image turned a quarter round into camera 5's: (u, v) -> (100 - v, u - 50).
TURN_7_TO_5 = (0.0, -1.0, 100.0, 1.0, 0.0, -50.0, 0.0, 0.0, 1.0)


def test_the_next_camera_gets_the_heading_the_robot_had_mapped_into_its_image():
    """At the handover the robot is at (93, 53) in camera 7 heading along +u (0 rad); the
    edge's homography turns 7's image a quarter round into 5's, so there it heads along +v
    (pi/2), and the map puts it at (47, 43), where camera 5 sees it. The step's Goal carries
    that heading; none where camera 5 sees the robot farther than heading_map_px (15) from
    where the map puts it (a bad fit there), at heading_map_px 0, or without a homography."""
    def handover(c5, homography=TURN_7_TO_5, **kw):
        h = make(early_handover_px=0, **kw)
        g = graph()
        h.send(K.graph_update(), GraphUpdate(dataclasses.replace(g, edges=tuple(
            dataclasses.replace(e, homography=homography) if (e.src, e.dst) == ("7", "5")
            else e for e in g.edges))))
        see(h, 1.0, c7=(50.0, 50.0))
        h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=int(S)))
        ack(h, 1.0)
        see(h, 2.0, c7=(70.0, 53.0))
        [goal] = of(see(h, 3.0, c7=(93.0, 53.0), c5=c5), Goal)
        assert goal.cam == "5"
        return goal.heading

    assert handover((47.0, 43.0)) == pytest.approx(math.pi / 2)
    assert handover((57.0, 43.0)) == pytest.approx(math.pi / 2)  # 10 px off: still
    assert handover((67.0, 43.0)) is None  # 20 px off
    assert handover((47.0, 43.0), heading_map_px=0.0) is None
    assert handover((47.0, 43.0), homography=()) is None


def test_hand_over_only_within_the_radius_and_when_the_next_camera_sees():
    h = make(early_handover_px=0)
    start(h)
    assert of(see(h, 2.0, c7=(80.0, 50.0), c5=(3.0, 3.0)), Goal) == []  # 20 px away
    assert of(see(h, 3.0, c7=(95.0, 50.0)), Goal) == []  # close, but 5 sees nothing
    out = see(h, 3.5, c7=(93.0, 53.0), c5=(10.0, 60.0))  # 7.6 px and 5 sees it
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v) == ("5", 60.0, 10.0)
    assert statuses(out) == [("handover", "5", 1)]
    assert h.operator.times.edges[("7", "5")].mean_s == pytest.approx(2.5)
    # The last camera drives to the target.
    out = see(h, 4.5, c5=(58.0, 12.0), c4=(90.0, 90.0))
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v, goal.goal_id) == ("4", 30.0, 40.0, "g1#1.2")
    assert not goal.through  # the target itself: slow down and stop there
    assert statuses(out) == [("handover", "4", 2)]


def test_early_handover_when_the_next_camera_sees_the_robot_ahead_of_the_point():
    """Edge 7 -> 5: the point is (0, 0) in camera 5, whose next target is (60, 10), 60.8 px
    away. Within early_handover_px of the point in 7, camera 5 takes over as soon as it sees
    the robot at least that close to (60, 10): the robot need not detour to the point."""
    h = make(early_handover_px=40)
    start(h)
    assert of(see(h, 2.0, c7=(50.0, 50.0), c5=(30.0, 20.0)), Goal) == []  # 50 px: too far
    assert of(see(h, 2.5, c7=(70.0, 50.0), c5=(-5.0, 30.0)), Goal) == []  # 5: behind it
    out = see(h, 3.0, c7=(70.0, 50.0), c5=(20.0, 20.0))  # 30 px in 7; 41 px to go in 5
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v) == ("5", 60.0, 10.0)
    assert statuses(out) == [("handover", "5", 1)]


def test_a_weak_sighting_in_the_next_camera_does_not_take_over():
    """Camera 5 reports the robot at score 0.2 while 7 sees it at 0.9: below
    weak_sighting_ratio (0.5) of it, a false detection, even at the handover point."""
    h = make(early_handover_px=0)
    start(h)

    def frame(t, score5):
        out = []
        for cam in ("4", "8"):
            out += h.send(K.detection(cam), det(cam, t))
        out += h.send(K.detection("5"), scored("5", t, (10.0, 60.0), score5))
        return of(out + h.send(K.detection("7"), det("7", t, (99.0, 50.0))), Goal)

    assert frame(2.0, 0.2) == [] and frame(3.0, 0.2) == []
    [goal] = frame(3.1, 0.6)
    assert goal.cam == "5"


def test_a_stale_detection_of_the_next_camera_does_not_count_as_seeing():
    h = make(fresh_s=0.5)
    start(h)
    h.send(K.detection("5"), det("5", 2.0, (10.0, 60.0)))
    out = h.send(K.detection("7"), det("7", 2.9, (99.0, 50.0)))
    assert of(out, Goal) == []  # 5's sighting is 0.9 s old


def test_one_camera_commanded_at_a_time():
    """Every step goal replaces the previous one; statuses name that camera, never two."""
    h = make()
    start(h)
    see(h, 2.0, c7=(99.0, 50.0), c5=(10.0, 60.0))
    see(h, 3.0, c5=(60.0, 11.0), c4=(90.0, 90.0))
    goals = of(h.outputs, Goal)
    assert [g.cam for g in goals] == ["7", "5", "4"]
    assert len({g.goal_id for g in goals}) == 3
    # A handover publishes the new camera's goal before announcing it, in one batch.
    for _key, status in [(k, m) for k, m in h.outputs if isinstance(m, Status)]:
        if status.state in ("driving", "handover"):
            earlier = [g for g in goals if g.stamp_ns <= status.stamp_ns]
            assert earlier[-1].cam == status.cam


def test_replan_when_a_camera_on_the_route_becomes_unavailable():
    h = make()
    start(h)
    see(h, 2.0, c7=(70.0, 50.0))
    out = h.send(K.graph_update(), GraphUpdate(graph(revision=2, unavailable=("5",))))
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "8", "4")
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v) == ("7", 20.0, 50.0)
    assert [m.state for m in of(out, Status)] == ["planning", "driving"]
    assert "camera 5 became unavailable" in of(out, Status)[0].detail
    # An older graph revision arriving late is ignored.
    assert h.send(K.graph_update(), GraphUpdate(graph(revision=1))) == []


def test_a_camera_whose_detections_stop_is_unavailable():
    h = make(camera_silent_s=2.0)
    start(h)
    for t in (2.0, 3.0, 3.5):  # 5 reports until 2.0, then falls silent
        h.send(K.detection("7"), det("7", t, (60.0, 50.0)))
        h.send(K.detection("8"), det("8", t))
        h.send(K.detection("4"), det("4", t))
        if t == 2.0:
            h.send(K.detection("5"), det("5", t))
    out = h.send(K.detection("7"), det("7", 4.1, (61.0, 50.0)))
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "8", "4")
    # 8 falls silent too: no route is left, and the failure says which camera is missing.
    for t in (4.5, 5.5, 6.5):
        h.send(K.detection("4"), det("4", t))
        out = h.send(K.detection("7"), det("7", t, (61.0, 50.0)))
    [final] = [m for m in of(out, Status) if m.state == "failed"]
    assert failure_reason(final) == "no path"
    assert "unavailable: 5 (silent for 4.5 s), 8 (silent for 3.0 s)" in final.detail


def test_failed_handover_times_out_and_replans_around_the_edge():
    h = make(handover_timeout_s=2.0)
    start(h)
    see(h, 2.0, c7=(98.0, 50.0))  # at the handover point; 5 does not see it
    out = controller_says(h, "succeeded", 2.2)  # the controller stopped there
    assert of(out, Goal) == []
    assert of(see(h, 4.0, c7=(98.0, 50.0)), Plan) == []
    out = see(h, 4.3, c7=(98.0, 50.0))
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "8", "4")
    assert "did not see the robot" in of(out, Status)[0].detail
    # 8 never sees it either: no route is left.
    see(h, 5.0, c7=(21.0, 50.0))
    out = see(h, 7.2, c7=(21.0, 50.0))
    [final] = [m for m in of(out, Status) if m.state == "failed"]
    assert failure_reason(final) == "no path"
    assert final.detail.endswith("unavailable: 8 (silent for 2.2 s), handovers (failed 7->5)")
    assert ("", "g1#stop") in [(g.cam, g.goal_id) for g in of(out, Goal)]  # stops them all
    [zero] = of(out, CmdVel)
    assert (zero.v, zero.w) == (0.0, 0.0)


def test_lost_robot_is_relocated_in_another_camera():
    h = make()
    start(h)
    see(h, 2.0, c7=(70.0, 50.0))
    see(h, 2.5, c8=(40.0, 40.0))  # 7 no longer sees it, 8 does
    out = controller_says(h, "failed", 2.6, "lost")
    [plan] = of(out, Plan)
    assert plan.cameras == ("8", "4")
    assert of(out, Goal)[-1].cam == "8"


def test_lost_robot_fails_when_no_camera_sees_it():
    h = make(locate_timeout_s=1.0)
    start(h)
    see(h, 2.0, c7=(70.0, 50.0))
    see(h, 2.5)
    out = controller_says(h, "failed", 2.6, "lost")
    assert [m.state for m in of(out, Status)] == ["planning"]  # locating, robot stopped
    assert [g.cam for g in of(out, Goal)] == [""]
    assert see(h, 3.4) == []
    out = see(h, 3.7)
    [final] = of(out, Status)
    assert final.state == "failed" and failure_reason(final) == "lost"
    assert h.operator.relay.outcomes[-1].reason == "lost"
    assert see(h, 4.0, c7=(1.0, 1.0)) == []  # over: nothing more happens


def test_no_camera_sees_the_robot_at_the_goal():
    h = make(locate_timeout_s=1.0)
    h.send(K.graph_update(), GraphUpdate(graph()))
    see(h, 1.0)
    h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g2"))
    out = see(h, 2.1)
    assert [failure_reason(m) for m in of(out, Status)] == ["lost"]


def test_lost_by_silence_of_every_camera_over_message_time():
    h = make(lost_timeout_s=1.0, locate_timeout_s=0.5)
    start(h)
    see(h, 1.5)
    out = see(h, 2.1)  # nobody has seen it for 1.1 s: re-plan, and nobody sees it
    assert "re-planning (lost)" in of(out, Status)[0].detail
    out = see(h, 2.7)
    assert [failure_reason(m) for m in of(out, Status)] == ["lost"]


def drive_to_last_step(h):
    start(h)
    see(h, 2.0, c7=(99.0, 50.0), c5=(10.0, 60.0))
    see(h, 3.0, c5=(60.0, 11.0), c4=(90.0, 90.0))
    assert of(h.outputs, Goal)[-1].cam == "4"


def test_success_within_5_px_after_settling(tmp_path):
    h = make(tmp_path, settle_s=0.5)
    drive_to_last_step(h)
    see(h, 9.0, c4=(31.0, 41.0))
    assert controller_says(h, "succeeded", 9.0) == []
    assert see(h, 9.2, c4=(31.0, 41.0)) == []  # settling
    out = see(h, 9.6, c4=(33.0, 43.0))  # 4.2 px
    [final] = of(out, Status)
    assert (final.state, final.goal_id, final.cam, final.handovers) == \
        ("succeeded", "g1", "4", 2)
    assert final.detail.startswith("stopped 4.2 px from the target")
    # Stamped when judged; its driving ended with the stop, settle_s before.
    assert (final.stamp_ns, final.ended_ns) == (round(9.6 * S), 9 * S)
    assert of(out, Goal) == []  # the controller has stopped already
    outcome = h.operator.relay.outcomes[-1]
    assert outcome.end_ns == 9 * S and outcome.move_ns == 1 * S
    assert outcome.cameras == ("7", "5", "4") and outcome.error_px == pytest.approx(4.24, 0.01)
    saved = (tmp_path / "times.json").read_text()
    assert '"cam": "4"' in saved and '"src": "7"' in saved


def test_off_target_after_stopping_drives_again():
    h = make(settle_s=0.5)
    drive_to_last_step(h)
    controller_says(h, "succeeded", 9.0)
    out = see(h, 9.6, c4=(37.0, 40.0))  # 7 px: not a success
    [again] = of(out, Goal)
    assert (again.cam, again.u, again.v) == ("4", 30.0, 40.0)
    assert [m.state for m in of(out, Status)] == ["driving"]
    controller_says(h, "succeeded", 11.0)
    out = see(h, 11.6, c4=(30.0, 41.0))
    assert [m.state for m in of(out, Status)] == ["succeeded"]


def test_timeout_fails_and_stops():
    h = make(timeout_s=5.0)
    start(h)
    see(h, 5.0, c7=(60.0, 50.0))
    out = see(h, 6.5, c7=(61.0, 50.0))
    final = of(out, Status)[-1]
    assert final.state == "failed" and failure_reason(final) == "timeout"
    assert [g.cam for g in of(out, Goal)] == [""]


def test_unreachable_target_camera_is_no_path():
    h = make()
    h.send(K.graph_update(), GraphUpdate(graph()))
    see(h, 1.0, c4=(50.0, 50.0))
    out = h.send(K.traverse(R), Goal(R, "9", 1.0, 1.0, goal_id="g3"))
    final = of(out, Status)[-1]
    assert failure_reason(final) == "no path" and "camera 9 is not in the graph" in final.detail
    h.send(K.graph_update(), GraphUpdate(graph(revision=2, unavailable=("5", "8"))))
    out = h.send(K.traverse(R), Goal(R, "7", 1.0, 1.0, goal_id="g4"))
    assert failure_reason(of(out, Status)[-1]) == "no path"


def test_collision_reported_by_the_robot_fails_the_traversal():
    h = make()
    start(h)
    out = h.send(K.status(R), Status(R, 2 * S, "failed", detail="collision: bumper"))
    final = of(out, Status)[-1]
    assert failure_reason(final) == "collision"
    assert [g.cam for g in of(out, Goal)] == [""]


def test_statuses_of_superseded_steps_and_its_own_are_ignored():
    h = make()
    start(h)
    assert h.send(K.status(R), Status(R, 2 * S, "failed", "g1#0.0", "7", detail="lost")) == []
    assert h.send(K.status(R), Status(R, 2 * S, "succeeded", "g1", "7")) == []


def test_a_new_goal_aborts_the_current_traversal():
    h = make()
    start(h)
    out = h.send(K.traverse(R), Goal(R, "7", 10.0, 10.0, goal_id="g9"))
    states = [(m.state, m.goal_id) for m in of(out, Status)]
    assert states[0] == ("aborted", "g1")
    assert ("driving", "g9") in states
    assert of(out, Goal)[-1].cam == "7"


def test_wall_clock_backstop_when_detections_stop():
    clock = Clock()
    h = make(clock=clock, wall_timeout_s=4.0)
    start(h)
    clock.now += 3.0
    assert of(h.tick("check"), Status) == []
    clock.now += 1.5
    out = h.tick("check")
    assert failure_reason(of(out, Status)[-1]) == "lost"


def test_bad_input_is_counted_not_fatal():
    h = make()
    assert h.send(K.traverse(R), b"\x00garbage") == []
    assert h.ctx.stats.get(K.traverse(R)).decode_errors == 1
    assert statuses(start(h)) == [("planning", "", 0), ("driving", "7", 0)]


def test_bad_settings_are_refused():
    with pytest.raises(config.ConfigError, match="cost must be one of"):
        config.load(PlannerOperatorSettings, cost="fast")
    with pytest.raises(config.ConfigError, match="handover_radius_px"):
        config.load(PlannerOperatorSettings, handover_radius_px=-1.0)


def test_a_step_no_controller_answers_is_refused_and_replanned():
    h = make(ack_timeout_s=2.0)
    start(h)
    see(h, 2.0, answer=False, c7=(99.0, 50.0), c5=(10.0, 60.0))  # handover to 5 ...
    assert of(h.outputs, Goal)[-1].cam == "5"
    assert of(see(h, 3.0, answer=False, c7=(99.0, 50.0), c5=(10.0, 60.0)), Plan) == []
    out = see(h, 4.1, answer=False, c7=(99.0, 50.0), c5=(10.0, 60.0))  # ... but nobody drives
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "8", "4")
    assert "no controller answered the step in camera 5" in of(out, Status)[0].detail


def scored(cam, t, center, score):
    u, v = center
    return Detection(cam=cam, seq=int(t * 10), stamp_ns=int(t * S), seen=True,
                     bbox=(u - 5, v - 5, u + 5, v + 5), center=center, heading=0.0,
                     score=score)


def test_a_weak_sighting_elsewhere_does_not_pull_the_route_away():
    h = make()
    h.send(K.graph_update(), GraphUpdate(graph()))
    for cam in ("4", "8"):
        h.send(K.detection(cam), det(cam, 1.0))
    h.send(K.detection("7"), scored("7", 1.0, (50.0, 50.0), 0.9))
    h.send(K.detection("5"), scored("5", 1.0, (70.0, 20.0), 0.1))  # false, just above 0
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=S))
    [plan] = of(out, Plan)
    assert plan.cameras == ("7", "5", "4")  # from 5 it would be one handover, but 5 is weak
    # Both strong (an overlap): the fewest handovers win again.
    h2 = make(weak_sighting_ratio=0.5)
    h2.send(K.graph_update(), GraphUpdate(graph()))
    for cam in ("4", "8"):
        h2.send(K.detection(cam), det(cam, 1.0))
    h2.send(K.detection("7"), scored("7", 1.0, (50.0, 50.0), 0.9))
    h2.send(K.detection("5"), scored("5", 1.0, (70.0, 20.0), 0.6))
    [plan2] = of(h2.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=S)), Plan)
    assert plan2.cameras == ("5", "4")


def framed(cam, t, box):
    """A detection with its frame's size (640x480), so the planner can tell whether the
    image border cuts the box."""
    x0, y0, x1, y1 = box
    return Detection(cam=cam, seq=int(t * 10), stamp_ns=int(t * S), seen=True, bbox=box,
                     center=((x0 + x1) / 2, (y0 + y1) / 2), heading=0.0, score=0.9,
                     width=640, height=480)


@pytest.mark.parametrize("box5, only5, route", [
    ((300.0, 0.0, 340.0, 30.0), False, ("7", "5", "4")),   # 5's top edge cuts it: from 7
    ((300.0, 10.0, 340.0, 50.0), False, ("5", "4")),       # 5 sees it whole: fewest handovers
    ((300.0, 0.0, 340.0, 30.0), True, ("5", "4")),         # only 5 sees it: cut or not
])
def test_a_camera_whose_border_cuts_the_robot_is_not_planned_from_while_another_sees_it_whole(
        box5, only5, route):
    h = make()
    h.send(K.graph_update(), GraphUpdate(graph()))
    for cam in ("4", "8"):
        h.send(K.detection(cam), det(cam, 1.0))
    h.send(K.detection("7"), framed("7", 1.0, (100.0, 200.0, 140.0, 240.0)) if not only5
           else det("7", 1.0))
    h.send(K.detection("5"), framed("5", 1.0, box5))
    [plan] = of(h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=S)), Plan)
    assert plan.cameras == route


def test_a_stuck_camera_is_not_planned_from_while_another_sees_the_robot():
    h = make()
    start(h)  # 7 -> 5 -> 4, driven by 7
    see(h, 2.0, c7=(50.0, 50.0), c8=(40.0, 40.0))
    out = controller_says(h, "failed", 2.1, "stuck: no progress towards the target in 7 for "
                                            "8 s (50 px to go)")
    [plan] = of(out, Plan)
    assert plan.cameras == ("8", "4")  # 7's sighting led nowhere: start from 8
    assert "re-planning (stuck)" in of(out, Status)[0].detail
    # Only the stuck camera sees it: it is tried again (the robot may be blocked) ...
    h2 = make(max_replans=1)
    start(h2)
    see(h2, 2.0, c7=(50.0, 50.0))
    [plan] = of(controller_says(h2, "failed", 2.1, "stuck: no progress"), Plan)
    assert plan.cameras[0] == "7"
    see(h2, 2.5, c7=(50.0, 50.0))
    # ... until the re-plans run out: the traversal fails as stuck.
    out = controller_says(h2, "failed", 3.0, "stuck: no progress")
    [final] = [m for m in of(out, Status) if m.state == "failed"]
    assert failure_reason(final) == "stuck"


# Edge 7 -> 5 with the homography u5 = u7 - 100, v5 = v7 - 50: its point (100, 50) in 7 is
# (0, 0) in 5, and camera 5's next target (60, 10) lies at (160, 60) in camera 7's image.
SHIFT_7_TO_5 = (1.0, 0.0, -100.0, 0.0, 1.0, -50.0, 0.0, 0.0, 1.0)


#: Where cameras 7 and 5 saw the robot at once: u 50-100 along v = 50 in camera 7.
OVERLAP_7 = tuple((float(u), 50.0) for u in range(50, 101, 5))


def aimed_graph():
    g = graph()
    edges = tuple(dataclasses.replace(e, homography=SHIFT_7_TO_5, cluster_px=OVERLAP_7)
                  if (e.src, e.dst) == ("7", "5") else e for e in g.edges)
    return dataclasses.replace(g, edges=edges)


def whole(cam, t, center, half=5.0, size=(640, 480)):
    """A seen detection with its image size, so the relay can tell a box cut by the border."""
    u, v = center
    return Detection(cam=cam, seq=int(t * 10), stamp_ns=int(t * S), seen=True,
                     bbox=(u - half, v - half, u + half, v + half), center=center,
                     heading=0.0, score=0.9, width=size[0], height=size[1])


def aimed_start(**kw):
    h = make(early_handover_px=0, **{"aim_through_overlap": True, "handover_exits": False,
                                     **kw})
    h.send(K.graph_update(), GraphUpdate(aimed_graph()))
    see(h, 1.0, c7=(50.0, 50.0))
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=int(S)))
    ack(h, 1.0)
    return h, out


def sight(h, t, c7, c5):
    out = h.send(K.detection("7"), whole("7", t, c7))
    out += h.send(K.detection("5"), c5)
    return out + ack(h, t)


def test_a_handover_step_aims_at_the_next_target_and_hands_over_in_the_overlap():
    h, out = aimed_start()
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v, goal.through) == ("7", 100.0, 50.0, True)
    # (60, 10) of camera 5 is (160, 60) in 7; the aim stops where the overlap does, 20 px
    # (overlap_px) past its last co-detection (100, 50), on the way there.
    d = math.hypot(60.0, 10.0)
    assert goal.aim == pytest.approx((100.0 + 20.0 * 60.0 / d, 50.0 + 20.0 * 10.0 / d),
                                     abs=1.0)
    # 40 px short of the point in 7. Camera 5 sees the robot cut by its left border: no.
    assert of(sight(h, 2.0, (60.0, 50.0), whole("5", 2.0, (4.0, 30.0))), Goal) == []
    # Whole, but farther from its next target (70.7 px) than the point is (60.8 px): no.
    assert of(sight(h, 2.5, (60.0, 50.0), whole("5", 2.5, (10.0, 60.0))), Goal) == []
    # Whole and ahead, but the robot is outside the overlap in 7 (camera 5 sees it far
    # away, through a doorway, say): no.
    assert of(sight(h, 2.8, (60.0, 90.0), whole("5", 2.8, (20.0, 20.0))), Goal) == []
    # Whole and ahead (41.2 px), in the overlap: camera 5 takes over, 40 px before the point.
    out = sight(h, 3.0, (60.0, 50.0), whole("5", 3.0, (20.0, 20.0)))
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v) == ("5", 60.0, 10.0)
    assert goal.aim is None  # edge 5 -> 4 has no homography
    assert statuses(out) == [("handover", "5", 1)]


def test_without_aiming_the_overlap_alone_does_not_hand_over():
    h, out = aimed_start(aim_through_overlap=False)  # the default
    assert of(out, Goal)[0].aim is None
    assert of(sight(h, 3.0, (60.0, 50.0), whole("5", 3.0, (20.0, 20.0))), Goal) == []


def test_stopped_at_the_end_of_an_aimed_drive_hands_over_to_the_next_camera():
    """The aimed drive ends where camera 7's floor does: stopped there, the robot is handed
    over as soon as camera 5 sees it, as at the handover point, even if not ahead of it."""
    h, _ = aimed_start()
    assert of(sight(h, 2.0, (150.0, 58.0), det("5", 2.0)), Goal) == []  # 5 sees nothing
    assert of(controller_says(h, "succeeded", 2.2), Goal) == []  # reached the drive's end
    out = sight(h, 2.5, (150.0, 58.0), whole("5", 2.5, (50.0, 80.0)))
    [goal] = of(out, Goal)
    assert goal.cam == "5"
    assert statuses(out) == [("handover", "5", 1)]


def test_without_co_detections_the_aim_is_the_next_target_itself():
    h = make(early_handover_px=0, aim_through_overlap=True, handover_exits=False)
    g = aimed_graph()
    edges = tuple(dataclasses.replace(e, cluster_px=()) for e in g.edges)
    h.send(K.graph_update(), GraphUpdate(dataclasses.replace(g, edges=edges)))
    see(h, 1.0, c7=(50.0, 50.0))
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=int(S)))
    assert of(out, Goal)[0].aim == pytest.approx((160.0, 60.0))


def test_a_handover_step_carries_the_crossing_and_hands_over_in_the_overlap():
    """With exits (handover_exits) the step's Goal carries the crossing into camera 5: the
    edge's co-detections, its homography, camera 5 and its target there (the next step's
    point), in place of an aim; a sample of at most max_exits of them. Control passes as
    with an aim: camera 5 sees the whole robot ahead of the point while it is in the
    overlap."""
    h = make(early_handover_px=0, max_exits=4, handover_exits=True)
    h.send(K.graph_update(), GraphUpdate(aimed_graph()))
    see(h, 1.0, c7=(50.0, 50.0))
    out = h.send(K.traverse(R), Goal(R, "4", *TARGET, goal_id="g1", stamp_ns=int(S)))
    ack(h, 1.0)
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v, goal.through, goal.aim) == ("7", 100.0, 50.0, True,
                                                                  None)
    assert (goal.next_cam, goal.next_target, goal.homography) == ("5", (60.0, 10.0),
                                                                  SHIFT_7_TO_5)
    assert goal.exits == OVERLAP_7[::3] and len(goal.exits) == 4  # 11 co-detections
    # Whole but farther from its target than the point is: no.
    assert of(sight(h, 2.5, (60.0, 50.0), whole("5", 2.5, (10.0, 60.0))), Goal) == []
    out = sight(h, 3.0, (60.0, 50.0), whole("5", 3.0, (20.0, 20.0)))
    [goal] = of(out, Goal)
    assert (goal.cam, goal.exits) == ("5", ())  # edge 5 -> 4 has no homography
    assert statuses(out) == [("handover", "5", 1)]
    # Off (the default): the aim instead (or nothing), no crossing.
    h, out = aimed_start(aim_through_overlap=False, handover_exits=False)
    assert of(out, Goal)[0].exits == () and of(out, Goal)[0].next_cam == ""


def test_onto_the_last_step_the_overlap_hands_over_even_when_not_ahead():
    """Target (5, 5) in camera 5, 7 px from the edge's point (0, 0) there: "at least as
    close to the target as the point is" would only hold within 7 px of the target, where
    the robot arrives at cruise speed on its way to the point. Onto the last step, with the
    target within target_by_point_px (20) of the point, a whole sighting by camera 5
    while the robot is in the overlap hands over (aiming off)."""
    h = make(early_handover_px=40)
    h.send(K.graph_update(), GraphUpdate(aimed_graph()))
    see(h, 1.0, c7=(50.0, 50.0))
    h.send(K.traverse(R), Goal(R, "5", 5.0, 5.0, goal_id="g1", stamp_ns=int(S)))
    ack(h, 1.0)
    [goal] = of(h.outputs, Goal)
    assert (goal.cam, goal.through) == ("7", True)
    # In the overlap, but camera 5 sees the robot cut by its border: no.
    assert of(sight(h, 2.0, (70.0, 50.0), whole("5", 2.0, (4.0, 30.0))), Goal) == []
    # Outside the overlap (25 px from the nearest co-detection), within 40 px: no.
    assert of(sight(h, 2.5, (80.0, 75.0), whole("5", 2.5, (20.0, 20.0))), Goal) == []
    # In the overlap and whole, 21 px from the target (farther than the point): hand over.
    out = sight(h, 3.0, (70.0, 50.0), whole("5", 3.0, (20.0, 20.0)))
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v, goal.through) == ("5", 5.0, 5.0, False)
    assert statuses(out) == [("handover", "5", 1)]


def test_in_the_overlap_near_the_point_the_next_camera_takes_over_ahead_or_not():
    """Target (40, 40) in camera 5, 57 px from the edge's point. Within early_handover_px
    (40) of the point in camera 7, a whole sighting by camera 5 while the robot is in the
    overlap hands over even though camera 5 sees it farther from the target (85 px) than
    the point is: its own field takes the robot on from there, and the robot cuts the
    corner the point would make instead of driving to it and turning (early_in_overlap)."""
    h = make(early_handover_px=40, early_in_overlap=True)
    h.send(K.graph_update(), GraphUpdate(aimed_graph()))
    see(h, 1.0, c7=(50.0, 50.0))
    h.send(K.traverse(R), Goal(R, "5", 40.0, 40.0, goal_id="g1", stamp_ns=int(S)))
    ack(h, 1.0)
    # (Each camera 7 detection is judged with camera 5's latest sighting, sent after it.)
    # Within 40 px of the point and in the overlap, but cut by camera 5's border: no.
    assert of(sight(h, 1.5, (70.0, 50.0), whole("5", 1.5, (4.0, 100.0))), Goal) == []
    # Within 40 px, whole, but outside the overlap (25 px from every co-detection): no.
    assert of(sight(h, 1.7, (80.0, 75.0), whole("5", 1.7, (100.0, 100.0))), Goal) == []
    # In the overlap but 60 px from the point in 7 (beyond 40): no.
    assert of(sight(h, 1.9, (40.0, 50.0), whole("5", 1.9, (100.0, 100.0))), Goal) == []
    out = sight(h, 2.0, (70.0, 50.0), whole("5", 2.0, (100.0, 100.0)))
    [goal] = of(out, Goal)
    assert (goal.cam, goal.u, goal.v) == ("5", 40.0, 40.0)
    assert statuses(out) == [("handover", "5", 1)]


def test_without_early_in_overlap_a_target_away_from_the_point_needs_the_robot_ahead():
    """The same without early_in_overlap (the default): a whole sighting in the overlap is
    not enough (camera 5 might see the robot through a doorway there, with its own way
    round to the target); camera 5 must see it ahead of the point."""
    h = make(early_handover_px=40)
    h.send(K.graph_update(), GraphUpdate(aimed_graph()))
    see(h, 1.0, c7=(50.0, 50.0))
    h.send(K.traverse(R), Goal(R, "5", 40.0, 40.0, goal_id="g1", stamp_ns=int(S)))
    ack(h, 1.0)
    # Whole and in the overlap, 85 px from the target in 5 (the point: 57 px): no.
    assert of(sight(h, 2.0, (70.0, 50.0), whole("5", 2.0, (100.0, 100.0))), Goal) == []
    out = sight(h, 3.0, (70.0, 50.0), whole("5", 3.0, (20.0, 20.0)))  # 28 px: ahead
    assert [g.cam for g in of(out, Goal)] == ["5"]


def test_onto_the_last_step_a_target_within_target_by_point_px_hands_over_in_the_overlap():
    """The target (40, 40) lies 57 px from the edge's point in camera 5. Within
    target_by_point_px (60) of it, onto the last step, a whole sighting in the overlap
    hands over though camera 5 sees the robot farther from the target (85 px) than the
    point is; at 0 (off) only a sighting ahead of the point does, as above."""
    for by_point, handed_over in ((60.0, True), (0.0, False)):
        h = make(early_handover_px=40, target_by_point_px=by_point)
        h.send(K.graph_update(), GraphUpdate(aimed_graph()))
        see(h, 1.0, c7=(50.0, 50.0))
        h.send(K.traverse(R), Goal(R, "5", 40.0, 40.0, goal_id="g1", stamp_ns=int(S)))
        ack(h, 1.0)
        out = sight(h, 2.0, (70.0, 50.0), whole("5", 2.0, (100.0, 100.0)))
        assert [g.cam for g in of(out, Goal)] == (["5"] if handed_over else [])
