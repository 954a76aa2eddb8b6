"""The in-camera controller operator on synthetic masks, without a simulator or network."""

import dataclasses
import math

import numpy as np
import pytest

from operators.controller import Controller, ControllerOperatorSettings, Target
from relay import config
from relay.control import HeadingController
from relay.drivable import save_mask
from relay.fakebus import OperatorHarness
from relay.field import make_field
from relay.keys import Keys
from relay.messages import (
    CameraGraph,
    CmdVel,
    Detection,
    Goal,
    GraphUpdate,
    HandoverEdge,
    Plan,
    PlanStep,
    Status,
)

K = Keys()
ROBOT = "tb2"
W, H = 160, 120
S = 1_000_000_000  # ns per s


def open_mask() -> np.ndarray:
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :4] = 0  # a wall on the left edge
    mask[40:80, 100:120] = 0  # a block in the middle right
    return mask


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def mask_dir(tmp_path):
    for cam in ("7", "8"):
        save_mask(tmp_path / f"{cam}.png", open_mask(), {"cam": cam, "prompt": [80, 20],
                                                          "backend": "test"})
    return tmp_path


def make(mask_dir, cams=("7", "8"), clock=None, **kw):
    settings = config.load(ControllerOperatorSettings, robot=ROBOT, cam=cams,
                           mask_dir=str(mask_dir), **kw)
    return OperatorHarness(Controller(settings, clock=clock or Clock()))


def det(cam, stamp_s, center=None, heading=0.0, seq=0):
    if center is None:
        return Detection(cam=cam, seq=seq, stamp_ns=int(stamp_s * S), seen=False)
    u, v = center
    return Detection(cam=cam, seq=seq, stamp_ns=int(stamp_s * S), seen=True,
                     bbox=(u - 5, v - 5, u + 5, v + 5), center=center, heading=heading,
                     score=0.9, width=W, height=H)


def of(out, cls):
    return [m for _, m in out if isinstance(m, cls)]


def goal(cam, u, v, gid="g1"):
    return Goal(robot=ROBOT, cam=cam, u=u, v=v, goal_id=gid, stamp_ns=5)


def test_goal_publishes_driving(mask_dir):
    h = make(mask_dir)
    out = h.send(K.goal(ROBOT), goal("7", 60, 100))
    assert [(k, m.state, m.cam, m.goal_id) for k, m in out] == \
        [(K.status(ROBOT), "driving", "7", "g1")]


def test_heading_is_predicted_from_the_commanded_turn_and_corrected_by_detections(mask_dir):
    """A detector stuck at heading 0 while the controller commands a turn: the heading it
    steers by moves with the commanded turn rate, pulled back by heading_gain of the
    difference; after a gap of more than 1 s the detection is taken as it is."""
    h = make(mask_dir, heading_gain=0.4)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    [(_, first)] = h.send(K.detection("7"), det("7", 1.0, (40.0, 20.0), heading=0.0))
    assert h.operator.target.heading_est == 0.0 and first.w != 0.0
    h.send(K.detection("7"), det("7", 1.1, (40.0, 20.0), heading=0.0))
    predicted = -1 * first.w * 0.1  # image_yaw_sign -1: w > 0 turns the image heading down
    assert h.operator.target.heading_est == pytest.approx(0.6 * predicted)
    h.send(K.detection("7"), det("7", 2.5, (40.0, 20.0), heading=0.3))
    assert h.operator.target.heading_est == pytest.approx(0.3)
    # Missed frames: the robot coasts on the last command for coast_s, then is stopped
    # (w = 0), so nothing more is predicted; the estimate moves 0.4 of the way to 0.5.
    for k in range(1, 6):
        h.send(K.detection("7"), det("7", 2.5 + 0.1 * k))
    assert h.operator.target.sent_w == 0.0
    h.send(K.detection("7"), det("7", 3.1, (40.0, 20.0), heading=0.5))
    assert h.operator.target.heading_est == pytest.approx(0.3 + 0.4 * 0.2)
    with pytest.raises(config.ConfigError, match="heading_gain"):
        make(mask_dir, heading_gain=0.0)


def test_a_goal_is_answered_at_once_from_the_detection_that_came_before_it(mask_dir):
    """A handover: the next camera's detection reaches the controller just before the
    planner's goal for that camera. The goal is acted on with it, without waiting a frame;
    a detection older than half a second is not used."""
    h = make(mask_dir)
    h.send(K.detection("8"), det("8", 2.0, (40.0, 20.0)))
    out = h.send(K.goal(ROBOT), Goal(robot=ROBOT, cam="8", u=40, v=100, goal_id="g1#0.1",
                                     stamp_ns=2 * S, through=True))
    assert [m.state for m in of(out, Status)] == ["driving"]
    [cmd] = of(out, CmdVel)
    assert cmd.cam == "8" and cmd.stamp_ns == 2 * S
    stale = make(mask_dir)
    stale.send(K.detection("8"), det("8", 1.0, (40.0, 20.0)))
    late = stale.send(K.goal(ROBOT), Goal(robot=ROBOT, cam="8", u=40, v=100, goal_id="g1",
                                          stamp_ns=2 * S))
    assert of(late, CmdVel) == []


def test_seen_detection_gives_pd_command_with_detection_stamp(mask_dir):
    h = make(mask_dir, heading_gain=1.0)  # the detected heading as it is (no filter)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    # Robot at (40, 20) facing +u; the goal is straight down the image (v+), so the desired
    # heading is +pi/2, the error +pi/2 and w = image_yaw_sign * PD(e) < 0 for a camera
    # looking down (see relay/control.py).
    out = h.send(K.detection("7"), det("7", 1.0, (40.0, 20.0), heading=0.0, seq=3))
    [(key, cmd)] = out
    assert key == K.cmd_vel(ROBOT)
    assert isinstance(cmd, CmdVel) and cmd.robot == ROBOT and cmd.cam == "7"
    assert cmd.stamp_ns == 1 * S
    reference = HeadingController(h.operator.settings.controller_settings())
    fld = make_field("geodesic", open_mask(), (40, 100), h.operator.settings.field_settings())
    ref = reference.step((40.0, 20.0), 0.0, 1 * S, fld)
    assert cmd.w == pytest.approx(ref.w) and cmd.v == pytest.approx(ref.v)
    assert cmd.w < 0
    # Now facing the goal: the D term (error rate by stamps) is the reference's too.
    [(_, cmd2)] = h.send(K.detection("7"), det("7", 1.1, (40.0, 22.0), heading=math.pi / 2))
    ref2 = reference.step((40.0, 22.0), math.pi / 2, int(1.1 * S), fld)
    assert cmd2.w == pytest.approx(ref2.w) and cmd2.v == pytest.approx(ref2.v)
    assert cmd2.v > 0 and cmd2.seq > cmd.seq and cmd2.stamp_ns == int(1.1 * S)


def test_a_through_goal_keeps_cruise_speed_near_the_waypoint(mask_dir):
    plain, through = make(mask_dir), make(mask_dir)
    plain.send(K.goal(ROBOT), goal("7", 40, 100))
    through.send(K.goal(ROBOT), Goal(robot=ROBOT, cam="7", u=40, v=100, goal_id="g1#1.0",
                                     stamp_ns=5, through=True))
    # 5 px before the goal; 35 px wide: 0.35 m is 35 px, so 2.5 px to brake in
    near = dataclasses.replace(det("7", 1.0, (40.0, 95.0), heading=math.pi / 2),
                               bbox=(22.5, 80.0, 57.5, 110.0))
    [(_, slow)] = plain.send(K.detection("7"), near)
    [(_, fast)] = through.send(K.detection("7"), near)
    assert fast.v == pytest.approx(through.operator.settings.linear_speed, rel=0.01)
    assert slow.v < 0.5 * fast.v


def test_potential_field_option(mask_dir):
    h = make(mask_dir, field="potential")
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    [(_, cmd)] = h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0), heading=0.0))
    assert cmd.w < 0
    assert type(h.operator.target.field).__name__ == "PotentialField"


def test_reached_publishes_succeeded_zero_command_then_nothing(mask_dir):
    h = make(mask_dir)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    h.send(K.detection("7"), det("7", 1.0, (40.0, 60.0), heading=math.pi / 2))
    out = h.send(K.detection("7"), det("7", 2.0, (41.0, 98.0), heading=math.pi / 2))
    [cmd] = of(out, CmdVel)
    assert (cmd.v, cmd.w, cmd.stamp_ns) == (0.0, 0.0, 2 * S)
    [st] = of(out, Status)
    assert st.state == "succeeded" and st.goal_id == "g1"
    assert h.send(K.detection("7"), det("7", 2.1, (50.0, 90.0))) == []
    assert h.tick() == []


def test_lost_by_stamps_stops_and_fails(mask_dir):
    h = make(mask_dir, lost_timeout_s=1.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0), heading=math.pi / 2))
    # Every missed frame is answered with a stop (the last command is 0.5 s old: no coasting).
    for stamp in (1.5, 2.0):  # 2.0: exactly the timeout, not lost yet
        out = h.send(K.detection("7"), det("7", stamp))
        assert [(m.v, m.w, m.stamp_ns) for m in of(out, CmdVel)] == [(0.0, 0.0, int(stamp * S))]
        assert of(out, Status) == []
    out = h.send(K.detection("7"), det("7", 2.1))
    [cmd] = of(out, CmdVel)
    assert (cmd.v, cmd.w, cmd.stamp_ns) == (0.0, 0.0, int(2.1 * S))
    [st] = of(out, Status)
    assert (st.state, st.detail, st.cam) == ("failed", "lost", "7")
    assert h.send(K.detection("7"), det("7", 2.2, (40.0, 40.0))) == []  # no more commands


def test_lost_without_any_seen_detection_counts_from_first_stamp(mask_dir):
    h = make(mask_dir, lost_timeout_s=0.5)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    assert [(m.v, m.w) for m in of(h.send(K.detection("7"), det("7", 10.0)), CmdVel)] == \
        [(0.0, 0.0)]  # answered, never driven yet: a stop
    out = h.send(K.detection("7"), det("7", 10.6))
    assert [m.detail for m in of(out, Status)] == ["lost"]


def test_a_missed_frame_repeats_the_last_command_then_stops(mask_dir):
    h = make(mask_dir, coast_s=0.3, lost_timeout_s=1.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    [(_, drive)] = h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0), heading=math.pi / 2))
    assert drive.v > 0
    for stamp, expected in ((1.1, (drive.v, drive.w)), (1.3, (drive.v, drive.w)),
                            (1.4, (0.0, 0.0))):
        [(_, cmd)] = h.send(K.detection("7"), det("7", stamp))
        assert ((cmd.v, cmd.w), cmd.stamp_ns, cmd.cam) == (expected, int(stamp * S), "7")
        assert cmd.seq > drive.seq
    # Seen again: steering resumes and the coasting window restarts from the new command.
    [(_, again)] = h.send(K.detection("7"), det("7", 1.5, (40.0, 32.0), heading=math.pi / 2))
    [(_, coast)] = h.send(K.detection("7"), det("7", 1.6))
    assert again.v > 0 and (coast.v, coast.w) == (again.v, again.w)


def test_commands_that_do_not_move_the_detection_end_as_stuck(mask_dir):
    h = make(mask_dir, stall_s=2.0, stall_px=5.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    for k in range(20):  # a false detection: it never moves, whatever is commanded
        out = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 30.0),
                                            heading=math.remainder(k * 0.7, 2 * math.pi)))
        assert of(out, Status) == []
    out = h.send(K.detection("7"), det("7", 3.1, (40.0, 30.0), heading=0.3))
    [st] = of(out, Status)
    assert st.state == "failed" and st.detail.startswith("stuck") and st.cam == "7"
    assert [(c.v, c.w) for c in of(out, CmdVel)] == [(0.0, 0.0)]


def test_steady_progress_is_never_stuck(mask_dir):
    h = make(mask_dir, stall_s=1.0, stall_px=5.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    for k in range(40):  # 2 px per 0.1 s towards the goal: 5 px every 0.25 s
        out = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 20.0 + 2 * k),
                                            heading=math.pi / 2))
        assert [m.state for m in of(out, Status)] in ([], ["succeeded"])
        assert "stuck" not in [m.detail[:5] for m in of(out, Status)]


def test_lost_by_wall_clock_when_detections_stop(mask_dir):
    clock = Clock()
    h = make(mask_dir, clock=clock, wall_timeout_s=2.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0), heading=math.pi / 2))
    clock.now += 1.5
    assert h.tick() == []
    clock.now += 1.0
    out = h.tick()
    [cmd] = of(out, CmdVel)
    assert (cmd.v, cmd.w, cmd.stamp_ns) == (0.0, 0.0, 1 * S)
    assert [(m.state, m.detail) for m in of(out, Status)] == [("failed", "lost")]
    assert h.tick() == []


def test_goal_on_obstacle_or_outside_fails_clearly(mask_dir):
    h = make(mask_dir)
    [(_, st)] = h.send(K.goal(ROBOT), goal("7", 110, 60))
    assert st.state == "failed" and "obstacle" in st.detail and st.cam == "7"
    [(_, st)] = h.send(K.goal(ROBOT), goal("7", 500, 60))
    assert st.state == "failed" and "outside" in st.detail
    assert h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0))) == []


def test_other_cameras_and_goals_are_ignored(mask_dir):
    h = make(mask_dir)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    # Camera 8 is controlled but not in control; camera 9 is not controlled at all.
    assert h.send(K.detection("8"), det("8", 1.0, (40.0, 30.0))) == []
    assert h.send(K.detection("9"), det("9", 1.0, (40.0, 30.0))) == []
    assert h.send(K.detection("8"), det("8", 5.0)) == []  # no lost from another camera
    assert len(of(h.send(K.detection("7"), det("7", 1.2, (40.0, 30.0))), CmdVel)) == 1
    # A goal for another robot is not heard; a goal for a camera of another controller
    # hands the robot over to it: silence here.
    assert h.send(K.goal("other"), goal("7", 40, 100)) == []
    [(key, stop)] = h.send(K.goal(ROBOT), goal("9", 40, 100))
    assert key == K.cmd_vel(ROBOT) and (stop.v, stop.w, stop.stamp_ns) == (0.0, 0.0, 1.2 * S)
    assert h.send(K.detection("7"), det("7", 1.3, (40.0, 30.0))) == []


def test_new_failing_goal_while_driving_stops_the_robot(mask_dir):
    h = make(mask_dir)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0)))
    out = h.send(K.goal(ROBOT), goal("7", 110, 60, gid="g2"))
    assert [(c.v, c.w) for c in of(out, CmdVel)] == [(0.0, 0.0)]
    assert [(m.state, m.goal_id) for m in of(out, Status)] == [("failed", "g2")]
    assert h.send(K.detection("7"), det("7", 1.1, (40.0, 30.0))) == []


def test_missing_mask_for_one_camera_fails_that_camera_only(tmp_path):
    save_mask(tmp_path / "7.png", open_mask(), {"cam": "7", "prompt": [80, 20],
                                                "backend": "test"})
    (tmp_path / "8.png").write_bytes(b"not a png")
    h = make(tmp_path, cams=("7", "8", "9"))
    for cam, text in (("8", "corrupt"), ("9", "does not exist")):
        [(_, st)] = h.send(K.goal(ROBOT), goal(cam, 40, 100))
        assert st.state == "failed" and st.cam == cam
        assert f"camera {cam} has no drivable mask" in st.detail and text in st.detail
    [(_, st)] = h.send(K.goal(ROBOT), goal("7", 40, 100))
    assert st.state == "driving"
    assert len(of(h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0))), CmdVel)) == 1


def test_missing_mask_dir_is_not_an_error_and_masks_load_later(tmp_path):
    h = make(tmp_path / "nowhere", cams=("7",))
    assert h.ctx.subscriptions
    [(_, st)] = h.send(K.goal(ROBOT), goal("7", 40, 100))
    assert st.state == "failed" and "does not exist" in st.detail
    save_mask(tmp_path / "nowhere" / "7.png", open_mask(), {"cam": "7"})
    [(_, st)] = h.send(K.goal(ROBOT), goal("7", 40, 100))
    assert st.state == "driving"


def test_default_settings_build():
    settings = config.load(ControllerOperatorSettings)
    assert settings.field == "geodesic" and settings.cam == ()
    h = OperatorHarness(Controller(settings))
    assert h.ctx.subscriptions
    with pytest.raises(config.ConfigError, match="field"):
        config.load(ControllerOperatorSettings, field="magic")
    with pytest.raises(config.ConfigError, match="lost_timeout_s"):
        config.load(ControllerOperatorSettings, lost_timeout_s=0.0)
    with pytest.raises(config.ConfigError, match="goal_radius_px"):
        config.load(ControllerOperatorSettings, goal_radius_px=-1.0)
    # The turn-on-the-spot threshold reaches the heading controller, checked there.
    ctl = config.load(ControllerOperatorSettings, turn_in_place_rad=1.5).controller_settings()
    assert ctl.turn_in_place_rad == 1.5
    with pytest.raises(config.ConfigError, match="turn_in_place_rad"):
        config.load(ControllerOperatorSettings, turn_in_place_rad=4.0)
    # So does the look-ahead along the field's path.
    assert config.load(ControllerOperatorSettings,
                       pursuit_m=0.2).controller_settings().pursuit_m == 0.2
    with pytest.raises(config.ConfigError, match="pursuit_m"):
        config.load(ControllerOperatorSettings, pursuit_m=-1.0)


def plan(*steps):
    return Plan(robot=ROBOT, goal_id="p1", stamp_ns=7, steps=tuple(
        PlanStep(cam, u, v, nxt) for cam, u, v, nxt in steps))


def test_plan_first_step_of_ours_then_handover(mask_dir):
    h = make(mask_dir, cams=("7",))
    out = h.send(K.plan(ROBOT), plan(("7", 40, 100, "5"), ("5", 10, 10, None)))
    [st] = of(out, Status)
    assert (st.state, st.step, st.steps, st.goal_id) == ("driving", 0, 2, "p1")
    out = h.send(K.detection("7"), det("7", 1.0, (40.0, 99.0)))
    [st] = of(out, Status)
    assert st.state == "handover" and "5 takes over" in st.detail
    assert [c.v for c in of(out, CmdVel)] == [0.0]


def test_plan_later_step_is_armed_until_its_camera_sees_the_robot(mask_dir):
    h = make(mask_dir, cams=("7",), lost_timeout_s=0.5)
    assert h.send(K.plan(ROBOT), plan(("5", 10, 10, "7"), ("7", 40, 100, None))) == []
    assert h.send(K.detection("7"), det("7", 1.0)) == []
    assert h.send(K.detection("7"), det("7", 9.0)) == []  # not lost: not in control yet
    assert h.tick() == []
    out = h.send(K.detection("7"), det("7", 9.1, (40.0, 30.0), heading=math.pi / 2))
    assert [(m.state, m.step) for m in of(out, Status)] == [("driving", 1)]
    assert len(of(out, CmdVel)) == 1
    out = h.send(K.detection("7"), det("7", 9.2, (40.0, 98.0)))
    assert [m.state for m in of(out, Status)] == ["succeeded"]


def test_plan_with_both_cameras_ours_moves_on(mask_dir):
    h = make(mask_dir)
    h.send(K.plan(ROBOT), plan(("7", 40, 100, "8"), ("8", 60, 20, None)))
    out = h.send(K.detection("7"), det("7", 1.0, (40.0, 99.0)))
    assert [(m.state, m.cam, m.step) for m in of(out, Status)] == [("driving", "8", 1)]
    assert h.send(K.detection("7"), det("7", 1.1, (40.0, 30.0))) == []
    assert len(of(h.send(K.detection("8"), det("8", 1.1, (40.0, 60.0))), CmdVel)) == 1


def test_heading_from_motion_when_detector_has_none(mask_dir):
    h = make(mask_dir, pursuit_m=0.0)  # compared with the plain heading law below
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    [(_, first)] = h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0), heading=None))
    assert (first.v, first.w) == (0.0, 0.0)  # cannot steer yet, never driven: a stop
    [(_, cmd)] = h.send(K.detection("7"), det("7", 1.1, (40.0, 33.0), heading=None))
    ref = HeadingController(h.operator.settings.controller_settings()).step(
        (40.0, 33.0), math.pi / 2, int(1.1 * S),
        make_field("geodesic", open_mask(), (40, 100), h.operator.settings.field_settings()))
    assert cmd.w == pytest.approx(ref.w)  # heading = direction of motion (down the image)


def test_a_camera_taking_over_a_driving_robot_steers_by_the_motion_it_saw(mask_dir):
    """Camera 7 saw the robot drive down its image (+v, 2 px a frame) for 0.7 s before it
    was given the robot (as at a handover), and its estimator says all along that the
    robot faces up, 180 deg off (a front/back confusion at the edge of its view). The
    controller steers by the motion it saw and drives on; had the robot stood there, that
    estimate is all it has, and it turns on the spot."""
    for drove in (True, False):
        h = make(mask_dir, pursuit_m=0.0)
        for k in range(8):  # not in control yet: nothing to answer
            center = (40.0, 20.0 + (2.0 * k if drove else 0.0))
            h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, center, -math.pi / 2))
        h.send(K.goal(ROBOT), goal("7", 40, 110))
        center = (40.0, 36.0 if drove else 20.0)
        [(_, cmd)] = h.send(K.detection("7"), det("7", 1.8, center, -math.pi / 2))
        if drove:
            assert cmd.v > 0 and abs(cmd.w) < 0.2  # on course: straight down
            # the goal's first command (from the latest detection) and this one
            assert h.operator.heading_overrides == 2
        else:
            assert cmd.v == 0 and abs(cmd.w) == pytest.approx(1.5)  # turns on the spot
    # A track that jitters in place or circles is no motion to inherit.
    h = make(mask_dir, pursuit_m=0.0)
    for k, dv in enumerate((0, 3, 0, 3, 0, 3, 0, 3)):
        h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0 + dv, 20.0 + dv), -math.pi / 2))
    h.send(K.goal(ROBOT), goal("7", 40, 110))
    [(_, cmd)] = h.send(K.detection("7"), det("7", 1.8, (40.0, 20.0), -math.pi / 2))
    assert cmd.v == 0


def test_a_heading_carried_over_a_handover_outvotes_flipped_first_estimates(mask_dir):
    """The planner hands the robot to camera 7 with its heading there (Goal.heading: down
    the image, pi/2, mapped from the camera that handed over). Camera 7's first estimates
    say it faces up (-pi/2): outliers against that heading, so the robot drives on towards
    the target below it, until heading_relock_frames (3 here) of them agree; also when
    the detection the goal answers at once is older than the goal (the planner stamps it
    with another camera's newer detection). Without the heading the first estimate is all
    there is: the robot turns on the spot."""
    for carried, first, forward in ((math.pi / 2, 1.0, [True, True, False]),
                                    (math.pi / 2, 0.98, [True, True, False]),
                                    (None, 1.0, [False])):
        h = make(mask_dir, pursuit_m=0.0, heading_relock_frames=3)
        h.send(K.detection("7"), det("7", first, (40.0, 20.0), -math.pi / 2))
        out = h.send(K.goal(ROBOT), Goal(robot=ROBOT, cam="7", u=40, v=110, goal_id="g1",
                                         stamp_ns=int(1.0 * S), heading=carried))
        cmds = of(out, CmdVel)
        for k in range(1, len(forward)):
            cmds += of(h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 20.0 + k),
                                                    -math.pi / 2)), CmdVel)
        assert [c.v > 0 for c in cmds] == forward


def test_heading_from_motion_overrides_a_detector_that_disagrees(mask_dir):
    """Driving straight down the image (+v) while the detector says it faces up (-v, a
    front/back confusion): after the motion window, the controller steers by the motion."""
    h = make(mask_dir, motion_window_s=0.5, motion_min_px=3.0, motion_override_deg=45.0,
             heading_gain=1.0, pursuit_m=0.0)  # compared with the plain heading law
    h.send(K.goal(ROBOT), goal("7", 40, 110))
    ref = HeadingController(h.operator.settings.controller_settings())
    fld = make_field("geodesic", open_mask(), (40, 110), h.operator.settings.field_settings())
    cmds = []
    for k in range(10):  # the robot really moves +v 2 px per frame
        truth_heading = math.pi / 2
        flipped = -math.pi / 2 if k >= 6 else truth_heading  # confused from frame 6 on
        center = (40.0, 20.0 + 2 * k)
        [(_, cmd)] = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, center, flipped))
        cmds.append(cmd)
        expected = ref.step(center, truth_heading, int((1.0 + 0.1 * k) * S), fld)
        assert cmd.w == pytest.approx(expected.w), k  # steered by the true direction
    assert all(c.v > 0 for c in cmds) and h.operator.heading_overrides == 4
    # Off (and the outlier gate off): the confused heading is used as it is (turn on the
    # spot).
    h2 = make(mask_dir, motion_window_s=0.0, heading_gate_deg=0.0)
    h2.send(K.goal(ROBOT), goal("7", 40, 110))
    for k in range(7):
        [(_, last)] = h2.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 20.0 + 2 * k),
                                                    -math.pi / 2 if k >= 6 else math.pi / 2))
    assert last.v == 0.0 and h2.operator.heading_overrides == 0


def test_a_heading_far_from_the_prediction_is_an_outlier_until_it_persists(mask_dir):
    """Driving straight at the goal, the detector flips (a front/back confusion of a far
    robot) for four frames: the gate keeps the predicted heading and the robot drives on.
    Flipped for heading_relock_frames in a row, the flip is taken as the heading: the
    prediction was the wrong one."""
    h = make(mask_dir, motion_window_s=0.0, heading_gate_deg=60.0, heading_relock_frames=5)
    h.send(K.goal(ROBOT), goal("7", 40, 110))
    cmds = []
    for k in range(10):
        seen = -math.pi / 2 if k in (3, 4, 5, 6) else math.pi / 2  # the robot faces +v
        [(_, cmd)] = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 20.0 + 2 * k),
                                                    seen))
        cmds.append(cmd)
    assert all(c.v > 0 for c in cmds)
    assert h.operator.heading_outliers == 4 and h.operator.heading_relocks == 0
    assert h.operator.target.heading_est == pytest.approx(math.pi / 2, abs=0.05)
    # A heading 90 deg off for five frames in a row: taken on the fifth.
    for k in range(10, 15):
        h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 40.0), 0.0))
    assert h.operator.heading_relocks == 1 and h.operator.target.heading_est == 0.0
    # Outliers that disagree with each other do not re-lock: each starts a new count.
    h3 = make(mask_dir, motion_window_s=0.0, heading_relock_frames=3)
    h3.send(K.goal(ROBOT), goal("7", 40, 110))
    h3.send(K.detection("7"), det("7", 1.0, (40.0, 20.0), math.pi / 2))
    for k, wild in enumerate((-math.pi / 2, 0.0, -math.pi / 2, 0.0), start=1):
        h3.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 20.0), wild))
    assert h3.operator.heading_relocks == 0 and h3.operator.heading_outliers == 4
    for bad in ({"heading_gate_deg": -1.0}, {"heading_gate_deg": 200.0},
                {"heading_relock_frames": 0}):
        with pytest.raises(config.ConfigError, match=next(iter(bad))):
            make(mask_dir, **bad)


def test_stale_detection_is_ignored(mask_dir):
    h = make(mask_dir)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    assert h.send(K.detection("7"), det("7", 2.0, (40.0, 30.0)))
    assert h.send(K.detection("7"), det("7", 1.0, (40.0, 30.0))) == []


def test_repeated_cam_flags_merge():
    argv = ["--robot", "tb2", "--cam", "7", "--cam=8", "--cam", "9", "10", "--mask-dir", "m"]
    assert config.merge_repeated_flag(argv, "--cam") == \
        ["--robot", "tb2", "--mask-dir", "m", "--cam", "7", "8", "9", "10"]
    assert config.merge_repeated_flag(["--robot", "x"], "--cam") == ["--robot", "x"]


def test_mask_margin_keeps_the_centre_off_the_boundary_but_not_off_the_goal(mask_dir):
    h = make(mask_dir, mask_margin_px=8)
    h.send(K.goal(ROBOT), goal("7", 96, 60))  # 4 px from the block: inside the margin
    free = h.operator.target.field.free
    assert not free[60, 8] and free[60, 20]  # the wall on the left now ends 8 px further in
    assert free[60, 96] and free[60, 92]  # the goal's neighbourhood stays drivable
    assert not free[35, 110] and free[30, 110]  # 5 px above the block: off; 10 px: on
    out = h.send(K.detection("7"), det("7", 1.0, center=(30.0, 60.0), heading=0.0))
    assert of(out, CmdVel)  # the robot drives to it
    with pytest.raises(ValueError, match="mask_margin_px"):
        ControllerOperatorSettings(cam=("7",), mask_margin_px=-1)


def test_plan_and_step_goal_for_the_same_pixel_build_one_field(mask_dir, monkeypatch):
    import operators.controller as controller_module

    built = []

    def counting(kind, mask, goal_uv, *a, **kw):
        built.append(goal_uv)
        return make_field(kind, mask, goal_uv, *a, **kw)

    monkeypatch.setattr(controller_module, "make_field", counting)
    h = make(mask_dir)
    plan = Plan(robot=ROBOT, goal_id="t1", stamp_ns=5,
                steps=(PlanStep("7", 60, 100, "8"), PlanStep("8", 30, 30)))
    h.send(K.plan(ROBOT), plan)
    h.send(K.goal(ROBOT), goal("7", 60, 100, gid="t1#0.0"))
    h.send(K.goal(ROBOT), goal("7", 30, 30, gid="t1#0.1"))
    h.send(K.goal(ROBOT), goal("7", 60, 100, gid="t1#0.2"))
    assert built == [(60, 100), (30, 30)]  # the third goal meets the first pixel again


def test_plans_are_only_announcements_when_not_following_them(mask_dir):
    h = make(mask_dir, follow_plans=False)
    plan = Plan(robot=ROBOT, goal_id="t1", stamp_ns=5, steps=(PlanStep("7", 60, 100),))
    assert h.send(K.plan(ROBOT), plan) == []
    assert h.send(K.detection("7"), det("7", 1.0, (40, 20))) == []  # no target, no command


def test_handover_within_a_traversal_sends_no_zero_but_a_stop_goal_does(mask_dir):
    h = make(mask_dir, cams=("7",))
    h.send(K.goal(ROBOT), goal("7", 40, 100, gid="t1#0.0"))
    assert of(h.send(K.detection("7"), det("7", 1.0, (40, 20))), CmdVel)  # driving
    # The planner hands over to camera 8 (another controller): no braking zero from here.
    assert h.send(K.goal(ROBOT), goal("8", 30, 30, gid="t1#0.1")) == []
    assert h.send(K.detection("7"), det("7", 1.1, (40, 22))) == []  # and no more commands
    # A new traversal or a stop goal (camera "") while driving brakes the robot.
    h.send(K.goal(ROBOT), goal("7", 40, 100, gid="t2#0.0"))
    h.send(K.detection("7"), det("7", 2.0, (40, 20)))
    zero = of(h.send(K.goal(ROBOT), goal("", 0, 0, gid="t2#stop")), CmdVel)
    assert [(c.v, c.w) for c in zero] == [(0.0, 0.0)]
    # A goal of another traversal for another camera also brakes first.
    h.send(K.goal(ROBOT), goal("7", 40, 100, gid="t3#0.0"))
    h.send(K.detection("7"), det("7", 3.0, (40, 20)))
    zero = of(h.send(K.goal(ROBOT), goal("8", 30, 30, gid="t4#0.0")), CmdVel)
    assert [(c.v, c.w) for c in zero] == [(0.0, 0.0)]


def test_robot_width_from_the_sidecar_keeps_the_centre_off_walls_but_not_doorways(tmp_path):
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :4] = 0
    save_mask(tmp_path / "7.png", mask, {"cam": "7", "prompt": [80, 20], "backend": "test",
                                         "robot_width": [6.0, 0.0]})
    rooms = np.zeros((H, W), np.uint8)
    rooms[10:110, 5:70] = 255
    rooms[10:110, 90:155] = 255
    rooms[55:61, 70:90] = 255  # a 6 px doorway: a 0.5 * 6 + 3 px margin would close it
    save_mask(tmp_path / "8.png", rooms, {"cam": "8", "prompt": [20, 20], "backend": "test",
                                          "robot_width": [6.0, 0.0]})
    h = make(tmp_path, robot_margin_share=0.5, robot_margin_extra_px=3.0)
    op = h.operator
    h.send(K.goal(ROBOT), goal("7", 100, 60))
    planned = op._planning_mask(op.cams["7"], 100.0, 60.0)
    assert planned[60, 8] == 0 and planned[60, 12] == 255  # 6 px margin from the wall
    assert planned[60, 100] == 255  # the goal's surroundings stay
    # Across the doorway: the eroded mask would cut the goal off, so the stored one is used.
    h.send(K.goal(ROBOT), goal("8", 120, 60, "g2"))
    [(_, cmd)] = h.send(K.detection("8"), det("8", 1.0, (30.0, 58.0), heading=0.0))
    assert cmd.v > 0  # a route exists: the robot drives towards the doorway
    assert np.array_equal(op._planning_mask(op.cams["8"], 120.0, 60.0), rooms)
    # Off: the stored mask as it is.
    off = make(tmp_path, robot_margin_share=0.0)
    off.send(K.goal(ROBOT), goal("7", 100, 60))
    assert np.array_equal(off.operator._planning_mask(off.operator.cams["7"], 100.0, 60.0), mask)


def test_hovering_just_outside_the_goal_radius_counts_as_reached(mask_dir):
    h = make(mask_dir, goal_radius_px=2.5, near_goal_px=4.0, near_goal_s=1.0)
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    states = []
    for k in range(15):  # 3.5 px short of the goal, no closer: it cannot steer finer
        out = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (40.0, 96.5),
                                            heading=math.pi / 2))
        states += [m.state for m in of(out, Status)]
        if states:
            break
    assert states == ["succeeded"] and 1.0 < 0.1 * k <= 1.2
    # Still approaching (1 px per 0.1 s): no early stop.
    h2 = make(mask_dir, goal_radius_px=2.5, near_goal_px=4.0, near_goal_s=0.2)
    h2.send(K.goal(ROBOT), goal("7", 40, 100))
    for k, v in enumerate((92.0, 93.0, 94.0, 95.0, 96.0)):
        assert of(h2.send(K.detection("7"), det("7", 1.0 + 0.5 * k, (40.0, v),
                                                 heading=math.pi / 2)), Status) == []


def aimed(cam, u, v, aim, gid="g1#1.0"):
    return Goal(robot=ROBOT, cam=cam, u=u, v=v, goal_id=gid, stamp_ns=5, through=True,
                aim=aim)


def test_an_aimed_waypoint_is_driven_on_towards_the_aim_while_the_way_is_clear(mask_dir):
    """Towards the block (columns 100-119): on along row 60 to 15 px before it. Off the
    image: to 15 px before the border. Into the wall at once, or without aiming: the
    waypoint itself."""
    h = make(mask_dir)
    h.send(K.goal(ROBOT), aimed("7", 40, 60, (150.0, 60.0)))
    t = h.operator.target
    assert 84.0 <= t.u <= 86.0 and t.v == pytest.approx(60.0)
    assert t.through and t.field.goal == (t.u, t.v)
    h.send(K.goal(ROBOT), aimed("7", 40, 80, (40.0, 900.0), gid="g1#2.0"))
    t = h.operator.target
    assert t.u == pytest.approx(40.0) and 103.0 <= t.v <= 105.0  # 119 is the last row
    h.send(K.goal(ROBOT), aimed("7", 40, 80, (40.0, 1e12), gid="g1#2.1"))  # far, same way
    assert h.operator.target.u == pytest.approx(40.0) and 103.0 <= h.operator.target.v <= 105.0
    h.send(K.goal(ROBOT), aimed("7", 12, 60, (-50.0, 60.0), gid="g1#3.0"))
    assert (h.operator.target.u, h.operator.target.v) == (12, 60)  # 9 px from the wall
    off = make(mask_dir, aim_clearance_px=0)
    off.send(K.goal(ROBOT), aimed("7", 40, 60, (150.0, 60.0)))
    assert (off.operator.target.u, off.operator.target.v) == (40, 60)
    # An aim on a goal that is not a waypoint is not one to drive on to.
    h.send(K.goal(ROBOT), dataclasses.replace(aimed("7", 40, 60, (150.0, 60.0), "g2"),
                                              through=False))
    assert (h.operator.target.u, h.operator.target.v) == (40, 60)


def drive_toy_robot(h, stuck_heading: float, radius_px: float = 25.0,
                    px_per_m: float = 100.0, seconds: float = 20.0):
    """A unicycle in image space under the controller, 10 fps, from (40, 20) facing +u
    towards a goal at (40, 100). Within ``radius_px`` of the start the detector's heading is
    stuck at ``stuck_heading`` whatever the robot does (an estimator bad at that place);
    elsewhere it is right. (final state, detail, (u, v)) when the goal ends."""
    h.send(K.goal(ROBOT), goal("7", 40, 100))
    u, v, heading = 40.0, 20.0, 0.0
    for k in range(int(seconds * 10)):
        seen = stuck_heading if math.dist((u, v), (40.0, 20.0)) < radius_px else heading
        out = h.send(K.detection("7"), det("7", 1.0 + 0.1 * k, (u, v), heading=seen))
        ended = [m for m in of(out, Status) if m.state in ("succeeded", "failed")]
        if ended:
            return ended[-1].state, ended[-1].detail, (u, v)
        for c in of(out, CmdVel):
            heading = math.remainder(heading - c.w * 0.1, 2 * math.pi)  # image_yaw_sign -1
            u += px_per_m * c.v * 0.1 * math.cos(heading)
            v += px_per_m * c.v * 0.1 * math.sin(heading)
    return "running", "", (u, v)


@pytest.mark.parametrize("cutoff_px", [25.0, 40.0])
@pytest.mark.parametrize("stuck_heading", [2.5, -2.0, 0.5])
def test_a_forward_probe_frees_a_robot_whose_heading_estimate_is_stuck(mask_dir,
                                                                       stuck_heading,
                                                                       cutoff_px):
    # Without the probe (and without noticing the estimate is stuck) it turns on the spot
    # chasing an estimate that never moves.
    state, detail, (u, v) = drive_toy_robot(
        make(mask_dir, probe_after_s=0.0, stuck_turn_deg=0.0, clearance_cutoff_px=cutoff_px),
        stuck_heading)
    assert state == "failed" and detail.startswith("stuck") and math.dist((u, v), (40, 20)) < 25
    # With it, the robot drives ahead a little, the motion shows where it faces, and it
    # gets out of the bad place and on to the goal. How long that takes depends on which
    # way the probe happens to face (the turns before it, which the field's shape sets):
    # 7.5-21 s here, so the stall check must not cut it short.
    h = make(mask_dir, stuck_turn_deg=0.0, stall_s=30.0, clearance_cutoff_px=cutoff_px)
    state, detail, (u, v) = drive_toy_robot(h, stuck_heading, seconds=30.0)
    assert state == "succeeded", detail
    assert math.dist((u, v), (40, 100)) < 5 and h.operator.heading_overrides > 0


@pytest.mark.parametrize("stuck_heading", [2.5, -2.0, 0.5])
def test_an_estimate_that_does_not_follow_the_commanded_turn_is_steered_past(mask_dir,
                                                                            stuck_heading):
    """The same stuck estimator, no probe: the estimate stays put while the controller
    turns the robot, so the controller steers by the turn it commanded (the prediction)
    until the robot drives and its motion gives the heading."""
    h = make(mask_dir, probe_after_s=0.0)
    state, detail, (u, v) = drive_toy_robot(h, stuck_heading)
    assert state == "succeeded", detail
    assert math.dist((u, v), (40, 100)) < 5


def field_towards(mask_dir, target, **settings):
    """The field a controller of camera 7 with ``settings`` builds for a goal at ``target``."""
    h = make(mask_dir, **settings)
    h.send(K.goal(ROBOT), goal("7", *target))
    return h.operator.target.field


def test_clearance_weight_reaches_the_field_and_is_checked(mask_dir):
    """--clearance-weight-px sets the geodesic field's extra cost near obstacles: 0 gives
    shortest paths (the value at a pixel is its straight distance where the way is free),
    the default a costlier way along the wall; a negative weight is refused."""
    values = {}
    for k in (0.0, 6.0):
        fld = field_towards(mask_dir, (60.0, 10.0), clearance_weight_px=k)
        assert fld.settings.clearance_weight_px == k
        values[k] = fld.value(8.0, 100.0)  # 4 px from the left wall, all the way up
    assert values[0.0] == pytest.approx(math.dist((8.0, 100.0), (60.0, 10.0)), rel=0.03)
    assert values[6.0] > 1.05 * values[0.0]
    with pytest.raises(ValueError, match="clearance_weight_px"):
        ControllerOperatorSettings(robot=ROBOT, clearance_weight_px=-1.0)


def test_clearance_cutoff_reaches_the_field_and_is_checked(mask_dir):
    """--clearance-cutoff-px bounds where the extra cost near obstacles applies: with a
    small cutoff a pixel 4 px from the wall still costs extra, one 20 px away no longer
    does (its value is the straight distance) while a cutoff of 40 px charges it;
    a cutoff of 1 px or less is refused."""
    values = {}
    for cut in (10.0, 40.0):
        fld = field_towards(mask_dir, (60.0, 10.0), clearance_cutoff_px=cut,
                            clearance_weight_px=6.0)
        assert fld.settings.clearance_cutoff_px == cut
        values[cut] = fld.value(24.0, 100.0)  # 20 px from the left wall
    straight = math.dist((24.0, 100.0), (60.0, 10.0))
    assert values[10.0] == pytest.approx(straight, rel=0.03)
    assert values[40.0] > 1.03 * values[10.0]
    with pytest.raises(ValueError, match="clearance_cutoff_px"):
        ControllerOperatorSettings(robot=ROBOT, clearance_cutoff_px=0.5)


def crossing_goal(next_cam, next_target):
    """A handover step in camera 7 into ``next_cam``, whose image continues 7's 100 px to the
    right (u there = u in 7 - 100), with two exits on 7's right: (150, 20) and (150, 100)."""
    return Goal(robot=ROBOT, cam="7", u=120.0, v=20.0, goal_id="g1", stamp_ns=5,
                through=True, next_cam=next_cam, next_target=next_target,
                homography=(1.0, 0.0, -100.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
                exits=((150.0, 20.0), (150.0, 100.0)))


def test_a_crossing_drives_to_the_exit_cheapest_on_through_the_next_camera(mask_dir):
    """The controller of camera 7 costs each exit by camera 8's own field from the exit's
    pixel there (8's mask, loaded as a peer's): the field's goal is the exit from which the
    whole way is shortest, and the field's value elsewhere counts the way on. Without the
    next camera's mask it drives to the step's point."""
    h = make(mask_dir, cams=("7",))
    h.send(K.goal(ROBOT), crossing_goal("8", (50.0, 100.0)))  # (150, 100) in 7
    fld = h.operator.target.field
    assert fld.goal == (150.0, 100.0)
    # From the top exit the way on is 80 px down camera 8's image: its value there.
    assert fld.value(150.0, 20.0) == pytest.approx(80.0, rel=0.1)
    h.send(K.goal(ROBOT), crossing_goal("8", (50.0, 20.0)))  # now the top exit is cheapest
    assert h.operator.target.field.goal == (150.0, 20.0)
    assert "8" in h.operator.peers and "8" not in h.operator.cams
    h.send(K.goal(ROBOT), crossing_goal("9", (50.0, 100.0)))  # no mask for camera 9
    assert h.operator.target.field.goal == (120.0, 20.0)
    assert [m.state for m in of(h.outputs, Status)][-1] == "driving"


def test_a_crossing_leaves_out_exits_by_a_wall(tmp_path):
    """An exit less clear of obstacles than an aim must be (``aim_clearance_px``; where
    none is, half as clear as the clearest) is not driven to, however cheap its way on: the
    co-detection next to a wall is where the learned mask is least to be trusted. With the
    threshold at 0 it is the one chosen."""
    wall = open_mask()
    wall[50:62, 130:] = 0  # an obstacle 3 px above the third exit
    save_mask(tmp_path / "7.png", wall, {"cam": "7", "prompt": [80, 20], "backend": "test"})
    save_mask(tmp_path / "8.png", open_mask(), {"cam": "8", "prompt": [80, 20],
                                               "backend": "test"})
    by_wall = dataclasses.replace(crossing_goal("8", (50.0, 64.0)),
                                  exits=((150.0, 20.0), (150.0, 100.0), (150.0, 64.0)))
    h = make(tmp_path, cams=("7",))
    h.send(K.goal(ROBOT), by_wall)
    assert h.operator.target.field.goal == (150.0, 100.0)  # the cheaper of the clear two
    h = make(tmp_path, cams=("7",), aim_clearance_px=0.0)
    h.send(K.goal(ROBOT), by_wall)
    assert h.operator.target.field.goal == (150.0, 64.0)


def test_progress_on_a_crossing_is_the_fields_value_not_the_nearest_exits_distance(mask_dir):
    """Bound for a far exit past a near one, the robot's straight distance to the nearest
    place it may end at grows for a while; its field value keeps falling, and that is the
    progress the stall check counts. By distance alone it would have failed as stuck."""
    h = make(mask_dir, cams=("7",), stall_s=2.0)
    ctl, t = h.operator, None
    for by_value in (True, False):
        t = ctl.target = Target("7", 0.0, 0.0, "g", field=None)  # type: ignore[arg-type]
        out = []
        for k in range(40):  # 4 s at 10 Hz: distance 50 -> 128 px, value 400 -> 244
            distance, value = 50.0 + 2.0 * k, 400.0 - 4.0 * k
            out = ctl._stalled(t, distance, int((1 + 0.1 * k) * S),
                               value if by_value else None)
            if out:
                break
        assert bool(out) != by_value
    assert of(out, Status)[-1].detail.startswith("stuck")


def test_probe_settings_are_checked():
    with pytest.raises(ValueError, match="probe_speed"):
        ControllerOperatorSettings(robot=ROBOT, probe_speed=0.5)
    with pytest.raises(ValueError, match="offset_radius_px"):
        ControllerOperatorSettings(robot=ROBOT, offset_radius_px=-1.0)
    ControllerOperatorSettings(robot=ROBOT, probe_after_s=0.0, probe_speed=0.0)  # off: fine


def drive_foreshortened_toy(h, cam="7", across=100.0, down=30.0, seconds=30.0):
    """A unicycle on a floor seen 100 px per metre across and 30 px per metre down the
    image (a camera looking along the floor), 15 fps, commands acting at once, speed
    changes limited to 0.6 m/s^2. Drives from (40, 8) to a goal 100 px down the image;
    (state, seconds to the end, (u, v), the fastest it was past the goal in px)."""
    h.send(K.goal(ROBOT), goal(cam, 40, 108))
    x, y, th, speed = 0.4, -0.08, -math.pi / 2, 0.0  # image (40, 8), heading down the image
    dt = 1 / 15
    overshoot = 0.0
    for k in range(int(seconds * 15)):
        u, v = across * x, -down * y  # v = -down * y: the image is mirrored (yaw sign -1)
        heading = math.atan2(-down * math.sin(th), across * math.cos(th))
        d = Detection(cam=cam, seq=k, stamp_ns=int((1.0 + k * dt) * S), seen=True,
                      bbox=(u - 17.5, v - 10, u + 17.5, v + 10), center=(u, v),
                      heading=heading, score=0.9, width=W, height=H)
        out = h.send(K.detection(cam), d)
        ended = [m for m in of(out, Status) if m.state in ("succeeded", "failed")]
        if ended:
            return ended[-1].state, k * dt, (u, v), overshoot
        for c in of(out, CmdVel):
            speed += max(-0.6 * dt, min(0.6 * dt, c.v - speed))
            th += c.w * dt
        x += speed * dt * math.cos(th)
        y += speed * dt * math.sin(th)
        overshoot = max(overshoot, -down * y - 108)
    return "running", seconds, (across * x, -down * y), overshoot


def test_the_controller_learns_the_foreshortening_and_brakes_later_down_the_view(tmp_path):
    """Across the image the robot's 35 px width says 100 px per metre; down it, the floor is
    30 px per metre. Braking on the width's scale creeps the last metre; the controller
    measures the scale while it cruises (image speed over speed), learns the camera's
    foreshortening from it and brakes where the floor says, reaching the goal sooner and
    without overshooting it."""
    for cam in ("7", "8"):
        save_mask(tmp_path / f"{cam}.png", np.full((H, W), 255, np.uint8),
                  {"cam": cam, "prompt": [80, 20], "backend": "test"})
    runs = {}
    for learn in (False, True):
        h = make(tmp_path, linear_speed=0.3, learn_foreshortening=learn)
        runs[learn] = drive_foreshortened_toy(h)
        learnt = h.operator.cams["7"].foreshortening
        if learn:  # k = down / across^2 = 30 / 100^2
            assert np.median(learnt) == pytest.approx(0.003, rel=0.1)
        else:
            assert not learnt
    for learn, (end, _seconds, (u, v), overshoot) in runs.items():
        assert end == "succeeded", learn
        assert math.dist((u, v), (40, 108)) <= 3.0 and overshoot <= 1.0
    assert runs[True][1] < runs[False][1] - 1.0


# --- handover fields built ahead (prepare_handovers) ----------------------------------------
def graph_with(*points, revision=1, cam="7"):
    """A graph with an edge from ``cam`` to another camera at each handover point."""
    others = [f"n{i}" for i in range(len(points))]
    edges = tuple(HandoverEdge(cam, others[i], p, (10.0, 10.0)) for i, p in enumerate(points))
    return CameraGraph(nodes=tuple(dict.fromkeys(("7", "8", cam, *others))), edges=edges,
                       revision=revision)


def count_builds(monkeypatch):
    """A list that grows by one for each field the controller builds."""
    import operators.controller as ctl
    built: list[tuple[float, float]] = []
    real = ctl.make_field

    def counting(kind, mask, goal_px, *args, **kw):
        built.append(tuple(goal_px))
        return real(kind, mask, goal_px, *args, **kw)

    monkeypatch.setattr(ctl, "make_field", counting)
    return built


def test_handover_fields_are_built_ahead_while_idle_and_a_goal_there_builds_none(
        mask_dir, monkeypatch):
    built = count_builds(monkeypatch)
    h = make(mask_dir)
    points = [(60.25, 100.5), (30.0, 20.0)]
    h.send(K.graph_update(), GraphUpdate(graph_with(*points)))
    assert built == []  # nothing built in the update's handler: one per timer tick
    h.tick("prepare_handover_field")
    assert len(built) == 1
    h.tick("prepare_handover_field")
    h.tick("prepare_handover_field")  # nothing left to build
    assert sorted(built) == sorted(points)
    prepared = h.operator.cams["7"].handover_fields[(60.25, 100.5)]
    # The same field an on-demand build makes (same planning mask and goal).
    fresh = make(mask_dir, prepare_handovers=False)
    fresh.send(K.goal(ROBOT), goal("7", 60.25, 100.5))
    at = np.array([[20.0, 20.0], [140.0, 110.0], [70.0, 60.0]])
    np.testing.assert_allclose(prepared.values_at(at),
                               fresh.operator.target.field.values_at(at))
    built.clear()
    out = h.send(K.goal(ROBOT), goal("7", 60.25, 100.5, gid="t#1.0"))
    assert [m.state for m in of(out, Status)] == ["driving"]
    assert built == []
    assert h.operator.target.field is prepared
    # Targets met later do not evict it (it is kept outside the field cache).
    for i in range(h.operator.settings.field_cache + 2):
        h.send(K.goal(ROBOT), goal("7", 20.0 + 5 * i, 110.0, gid=f"g{i}"))
    assert h.operator.cams["7"].handover_fields[(60.25, 100.5)] is prepared


def test_handover_fields_wait_while_a_target_is_driven(mask_dir, monkeypatch):
    h = make(mask_dir)
    h.send(K.goal(ROBOT), goal("7", 60, 100))
    built = count_builds(monkeypatch)
    h.send(K.graph_update(), GraphUpdate(graph_with((30.0, 20.0))))
    h.tick("prepare_handover_field")
    assert built == []
    h.send(K.goal(ROBOT), Goal(robot=ROBOT, cam="", u=0, v=0, goal_id="stop", stamp_ns=6))
    assert h.operator.target is None
    h.tick("prepare_handover_field")
    assert built == [(30.0, 20.0)]


def test_a_new_graph_drops_fields_of_points_it_no_longer_has(mask_dir):
    h = make(mask_dir)
    h.send(K.graph_update(), GraphUpdate(graph_with((30.0, 20.0), (60.0, 100.0))))
    for _ in range(3):
        h.tick("prepare_handover_field")
    state = h.operator.cams["7"]
    assert set(state.handover_fields) == {(30.0, 20.0), (60.0, 100.0)}
    # An older revision arriving late changes nothing.
    h.send(K.graph_update(), GraphUpdate(graph_with((90.0, 20.0), revision=0)))
    assert set(state.handover_fields) == {(30.0, 20.0), (60.0, 100.0)}
    h.send(K.graph_update(), GraphUpdate(graph_with((60.0, 100.0), (90.0, 20.0), revision=2)))
    assert set(state.handover_fields) == {(60.0, 100.0)}
    h.tick("prepare_handover_field")
    assert set(state.handover_fields) == {(60.0, 100.0), (90.0, 20.0)}
    # Points of cameras this controller does not control are not prepared.
    h.send(K.graph_update(), GraphUpdate(graph_with((30.0, 20.0), revision=3, cam="9")))
    h.tick("prepare_handover_field")
    assert state.handover_fields == {}


def test_a_handover_point_on_an_obstacle_is_reported_once_and_its_goal_fails_as_before(
        mask_dir, monkeypatch, caplog):
    built = count_builds(monkeypatch)
    h = make(mask_dir)
    h.send(K.graph_update(), GraphUpdate(graph_with((110.0, 60.0))))  # inside the block
    for _ in range(3):
        h.tick("prepare_handover_field")
    assert len(built) == 1
    assert h.operator.cams["7"].handover_fields == {(110.0, 60.0): None}
    assert sum("no field towards the handover point" in r.message for r in caplog.records) == 1
    out = h.send(K.goal(ROBOT), goal("7", 110.0, 60.0))
    assert [m.state for m in of(out, Status)] == ["failed"]
    assert "bad target in camera 7" in of(out, Status)[0].detail


def test_a_reloaded_mask_prepares_its_handover_fields_again(mask_dir, monkeypatch):
    h = make(mask_dir)
    h.send(K.graph_update(), GraphUpdate(graph_with((30.0, 20.0))))
    h.tick("prepare_handover_field")
    state = h.operator.cams["7"]
    old = state.handover_fields[(30.0, 20.0)]
    assert h.operator._load(state)
    assert state.handover_fields == {}
    h.tick("prepare_handover_field")
    assert state.handover_fields[(30.0, 20.0)] is not old


def test_on_start_builds_every_handover_field_before_the_controller_is_ready(
        mask_dir, monkeypatch):
    """At start (the runner answers on the stats key only after on_start) the controller
    builds the fields of every handover point of the graph it was given, not one per tick:
    a first goal right after start finds them."""
    built = count_builds(monkeypatch)
    h = make(mask_dir)
    points = [(60.25, 100.5), (30.0, 20.0), (140.0, 100.0)]
    h.send(K.graph_update(), GraphUpdate(graph_with(*points)))
    h.operator.on_start()  # no bus in the harness: the graph above is the one it has
    assert sorted(built) == sorted(points)
    assert set(h.operator.cams["7"].handover_fields) == set(points)
    built.clear()
    h.send(K.goal(ROBOT), goal("7", 30.0, 20.0, gid="t#1.0"))
    assert built == []
