"""The experiment's bookkeeping on hand-made records (the paper's own table among them), and
the human baseline on small hand-made floor plans."""

import csv
import io
import itertools
import json
import math
import random

import pytest

from edge.sim.physics import Obstacle
from edge.sim.scenario import RobotSpec, load_scenario
from relay.experiment import (
    DESTINATION_CYCLE,
    Destination,
    ExperimentError,
    ExperimentResult,
    TraversalRecord,
    protocol_legs,
    run_protocol,
    thin_path,
)
from relay.human_baseline import BaselineError, FloorPlan, human_drive

CYCLE = [Destination(i, cam, 100.0 + i, 200.0) for i, cam in enumerate(DESTINATION_CYCLE)]
# Table 1 of the paper; None marks its three failures ('x').
PAPER = [
    [44.1, 38.6, 76.1, 53.9, 29.3, 38.4, 63.8],
    [41.3, 38.6, 76.5, 56.3, 28.5, 41.9, 64.9],
    [42.8, 39.3, None, 55.7, 29.1, 48.6, 64.5],
    [41.0, 46.5, 75.6, 54.1, 29.3, 40.6, None],
    [42.9, 39.8, 76.1, 56.2, 28.9, None, 61.5],
]
PAPER_HUMAN = [38.0, 34.9, 73.7, 51.8, 27.6, 35.9, 60.3]
PAPER_TOTALS = [344.2, 348.0, 356.1, 350.8, 347.8]


def record(run, index, seconds, *, state="succeeded", error=2.0, collisions=0, reason="",
           premove=0.01):
    src, dst = CYCLE[index].cam, CYCLE[(index + 1) % len(CYCLE)].cam
    return TraversalRecord(run, index, src, dst, state, seconds, reason, error, collisions,
                           premove)


def paper_result():
    records = []
    for run, row in enumerate(PAPER, start=1):
        for i, t in enumerate(row):
            if t is None:  # the paper's failures: an orbit and a wall touch
                records.append(record(run, i, 120.0, state="failed", reason="timeout")
                               if i != 5 else record(run, i, 45.0, collisions=1))
            else:
                records.append(record(run, i, t, premove=0.02 * run))
    return ExperimentResult(CYCLE, 5, records, PAPER_HUMAN)


def test_the_protocol_legs_follow_the_cycle():
    legs = protocol_legs(CYCLE, 2)
    assert [leg.label for leg in legs[:7]] == [
        "7->5", "5->3", "3->7", "7->4", "4->8", "8->6", "6->7"]
    assert len(legs) == 14 and legs[7].run == 2 and legs[7].index == 0
    with pytest.raises(ExperimentError, match="runs must be >= 1"):
        protocol_legs(CYCLE, 0)


def test_the_papers_table_gives_the_papers_figures():
    result = paper_result()
    assert result.successes == 32
    for run, total in enumerate(PAPER_TOTALS, start=1):
        assert result.run_total(run) == pytest.approx(total, abs=0.05)
    assert 100 * result.autonomy_by_time() == pytest.approx(89.6, abs=0.05)
    assert result.percent_slower_than_human() == pytest.approx(8.4, abs=0.05)
    assert result.substitutes()[2] == pytest.approx((76.1 + 76.5 + 75.6 + 76.1) / 4)
    # Successes took 0.02 s x run number before moving (7+7+6+6+6 of them), failures 0.01 s.
    mean, longest = result.premove_s()
    assert mean == pytest.approx((0.02 * (7 + 14 + 18 + 24 + 30) + 3 * 0.01) / 35)
    assert longest == pytest.approx(0.1)


def test_the_table_text_has_runs_failures_totals_and_the_human_row():
    text = paper_result().table_text()
    lines = text.splitlines()
    assert lines[0].split("|")[1].strip() == "7->5" and "Total" in lines[0]
    row3 = lines[4].replace("||", "|").split("|")
    assert [c.strip() for c in row3] == ["3", "42.8", "39.3", "x", "55.7", "29.1", "48.6",
                                         "64.5", "356.1"]
    human = next(line for line in lines if line.startswith("Human"))
    assert human.rstrip().endswith("322.2")
    assert "successes: 32/35" in text and "autonomy by time: 89.6 %" in text
    assert "slower than the human: 8.4 %" in text
    assert "failed: run 5/8->6: collision" in text and "failed: run 3/3->7: timeout" in text


@pytest.mark.parametrize("kw, ok, why", [
    ({"error": 5.0}, True, ""),
    ({"error": 5.01}, False, "missed target"),
    ({"error": None}, False, "missed target"),
    ({"collisions": 1}, False, "collision"),
    ({"state": "failed", "reason": "lost"}, False, "lost"),
    ({"state": "failed", "reason": "no path", "collisions": 2}, False, "collision"),
])
def test_success_needs_5_px_and_no_collision(kw, ok, why):
    r = record(1, 0, 10.0, **kw)
    assert r.succeeded() is ok and r.failure() == why


def test_a_traversal_failed_in_every_run_counts_as_the_human_time():
    records = [record(run, i, 10.0) for run in (1, 2) for i in range(7)]
    records[2] = record(1, 2, 99.0, state="failed", reason="lost")
    records[9] = record(2, 2, 99.0, collisions=1)
    result = ExperimentResult(CYCLE, 2, records, [8.0] * 7)
    assert result.substitutes()[2] == 8.0
    assert result.run_total(1) == pytest.approx(68.0)
    assert result.autonomy_by_time() == pytest.approx(1 - 16.0 / 136.0)
    with pytest.raises(ExperimentError, match="3->7 failed in every run"):
        ExperimentResult(CYCLE, 2, records).substitutes()


def test_records_must_fit_the_protocol():
    with pytest.raises(ExperimentError, match="outside 1 runs"):
        ExperimentResult(CYCLE, 1, [record(2, 0, 1.0)])
    with pytest.raises(ExperimentError, match="two records"):
        ExperimentResult(CYCLE, 1, [record(1, 0, 1.0), record(1, 0, 2.0)])
    with pytest.raises(ExperimentError, match="6 traversal"):
        ExperimentResult(CYCLE, 1, [record(1, 0, 1.0)]).autonomy_by_time()
    with pytest.raises(ExperimentError, match="traversal_s"):
        record(1, 0, -1.0)


def test_csv_and_json_are_written_and_read_back(tmp_path):
    result = paper_result()
    result.write(tmp_path / "exp.csv", tmp_path / "exp.json")
    rows = list(csv.DictReader(io.StringIO((tmp_path / "exp.csv").read_text())))
    assert len(rows) == 35 and rows[0]["leg"] == "7->5" and rows[0]["success"] == "1"
    failed = [(r["run"], r["leg"], r["failure"]) for r in rows if r["success"] == "0"]
    assert failed == [("3", "3->7", "timeout"), ("4", "6->7", "timeout"),
                      ("5", "8->6", "collision")]
    body = json.loads((tmp_path / "exp.json").read_text())
    assert body["table_s"][2][2] is None and body["table_s"][0][0] == 44.1
    assert body["summary"]["successes"] == 32
    assert body["summary"]["autonomy_by_time"] == pytest.approx(0.896, abs=5e-4)
    assert len(body["records"]) == 35 and body["human_s"] == PAPER_HUMAN


def test_a_true_path_is_thinned_to_its_shape_and_length():
    # 1 mm steps along an L (1 m, then 0.5 m), with the robot standing still at the corner
    # and at the end: frames there repeat one position.
    leg1 = [(i / 1000, 0.0) for i in range(1001)]
    leg2 = [(1.0, i / 1000) for i in range(1, 501)]
    points = leg1 + [(1.0, 0.0)] * 20 + leg2 + [(1.0, 0.5)] * 20
    thin = thin_path(points)
    assert thin[0] == (0.0, 0.0) and thin[-1] == (1.0, 0.5)
    assert 70 <= len(thin) <= 80  # one point per 2 cm
    assert all(math.dist(a, b) >= 0.02 - 1e-9 for a, b in itertools.pairwise(thin[:-1]))
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(thin))
    assert 0.99 * 1.5 <= length <= 1.5  # the thinning cuts the corner by a few mm
    assert thin_path([]) == () and thin_path([(2.0, 3.0)]) == ((2.0, 3.0),)


def test_a_records_path_goes_into_the_json_with_its_length(tmp_path):
    path = thin_path([(0.0, 0.0), (3.0, 0.0), (3.0, 4.0)])
    rec = TraversalRecord(1, 0, "7", "5", "succeeded", 20.0, final_error_px=1.0, path=path,
                          human_path_m=6.5)
    assert rec.path_m == pytest.approx(7.0)
    assert record(1, 0, 1.0).path_m is None  # no ground truth: no path
    result = ExperimentResult(CYCLE, 1, [rec] + [record(1, i, 1.0) for i in range(1, 7)])
    body = json.loads(result.to_json())
    out = body["records"][0]
    assert out["path"] == [[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]
    assert out["path_m"] == pytest.approx(7.0) and out["human_path_m"] == 6.5
    with pytest.raises(ExperimentError, match="path"):
        TraversalRecord(1, 0, "7", "5", "succeeded", 1.0, path=((0.0, math.nan),))


class FakeRunner:
    """Drives nothing: each traversal takes 10 s + index, the 4th of run 2 fails."""

    def __init__(self):
        self.placed = None
        self.legs = []

    def choose_destinations(self, cycle, rng):
        return [Destination(i, cam, rng.uniform(0, 640), rng.uniform(0, 480))
                for i, cam in enumerate(cycle)]

    def place_at(self, destination):
        self.placed = destination

    def traverse(self, leg):
        self.legs.append(leg.label)
        failed = (leg.run, leg.index) == (2, 3)
        return TraversalRecord(leg.run, leg.index, leg.src.cam, leg.dst.cam,
                               "failed" if failed else "succeeded", 10.0 + leg.index,
                               "lost" if failed else "", None if failed else 1.0)

    def human_time_s(self, src, dst):
        return 9.0


def test_run_protocol_drives_every_leg_and_scores_it():
    runner = FakeRunner()
    seen = []
    result = run_protocol(runner, runs=2, seed=7, on_record=seen.append)
    assert runner.placed.cam == "7" and len(runner.legs) == 14 == len(seen)
    assert result.successes == 13 and result.cell(2, 3) is None
    again = run_protocol(FakeRunner(), runs=2, seed=7)
    assert [d.u for d in again.destinations] == [d.u for d in result.destinations]
    assert result.percent_slower_than_human() == pytest.approx(100 * (91 / 63 - 1))
    rng = random.Random(7)
    assert result.destinations[0].u == pytest.approx(rng.uniform(0, 640))


# --- the human baseline ----------------------------------------------------------------------

ROOM = [(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (0.0, 2.0)]
ROBOT = RobotSpec(radius=0.2, max_linear=0.3, max_angular=1.5, linear_accel=0.6)


def box(name, cx, cy, hx, hy, yaw=0.0):
    return Obstacle(name, "furniture", cx, cy, hx, hy, yaw, 0.5)


def test_open_floor_is_a_straight_line():
    plan = FloorPlan([], [ROOM], radius=0.2, margin=0.0)
    drive = human_drive(plan, (0.5, 1.0, math.pi), (3.5, 1.0), ROBOT)
    assert drive.length_m == pytest.approx(3.0)
    assert drive.waypoints == ((0.5, 1.0), (3.5, 1.0))
    # Turn round (pi at 1.5 rad/s), then 3 m at 0.3 m/s with one ramp up and one down.
    assert drive.time_s == pytest.approx(math.pi / 1.5 + 3.0 / 0.3 + 0.3 / 0.6)
    assert drive.stop_turn_time_s == pytest.approx(drive.time_s)


def test_around_a_box_the_path_is_the_tangent_path():
    plan = FloorPlan([box("b", 2.0, 1.0, 0.2, 0.5)], [ROOM], radius=0.2, margin=0.0)
    length, waypoints = plan.shortest_path((0.5, 1.0), (3.5, 1.0))
    # Exact: tangent from the start to the arc round corner (1.8, 1.5) of radius 0.2, the
    # arc, 0.4 m along the inflated top, and the same down to the goal.
    d = math.hypot(1.3, 0.5)
    tangent = math.sqrt(d * d - 0.04)
    arc = 0.2 * (math.atan2(0.5, 1.3) + math.asin(0.2 / d))
    exact = 2 * (tangent + arc) + 0.4
    assert exact <= length <= exact + 0.005  # circumscribed corners: never shorter
    for (x0, y0), (x1, y1) in itertools.pairwise(waypoints):
        for t in (0.0, 0.25, 0.5, 0.75, 1.0):
            assert plan.clearance(x0 + t * (x1 - x0), y0 + t * (y1 - y0)) >= 0.2 - 1e-6


def test_margin_keeps_the_driver_farther_from_obstacles():
    tight = FloorPlan([box("b", 2.0, 1.0, 0.2, 0.5)], [ROOM], radius=0.2, margin=0.0)
    wide = FloorPlan([box("b", 2.0, 1.0, 0.2, 0.5)], [ROOM], radius=0.2, margin=0.1)
    assert wide.shortest_path((0.5, 1.0), (3.5, 1.0))[0] > \
        tight.shortest_path((0.5, 1.0), (3.5, 1.0))[0] + 0.05


def test_a_doorway_and_a_bare_floor_corner():
    # A wall across the room at x = 2 with a doorway at y in [1.3, 2.0]; robot 0.2 m.
    wall = box("wall", 2.0, 0.65, 0.05, 0.65)
    plan = FloorPlan([wall], [ROOM], radius=0.2, margin=0.0)
    length, waypoints = plan.shortest_path((1.0, 0.5), (3.0, 0.5))
    assert any(y > 1.3 + 0.19 for _x, y in waypoints)  # through the doorway
    # Exact: tangent to the arcs round the wall's end (1.95 | 2.05, 1.3), 0.1 m between.
    d = math.hypot(0.95, 0.8)
    arc = 0.2 * (math.atan2(0.8, 0.95) + math.asin(0.2 / d))
    exact = 2 * (math.sqrt(d * d - 0.04) + arc) + 0.1
    assert exact <= length <= exact + 0.01
    # An L-shaped floor without walls: the centre stays on the floor round the inner corner.
    ell = [(0.0, 0.0), (3.0, 0.0), (3.0, 1.0), (1.0, 1.0), (1.0, 3.0), (0.0, 3.0)]
    length, _ = FloorPlan([], [ell], radius=0.2).shortest_path((2.5, 0.5), (0.5, 2.5))
    assert length == pytest.approx(2 * math.hypot(1.5, 0.5), abs=0.01)


def test_no_path_and_bad_ends_are_errors():
    plan = FloorPlan([box("wall", 2.0, 1.0, 0.05, 1.0)], [ROOM], radius=0.2)
    with pytest.raises(BaselineError, match="no collision-free path"):
        plan.shortest_path((1.0, 1.0), (3.0, 1.0))
    with pytest.raises(BaselineError, match="not on the floor"):
        plan.shortest_path((5.0, 1.0), (3.0, 1.0))
    with pytest.raises(BaselineError, match="collides"):
        plan.shortest_path((1.0, 1.0), (2.1, 1.0))


def test_the_default_building_routes_through_doorways():
    scenario = load_scenario("default")
    plan = FloorPlan.from_scenario(scenario)
    start, goal = (2.5, -2.0, math.pi / 2), (8.5, 8.0)  # office A to the lab
    drive = human_drive(plan, start, goal, scenario.robot)
    assert drive.length_m > math.dist(start[:2], goal)
    for p, q in itertools.pairwise(drive.waypoints):
        assert plan.segments_clear(p, [q])[0] and plan.segment_on_floor(p, q)
    assert drive.time_s > drive.length_m / scenario.robot.max_linear
    assert drive.stop_turn_time_s >= drive.time_s


def test_the_human_row_for_destinations_of_a_scenario():
    from relay.human_baseline import HumanBaseline

    baseline = HumanBaseline(load_scenario("two_rooms"))
    room = baseline.plan.floor[0]
    a = (float(room[:, 0].min()) + 0.6, float(room[:, 1].min()) + 0.6)
    b = (float(room[:, 0].max()) - 0.6, float(room[:, 1].max()) - 0.6)
    src, dst = Destination(0, "A", 1.0, 2.0, a), Destination(1, "B", 3.0, 4.0, b)
    drive = baseline.drive(a, b)
    assert baseline.time_s(src, dst) == pytest.approx(drive.time_s)
    # Facing the first leg already: no initial turn in the time.
    limits = baseline.robot
    assert drive.time_s == pytest.approx(drive.length_m / limits.max_linear
                                         + limits.max_linear / limits.linear_accel)
    with pytest.raises(BaselineError, match="needs its floor point"):
        baseline.time_s(Destination(0, "A", 1.0, 2.0), dst)
    # A cycle: each traversal starts with the heading the driver arrived with, so going
    # back the way it came costs a half turn on the spot.
    there, back = baseline.cycle_times([src, dst])
    assert there == pytest.approx(back)
    # The robot is set down at the first destination facing as the driver arrives there
    # from the last one (here from b: the straight way, pointing from b to a).
    heading = baseline.start_heading([src, dst], 0)
    assert heading == pytest.approx(math.atan2(a[1] - b[1], a[0] - b[0]))
    assert baseline.start_heading([src, dst], 1) == pytest.approx(
        math.atan2(b[1] - a[1], b[0] - a[0]))
    assert baseline.start_heading([src], 0) == 0.0  # no previous destination
    assert baseline.start_heading([Destination(0, "A", 1.0, 2.0), dst], 1) == 0.0
    assert there == pytest.approx(drive.time_s + math.pi / limits.max_angular)


def test_no_operator_imports_the_scorer():
    """The human baseline reads the simulator's truth: the system must not import it."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for path in [*sorted((root / "operators").glob("*.py")), root / "relay" / "planner.py",
                 root / "relay" / "experiment.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or "", *(f"{node.module}.{a.name}" for a in node.names)]
                if isinstance(node, ast.ImportFrom) else [])
            for name in names:
                assert name != "relay.human_baseline", f"{path.name} imports the scorer"
                assert name.split(".")[0] != "edge", f"{path.name} imports {name}"


def test_the_table_text_of_a_run_without_any_success_says_what_it_cannot_compute():
    records = [record(1, i, 50.0, state="failed", reason="lost") for i in range(7)]
    result = ExperimentResult(CYCLE, 1, records, [8.0] * 7)
    text = result.table_text()
    # Every leg substituted by the human time: the overall comparison exists (0 %), the
    # successful-only one has no traversal to compare and is printed as such.
    assert "successes: 0/7" in text
    assert result.summary()["percent_slower_successful_only"] is None
    assert "slower than the human: 0.0 %" in text
    assert "successful traversals only: n/a %" in text
