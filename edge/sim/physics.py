"""Differential-drive physics of the simulated robot, with collisions.

Units: metres, seconds, radians; time stamps in integer nanoseconds. The robot is a
unicycle: pose (x, y, theta) with theta counter-clockwise from world +x, body velocities
v (forward, m/s) and w (counter-clockwise, rad/s). Each fixed step first moves the actual
velocities towards the held command, bounded by the acceleration limits, then clips them
to the speed limits, adds actuation noise while moving, and integrates the exact arc.

Obstacles are rotated rectangles in the floor plane (solid wall stretches and furniture).
The robot footprint is a circle. A step whose end pose would overlap an obstacle is not
taken: the base stays at the last free pose and both velocities drop to zero. One
:class:`Collision` is recorded per contact episode (the first blocked step after a free
one; the episode ends when the base is 1 cm clear again), so a robot pushing against
a wall does not flood the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from edge.sim.scenario import RGB, RobotSpec, Scenario

CONTACT_RELEASE = 0.01  # m of clearance that ends a contact episode


@dataclass(frozen=True)
class Obstacle:
    """A box standing on the floor: centre, half extents along its own axes, yaw."""

    name: str  # "wall[i].j" (solid stretch j of wall i) or "furniture:<id>"
    kind: str  # "wall" | "furniture"
    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float
    height: float
    color: RGB | None = None  # furniture only; wall faces take the facing room's look


@dataclass(frozen=True)
class Collision:
    time_ns: int
    pose: tuple[float, float, float]  # last free pose, where the base stopped
    obstacle: str  # Obstacle.name


def scenario_obstacles(sc: Scenario) -> list[Obstacle]:
    """Solid wall stretches (openings removed) and furniture boxes of a scenario."""
    out: list[Obstacle] = []
    for i, w in enumerate(sc.walls):
        (x0, y0), (x1, y1) = w.start, w.end
        length = w.length
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        yaw = math.atan2(uy, ux)
        solid, s = [], 0.0
        for s0, s1 in w.openings:
            solid.append((s, s0))
            s = s1
        solid.append((s, length))
        for j, (a, b) in enumerate(p for p in solid if p[1] - p[0] > 1e-6):
            # Extend each stretch by half a thickness at real wall ends so corners close.
            a_ext = a - w.thickness / 2 if a == 0 else a
            b_ext = b + w.thickness / 2 if b == length else b
            m = (a_ext + b_ext) / 2
            out.append(Obstacle(f"wall[{i}].{j}", "wall", x0 + ux * m, y0 + uy * m,
                                (b_ext - a_ext) / 2, w.thickness / 2, yaw, w.height))
    for f in sc.furniture:
        out.append(Obstacle(f"furniture:{f.id}", "furniture", f.center[0], f.center[1],
                            f.size[0] / 2, f.size[1] / 2, f.yaw, f.height, f.color))
    return out


class ObstacleSet:
    """Vectorised circle-vs-rotated-rectangle tests over all obstacles."""

    def __init__(self, obstacles: list[Obstacle]):
        self.obstacles = obstacles
        a = np.array([[o.cx, o.cy, math.cos(o.yaw), math.sin(o.yaw), o.hx, o.hy]
                      for o in obstacles]).reshape(-1, 6)
        self.cx, self.cy, self.c, self.s, self.hx, self.hy = a.T

    def clearance(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Distance (m) from points to each obstacle, shape (..., n_obstacles); 0 inside."""
        dx = np.asarray(x, dtype=np.float64)[..., None] - self.cx
        dy = np.asarray(y, dtype=np.float64)[..., None] - self.cy
        lx = np.abs(self.c * dx + self.s * dy) - self.hx
        ly = np.abs(-self.s * dx + self.c * dy) - self.hy
        return np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))

    def hit(self, x: float, y: float, radius: float) -> int:
        """Index of the obstacle a circle at (x, y) overlaps (nearest), or -1."""
        if not self.obstacles:
            return -1
        d = self.clearance(x, y)
        k = int(np.argmin(d))
        return k if d[k] < radius else -1


def _approach(current: float, target: float, max_delta: float) -> float:
    return current + max(-max_delta, min(max_delta, target - current))


class DiffDrive:
    """Unicycle base with velocity / acceleration limits, noise and collisions."""

    def __init__(self, spec: RobotSpec, obstacles: ObstacleSet, pose: tuple[float, float, float],
                 rng: np.random.Generator, step_s: float = 0.005):
        self.spec, self.obstacles, self.rng, self.step_s = spec, obstacles, rng, step_s
        self.x, self.y, self.theta = pose
        self.v = self.w = 0.0
        self.v_cmd = self.w_cmd = 0.0
        self.in_contact = False

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.theta

    def set_command(self, v: float, w: float) -> None:
        self.v_cmd = max(-self.spec.max_linear, min(self.spec.max_linear, float(v)))
        self.w_cmd = max(-self.spec.max_angular, min(self.spec.max_angular, float(w)))

    def collides(self, x: float, y: float) -> str | None:
        k = self.obstacles.hit(x, y, self.spec.radius)
        return None if k < 0 else self.obstacles.obstacles[k].name

    def place(self, x: float, y: float, theta: float) -> None:
        hit = self.collides(x, y)
        if hit is not None:
            raise ValueError(f"pose ({x:.3f}, {y:.3f}) collides with {hit}")
        self.x, self.y, self.theta = float(x), float(y), _wrap(float(theta))
        self.v = self.w = 0.0
        self.in_contact = False

    def advance(self, dt_s: float, t0_ns: int) -> list[Collision]:
        """Integrate dt_s seconds in equal sub-steps of at most step_s; return new collisions."""
        n = max(1, math.ceil(dt_s / self.step_s - 1e-9))
        h = dt_s / n
        sp = self.spec
        noise = self.rng.standard_normal((n, 2)) * (sp.noise_linear_std, sp.noise_angular_std)
        events = []
        for i in range(n):
            self.v = _approach(self.v, self.v_cmd, sp.linear_accel * h)
            self.w = _approach(self.w, self.w_cmd, sp.angular_accel * h)
            if self.v == 0.0 and self.w == 0.0:
                continue
            v = self.v + float(noise[i, 0])
            w = self.w + float(noise[i, 1])
            th = self.theta
            if abs(w) > 1e-9:
                nx = self.x + v / w * (math.sin(th + w * h) - math.sin(th))
                ny = self.y - v / w * (math.cos(th + w * h) - math.cos(th))
            else:
                nx = self.x + v * h * math.cos(th)
                ny = self.y + v * h * math.sin(th)
            hit = self.collides(nx, ny) if (nx, ny) != (self.x, self.y) else None
            if hit is not None:
                if not self.in_contact:
                    t_ns = t0_ns + round((i + 1) * h * 1e9)
                    events.append(Collision(t_ns, self.pose, hit))
                self.in_contact = True
                self.v = self.w = 0.0
                continue
            self.x, self.y, self.theta = nx, ny, _wrap(th + w * h)
            # Hysteresis: the contact episode ends once the base is clearly free again.
            if self.in_contact and self.obstacles.hit(nx, ny, sp.radius + CONTACT_RELEASE) < 0:
                self.in_contact = False
        return events


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
