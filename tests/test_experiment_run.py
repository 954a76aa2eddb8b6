"""The bus-based experiment runner's bookkeeping, on a fake bus with a scripted planner/sim."""

from __future__ import annotations

import itertools
import json
import math
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from edge.sim_node import resolve_scenario
from relay.detector.collect import save_chunk
from relay.drivable import load_mask, save_mask
from relay.experiment import Destination, Leg, run_protocol
from relay.experiment_run import (
    PLACE_SETTLE_S,
    BusRunner,
    RunError,
    Settings,
    Stack,
    Watch,
    attach,
    build_parser,
    default_cycle,
    graph_complete,
    join_pass_through,
    make_masks,
    next_walk_camera,
    on_learned_floor,
    placement_settle_s,
    placement_settled,
    shared_points,
)
from relay.fakebus import FakeBus
from relay.human_baseline import HumanBaseline
from relay.keys import Keys
from relay.messages import (
    CameraGraph,
    CmdVel,
    Goal,
    HandoverEdge,
    SimCameraTruth,
    SimCollision,
    SimPlace,
    SimTruth,
    Status,
    decode,
    encode,
)

K = Keys()
R = "tb2"


class ScriptedSim:
    """Answers a place with truth there, a traversal goal with moves, an outcome and truth.

    ``script[goal cam]`` = (state, detail, error_px, collisions, premove_ticks, drive_ticks).
    Message time advances 100 ms per tick.
    """

    def __init__(self, bus: FakeBus, script: dict[str, tuple]) -> None:
        self.bus, self.script = bus, script
        self.now_ns = 1_000_000_000
        self.pose = (0.0, 0.0, 0.0)
        self.cams: tuple[SimCameraTruth, ...] = ()
        bus.subscribe(K.sim("robot", R, "place"), self.on_place)
        bus.subscribe(K.traverse(R), self.on_goal)
        self.goals: list[Goal] = []

    def pub(self, key, msg) -> None:
        self.bus.publish(key, encode(msg), latest_only=False)

    def truth(self) -> None:
        self.pub(K.sim("truth"), SimTruth(R, self.now_ns, self.pose, (0.0, 0.0), self.cams))

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.now_ns += 100_000_000
            self.truth()

    def on_place(self, _key, payload) -> None:
        p = decode(payload, SimPlace)
        self.pose = (p.x, p.y, p.theta)
        self.truth()
        self.tick(round(PLACE_SETTLE_S / 0.1))  # the clock runs on while the runner waits

    def on_goal(self, _key, payload) -> None:
        goal = decode(payload, Goal)
        self.goals.append(goal)
        if goal.cam not in self.script:
            return  # a planner that never answers
        state, detail, error, collisions, premove_ticks, drive_ticks = self.script[goal.cam]
        self.pub(K.status(R), Status(R, self.now_ns, "planning", goal.goal_id))
        self.pub(K.cmd_vel(R), CmdVel(R, 0.0, 0.0, self.now_ns, 1, goal.cam))  # not a move
        self.tick(premove_ticks)
        # The first step's controller: its field is built, it drives on the next detection.
        self.pub(K.status(R), Status(R, self.now_ns, "driving", goal.goal_id + "#1.0",
                                     goal.cam))
        first_move = self.now_ns
        self.pub(K.cmd_vel(R), CmdVel(R, 0.3, 0.0, self.now_ns, 2, goal.cam))
        for _ in range(collisions):
            self.pub(K.sim("collision"), SimCollision(R, self.now_ns, self.pose, "wall"))
        self.tick(drive_ticks)
        self.cams = (SimCameraTruth(goal.cam, True, 1.0, (0, 0, 1, 1),
                                    (goal.u + error, goal.v), 0.0),)
        self.pub(K.status(R), Status(R, self.now_ns, state, goal.goal_id, goal.cam,
                                     detail=detail, handovers=1))
        self.last_first_move_ns = first_move
        self.tick(12)  # the runner scores the position a second after the outcome


@pytest.fixture(scope="module")
def two_rooms():
    return World.from_scenario(load_scenario(resolve_scenario("two_rooms")), 0)


def make_runner(world, script, masks=None):
    bus = FakeBus()
    sim = ScriptedSim(bus, script)
    watch = Watch()
    ticks = iter(range(10**6))

    def clock() -> float:  # each read 10 ms later
        return 0.01 * next(ticks)

    attach(bus, K, watch, R, clock)
    masks = masks or {c: np.full((480, 640), 255, np.uint8) for c in world.camera_ids}
    runner = BusRunner(bus, K, world, masks, watch, R, traversal_wall_s=5.0,
                       log=lambda _s: None, clock=clock)
    return runner, sim, watch


def dest(i, cam, world_xy=(1.0, 1.0)):
    return Destination(i, cam, 300.0, 200.0, world_xy)


def test_traversal_time_counts_from_the_first_move_and_scores_on_truth(two_rooms):
    a, b = two_rooms.camera_ids[:2]
    runner, sim, _w = make_runner(two_rooms, {b: ("succeeded", "", 3.0, 0, 4, 50)})
    sim.truth()
    rec = runner.traverse(Leg(1, 0, dest(0, a), dest(1, b)))
    assert rec.state == "succeeded" and rec.collisions == 0
    assert rec.traversal_s == pytest.approx(5.0)  # 50 ticks of 100 ms, planning excluded
    assert rec.final_error_px == pytest.approx(3.0)
    # Clock reads 10 ms apart: goal sent, the planner's status, the zero command (not a
    # move), the controller driving (route and field done), the first move.
    assert rec.premove_s == pytest.approx(0.03)
    assert rec.first_move_s == pytest.approx(0.04)
    assert rec.handovers == 1 and rec.succeeded()
    goal = sim.goals[-1]
    assert (goal.cam, goal.u, goal.v) == (b, 300.0, 200.0)


def test_the_watch_measures_the_true_path_and_the_time_on_the_spot():
    """Truth at 10 Hz: 2 s at 0.3 m/s along x, 1 s turning on the spot, 1 s at 0.3 m/s
    along y. The path is 0.9 m, 1 s of it on the spot; stamps outside are not counted."""
    watch = Watch()
    x = y = 0.0
    for i in range(41):
        if 0 < i <= 20:
            x += 0.03
        elif i > 30:
            y += 0.03
        watch.on_truth(SimTruth(R, i * 100_000_000, (x, y, 0.0), (0.0, 0.0)))
    path = watch.path(0, 4_000_000_000)
    assert len(path) == 41 and path[-1] == pytest.approx((0.6, 0.3))
    assert sum(math.dist(a, b) for a, b in itertools.pairwise(path)) == pytest.approx(0.9)
    assert watch.stopped_s(0, 4_000_000_000) == pytest.approx(1.0)
    assert watch.stopped_s(0, 2_000_000_000) == 0.0
    assert watch.stopped_s(2_500_000_000, 4_000_000_000) == pytest.approx(0.5)


def test_collisions_misses_and_failure_reasons_are_failures(two_rooms):
    a, b, c = two_rooms.camera_ids[:3]
    runner, sim, _w = make_runner(two_rooms, {
        a: ("succeeded", "", 1.0, 2, 1, 10),  # bumped into something on the way
        b: ("succeeded", "", 7.5, 0, 1, 10),  # stopped too far from the target
        c: ("failed", "lost: no camera sees the robot", 0.0, 0, 1, 10)})
    sim.truth()
    hit = runner.traverse(Leg(1, 0, dest(0, c), dest(1, a)))
    far = runner.traverse(Leg(1, 1, dest(1, a), dest(2, b)))
    lost = runner.traverse(Leg(1, 2, dest(2, b), dest(0, c)))
    assert (hit.collisions, hit.failure()) == (2, "collision")
    assert far.failure() == "missed target"
    assert (lost.state, lost.reason, lost.failure()) == ("failed", "lost", "lost")


def test_no_outcome_is_an_error_not_a_record(two_rooms):
    a, b = two_rooms.camera_ids[:2]
    runner, _sim, _w = make_runner(two_rooms, {})  # the planner never answers
    runner.traversal_wall_s = 0.2
    with pytest.raises(RunError, match="no outcome"):
        runner.traverse(Leg(1, 0, dest(0, a), dest(1, b)))


def test_destinations_are_free_floor_inside_the_view_and_the_learned_mask(two_rooms):
    cams = list(two_rooms.camera_ids)
    masks = {}
    for cam in cams:  # the learned region: only the left half of each image
        m = np.zeros((480, 640), np.uint8)
        m[:, :320] = 255
        masks[cam] = m
    runner, _sim, _w = make_runner(two_rooms, {}, masks)
    picked = runner.choose_destinations(cams, random.Random(3))
    assert [d.cam for d in picked] == cams
    for d in picked:
        assert d.u < 320
        two_rooms.place_robot(*d.world, 0.0)
        t = two_rooms.truth(d.cam)
        assert t.visible and t.visible_fraction >= 0.999
        assert math.dist(t.center, (d.u, d.v)) < 25.0  # the heading moves the centre a little
    again, _s, _w = make_runner(two_rooms, {}, masks)
    assert again.choose_destinations(cams, random.Random(3)) == picked


def test_protocol_over_the_fake_bus_writes_the_table(two_rooms, tmp_path):
    cams = list(two_rooms.camera_ids)
    script = {cams[0]: ("succeeded", "", 0.5, 0, 2, 30),
              cams[1]: ("failed", "timeout: 600 s", 0.0, 0, 2, 30),
              cams[2]: ("succeeded", "", 1.0, 0, 2, 40)}
    runner, sim, _w = make_runner(two_rooms, script)
    sim.truth()
    result = run_protocol(runner, cycle=cams, runs=2, seed=1)
    assert result.successes == 4  # every traversal into cams[1] failed
    assert result.human_s is not None and all(h > 0 for h in result.human_s)
    result.write(tmp_path / "e.csv", tmp_path / "e.json")
    rows = (tmp_path / "e.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * len(cams)
    body = json.loads((tmp_path / "e.json").read_text())
    assert body["summary"]["successes"] == 4
    # Traversal i drives to destination i + 1: into cams[1], cams[2], then back to cams[0].
    assert body["table_s"][0] == [None, pytest.approx(4.0), pytest.approx(3.0)]
    # The first destination's floor point is where the robot was set down, facing as the
    # human baseline's driver arrives there from the last destination of the cycle.
    first, last = result.destinations[0].world, result.destinations[-1].world
    assert sim.pose[:2] == pytest.approx(first)
    heading = HumanBaseline(two_rooms.scenario).arrival_heading(last, first)
    assert sim.pose[2] == pytest.approx(heading) and abs(heading) > 0.1
    assert "x" in result.table_text()


def test_graph_completeness():
    def edge(a, b):
        return HandoverEdge(a, b, (1.0, 1.0), (2.0, 2.0), 20)

    g = CameraGraph(("1", "2", "3"), (edge("1", "2"), edge("2", "1")))
    assert graph_complete(g, ("1", "2")) == ["camera 3 has no edges"]
    assert "no route 1->3" in graph_complete(g, ("1", "3"))
    full = CameraGraph(("1", "2", "3"), (edge("1", "2"), edge("2", "3"), edge("3", "1")))
    assert graph_complete(full, ("1", "2", "3")) == []


def test_the_next_graph_walk_is_in_a_camera_still_without_edges_walked_least():
    def edge(a, b):
        return HandoverEdge(a, b, (1.0, 1.0), (2.0, 2.0), 20)

    cams = ("1", "2", "3", "4")
    assert next_walk_camera(cams, None, {}) == "1"  # no graph yet: the first camera
    # A walk in camera 1 linked 1 and 2 both ways: 2 needs no walk of its own.
    linked = CameraGraph(cams, (edge("1", "2"), edge("2", "1")))
    assert next_walk_camera(cams, linked, {"1": 1}) == "3"
    # Camera 3 walked without getting edges: it and 4 still have none, 4 walked less.
    assert next_walk_camera(cams, linked, {"1": 1, "3": 1}) == "4"
    assert next_walk_camera(cams, linked, {"1": 1, "3": 1, "4": 1}) == "3"
    # A camera that alone still lacks edges is walked again, however often it was.
    most = CameraGraph(cams, (edge("1", "2"), edge("2", "3"), edge("3", "1"), edge("3", "2")))
    assert next_walk_camera(cams, most, {"1": 1, "4": 5}) == "4"
    # Every camera has edges but routes are missing: every camera in turn, least walked.
    full = CameraGraph(cams, (*most.edges, edge("4", "3")))
    assert next_walk_camera(cams, full, {"1": 1, "2": 1, "3": 2, "4": 5}) == "1"
    assert next_walk_camera(cams, full, {"1": 2, "2": 1, "3": 2, "4": 5}) == "2"


def test_graph_walks_start_on_floor_the_camera_knows_to_be_drivable(two_rooms):
    points = shared_points(two_rooms, "A", ["B", "C"])
    assert len(points) > 10
    lower = np.zeros((480, 640), np.uint8)
    lower[300:] = 255  # the camera's learned floor: the bottom of the image only
    kept = on_learned_floor(two_rooms, "A", points, lower, 12.0)

    def centre(point):
        return two_rooms.pixel_of("A", *point, two_rooms.scenario.robot.base_height)

    for point in points[::25]:  # the robot's centre, as the truth has it
        two_rooms.place_robot(*point, 0.0)
        assert two_rooms.truth("A").center == pytest.approx(centre(point))
    assert 0 < len(kept) < len(points)
    for point in points:
        u, v = centre(point)
        # 12 px from the mask's edge (row 299 is the last off it; at the centre's pixel)
        # and from the image border (pixel centres at integers)
        inside = round(v) - 299 >= 12 and 11.5 <= u <= 627.5 and v <= 467.5
        assert (point in kept) == inside, (point, u, v)
    # No place on the learned floor: every place, rather than no walk at all.
    assert on_learned_floor(two_rooms, "A", points, np.zeros_like(lower), 12.0) == points


def test_default_cycle():
    assert default_cycle("default", [str(i) for i in range(3, 9)]) == (
        "7", "5", "3", "7", "4", "8", "6")
    assert default_cycle("two_rooms", ["A", "B", "C"]) == ("A", "B", "C")


def test_stack_stops_its_children(tmp_path):
    stack = Stack(tmp_path / "logs", grace_s=5.0)
    proc = stack.start("router", "router", "--listen", "tcp/127.0.0.1:0")
    stack.check()
    stack.close()
    assert proc.poll() is not None
    with pytest.raises(RunError, match="exited"):
        stack.procs.append(("gone", proc))
        stack.check()


def test_the_simulator_places_the_robot_for_the_scorer(two_rooms):
    from edge.sim_node import SimNode, SimSettings
    from relay.fakebus import OperatorHarness

    node = SimNode(SimSettings(scenario="two_rooms", clock="fast"))
    harness = OperatorHarness(node)
    key = K.sim("robot", R, "place")
    harness.send(key, SimPlace(R, 2.0, 1.5, 0.5))
    assert node.world.robot_pose() == pytest.approx((2.0, 1.5, 0.5))
    before = node.world.robot_pose()
    for bad in (SimPlace("other", 2.0, 1.5, 0.0), SimPlace(R, math.nan, 1.5, 0.0),
                SimPlace(R, -50.0, 1.5, 0.0)):  # another robot, not finite, off the floor
        harness.send(key, bad)  # refused (counted as a handler error), nothing moves
        assert node.world.robot_pose() == pytest.approx(before)


def test_a_placement_is_used_only_once_the_cameras_have_seen_it():
    """The robot counts as set down 0.3 s (message time) after the first truth since the
    placement was sent that shows it at the placed pose, heading included, so that no
    camera's latest sighting is still of where it was before."""
    watch = Watch()

    def settled() -> bool:
        return placement_settled(watch, 2.0, 1.5, 0.5, since_ns=1_000_000_000, settle_s=0.3)

    assert not settled()  # no truth yet
    for stamp_s, pose, want in [
            (0.9, (2.0, 1.5, 0.5), False),  # there before the placement was sent: not it
            (1.0, (5.0, 5.0, 0.5), False),  # the newest truth then: still where it was
            (1.1, (2.0, 1.5, -2.0), False),  # at the place, but not as placed
            (1.2, (2.0, 1.51, 0.5 + 2 * math.pi), False),  # set down: from here on...
            (1.4, (2.0, 1.51, 0.5), False),
            (1.5, (2.0, 1.5, 0.51), True)]:  # ... 0.3 s
        watch.on_truth(SimTruth(R, round(stamp_s * 1e9), pose, (0.0, 0.0)))
        assert settled() is want, stamp_s


def test_the_wait_after_a_placement_covers_two_frames_of_the_slowest_camera():
    def scenario(*fps):
        return SimpleNamespace(cameras=[SimpleNamespace(fps=f) for f in fps])

    assert placement_settle_s(scenario(15.0, 10.0)) == PLACE_SETTLE_S
    assert placement_settle_s(scenario(15.0, 2.0)) == pytest.approx(1.0)
    assert placement_settle_s(scenario()) == PLACE_SETTLE_S


def test_pass_through_flags_take_a_single_dashed_flag():
    args = build_parser().parse_args(join_pass_through(
        ["--detector-args", "--heading-track", "--controller-args", "--braking-decel 0",
         "--cycles", "2", "--planner-args=--early-handover-px 0"]))
    assert (args.detector_args, args.controller_args, args.planner_args, args.cycles) == (
        "--heading-track", "--braking-decel 0", "--early-handover-px 0", 2)
    assert join_pass_through(["--planner-args"]) == ["--planner-args"]  # argparse says why


def test_a_recording_name_is_checked_before_any_work(capsys):
    parser = build_parser()
    assert parser.parse_args(["--record", ""]).record is None  # '' = no recording
    assert parser.parse_args([]).record is None
    assert parser.parse_args(["--record", "out/run.rrd"]).record == Path("out/run.rrd")
    with pytest.raises(SystemExit):
        parser.parse_args(["--record", "run.txt"])  # the viewer would refuse it at the end
    assert "should end in .rrd" in capsys.readouterr().err


def test_detector_shards_deal_every_camera_once():
    from relay.experiment_run import detector_shards

    assert detector_shards(["3", "4", "5", "6", "7", "8"], 2) == [["3", "5", "7"],
                                                                  ["4", "6", "8"]]
    assert detector_shards(["a", "b"], 4) == [["a"], ["b"]]
    assert detector_shards(["a", "b", "c"], 0) == [["a", "b", "c"]]


def test_masks_are_segmented_from_distinct_frames_and_redone_when_made_another_way(
        two_rooms, tmp_path, monkeypatch):
    import relay.drivable

    cam = two_rooms.camera_ids[0]
    # Spins with boxes along two image rows: the robot's width per row goes in the sidecar.
    centers = np.array([[300.0, 200.0], [320.0, 400.0]])
    boxes = np.array([[290.0, 190.0, 310.0, 210.0], [300.0, 380.0, 340.0, 420.0]])
    save_chunk(tmp_path / "data" / cam / "spins_000.npz", jpeg=np.zeros(0, np.uint8),
               jpeg_off=np.zeros(3, np.int64), stamp_ns=np.arange(2), boxes=boxes,
               centers=centers)
    calls = []

    def segment(frames, prompt, *_a, **_k):
        calls.append(frames)
        out = np.zeros(frames[0].shape[:2], np.uint8)
        out[200:, :] = 255
        return out

    monkeypatch.setattr(relay.drivable, "segment_drivable", segment)
    s = Settings(scenario="two_rooms", dir=tmp_path)
    # A mask cached by the old recipe (every frame one render of one instant): redone.
    path = tmp_path / "masks" / f"{cam}.png"
    spec = two_rooms.scenario.camera(cam)
    save_mask(path, np.full((480, 640), 255, np.uint8),
              {"cam": cam, "prompt": [float(spec.prompt[0]), float(spec.prompt[1])],
               "scenario": "two_rooms", "robot_width": [0.0, 0.05]})  # all but the recipe
    make_masks(s, two_rooms, [cam], lambda _m: None)
    assert len(calls) == 1
    frames = calls[0]
    assert len(frames) == 5
    # Each frame its own noise, as a live camera's: a median of copies suppresses nothing.
    assert all((a != b).any() for a, b in itertools.pairwise(frames))
    assert not two_rooms.truth(cam).visible  # segmented with the robot out of view
    mask, meta = load_mask(path)
    assert (mask[:200] == 0).all() and (mask[200:] == 255).all()
    assert meta["robot_width"] == pytest.approx([0.0, 0.05], abs=1e-3)
    # Made this way and still valid: kept, not segmented again.
    make_masks(s, two_rooms, [cam], lambda _m: None)
    assert len(calls) == 1


def test_watch_measures_the_true_path_between_two_stamps(two_rooms):
    watch = Watch()
    for i, (x, y) in enumerate([(0.0, 0.0), (3.0, 4.0), (3.0, 5.0), (9.0, 5.0)]):
        watch.on_truth(SimTruth(R, (i + 1) * 100, (x, y, 0.0), (0.0, 0.0)))

    free = two_rooms.robot_pose()[:2]  # ends for the human's path (its length is not checked)

    def path_m(start_ns, end_ns):
        return HumanBaseline(two_rooms.scenario).path_gap(
            free, free, watch.path(start_ns, end_ns))[0]

    assert path_m(100, 400) == pytest.approx(5.0 + 1.0 + 6.0)
    assert path_m(150, 350) == pytest.approx(1.0)  # only truths inside the span
    assert path_m(500, 600) == 0.0
    # Against a human who need not move: the whole path is extra, at the robot's top speed.
    _robot_m, human_m, extra_s = HumanBaseline(two_rooms.scenario).path_gap(
        free, free, watch.path(100, 400))
    assert human_m == 0.0
    assert extra_s == pytest.approx(12.0 / two_rooms.scenario.robot.max_linear)


def test_an_interrupt_while_stopping_still_stops_every_child(tmp_path):
    """A second interrupt while the children are being stopped (a kill after Ctrl-C) used to
    leave the rest running: it now cuts the grace short, kills and waits for every child,
    and is raised after."""
    # Children that ignore the clean stop (SIGINT) and say when it came.
    code = ("import pathlib, signal, sys, time\n"
            "signal.signal(signal.SIGINT, lambda *a: pathlib.Path(sys.argv[1]).touch())\n"
            "print('ready', flush=True)\n"
            "time.sleep(120)\n")
    stack = Stack(tmp_path / "logs", grace_s=60.0)
    marks = [tmp_path / f"sigint-{i}" for i in range(2)]
    main = threading.main_thread().ident
    cancel = threading.Event()

    def interrupt_once_both_were_asked_to_stop():
        while not all(m.exists() for m in marks):
            if cancel.wait(0.02):
                return  # the test failed before close(): no signal into the rest of pytest
        signal.pthread_kill(main, signal.SIGTERM)  # the handlers of close() are in place

    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    helper = threading.Thread(target=interrupt_once_both_were_asked_to_stop)
    procs: list[subprocess.Popen] = []
    try:
        for i, mark in enumerate(marks):
            proc = subprocess.Popen([sys.executable, "-c", code, str(mark)],
                                    stdout=subprocess.PIPE, text=True)
            procs.append(proc)
            assert proc.stdout.readline().strip() == "ready"  # its handler is in place
            stack.procs.append((f"child-{i}", proc))
        helper.start()
        started = time.monotonic()
        with pytest.raises(KeyboardInterrupt):
            stack.close()
        assert time.monotonic() - started < 30  # not the 60 s grace
        assert all(p.poll() is not None for p in procs)
        assert all(m.exists() for m in marks)
    finally:
        cancel.set()
        if helper.is_alive():
            helper.join(30)
        signal.signal(signal.SIGTERM, previous)
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait(10)
            p.stdout.close()
