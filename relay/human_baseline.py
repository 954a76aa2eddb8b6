"""The human baseline of the experiment: a driver with perfect knowledge of the building.

The paper compares each traversal with a person driving the same robot at the same maximum
speed while looking at it. Here that driver knows the simulator's true floor plan and
follows the *shortest collision-free path* from the start to the goal: the robot's centre
stays on the floor (inside a room polygon) and at least ``radius + margin`` from every
obstacle (solid wall stretches and furniture boxes, as the physics sees them).

The path is found exactly up to the rounding of obstacle corners: each obstacle inflated by
``radius + margin`` is a rounded rectangle, replaced by the polygon circumscribing it with
``corner_vertices`` vertices per corner (so every path found is collision-free, and where it
bends around a corner arc it is at most ``tan(x) / x - 1`` longer there, ``x = 45 deg /
corner_vertices``: 1.3 % of the arc's length for 4). The shortest path among polygons runs
through their vertices: A* over the visibility graph of those vertices and of the floor
polygons' corners, segments checked exactly against every box and sampled against the floor.

Time at the robot's limits (its :class:`~edge.sim.scenario.RobotSpec`): ``time_s`` turns
on the spot from the start heading towards the first leg at ``max_angular``, then drives
the whole path at ``max_linear`` with one acceleration at the start and one braking at the
end (``linear_accel``), taking the corners without slowing down -- a lower bound on what a
human achieves, so the comparison is never flattering to the system.
``stop_turn_time_s`` is the stricter reading of a differential drive: stop, turn on the spot
and accelerate again at every corner.

This module is the scorer, not the system: it reads the simulator's ground truth and may
import ``edge.sim``; nothing under ``operators/`` may import it (tests/test_isolation.py).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from edge.sim.physics import Obstacle, scenario_obstacles
from edge.sim.scenario import RobotSpec, Scenario

Point = tuple[float, float]
TOLERANCE_M = 1e-7  # numerical slack for segments tangent to an inflated corner
FLOOR_STEP_M = 0.05  # spacing of the floor checks along a segment


class BaselineError(ValueError):
    """A start or goal the driver cannot use (off the floor, inside an obstacle)."""


@dataclass(frozen=True)
class HumanDrive:
    """The baseline for one traversal."""

    length_m: float
    time_s: float  # turn once, then the whole path at top speed (see the module docstring)
    stop_turn_time_s: float  # stop and turn on the spot at every corner
    waypoints: tuple[Point, ...]


class FloorPlan:
    """Obstacles and floor of a building, and shortest collision-free paths across it."""

    def __init__(self, obstacles: Sequence[Obstacle], floor: Sequence[Sequence[Point]],
                 radius: float, margin: float = 0.02, corner_vertices: int = 4) -> None:
        if not (radius > 0 and margin >= 0 and corner_vertices >= 1):
            raise ValueError("radius must be > 0, margin >= 0 and corner_vertices >= 1")
        if not floor:
            raise ValueError("a floor plan needs at least one floor polygon")
        self.obstacles = list(obstacles)
        self.floor = [np.asarray(poly, dtype=np.float64) for poly in floor]
        self.radius, self.margin = float(radius), float(margin)
        self.inflate = self.radius + self.margin
        a = np.array([[o.cx, o.cy, math.cos(o.yaw), math.sin(o.yaw), o.hx, o.hy]
                      for o in self.obstacles], dtype=np.float64).reshape(-1, 6)
        self._cx, self._cy, self._c, self._s, self._hx, self._hy = a.T
        self.vertices = np.vstack([self._corner_vertices(corner_vertices),
                                   self._floor_vertices()])

    @classmethod
    def from_scenario(cls, scenario: Scenario, margin: float = 0.02,
                      corner_vertices: int = 4) -> FloorPlan:
        return cls(scenario_obstacles(scenario), [r.polygon for r in scenario.rooms],
                   scenario.robot.radius, margin, corner_vertices)

    # --- geometry ----------------------------------------------------------------------------
    def clearance(self, x: float, y: float) -> float:
        """Distance (m) from a point to the nearest obstacle (inf without obstacles)."""
        if not self.obstacles:
            return math.inf
        lx, ly = self._local(np.array([x]), np.array([y]))
        d = np.hypot(np.maximum(np.abs(lx) - self._hx, 0), np.maximum(np.abs(ly) - self._hy, 0))
        return float(d.min())

    def on_floor(self, points: np.ndarray) -> np.ndarray:
        """Which of the points (M, 2) lie inside some floor polygon (even-odd rule)."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        inside = np.zeros(len(points), dtype=bool)
        x, y = points[:, 0], points[:, 1]
        for poly in self.floor:
            here = np.zeros(len(points), dtype=bool)
            for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
                crosses = (y0 > y) != (y1 > y)
                with np.errstate(divide="ignore", invalid="ignore"):
                    x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                here ^= crosses & (x < x_at)
            inside |= here
        return inside

    def _local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (...,) into every obstacle's frame: arrays (..., n_obstacles)."""
        dx, dy = x[..., None] - self._cx, y[..., None] - self._cy
        return self._c * dx + self._s * dy, -self._s * dx + self._c * dy

    def segments_clear(self, p: Point, qs: np.ndarray) -> np.ndarray:
        """For segments p -> q (q in qs, (V, 2)): at least ``inflate`` from every obstacle."""
        qs = np.atleast_2d(qs)
        if not self.obstacles:
            return np.ones(len(qs), dtype=bool)
        ax, ay = self._local(np.full(len(qs), p[0]), np.full(len(qs), p[1]))
        bx, by = self._local(qs[:, 0], qs[:, 1])
        hx, hy = self._hx, self._hy
        # Two disjoint convex sets are closest at a vertex of one: the segment's end points
        # against the box, the box's corners against the segment.
        dist = np.minimum(_point_box(ax, ay, hx, hy), _point_box(bx, by, hx, hy))
        for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            dist = np.minimum(dist, _point_segment(sx * hx, sy * hy, ax, ay, bx, by))
        hits = _segment_hits_box(ax, ay, bx, by, hx, hy)
        dist = np.where(hits, 0.0, dist)
        return (dist >= self.inflate - TOLERANCE_M).all(axis=1)

    def segment_on_floor(self, p: Point, q: Point) -> bool:
        n = max(2, math.ceil(math.dist(p, q) / FLOOR_STEP_M) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = (1 - t) * np.asarray(p) + t * np.asarray(q)
        return bool(self.on_floor(pts).all())

    def check_point(self, point: Point, what: str) -> None:
        if not self.on_floor(np.array([point]))[0]:
            raise BaselineError(f"the {what} ({point[0]:.3f}, {point[1]:.3f}) is not on the "
                                "floor")
        if self.clearance(*point) < self.radius:
            raise BaselineError(f"the {what} ({point[0]:.3f}, {point[1]:.3f}) collides with "
                                "an obstacle")

    def _corner_vertices(self, per_corner: int) -> np.ndarray:
        """Vertices of the polygons circumscribing every inflated obstacle, on free floor."""
        out = []
        reach = self.inflate * (1 + 1e-6) / math.cos(math.pi / (4 * per_corner))
        for o in self.obstacles:
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            for k, (sx, sy) in enumerate(((1, 1), (-1, 1), (-1, -1), (1, -1))):
                base = k * math.pi / 2  # the corner's arc spans base .. base + 90 deg
                for j in range(per_corner):
                    a = base + (j + 0.5) * (math.pi / 2) / per_corner
                    lx, ly = sx * o.hx + reach * math.cos(a), sy * o.hy + reach * math.sin(a)
                    out.append((o.cx + c * lx - s * ly, o.cy + s * lx + c * ly))
        if not out:
            return np.zeros((0, 2))
        pts = np.array(out)
        free = self.on_floor(pts) & np.array(
            [self.clearance(x, y) >= self.inflate - TOLERANCE_M for x, y in pts], dtype=bool)
        return pts[free]

    def _floor_vertices(self) -> np.ndarray:
        """Corners of the floor polygons, 1 mm inside the floor: where a path bends around
        a floor edge that has no wall."""
        out = []
        for poly in self.floor:
            for k, v in enumerate(poly):
                a, b = poly[k - 1] - v, poly[(k + 1) % len(poly)] - v
                bisector = a / np.linalg.norm(a) + b / np.linalg.norm(b)
                norm = np.linalg.norm(bisector)
                if norm < 1e-9:
                    continue  # a straight corner: no bend can happen there
                for sign in (1.0, -1.0):
                    q = v + sign * 1e-3 * bisector / norm
                    if (self.on_floor(q[None])[0]
                            and self.clearance(float(q[0]), float(q[1])) >= self.inflate):
                        out.append(q)
        return np.array(out).reshape(-1, 2)

    # --- search ------------------------------------------------------------------------------
    def shortest_path(self, start: Point, goal: Point) -> tuple[float, tuple[Point, ...]]:
        """Length (m) and waypoints of the shortest collision-free path; BaselineError if
        there is none. Start and goal need only the bare radius of clearance (the robot
        stood there); the margin applies on the way."""
        self.check_point(start, "start")
        self.check_point(goal, "goal")
        nodes = np.vstack([np.array([start, goal], dtype=np.float64), self.vertices])
        near_end = [self.clearance(*start), self.clearance(*goal)]
        inflate = self.inflate
        if min(near_end) < inflate:  # an end inside the margin: relax it for this search
            self.inflate = min(near_end)
        try:
            return self._astar(nodes)
        finally:
            self.inflate = inflate

    def _astar(self, nodes: np.ndarray) -> tuple[float, tuple[Point, ...]]:
        goal = nodes[1]
        n = len(nodes)
        g = np.full(n, math.inf)
        g[0] = 0.0
        parent = np.full(n, -1)
        closed = np.zeros(n, dtype=bool)
        heap = [(float(np.linalg.norm(nodes[0] - goal)), 0)]
        while heap:
            _f, i = heapq.heappop(heap)
            if closed[i]:
                continue
            if i == 1:
                path = [1]
                while path[-1] != 0:
                    path.append(int(parent[path[-1]]))
                pts = tuple((float(nodes[k][0]), float(nodes[k][1])) for k in reversed(path))
                return float(g[1]), pts
            closed[i] = True
            p = (float(nodes[i][0]), float(nodes[i][1]))
            open_idx = np.flatnonzero(~closed)
            d = np.linalg.norm(nodes[open_idx] - nodes[i], axis=1)
            better = g[i] + d < g[open_idx]
            open_idx, d = open_idx[better], d[better]
            if len(open_idx) == 0:
                continue
            visible = self.segments_clear(p, nodes[open_idx])
            for j, dj in zip(open_idx[visible], d[visible], strict=True):
                q = (float(nodes[j][0]), float(nodes[j][1]))
                if not self.segment_on_floor(p, q):
                    continue
                g[j] = g[i] + dj
                parent[j] = i
                heapq.heappush(heap, (g[j] + float(np.linalg.norm(nodes[j] - goal)), int(j)))
        raise BaselineError("no collision-free path between the start and the goal")


def human_drive(plan: FloorPlan, start: tuple[float, float, float], goal: Point,
                robot: RobotSpec) -> HumanDrive:
    """The baseline from pose ``start`` (x, y m, theta rad) to the point ``goal`` (m)."""
    length, waypoints = plan.shortest_path((start[0], start[1]), goal)
    legs = list(itertools.pairwise(waypoints))
    headings = [math.atan2(q[1] - p[1], q[0] - p[0]) for p, q in legs if p != q]
    turns = [abs(_wrap(b - a)) for a, b in zip([start[2], *headings], headings, strict=False)]
    first_turn = turns[0] if turns else 0.0

    def drive_s(distance: float) -> float:
        """Accelerate, cruise, brake over ``distance`` within the speed and accel limits."""
        v, a = robot.max_linear, robot.linear_accel
        if distance >= v * v / a:
            return distance / v + v / a
        return 2.0 * math.sqrt(distance / a)

    time_s = first_turn / robot.max_angular + drive_s(length)
    stop_turn_s = (sum(turns) / robot.max_angular
                   + sum(drive_s(math.dist(p, q)) for p, q in legs))
    return HumanDrive(length, time_s, stop_turn_s, waypoints)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _point_box(x: np.ndarray, y: np.ndarray, hx: np.ndarray, hy: np.ndarray) -> np.ndarray:
    return np.hypot(np.maximum(np.abs(x) - hx, 0), np.maximum(np.abs(y) - hy, 0))


def _point_segment(px, py, ax, ay, bx, by) -> np.ndarray:
    dx, dy = bx - ax, by - ay
    length2 = dx * dx + dy * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(length2 > 0, ((px - ax) * dx + (py - ay) * dy) / length2, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(ax + t * dx - px, ay + t * dy - py)


def _segment_hits_box(ax, ay, bx, by, hx, hy) -> np.ndarray:
    """Liang-Barsky: does segment a -> b meet the box |x| <= hx, |y| <= hy?"""
    dx, dy = bx - ax, by - ay
    t0 = np.zeros_like(ax)
    t1 = np.ones_like(ax)
    ok = np.ones(ax.shape, dtype=bool)
    for p, q in ((-dx, ax + hx), (dx, hx - ax), (-dy, ay + hy), (dy, hy - ay)):
        parallel = p == 0
        ok &= ~(parallel & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        t0 = np.where(~parallel & (p < 0), np.maximum(t0, t), t0)
        t1 = np.where(~parallel & (p > 0), np.minimum(t1, t), t1)
    return ok & (t0 <= t1)


class HumanBaseline:
    """The experiment's human row for one scenario: its floor plan and its robot's limits.

    ``time_s`` fits :meth:`relay.experiment.TraversalRunner.human_time_s`: destinations
    carry their floor point (``Destination.world``, the scorer's ground truth). The robot's
    heading at a destination is not part of the protocol, so the driver starts facing the
    first leg (no initial turn) unless a heading is given to :meth:`drive`.
    """

    def __init__(self, scenario: Scenario, margin: float = 0.02) -> None:
        self.plan = FloorPlan.from_scenario(scenario, margin)
        self.robot = scenario.robot

    def drive(self, start: Point, goal: Point, heading: float | None = None) -> HumanDrive:
        if heading is None:
            _length, waypoints = self.plan.shortest_path(start, goal)
            nxt = waypoints[1] if len(waypoints) > 1 else goal
            heading = math.atan2(nxt[1] - start[1], nxt[0] - start[0])
        return human_drive(self.plan, (start[0], start[1], heading), goal, self.robot)

    def path_gap(self, start: Point, goal: Point,
                 robot_path: Sequence[Sequence[float]]) -> tuple[float, float, float]:
        """A robot's true path (rows x, y m) against the shortest one between its ends'
        destinations: (its length m, the shortest path's m, the difference in s at the
        robot's top speed)."""
        robot_m = sum(math.dist(a[:2], b[:2]) for a, b in itertools.pairwise(robot_path))
        human_m = self.plan.shortest_path(start, goal)[0]
        return robot_m, human_m, (robot_m - human_m) / self.robot.max_linear

    def time_s(self, src, dst) -> float:
        """One traversal, starting faced along its first leg (no initial turn)."""
        for d in (src, dst):
            if d.world is None:
                raise BaselineError(f"destination {d.index} needs its floor point "
                                    "(Destination.world) for the human baseline")
        return self.drive(src.world, dst.world).time_s

    def cycle_times(self, destinations) -> list[float]:
        """The human row of a cycle: traversal ``i`` from destination ``i`` to ``i + 1`` (the
        last back to the first), each starting with the heading the driver arrived with at
        its start (the direction of the last leg of the path into it), as the system's
        robot starts each traversal facing wherever it stopped."""
        n = len(destinations)
        for d in destinations:
            if d.world is None:
                raise BaselineError(f"destination {d.index} needs its floor point "
                                    "(Destination.world) for the human baseline")
        out = []
        for i in range(n):
            src, dst = destinations[i].world, destinations[(i + 1) % n].world
            heading = self.arrival_heading(destinations[i - 1].world, src)
            out.append(human_drive(self.plan, (src[0], src[1], heading), dst,
                                   self.robot).time_s)
        return out

    def start_heading(self, destinations: Sequence, index: int) -> float:
        """The heading (rad) to set the robot down with at ``destinations[index]``: as the
        driver arrives there from the cycle's previous destination (0 without one), so that
        the first traversal starts as the human row's does."""
        if len(destinations) < 2:
            return 0.0
        before, here = destinations[index - 1].world, destinations[index].world
        if before is None or here is None:
            return 0.0
        return self.arrival_heading(before, here)

    def arrival_heading(self, start: Point, goal: Point) -> float:
        """The heading (rad) the driver arrives at ``goal`` with from ``start``: that of the
        shortest path's last leg. The experiment sets the robot down at its first
        destination facing so, as the human row's first traversal starts."""
        path = self.plan.shortest_path(start, goal)[1]
        (x0, y0), (x1, y1) = path[-2], path[-1]
        return math.atan2(y1 - y0, x1 - x0)
