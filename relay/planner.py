"""High-level planner and camera-to-camera relay (section 3.5 of the paper), pure logic.

Three parts, none of which touches the network:

* :func:`plan_route` -- A* on the camera handover graph (a :class:`~relay.messages.CameraGraph`
  or a ``networkx.DiGraph``). The paper's cost is the number of handovers; ties are broken by
  the expected traversal time. ``mode="time"`` makes the expected time the cost and the
  handover count the tie-break. Unavailable cameras and excluded edges are never used; when
  no route exists the result is a falsy :class:`NoPath` that says why.
* :class:`TraversalTimes` -- the expected times, learned from past traversals: a running
  estimate per edge ``a -> b`` (time from taking control in ``a`` to handing over to ``b``)
  and per camera for the last step (time from taking control to reaching the target),
  persisted atomically as JSON.
* :class:`Relay` -- the state machine of one robot's traversals. Fed with traversal goals,
  detections, the controllers' statuses and graph updates, it answers with the messages to
  publish: the :class:`~relay.messages.Plan`, one :class:`~relay.messages.Goal` per plan step
  to the in-camera controllers (each replaces the previous one, so exactly one camera's
  controller is commanded at any time), and the traversal :class:`~relay.messages.Status`.

Relay rules. The robot's camera is one whose latest detection is seen and fresh (stamp within
``fresh_s`` of the newest detection stamp); among several, the one with the best route wins,
but a sighting scoring below ``weak_sighting_ratio`` of the best one is ignored (a false
detection elsewhere must not pull the route away from the robot), and so is a camera whose
controller reported ``stuck`` (commands that did not move the detection) while another
camera sees the robot, or whose image border cuts the robot (box within ``border_px`` of the
edge) while another camera sees it whole. Steps before the last are given as waypoints
(``Goal.through``): the controller keeps its speed through a handover point. Control
passes from camera ``c`` to the next camera ``n`` when the robot's detected centre in ``c``
is within ``handover_radius_px`` of the handover point and ``n`` sees the robot (scoring at least
``weak_sighting_ratio`` of ``c``'s score), or already within
``early_handover_px`` when ``n`` sees the robot at least as close to its next target as the
handover point is (cutting the corner the point would make) or, onto the last step with
the target within ``target_by_point_px`` of the point, sees the whole robot while it
is in the overlap the edge was learned from (``overlap_px`` of one of its co-detections in
``c``): the last camera drives straight to the target from there instead of the robot
passing the target at cruise speed on the way to the point and turning back. With
``early_in_overlap`` (opt-in) that whole sighting in the overlap is enough on every step.
Where the edge has a
homography (``aim_through_overlap``), the step's Goal also carries ``aim``, the next target
as seen in ``c``'s image: ``c``'s controller drives on past the point towards it, and
control passes as soon as ``n`` sees the whole robot (box clear of its image border) at
least that close to its next target while the robot is in the overlap the edge was learned
from (``overlap_px`` of one of its co-detections in ``c``), or sees it at all once ``c``'s
controller has stopped at the end of that drive. With ``handover_exits`` (opt-in), a
handover step's Goal instead carries the edge's co-detections as *exits*, with the
homography, the next camera and its target: ``c``'s controller costs each exit by ``n``'s
own field from the exit's pixel there and drives to the one where the whole way is
cheapest (the way across the overlap a shortest path takes, not the point farthest from
obstacles), and control passes as with an aim. The Goal that passes control to ``n``
carries the robot's heading there (``Goal.heading``): ``c``'s latest heading, a short step
along it mapped through the edge's homography, where that map puts the robot within
``heading_map_px`` of ``n``'s own sighting; ``n`` first sees the robot at the edge of its
view, where its estimates are the least reliable, and its controller judges them against
that heading. If ``n`` has not seen
it ``handover_timeout_s`` after the robot reached the handover region (or its controller
stopped there), the handover failed: that edge is excluded and the relay
re-plans. It also re-plans when a camera on the remaining route becomes unavailable (gone
from the graph, marked unavailable, silent for ``camera_silent_s`` while others report, or
refused by its controller, or whose controller never answers a step within
``ack_timeout_s``) and when the robot is lost (the controller says so, or no camera
saw it for ``lost_timeout_s``); a re-plan locates the robot again and fails as ``lost`` when
no camera sees it within ``locate_timeout_s``. A traversal succeeds when the last camera's
controller has stopped the robot and, ``settle_s`` later, the detected centre is within
``success_radius_px`` of the target (farther: the target is driven to again); it fails as
``collision`` (a status from the robot saying so), ``lost``, ``timeout`` (``timeout_s`` from
the goal), ``no path`` (its detail names the unavailable cameras and why) or ``stuck``. All
times are message stamps, never the wall clock.
"""

from __future__ import annotations

import collections
import heapq
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from relay.atomic import write_atomic
from relay.config import require_finite, setting
from relay.handover import invert_homography, map_point, map_points
from relay.messages import (
    STATUS_STATES,
    CameraGraph,
    CmdVel,
    Detection,
    Goal,
    HandoverEdge,
    Plan,
    PlanStep,
    Status,
)

MODES = ("handovers", "time")
FAILURE_REASONS = ("collision", "lost", "timeout", "no path", "stuck")
NS = 1_000_000_000
TIMES_FORMAT = "robot-relay/traversal-times"
HEADING_STEP_PX = 10.0  # a heading is carried across a handover as this long a step


class PlannerError(ValueError):
    """Input the planner cannot use (a malformed graph, a bad mode, a corrupt times file)."""


# ---------------------------------------------------------------------------------------------
# The graph as the planner sees it.


@dataclass(frozen=True)
class Network:
    """Cameras, handover edges keyed ``(src, dst)`` and the cameras marked unavailable."""

    nodes: frozenset[str]
    edges: dict[tuple[str, str], HandoverEdge] = field(default_factory=dict)
    unavailable: frozenset[str] = frozenset()
    revision: int = 0

    def out_edges(self, cam: str) -> list[HandoverEdge]:
        return [e for (src, _dst), e in sorted(self.edges.items()) if src == cam]


def network_from(graph: Any, unavailable: Iterable[str] = ()) -> Network:
    """A :class:`Network` from a CameraGraph, a networkx DiGraph or a Network.

    networkx: node attribute ``available`` (default True); edge attributes ``src_px`` and
    ``dst_px`` (u, v pixel pairs), optional ``support`` and ``clearance_px`` -- or ``edge``,
    a :class:`HandoverEdge`.
    """
    extra = frozenset(unavailable)
    if isinstance(graph, Network):
        return Network(graph.nodes, dict(graph.edges), graph.unavailable | extra, graph.revision)
    if isinstance(graph, CameraGraph):
        return Network(frozenset(graph.nodes), {(e.src, e.dst): e for e in graph.edges},
                       frozenset(graph.unavailable) | extra, graph.revision)
    if type(graph).__module__.split(".")[0] == "networkx":
        if not graph.is_directed():
            raise PlannerError("the camera graph must be directed (networkx.DiGraph)")
        edges: dict[tuple[str, str], HandoverEdge] = {}
        for src, dst, data in graph.edges(data=True):
            src, dst = str(src), str(dst)
            if isinstance(data.get("edge"), HandoverEdge):
                edges[(src, dst)] = data["edge"]
                continue
            try:
                edges[(src, dst)] = HandoverEdge(
                    src, dst, _pixel(data["src_px"]), _pixel(data["dst_px"]),
                    int(data.get("support", 0)), float(data.get("clearance_px", 0.0)))
            except KeyError as exc:
                raise PlannerError(f"edge {src}->{dst}: missing attribute {exc}") from None
            except (TypeError, ValueError) as exc:
                raise PlannerError(f"edge {src}->{dst}: {exc}") from None
        off = {str(n) for n, ok in graph.nodes(data="available", default=True) if not ok}
        return Network(frozenset(str(n) for n in graph.nodes), edges, frozenset(off) | extra,
                       int(graph.graph.get("revision", 0)))
    raise PlannerError(f"expected a CameraGraph or a networkx.DiGraph, got "
                       f"{type(graph).__name__}")


def _pixel(value: Any) -> tuple[float, float]:
    u, v = value
    u, v = float(u), float(v)
    if not (math.isfinite(u) and math.isfinite(v)):
        raise ValueError(f"pixel must be finite, got {value!r}")
    return u, v


# ---------------------------------------------------------------------------------------------
# Learned traversal times.


@dataclass
class Estimate:
    """A running mean: exact over the first ``1/alpha`` samples, then exponential."""

    mean_s: float
    count: int = 1

    def add(self, seconds: float, alpha: float) -> None:
        self.count += 1
        weight = max(alpha, 1.0 / self.count)
        self.mean_s += weight * (seconds - self.mean_s)


class TraversalTimes:
    """Expected driving times per edge and per final camera, learned from traversals.

    Unknown entries use the mean of the known ones (the cameras of one building are alike
    enough for a tie-break), or ``default_s`` while nothing is known.
    """

    def __init__(self, alpha: float = 0.3, default_s: float = 20.0) -> None:
        if not (0.0 < alpha <= 1.0):
            raise PlannerError(f"alpha must be in (0, 1], got {alpha}")
        if not (math.isfinite(default_s) and default_s > 0):
            raise PlannerError(f"default_s must be finite and > 0, got {default_s}")
        self.alpha, self.default_s = alpha, default_s
        self.edges: dict[tuple[str, str], Estimate] = {}
        self.finals: dict[str, Estimate] = {}

    def prior_s(self) -> float:
        known = [e.mean_s for e in (*self.edges.values(), *self.finals.values())]
        return sum(known) / len(known) if known else self.default_s

    def edge_s(self, src: str, dst: str) -> float:
        est = self.edges.get((src, dst))
        return est.mean_s if est else self.prior_s()

    def final_s(self, cam: str) -> float:
        est = self.finals.get(cam)
        return est.mean_s if est else self.prior_s()

    def observe_edge(self, src: str, dst: str, seconds: float) -> None:
        self._observe(self.edges, (src, dst), seconds)

    def observe_final(self, cam: str, seconds: float) -> None:
        self._observe(self.finals, cam, seconds)

    def _observe(self, table: dict, key: Any, seconds: float) -> None:
        if not (math.isfinite(seconds) and seconds >= 0):
            raise PlannerError(f"a traversal time must be finite and >= 0 s, got {seconds}")
        if key in table:
            table[key].add(seconds, self.alpha)
        else:
            table[key] = Estimate(seconds)

    # --- persistence ---------------------------------------------------------------------
    def to_json(self) -> str:
        body = {
            "format": TIMES_FORMAT, "version": 1, "alpha": self.alpha,
            "default_s": self.default_s,
            "edges": [{"src": s, "dst": d, "mean_s": e.mean_s, "count": e.count}
                      for (s, d), e in sorted(self.edges.items())],
            "finals": [{"cam": c, "mean_s": e.mean_s, "count": e.count}
                       for c, e in sorted(self.finals.items())],
        }
        return json.dumps(body, indent=2)

    @classmethod
    def from_json(cls, text: str | bytes) -> TraversalTimes:
        try:
            body = json.loads(text)
            if body.get("format") != TIMES_FORMAT or body.get("version") != 1:
                raise ValueError(f"expected format {TIMES_FORMAT!r} version 1")
            times = cls(float(body["alpha"]), float(body["default_s"]))
            for row in body["edges"]:
                times.edges[(str(row["src"]), str(row["dst"]))] = Estimate(
                    float(row["mean_s"]), int(row["count"]))
            for row in body["finals"]:
                times.finals[str(row["cam"])] = Estimate(float(row["mean_s"]), int(row["count"]))
        except PlannerError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise PlannerError(f"traversal times: {type(exc).__name__}: {exc}") from None
        return times

    def save(self, path: str | Path) -> None:
        write_atomic(path, self.to_json().encode())

    @classmethod
    def load(cls, path: str | Path, **defaults: float) -> TraversalTimes:
        """Read a times file; a missing one gives empty estimates, a corrupt one an error."""
        path = Path(path)
        if not path.exists():
            return cls(**defaults)
        try:
            return cls.from_json(path.read_bytes())
        except PlannerError as exc:
            raise PlannerError(f"{path}: {exc}") from None


# ---------------------------------------------------------------------------------------------
# A*.


@dataclass(frozen=True)
class Route:
    """Cameras from the robot's camera to the target camera, and the edges between them."""

    cameras: tuple[str, ...]
    edges: tuple[HandoverEdge, ...]
    expected_s: float  # learned driving time of the whole route

    @property
    def handovers(self) -> int:
        return len(self.edges)

    def steps(self, target: tuple[float, float]) -> tuple[PlanStep, ...]:
        hand = [PlanStep(e.src, e.src_px[0], e.src_px[1], e.dst) for e in self.edges]
        return (*hand, PlanStep(self.cameras[-1], float(target[0]), float(target[1])))

    def __bool__(self) -> bool:
        return True


@dataclass(frozen=True)
class NoPath:
    """No usable route; ``reason`` says why (unknown camera, unavailable, disconnected)."""

    reason: str

    def __bool__(self) -> bool:
        return False


def plan_route(graph: Any, start: str, goal: str, *, mode: str = "handovers",
               times: TraversalTimes | None = None, unavailable: Iterable[str] = (),
               excluded_edges: Iterable[tuple[str, str]] = ()) -> Route | NoPath:
    """A* from camera ``start`` to camera ``goal``; see the module docstring for the cost."""
    if mode not in MODES:
        raise PlannerError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    net = network_from(graph, unavailable)
    times = times or TraversalTimes()
    for cam, what in ((start, "robot's"), (goal, "target")):
        if cam not in net.nodes:
            return NoPath(f"the {what} camera {cam} is not in the graph")
        if cam in net.unavailable:
            return NoPath(f"the {what} camera {cam} is unavailable")
    banned = set(excluded_edges)
    usable = [e for key, e in sorted(net.edges.items())
              if key not in banned and e.src not in net.unavailable
              and e.dst not in net.unavailable]
    adjacency: dict[str, list[tuple[HandoverEdge, float]]] = {}
    for e in usable:
        adjacency.setdefault(e.src, []).append((e, times.edge_s(e.src, e.dst)))
    min_edge_s = min((t for links in adjacency.values() for _e, t in links), default=0.0)

    def cost(edge_s: float) -> tuple[float, float]:
        return (1.0, edge_s) if mode == "handovers" else (edge_s, 1.0)

    def heuristic(cam: str) -> tuple[float, float]:
        # Consistent lower bounds: any camera but the goal needs at least one more handover.
        if cam == goal:
            return (0.0, 0.0)
        return (1.0, 0.0) if mode == "handovers" else (min_edge_s, 1.0)

    # Heap entries: (f, g, cameras so far, edges so far); the camera tuple makes ties
    # deterministic (lexicographically smallest camera sequence wins).
    frontier: list[tuple[tuple[float, float], tuple[float, float], tuple[str, ...],
                         tuple[HandoverEdge, ...]]] = [(heuristic(start), (0.0, 0.0),
                                                         (start,), ())]
    closed: set[str] = set()
    while frontier:
        _f, g, cams, edges = heapq.heappop(frontier)
        here = cams[-1]
        if here in closed:
            continue
        if here == goal:
            expected = sum(times.edge_s(e.src, e.dst) for e in edges) + times.final_s(goal)
            return Route(cams, edges, expected)
        closed.add(here)
        for edge, edge_s in adjacency.get(here, ()):
            if edge.dst in closed:
                continue
            step = cost(edge_s)
            g2 = (g[0] + step[0], g[1] + step[1])
            h = heuristic(edge.dst)
            heapq.heappush(frontier, ((g2[0] + h[0], g2[1] + h[1]), g2, (*cams, edge.dst),
                                      (*edges, edge)))
    return NoPath(f"no route from camera {start} to camera {goal} over the available "
                  "handovers")


def route_key(route: Route, mode: str) -> tuple[float, float]:
    """The cost :func:`plan_route` minimises, to compare routes from different cameras."""
    if mode == "handovers":
        return (route.handovers, route.expected_s)
    return (route.expected_s, route.handovers)


# ---------------------------------------------------------------------------------------------
# The relay.


@dataclass(frozen=True)
class RelaySettings:
    """Radii, timeouts (message time) and the cost mode of the relay."""

    mode: str = setting("handovers", "route cost: handovers (the paper's; ties by learned "
                                     "time) or time (learned time; ties by handovers)")
    handover_radius_px: float = setting(
        10.0, "hand over when the robot is within this distance of the handover point (px)")
    early_handover_px: float = setting(
        100.0, "hand over already within this distance of the handover point (px) when the "
              "next camera sees the robot at least as close to its next target as the "
              "handover point is (0 = off)")
    early_in_overlap: bool = setting(
        False, "within early_handover_px of the point, hand over as soon as the next camera "
              "sees the whole robot while it is in the edge's overlap, ahead of the point "
              "or not (off: only once the next camera sees it at least as close to its next "
              "target as the point is)")
    aim_through_overlap: bool = setting(
        False, "give a handover step's controller the next target as seen in its image (the "
              "edge's homography), so it drives on through the overlap towards it; the "
              "handover is then made as soon as the next camera sees the whole robot, "
              "in the overlap, at least as close to its next target as the handover "
              "point is")
    handover_exits: bool = setting(
        False, "give a handover step's controller the edge's co-detections as exits, with "
               "the homography and the next camera's target: it costs each exit by the "
               "next camera's field and drives to the one where the whole way is cheapest, "
               "crossing the overlap there; the handover is made as with "
               "aim_through_overlap (which it replaces where the edge has a homography)")
    max_exits: int = setting(64, "at most this many exits per handover step (an even "
                                 "sample of the edge's co-detections)")
    target_by_point_px: float = setting(
        20.0, "onto the last step with the target this close to the handover point in the "
              "last camera (px), hand over as soon as that camera sees the whole robot in "
              "the edge's overlap: it drives straight to the target instead of via the "
              "point (0 = off)")
    heading_map_px: float = setting(
        15.0, "at a handover, give the next camera the robot's heading mapped from the one "
              "handing over (the edge's homography) when the map puts the robot within "
              "this distance (px) of where the next camera sees it (0 = never)")
    border_px: float = setting(
        2.0, "a detection box this close to the image edge (px) is cut, not whole")
    overlap_px: float = setting(
        20.0, "the robot is in an edge's overlap within this distance (px) of one of the "
              "edge's co-detections (cluster_px); only there does a sighting by the next "
              "camera hand over early")
    success_radius_px: float = setting(
        5.0, "success: stopped with the detected centre within this distance of the "
             "target (px)")
    handover_timeout_s: float = setting(
        5.0, "a handover fails when the next camera has not seen the robot this long after "
             "it reached the handover region (s, message time)")
    lost_timeout_s: float = setting(
        3.0, "the robot is lost after this long without any camera seeing it (s)")
    locate_timeout_s: float = setting(
        3.0, "fail as lost when no camera sees the robot this long after a goal or a "
             "re-plan (s)")
    fresh_s: float = setting(
        0.5, "a camera sees the robot now when its latest detection is seen and at most "
             "this much older than the newest detection of any camera (s)")
    camera_silent_s: float = setting(
        2.0, "a camera whose detections stopped this long before the newest detection of "
             "any camera is unavailable (s)")
    settle_s: float = setting(
        0.5, "after the last controller stops, wait this long before judging success (s)")
    ack_timeout_s: float = setting(
        2.0, "a step no controller has answered (any status for its goal id) this long after "
             "it was given is refused: its camera is avoided and the relay re-plans (s; 0 = "
             "off)")
    timeout_s: float = setting(300.0, "fail as timeout this long after the goal (s)")
    max_replans: int = setting(5, "re-plans allowed per traversal before it fails")
    weak_sighting_ratio: float = setting(
        0.5, "plan from a camera only if its detection score is at least this fraction of "
             "the best score of the cameras that see the robot now (0 = any sighting)")

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        require_finite(self, "handover_radius_px", "success_radius_px", "handover_timeout_s",
                       "lost_timeout_s", "locate_timeout_s", "fresh_s", "camera_silent_s",
                       "timeout_s", above=0)
        require_finite(self, "settle_s", "ack_timeout_s", "early_handover_px", "border_px",
                       "target_by_point_px", "heading_map_px",
                       "overlap_px", at_least=0)
        if self.max_exits < 1:
            raise ValueError(f"max_exits must be >= 1, got {self.max_exits}")
        if self.max_replans < 0:
            raise ValueError(f"max_replans must be >= 0, got {self.max_replans}")
        if not 0 <= self.weak_sighting_ratio <= 1:
            raise ValueError(f"weak_sighting_ratio must be in [0, 1], got "
                             f"{self.weak_sighting_ratio}")


@dataclass(frozen=True)
class Outcome:
    """How one traversal ended (kept in :attr:`Relay.outcomes`)."""

    goal_id: str
    state: str  # succeeded | failed | aborted
    reason: str  # "" on success; one of FAILURE_REASONS, or "aborted"
    detail: str
    start_ns: int  # the goal, in message time
    move_ns: int | None  # the first drive command (after pre-move planning)
    end_ns: int
    handovers: int
    replans: int
    error_px: float | None  # detected centre to target at the end, when known
    cameras: tuple[str, ...]  # cameras that held control, in order
    plan_compute_s: float  # wall time spent in route search (computation, not driving)


def failure_reason(status: Status) -> str:
    """The reason word of a failed traversal status ("lost", "no path", ...)."""
    return status.detail.split(":", 1)[0].strip() if status.state == "failed" else ""


@dataclass
class _Seen:
    stamp_ns: int
    seen: bool
    center: tuple[float, float] | None
    score: float = 0.0
    whole: bool = False  # the box lies inside the image, clear of its edges (_wholly_seen)
    heading: float | None = None  # image heading (rad), for carrying it over a handover


@dataclass
class _Traversal:
    goal: Goal
    goal_id: str
    start_ns: int
    route: Route | None = None
    step: int = 0
    attempt: int = 0
    sub_id: str = ""
    commanding: str = ""  # camera whose controller holds the current step ("" = none)
    acked: bool = False  # its controller has answered the current step
    phase: str = "locating"  # locating | driving | settling
    locate_since: int | None = None
    step_start_ns: int = 0
    move_ns: int | None = None
    handover_wait_since: int | None = None
    settle_since: int | None = None
    reached_ns: int | None = None
    last_seen_ns: int = 0
    handovers: int = 0
    replans: int = 0
    failed_edges: set[tuple[str, str]] = field(default_factory=set)
    refused: set[str] = field(default_factory=set)  # cameras whose controller refused
    distrusted: set[str] = field(default_factory=set)  # its controller made no progress
    history: list[str] = field(default_factory=list)
    compute_s: float = 0.0
    said_waiting: bool = False
    aimed: bool = False  # the current step's Goal carries an aim or exits (see Relay._aim)


Message = Goal | Plan | Status | CmdVel


class Relay:
    """The relay state machine of one robot. Every input method returns messages to publish."""

    def __init__(self, robot: str, settings: RelaySettings | None = None,
                 times: TraversalTimes | None = None, *, publish_plan: bool = True,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.robot = robot
        self.settings = settings or RelaySettings()
        self.times = times or TraversalTimes()
        self.publish_plan = publish_plan
        self.timer = timer  # measures route-search computation only
        self.network: Network | None = None
        self.marked_unavailable: frozenset[str] = frozenset()
        self.latest: dict[str, _Seen] = {}
        self.now_ns = 0
        self.active: _Traversal | None = None
        self.outcomes: collections.deque[Outcome] = collections.deque(maxlen=1000)  # newest
        self.finished = 0  # traversals ended so far
        self._goals = 0
        self._seq = 0

    # --- inputs --------------------------------------------------------------------------
    def set_graph(self, graph: Any, unavailable: Iterable[str] = ()) -> list[Message]:
        """A new graph (from the service's reply or an update)."""
        self.network = network_from(graph)
        self.marked_unavailable = frozenset(unavailable)
        t = self.active
        if t is None:
            return []
        if t.route is None:
            return self._start()
        broken = self._route_problem(t)
        return self._replan("unavailable", broken) if broken else []

    def set_unavailable(self, cams: Iterable[str]) -> list[Message]:
        """Cameras known unavailable from elsewhere (liveliness, an operator)."""
        self.marked_unavailable = frozenset(cams)
        t = self.active
        if t is None or t.route is None:
            return []
        broken = self._route_problem(t)
        return self._replan("unavailable", broken) if broken else []

    def on_goal(self, goal: Goal) -> list[Message]:
        if goal.robot != self.robot:
            return []
        out: list[Message] = []
        if self.active is not None:
            out += self._end("aborted", "aborted", f"superseded by a new goal for camera "
                                                   f"{goal.cam}")
        self._goals += 1
        gid = goal.goal_id or f"{self.robot}-goal-{self._goals}"
        self.active = _Traversal(goal, gid, self.now_ns or goal.stamp_ns)
        self.active.locate_since = self.active.start_ns
        self.active.last_seen_ns = self.active.start_ns
        out.append(self._status("planning", f"goal: pixel ({goal.u:.1f}, {goal.v:.1f}) in "
                                            f"camera {goal.cam}"))
        return out + self._start()

    def on_detection(self, det: Detection) -> list[Message]:
        self.latest[det.cam] = _Seen(det.stamp_ns, det.seen, det.center if det.seen else None,
                                     det.score if det.seen else 0.0,
                                     det.seen and self._inside_image(det),
                                     det.heading if det.seen else None)
        self.now_ns = max(self.now_ns, det.stamp_ns)
        t = self.active
        if t is None:
            return []
        if det.seen and self.network is not None and det.cam in self.network.nodes:
            t.last_seen_ns = max(t.last_seen_ns, det.stamp_ns)
        if t.route is None:
            return self._start() or self.tick()
        broken = self._route_problem(t)
        if broken:
            return self._replan("unavailable", broken)
        if t.phase == "driving":
            out = self._check_handover(t)
            if out:
                return out
        elif t.phase == "settling" and det.cam == t.route.cameras[-1]:
            out = self._check_settled(t, det)
            if out:
                return out
        return self.tick()

    def on_status(self, status: Status) -> list[Message]:
        t = self.active
        if t is None or status.robot != self.robot:
            return []
        if (status.state == "failed" and status.detail.startswith("collision")
                and status.goal_id in ("", t.goal_id, t.sub_id)):
            return self._fail("collision", status.detail)
        if status.goal_id != t.sub_id or t.route is None:
            return []  # our own traversal statuses, or a superseded step
        t.acked = True
        last = t.step == len(t.route.cameras) - 1
        if status.state == "succeeded":
            if last:
                t.phase, t.settle_since, t.reached_ns = "settling", status.stamp_ns, \
                    status.stamp_ns
                return []
            if t.handover_wait_since is None:
                t.handover_wait_since = status.stamp_ns  # stopped at the handover point
            return self._check_handover(t)
        if status.state != "failed":
            return []
        detail = status.detail
        if detail.startswith("lost"):
            return self._replan("lost", f"camera {t.commanding} lost the robot")
        if detail.startswith("stuck"):
            # Commands did not move the detection: the robot is blocked, or that camera's
            # sighting is false. Start from another camera that sees it, if there is one.
            t.distrusted.add(t.commanding)
            return self._replan("stuck", f"camera {t.commanding}: {detail}")
        if detail.startswith(("unreachable", "bad target")):
            if last:
                return self._fail("no path", f"the target is not reachable in camera "
                                             f"{t.commanding}: {detail}")
            edge = t.route.edges[t.step]
            t.failed_edges.add((edge.src, edge.dst))
            return self._replan("handover", f"handover point {edge.src}->{edge.dst} not "
                                            f"reachable: {detail}")
        t.refused.add(t.commanding)  # no mask, or another refusal: do not use this camera
        return self._replan("unavailable", f"camera {t.commanding} refused: {detail}")

    def tick(self, now_ns: int | None = None) -> list[Message]:
        """Check the timeouts at message time ``now_ns`` (default: the newest stamp seen)."""
        if now_ns is not None:
            self.now_ns = max(self.now_ns, now_ns)
        t = self.active
        if t is None:
            return []
        now, s = self.now_ns, self.settings
        if now - t.start_ns > s.timeout_s * NS:
            return self._fail("timeout", f"not done {s.timeout_s:g} s after the goal")
        if t.route is None:
            if (self.network is not None and t.locate_since is not None
                    and now - t.locate_since > s.locate_timeout_s * NS):
                return self._fail("lost", f"no camera saw the robot for "
                                          f"{s.locate_timeout_s:g} s")
            return []
        if t.phase == "driving" and t.handover_wait_since is not None and \
                now - t.handover_wait_since > s.handover_timeout_s * NS:
            edge = t.route.edges[t.step]
            t.failed_edges.add((edge.src, edge.dst))
            return self._replan("handover", f"camera {edge.dst} did not see the robot "
                                            f"{s.handover_timeout_s:g} s after it reached "
                                            f"the handover point in {edge.src}")
        if now - t.last_seen_ns > s.lost_timeout_s * NS:
            return self._replan("lost", f"no camera saw the robot for {s.lost_timeout_s:g} s")
        if (s.ack_timeout_s > 0 and not t.acked
                and now - t.step_start_ns > s.ack_timeout_s * NS):
            t.refused.add(t.commanding)
            return self._replan("unavailable", f"no controller answered the step in camera "
                                               f"{t.commanding} for {s.ack_timeout_s:g} s")
        return []

    def abort(self, reason: str, detail: str) -> list[Message]:
        """End the traversal now (the operator's wall-clock backstop, a shutdown)."""
        if self.active is None:
            return []
        if reason == "aborted":
            return self._end("aborted", "aborted", detail, stop=True)
        return self._fail(reason, detail)

    # --- helpers: seeing -----------------------------------------------------------------
    def sees(self, cam: str) -> bool:
        """Whether ``cam``'s latest detection is seen and fresh."""
        seen = self.latest.get(cam)
        return (seen is not None and seen.seen
                and self.now_ns - seen.stamp_ns <= self.settings.fresh_s * NS)

    def unavailable(self, t: _Traversal | None = None) -> frozenset[str]:
        """Cameras not to use now: marked by the graph or others, silent, or refused."""
        silent = {cam for cam, seen in self.latest.items()
                  if self.now_ns - seen.stamp_ns > self.settings.camera_silent_s * NS}
        net = self.network.unavailable if self.network else frozenset()
        return net | self.marked_unavailable | silent | (t.refused if t else set())

    def _start_cameras(self, t: _Traversal, off: frozenset[str]) -> list[str]:
        """Cameras to plan from: available ones that see the robot now, without the weak
        sightings when a strong one exists (a false detection elsewhere, often just above
        the detector's threshold, must not pull the route away from the robot), without
        cameras whose controller made no progress, unless nothing else sees it, and without
        those whose image border cuts the robot while another sees it whole: half a robot
        at the edge of a view gives a poor centre and heading to steer by (a traversal
        started there drove into a wall beside the view's edge)."""
        assert self.network is not None
        seeing = [c for c in sorted(self.network.nodes) if c not in off and self.sees(c)]
        trusted = [c for c in seeing if c not in t.distrusted] or seeing
        if not trusted:
            return []
        best = max(self.latest[c].score for c in trusted)
        floor = self.settings.weak_sighting_ratio * best
        strong = [c for c in trusted if self.latest[c].score >= floor]
        return [c for c in strong if self._wholly_seen(c)] or strong

    def _unavailable_why(self, t: _Traversal) -> str:
        """``"; unavailable: 8 (silent), ..."`` for a no-path detail ("" when none is)."""
        why: dict[str, str] = {}
        net = self.network.unavailable if self.network else frozenset()
        for cam in sorted(self.unavailable(t)):
            if cam in t.refused:
                why[cam] = "its controller refused"
            elif cam in net or cam in self.marked_unavailable:
                why[cam] = "marked unavailable"
            else:
                seen = self.latest[cam]
                why[cam] = f"silent for {(self.now_ns - seen.stamp_ns) / NS:.1f} s"
        if t.failed_edges:
            why["handovers"] = "failed " + ", ".join(f"{a}->{b}" for a, b in
                                                      sorted(t.failed_edges))
        return ("; unavailable: " + ", ".join(f"{k} ({v})" for k, v in why.items())
                if why else "")

    def _route_problem(self, t: _Traversal) -> str:
        """Why the remaining route cannot be driven any more ("" if it can)."""
        if t.route is None or self.network is None:
            return ""
        off = self.unavailable(t)
        for cam in t.route.cameras[t.step:]:
            if cam not in self.network.nodes:
                return f"camera {cam} left the graph"
            if cam in off:
                return f"camera {cam} became unavailable"
        for edge in t.route.edges[t.step:]:
            if (edge.src, edge.dst) not in self.network.edges:
                return f"handover {edge.src}->{edge.dst} left the graph"
        return ""

    # --- helpers: planning and driving ---------------------------------------------------
    def _start(self) -> list[Message]:
        """Plan from the camera that sees the robot now and drive step 0, if possible."""
        t = self.active
        assert t is not None
        if self.network is None:
            if not t.said_waiting:
                t.said_waiting = True
                return [self._status("planning", "waiting for the camera graph")]
            return []
        if t.goal.cam not in self.network.nodes:
            return self._fail("no path", f"the target camera {t.goal.cam} is not in the graph")
        off = self.unavailable(t)
        candidates = self._start_cameras(t, off)
        if not candidates:
            return []  # keep locating; tick() fails as lost after locate_timeout_s
        began = self.timer()
        routes = [plan_route(self.network, c, t.goal.cam, mode=self.settings.mode,
                             times=self.times, unavailable=off,
                             excluded_edges=t.failed_edges) for c in candidates]
        t.compute_s += self.timer() - began
        found = [r for r in routes if r]
        if not found:
            why = routes[0].reason  # type: ignore[union-attr]
            return self._fail("no path", f"{why}{self._unavailable_why(t)}")
        # Best route; among equals keep the camera already in control (no needless switch).
        best = min(found, key=lambda r: (route_key(r, self.settings.mode),
                                         r.cameras[0] != t.commanding, r.cameras))
        t.route, t.step, t.attempt = best, 0, t.attempt + 1
        t.phase, t.locate_since = "driving", None
        if t.move_ns is None:
            t.move_ns = self.now_ns
        out: list[Message] = []
        plan = Plan(self.robot, t.goal_id, self.now_ns, best.steps((t.goal.u, t.goal.v)),
                    cost=float(best.handovers) if self.settings.mode == "handovers"
                    else best.expected_s)
        if self.publish_plan:
            out.append(plan)
        out += self._drive(t)
        out.append(self._status(
            "driving", f"route {'>'.join(best.cameras)}: {best.handovers} handover(s), "
                       f"~{best.expected_s:.1f} s expected, planned in "
                       f"{t.compute_s * 1e3:.2f} ms"))
        return out

    def _drive(self, t: _Traversal, heading: float | None = None) -> list[Message]:
        """Give the current step to its camera's controller (replacing any other), with the
        robot's image heading there where it is known (``Goal.heading``)."""
        assert t.route is not None
        step = t.route.steps((t.goal.u, t.goal.v))[t.step]
        t.sub_id = f"{t.goal_id}#{t.attempt}.{t.step}"
        t.commanding = step.cam
        t.acked = False
        t.step_start_ns = self.now_ns
        t.handover_wait_since = t.settle_since = None
        if not t.history or t.history[-1] != step.cam:
            t.history.append(step.cam)
        through = t.step < len(t.route.cameras) - 1  # a handover point: pass it at speed
        crossing = self._crossing(t) if through else {}
        aim = self._aim(t) if through and not crossing else None
        t.aimed = aim is not None or bool(crossing)
        return [Goal(self.robot, step.cam, step.u, step.v, t.sub_id, self.now_ns,
                     through=through, aim=aim, heading=heading, **crossing)]

    def _heading_across(self, edge: HandoverEdge, here: _Seen) -> float | None:
        """The robot's image heading in ``edge.dst`` from its detection ``here`` in
        ``edge.src``: a short step along it mapped through the edge's homography (both
        images see the plane of the robot's top, so the map holds for directions in it
        too). None without a heading or a homography, or where the map puts the robot more
        than ``heading_map_px`` from where the next camera sees it (a map fitted badly
        there)."""
        there = self.latest.get(edge.dst)
        if (here.heading is None or here.center is None or len(edge.homography) != 9
                or there is None or there.center is None
                or self.settings.heading_map_px <= 0):
            return None
        step = HEADING_STEP_PX * np.array([math.cos(here.heading), math.sin(here.heading)])
        mapped, _scale = map_points(edge.homography, np.array([here.center,
                                                               here.center + step]))
        if not np.isfinite(mapped).all():
            return None
        if math.dist(mapped[0], there.center) > self.settings.heading_map_px:
            return None
        du, dv = mapped[1] - mapped[0]
        return math.atan2(dv, du) if math.hypot(du, dv) > 1e-6 else None

    def _crossing(self, t: _Traversal) -> dict[str, Any]:
        """The Goal fields of a handover step's crossing (``handover_exits``): the next
        camera, its target, the edge's homography and an even sample of its co-detections;
        {} when off or the edge has no homography or co-detections."""
        assert t.route is not None
        edge = t.route.edges[t.step]
        if not (self.settings.handover_exits and len(edge.homography) == 9
                and edge.cluster_px):
            return {}
        nxt = t.route.steps((t.goal.u, t.goal.v))[t.step + 1]
        every = -(-len(edge.cluster_px) // self.settings.max_exits)
        exits = tuple((round(u, 2), round(v, 2)) for u, v in edge.cluster_px[::every])
        return {"next_cam": edge.dst, "next_target": (nxt.u, nxt.v),
                "homography": edge.homography, "exits": exits}

    def _aim(self, t: _Traversal) -> tuple[float, float] | None:
        """Where the next step's target lies in the current camera's image, through the
        edge's homography, as far towards it as the overlap goes (:meth:`_overlap_end`);
        None without a homography, or with ``aim_through_overlap`` off."""
        assert t.route is not None
        if not self.settings.aim_through_overlap:
            return None
        edge = t.route.edges[t.step]
        nxt = t.route.steps((t.goal.u, t.goal.v))[t.step + 1]
        point = map_point(invert_homography(edge.homography), (nxt.u, nxt.v))
        if point is None:
            return None
        point = self._overlap_end(edge, point)
        return round(point[0], 2), round(point[1], 2)

    def _overlap_end(self, edge: HandoverEdge, aim: tuple[float, float]
                     ) -> tuple[float, float]:
        """The last point on the way from the handover point towards ``aim`` that is still
        in the edge's overlap (``overlap_px`` of one of its co-detections), or ``aim`` when
        the edge has none. Past the overlap the robot would only drive away from where the
        next camera can take over (beside a doorway that the next camera's path leads
        back through, say)."""
        if not edge.cluster_px:
            return aim
        start = np.asarray(edge.src_px, np.float64)
        way = np.asarray(aim, np.float64) - start
        length = float(np.hypot(*way))
        if length < 1.0:
            return aim
        steps = min(math.floor(length), 2000)  # 1 px steps (an aim can be far off the image)
        last = start
        for first in range(0, steps + 1, 64):  # in chunks: the way usually leaves soon
            k = np.arange(first, min(first + 64, steps + 1))
            points = start + k[:, None] / length * way
            out = np.flatnonzero(~self._near_cluster(edge, points))
            if len(out):
                if out[0] > 0:
                    last = points[out[0] - 1]
                break
            last = points[-1]
        return float(last[0]), float(last[1])

    def _check_handover(self, t: _Traversal) -> list[Message]:
        assert t.route is not None
        if t.step >= len(t.route.edges):
            return []
        edge = t.route.edges[t.step]
        here = self.latest.get(edge.src)
        if not self.sees(edge.src) or here is None or here.center is None:
            return []
        to_point = math.dist(here.center, edge.src_px)
        near = to_point <= self.settings.handover_radius_px
        # Stopped at the end of an aimed drive (see _aim) counts as at the point.
        at_point = near or (t.aimed and t.handover_wait_since is not None)
        by_point = self._target_by_point(t, edge)
        # The overlap test scans the edge's co-detections: only where it can matter.
        anywhere_in_overlap = self.settings.early_in_overlap  # not only onto the last step
        overlap = ((t.aimed or by_point or anywhere_in_overlap)
                   and self._in_overlap(edge, here.center) and self._wholly_seen(edge.dst))
        near_point = to_point <= self.settings.early_handover_px
        early = (((near_point or (t.aimed and overlap))
                 and (self._ahead_in_next(t, edge) or (by_point and overlap)))
                 or (near_point and anywhere_in_overlap and overlap))
        if (at_point or early) and self._can_take_over(edge):
            self.times.observe_edge(edge.src, edge.dst,
                                    (self.now_ns - t.step_start_ns) / NS)
            t.handovers += 1
            t.step += 1
            out = self._drive(t, heading=self._heading_across(edge, here))
            out.append(self._status("handover", f"handover {edge.src} -> {edge.dst}"))
            return out
        if near and t.handover_wait_since is None:
            t.handover_wait_since = self.now_ns
        return []

    def _can_take_over(self, edge: HandoverEdge) -> bool:
        """Whether the next camera sees the robot now, as strongly as a start camera must
        (at least ``weak_sighting_ratio`` of the score in the camera in control): a false
        detection there must not take the robot over."""
        if not self.sees(edge.dst):
            return False
        return (self.latest[edge.dst].score
                >= self.settings.weak_sighting_ratio * self.latest[edge.src].score)

    def _in_overlap(self, edge: HandoverEdge, center: tuple[float, float]) -> bool:
        """Whether ``center`` (px in the edge's source camera) lies in the overlap the edge
        was learned from. Elsewhere a sighting by the next camera (the robot far away,
        through a doorway, say) is no place to hand over at."""
        return bool(self._near_cluster(edge, np.asarray([center], np.float64))[0])

    def _near_cluster(self, edge: HandoverEdge, points: np.ndarray) -> np.ndarray:
        """Per point (rows u, v px in the source camera): within ``overlap_px`` of one of
        the edge's co-detections (all False for an edge without them)."""
        if not edge.cluster_px:
            return np.zeros(len(points), bool)
        cluster = np.asarray(edge.cluster_px, np.float64)
        d2 = ((points[:, None, :] - cluster[None]) ** 2).sum(-1).min(1)
        return d2 <= self.settings.overlap_px ** 2

    def _wholly_seen(self, cam: str) -> bool:
        seen = self.latest.get(cam)
        return seen is not None and seen.whole

    def _inside_image(self, det: Detection) -> bool:
        """Whether the detection box lies inside its image, ``border_px`` clear of the
        edges (a robot cut by the border is detected, but not well)."""
        if det.bbox is None or det.width <= 0 or det.height <= 0:
            return False
        b = self.settings.border_px
        x0, y0, x1, y1 = det.bbox
        return x0 >= b and y0 >= b and x1 <= det.width - 1 - b and y1 <= det.height - 1 - b

    def _target_by_point(self, t: _Traversal, edge: HandoverEdge) -> bool:
        """Whether the edge leads onto the last step and the target lies within
        ``target_by_point_px`` of the edge's point in the last camera. "Ahead" (below) then
        holds only that close to the target, where the robot arrives at cruise speed on its
        way to the point and has to turn back; from the overlap the last camera drives
        straight to the target instead."""
        assert t.route is not None
        if t.step + 1 != len(t.route.edges):
            return False
        return math.dist(edge.dst_px, (t.goal.u, t.goal.v)) \
            <= self.settings.target_by_point_px

    def _ahead_in_next(self, t: _Traversal, edge: HandoverEdge) -> bool:
        """Whether the next camera sees the robot at least as close to its own target as the
        handover point is (straight image distance): handing over there cuts the corner the
        handover point would make."""
        there = self.latest.get(edge.dst)
        if there is None or there.center is None or t.route is None:
            return False
        nxt = t.route.steps((t.goal.u, t.goal.v))[t.step + 1]
        target = (nxt.u, nxt.v)
        return math.dist(there.center, target) <= math.dist(edge.dst_px, target)

    def _check_settled(self, t: _Traversal, det: Detection) -> list[Message]:
        assert t.settle_since is not None and t.route is not None
        if not det.seen or det.center is None:
            return []
        if det.stamp_ns - t.settle_since < self.settings.settle_s * NS:
            return []
        error = math.dist(det.center, (t.goal.u, t.goal.v))
        if error <= self.settings.success_radius_px:
            reached = t.reached_ns if t.reached_ns is not None else det.stamp_ns
            self.times.observe_final(t.route.cameras[-1], (reached - t.step_start_ns) / NS)
            return self._end("succeeded", "", f"stopped {error:.1f} px from the target "
                                              f"after {t.handovers} handover(s)",
                             error_px=error, stop=False, end_ns=reached)
        # Drifted off after stopping: drive to the target again (timeout_s bounds this).
        t.phase = "driving"
        out = self._drive(t)
        out.append(self._status("driving", f"stopped {error:.1f} px from the target; "
                                           "correcting"))
        return out

    def _replan(self, trigger: str, why: str) -> list[Message]:
        t = self.active
        assert t is not None
        t.replans += 1
        if t.replans > self.settings.max_replans:
            reason = trigger if trigger in ("lost", "stuck") else "no path"
            return self._fail(reason, f"{why} (after {self.settings.max_replans} re-plans)")
        t.route, t.phase, t.locate_since = None, "locating", self.now_ns
        t.last_seen_ns = self.now_ns  # a fresh lost budget for the new route
        out = [self._status("planning", f"re-planning ({trigger}): {why}")]
        started = self._start()
        if not started and t.commanding:
            out += self._stop(t)  # nobody sees the robot: stop it while locating
        return out + started

    # --- helpers: ending -----------------------------------------------------------------
    def _stop(self, t: _Traversal) -> list[Message]:
        """Stop every controller: a goal for no camera (each controller drops its target
        with a zero command) and a zero command of our own in case none is running."""
        t.commanding = ""
        t.sub_id = f"{t.goal_id}#stop"
        self._seq += 1
        return [Goal(self.robot, "", 0.0, 0.0, t.sub_id, self.now_ns),
                CmdVel(self.robot, 0.0, 0.0, self.now_ns, self._seq, "")]

    def _fail(self, reason: str, detail: str) -> list[Message]:
        assert reason in FAILURE_REASONS, reason
        return self._end("failed", reason, detail, stop=True)

    def _end(self, state: str, reason: str, detail: str, *, error_px: float | None = None,
             stop: bool = True, end_ns: int | None = None) -> list[Message]:
        t = self.active
        assert t is not None
        text = f"{reason}: {detail}" if reason else detail
        status = self._status(state, text)  # before stopping: names the camera in control
        if end_ns is not None and end_ns < status.stamp_ns:
            status = replace(status, ended_ns=end_ns)
        out: list[Message] = self._stop(t) if stop and t.commanding else []
        out.append(status)
        if error_px is None and t.route is not None:
            last = self.latest.get(t.route.cameras[-1])
            if last is not None and last.center is not None and self.sees(t.route.cameras[-1]):
                error_px = math.dist(last.center, (t.goal.u, t.goal.v))
        self.outcomes.append(Outcome(
            t.goal_id, state, reason, detail, t.start_ns, t.move_ns,
            self.now_ns if end_ns is None else end_ns, t.handovers, t.replans, error_px,
            tuple(t.history), t.compute_s))
        self.finished += 1
        self.active = None
        return out

    def _status(self, state: str, detail: str = "") -> Status:
        assert state in STATUS_STATES
        t = self.active
        assert t is not None
        steps = len(t.route.cameras) if t.route else 0
        return Status(self.robot, self.now_ns, state, t.goal_id, t.commanding, t.step, steps,
                      detail, handovers=t.handovers)
