"""A* over hand-made camera graphs, and the learned traversal times."""

import json

import networkx as nx
import pytest

from relay.messages import CameraGraph, HandoverEdge
from relay.planner import (
    NoPath,
    PlannerError,
    Route,
    TraversalTimes,
    network_from,
    plan_route,
)


def edge(a, b, px=(10.0, 20.0)):
    return HandoverEdge(a, b, px, (px[1], px[0]), support=5)


def both(a, b):
    return [edge(a, b), edge(b, a)]


#   7 - 8 - 4            fewest handovers 7 -> 4: 7 8 4 (2) or 7 5 4 (2), never 7 3 6 4 (3)
#   |   |   |
#   3 - 6 --+ 5 joins 7 and 4 too
def office() -> CameraGraph:
    edges = [*both("7", "8"), *both("8", "4"), *both("7", "3"), *both("3", "6"),
             *both("6", "4"), *both("7", "5"), *both("5", "4")]
    return CameraGraph(nodes=("3", "4", "5", "6", "7", "8"), edges=tuple(edges), revision=3)


def test_fewest_handovers_with_deterministic_ties():
    route = plan_route(office(), "7", "4")
    assert isinstance(route, Route)
    assert route.handovers == 2
    # Two equal routes and no learned times: the lexicographically smaller one, every time.
    assert route.cameras == ("7", "5", "4")
    assert [e.src for e in route.edges] == ["7", "5"]
    assert plan_route(office(), "7", "4").cameras == route.cameras


def test_plan_steps_carry_handover_points_and_the_target():
    route = plan_route(office(), "7", "8")
    steps = route.steps((100.0, 50.0))
    assert [(s.cam, s.u, s.v, s.next_cam) for s in steps] == [
        ("7", 10.0, 20.0, "8"), ("8", 100.0, 50.0, None)]


def test_start_is_goal_needs_no_handover():
    route = plan_route(office(), "6", "6")
    assert route.cameras == ("6",) and route.handovers == 0


def test_edges_are_directed():
    g = CameraGraph(nodes=("a", "b"), edges=(edge("a", "b"),))
    assert plan_route(g, "a", "b").cameras == ("a", "b")
    back = plan_route(g, "b", "a")
    assert isinstance(back, NoPath) and not back
    assert "no route from camera b to camera a" in back.reason


def test_unavailable_cameras_are_avoided():
    route = plan_route(office(), "7", "4", unavailable={"5"})
    assert route.cameras == ("7", "8", "4")
    route = plan_route(office(), "7", "4", unavailable={"5", "8"})
    assert route.cameras == ("7", "3", "6", "4") and route.handovers == 3


def test_graph_marked_unavailable_is_honoured():
    g = office()
    marked = CameraGraph(nodes=g.nodes, edges=g.edges, unavailable=("5", "8"))
    assert plan_route(marked, "7", "4").cameras == ("7", "3", "6", "4")


def test_excluded_edges_are_avoided():
    route = plan_route(office(), "7", "4", excluded_edges={("7", "5"), ("8", "4")})
    assert route.cameras == ("7", "3", "6", "4")


@pytest.mark.parametrize("start, goal, unavailable, text", [
    ("7", "4", {"5", "8", "6"}, "no route from camera 7 to camera 4"),
    ("9", "4", set(), "robot's camera 9 is not in the graph"),
    ("7", "9", set(), "target camera 9 is not in the graph"),
    ("7", "4", {"4"}, "target camera 4 is unavailable"),
    ("7", "4", {"7"}, "robot's camera 7 is unavailable"),
])
def test_no_path_says_why(start, goal, unavailable, text):
    result = plan_route(office(), start, goal, unavailable=unavailable)
    assert isinstance(result, NoPath) and not result
    assert text in result.reason


def test_learned_times_break_handover_ties():
    times = TraversalTimes()
    times.observe_edge("7", "5", 40.0)  # the corridor through 5 is slow
    times.observe_edge("5", "4", 30.0)
    times.observe_edge("7", "8", 10.0)
    times.observe_edge("8", "4", 12.0)
    route = plan_route(office(), "7", "4", times=times)
    assert route.cameras == ("7", "8", "4")
    times.observe_final("4", 8.0)
    assert plan_route(office(), "7", "4", times=times).expected_s == pytest.approx(30.0)


def test_time_mode_prefers_faster_routes_with_more_handovers():
    times = TraversalTimes()
    for a, b, s in [("7", "5", 50), ("5", "4", 50), ("7", "8", 50), ("8", "4", 50),
                    ("7", "3", 5), ("3", "6", 5), ("6", "4", 5)]:
        times.observe_edge(a, b, s)
    assert plan_route(office(), "7", "4", times=times).handovers == 2  # the paper's cost
    fast = plan_route(office(), "7", "4", times=times, mode="time")
    assert fast.cameras == ("7", "3", "6", "4")


def test_time_mode_ties_are_broken_by_handovers():
    # Equal expected time (no data: the same prior everywhere would favour fewer edges
    # anyway), so make a 2-handover and a 3-handover route cost exactly the same.
    times = TraversalTimes()
    for a, b, s in [("7", "5", 30), ("5", "4", 30), ("7", "3", 20), ("3", "6", 20),
                    ("6", "4", 20), ("7", "8", 100), ("8", "4", 100)]:
        times.observe_edge(a, b, s)
    assert plan_route(office(), "7", "4", times=times, mode="time").cameras == \
        ("7", "5", "4")


def test_bad_mode_is_refused():
    with pytest.raises(PlannerError, match="mode must be one of"):
        plan_route(office(), "7", "4", mode="fastest")


def test_networkx_graph_with_unavailable_node():
    g = nx.DiGraph()
    g.add_node("a")
    g.add_node("b", available=False)
    g.add_node("c")
    for x, y in [("a", "b"), ("b", "c"), ("a", "c")]:
        g.add_edge(x, y, src_px=(1, 2), dst_px=(3, 4), support=9)
    assert plan_route(g, "a", "c").cameras == ("a", "c")
    g.remove_edge("a", "c")
    assert not plan_route(g, "a", "c")
    net = network_from(g)
    assert net.unavailable == {"b"} and net.edges[("a", "b")].src_px == (1.0, 2.0)


def test_bad_networkx_graphs_are_refused():
    g = nx.DiGraph()
    g.add_edge("a", "b", src_px=(1, 2))
    with pytest.raises(PlannerError, match="edge a->b: missing attribute 'dst_px'"):
        network_from(g)
    with pytest.raises(PlannerError, match="must be directed"):
        network_from(nx.Graph())
    with pytest.raises(PlannerError, match="expected a CameraGraph"):
        network_from({"nodes": []})


def test_times_running_estimate_and_prior():
    times = TraversalTimes(alpha=0.5, default_s=15.0)
    assert times.edge_s("a", "b") == 15.0  # nothing known: the default
    times.observe_edge("a", "b", 10.0)
    times.observe_edge("a", "b", 20.0)  # exact mean over the first 1/alpha samples
    assert times.edge_s("a", "b") == pytest.approx(15.0)
    times.observe_edge("a", "b", 35.0)  # then exponential: 15 + 0.5 * 20
    assert times.edge_s("a", "b") == pytest.approx(25.0)
    times.observe_final("b", 5.0)
    assert times.edge_s("x", "y") == pytest.approx(15.0)  # unknown: mean of the known
    with pytest.raises(PlannerError, match="finite and >= 0"):
        times.observe_edge("a", "b", float("nan"))


def test_times_persist_atomically_and_corruption_is_reported(tmp_path):
    path = tmp_path / "times.json"
    assert TraversalTimes.load(path).edges == {}  # missing file: nothing learned yet
    times = TraversalTimes()
    times.observe_edge("7", "8", 12.5)
    times.observe_final("8", 4.0)
    times.save(path)
    back = TraversalTimes.load(path)
    assert back.edge_s("7", "8") == 12.5 and back.final_s("8") == 4.0
    assert back.edges[("7", "8")].count == 1
    path.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(PlannerError, match=r"times\.json: .*expected format"):
        TraversalTimes.load(path)
    path.write_text("{not json")
    with pytest.raises(PlannerError, match=r"times\.json"):
        TraversalTimes.load(path)
