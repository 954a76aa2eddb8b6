"""The simulated building: cameras, robot physics, rendering and ground truth.

Pure logic, no transport: a Zenoh process wraps :class:`World`. Time is simulated
(``time_ns`` since start) and only advances in :meth:`World.step`; frames and truth are
functions of the current state, so rendering never changes the trajectory.

Conventions (see :mod:`edge.sim.geometry`): world x, y on the floor, z up, metres; pose
theta counter-clockwise from +x, radians; pixels u right, v down, centres at integers.

Robot truth in a camera (:class:`RobotTruth`):

- ``center``: projection of the base centre at the top of the base (x, y, base_height),
  the point a detector's box centre best matches; ``contact``: projection of (x, y, 0).
- ``heading_img``: atan2(dv, du) of the image vector from ``center`` to the projection of
  the point 0.2 m ahead at the same height (radians; 0 = image right, pi/2 = image down).
- ``visible_fraction``: robot silhouette pixels inside the image and not occluded by the
  static scene, over all silhouette pixels of the robot (including off-image ones).
- ``visible``: visible_fraction >= 0.3 and ``center`` inside the image.
- ``bbox``: (x0, y0, x1, y1) of the visible silhouette in continuous pixel coordinates
  (a box covering pixel columns a..b spans a - 0.5 .. b + 0.5), or None.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge.sim.geometry import CameraModel
from edge.sim.physics import Collision, DiffDrive, ObstacleSet, scenario_obstacles
from edge.sim.render import (
    FLOOR,
    FloorMap,
    NoiseBank,
    RobotLayer,
    StaticView,
    composite,
    render_robot,
    render_static,
)
from edge.sim.scenario import Scenario, ScenarioError

VISIBLE_FRACTION = 0.3  # share of the silhouette that must be visible to count as seen
HEADING_LOOKAHEAD = 0.2  # m ahead of the centre used for heading_img
OCCLUSION_TOL = 0.03  # m: a point this much behind the static surface still counts as seen


@dataclass(frozen=True)
class RobotTruth:
    cam_id: str
    time_ns: int
    pose: tuple[float, float, float]  # world x, y (m), theta (rad)
    visible: bool
    visible_fraction: float
    bbox: tuple[float, float, float, float] | None
    center: tuple[float, float] | None  # None when behind the camera
    contact: tuple[float, float] | None
    heading_img: float | None  # rad, atan2(dv, du)


@dataclass(frozen=True)
class WorldState:
    """What :meth:`World.snapshot` keeps: the clock, the collisions so far, the base's
    state (pose, velocities, command, contact) and its noise generator's state."""

    time_ns: int
    n_collisions: int
    robot: tuple[float, float, float, float, float, float, float, bool]
    rng: dict


class World:
    """One simulated floor with its cameras and one differential-drive robot."""

    def __init__(self, scenario: Scenario, seed: int | None = None):
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        self.obstacles = scenario_obstacles(scenario)
        self._obstacle_set = ObstacleSet(self.obstacles)
        self.floor_map = FloorMap(scenario, self.obstacles)
        self.camera_ids = [c.id for c in scenario.cameras]
        self._cams = {c.id: CameraModel(c) for c in scenario.cameras}
        for i, c in enumerate(scenario.cameras):
            k = self._obstacle_set.hit(c.position[0], c.position[1], 1e-6)
            if k >= 0 and self.obstacles[k].height >= c.height:
                raise ScenarioError(
                    f"cameras[{i}].position: inside {self.obstacles[k].name}; cameras must "
                    "be mounted in front of walls, not in them")
        self._views: dict[str, StaticView] = {}
        self._banks: dict[tuple[int, int], NoiseBank] = {}
        self._layers: dict[str, tuple[tuple[float, float, float], RobotLayer | None]] = {}
        self.time_ns = 0
        self.collisions: list[Collision] = []
        start = scenario.start_pose
        self._robot = DiffDrive(scenario.robot, self._obstacle_set, (start.x, start.y,
                                start.theta), np.random.default_rng([self.seed, 1]))
        hit = self._robot.collides(start.x, start.y)
        if hit is not None:
            raise ScenarioError(f"robot.start: pose collides with {hit}")
        self._reachable_cache: np.ndarray | None = None
        self._connected_cache: np.ndarray | None = None
        self._viewable: dict[str, np.ndarray] = {}

    @classmethod
    def from_scenario(cls, scenario: Scenario, seed: int | None = None) -> World:
        return cls(scenario, seed)

    # -- cameras ------------------------------------------------------------------------

    def camera(self, cam_id: str) -> CameraModel:
        return self._cams[cam_id]

    def static_view(self, cam_id: str) -> StaticView:
        """Cached noise-free render of the fixed scene (built on first use)."""
        if cam_id not in self._views:
            self._views[cam_id] = render_static(self._cams[cam_id], self.scenario,
                                                self.obstacles, self.floor_map)
        return self._views[cam_id]

    # -- robot --------------------------------------------------------------------------

    def set_command(self, v: float, w: float) -> None:
        """Desired body velocities (m/s, rad/s), clipped to the limits, held until changed."""
        self._robot.set_command(v, w)

    def step(self, dt_s: float) -> None:
        """Advance physics by dt_s seconds in sub-steps of at most 5 ms."""
        if dt_s <= 0:
            return
        self.collisions.extend(self._robot.advance(dt_s, self.time_ns))
        self.time_ns += round(dt_s * 1e9)

    def snapshot(self) -> WorldState:
        """The state that :meth:`step`, :meth:`set_command` and :meth:`place_robot` change,
        for :meth:`restore` (a walk that renders the next frame before it knows the
        command, and goes back when it guessed wrong)."""
        r = self._robot
        return WorldState(self.time_ns, len(self.collisions),
                          (r.x, r.y, r.theta, r.v, r.w, r.v_cmd, r.w_cmd, r.in_contact),
                          r.rng.bit_generator.state)

    def restore(self, state: WorldState) -> None:
        """Back to a :meth:`snapshot` of this world: stepping on from here is the same as
        stepping on from when it was taken."""
        r = self._robot
        self.time_ns = state.time_ns
        del self.collisions[state.n_collisions:]
        r.x, r.y, r.theta, r.v, r.w, r.v_cmd, r.w_cmd, r.in_contact = state.robot
        r.rng.bit_generator.state = state.rng

    def place_robot(self, x: float, y: float, theta: float) -> None:
        """Teleport the robot (velocities zeroed); ValueError if the pose is in collision."""
        self._robot.place(x, y, theta)

    def robot_pose(self) -> tuple[float, float, float]:
        return self._robot.pose

    def robot_velocity(self) -> tuple[float, float]:
        return self._robot.v, self._robot.w

    # -- rendering and truth ------------------------------------------------------------

    def _layer(self, cam_id: str) -> RobotLayer | None:
        pose = self._robot.pose
        cached = self._layers.get(cam_id)
        if cached is not None and cached[0] == pose:
            return cached[1]
        sc = self.scenario
        room = int(self.floor_map.room_at(np.array(pose[0]), np.array(pose[1])))
        bright = sc.rooms[room].floor.brightness if room >= 0 else 1.0
        layer = render_robot(self._cams[cam_id], self.static_view(cam_id), sc.robot, pose,
                             np.array(sc.lighting.direction, np.float32),
                             sc.lighting.ambient, bright)
        self._layers[cam_id] = (pose, layer)
        return layer

    def render_clean(self, cam_id: str) -> np.ndarray:
        """Noise-free BGR frame with the robot (for tests and contact sheets)."""
        frame = self.static_view(cam_id).image.copy()
        layer = self._layer(cam_id)
        if layer is not None:
            composite(frame, layer)
        return frame

    def render(self, cam_id: str) -> np.ndarray:
        """BGR uint8 frame at the current time, with exposure flicker and sensor noise.

        The noise depends only on (seed, camera, time_ns), not on call order.
        """
        cam = self._cams[cam_id]
        frame = self.render_clean(cam_id)
        rng = np.random.default_rng([self.seed, 3, self.camera_ids.index(cam_id), self.time_ns])
        key = (cam.height, cam.width)
        if key not in self._banks:
            self._banks[key] = NoiseBank(cam.height, cam.width, self.scenario.sensor.noise_std,
                                         np.random.default_rng([self.seed, 2, *key]))
        gain = 1.0 + self.scenario.lighting.flicker_std * float(rng.standard_normal())
        return self._banks[key].apply(frame, gain, rng)

    def robot_mask(self, cam_id: str) -> np.ndarray:
        """HxW bool: pixels showing the robot now (visible silhouette)."""
        cam = self._cams[cam_id]
        mask = np.zeros((cam.height, cam.width), bool)
        layer = self._layer(cam_id)
        if layer is not None:
            a0, b0 = max(layer.u0, 0), max(layer.v0, 0)
            a1, b1 = min(layer.u1, cam.width), min(layer.v1, cam.height)
            mask[b0:b1, a0:a1] = layer.visible[b0 - layer.v0:b1 - layer.v0,
                                               a0 - layer.u0:a1 - layer.u0]
        return mask

    def truth(self, cam_id: str) -> RobotTruth:
        """Ground truth of the robot in one camera now (scoring only; never for operators)."""
        cam = self._cams[cam_id]
        x, y, th = self._robot.pose
        zc = self.scenario.robot.base_height
        center = cam.project_point(x, y, zc)
        contact = cam.project_point(x, y, 0.0)
        ahead = cam.project_point(x + HEADING_LOOKAHEAD * math.cos(th),
                                  y + HEADING_LOOKAHEAD * math.sin(th), zc)
        heading = None
        if center is not None and ahead is not None:
            heading = math.atan2(ahead[1] - center[1], ahead[0] - center[0])
        layer = self._layer(cam_id)
        frac, bbox = 0.0, None
        if layer is not None and layer.silhouette.any():
            frac = float(layer.visible.sum()) / float(layer.silhouette.sum())
            vv, uu = np.nonzero(layer.visible)
            if uu.size:
                bbox = (layer.u0 + uu.min() - 0.5, layer.v0 + vv.min() - 0.5,
                        layer.u0 + uu.max() + 0.5, layer.v0 + vv.max() + 0.5)
                bbox = tuple(float(b) for b in bbox)
        visible = frac >= VISIBLE_FRACTION and center is not None and cam.in_image(*center)
        return RobotTruth(cam_id, self.time_ns, self._robot.pose, visible, frac, bbox, center,
                          contact, heading)

    # -- floor geometry -----------------------------------------------------------------

    def pixel_of(self, cam_id: str, x: float, y: float, z: float = 0.0,
                 occluded_ok: bool = False) -> tuple[float, float] | None:
        """Pixel of world point (x, y, z) in a camera; None when behind the camera, outside
        the image or (unless occluded_ok) hidden behind the static scene."""
        cam = self._cams[cam_id]
        uv = cam.project_point(x, y, z)
        if uv is None or not cam.in_image(*uv):
            return None
        if not occluded_ok:
            view = self.static_view(cam_id)
            iu, iv = min(round(uv[0]), cam.width - 1), min(round(uv[1]), cam.height - 1)
            dist = float(np.linalg.norm(np.array([x, y, z]) - cam.center))
            if dist > view.depth[iv, iu] + OCCLUSION_TOL:
                return None
        return uv

    def floor_of(self, cam_id: str, u: float, v: float) -> tuple[float, float] | None:
        """World floor point (x, y) seen at pixel (u, v); None unless the pixel shows floor."""
        cam = self._cams[cam_id]
        if not cam.in_image(u, v):
            return None
        iu, iv = min(round(u), cam.width - 1), min(round(v), cam.height - 1)
        if self.static_view(cam_id).surface[iv, iu] != FLOOR:
            return None
        return cam.floor_point(u, v)

    def _reachable(self) -> np.ndarray:
        """Floor-map cells where the robot centre can be and that connect to the start."""
        if self._reachable_cache is None:
            fm = self.floor_map
            free = ((fm.room >= 0) & (fm.clearance > self.scenario.robot.radius)).astype(np.uint8)
            _, labels = cv2.connectedComponents(free, connectivity=8)
            p = self.scenario.start_pose
            iy, ix = fm.index(np.array(p.x), np.array(p.y))
            self._reachable_cache = (labels == labels[iy, ix]) & (free > 0)
        return self._reachable_cache

    def is_reachable(self, x: float, y: float) -> bool:
        iy, ix = self.floor_map.index(np.array(x), np.array(y))
        return bool(self._reachable()[iy, ix])

    def drivable_mask(self, cam_id: str) -> np.ndarray:
        """uint8 HxW, 255 where the pixel shows floor on which the robot centre can stand
        (clear of walls and furniture by the robot radius, connected to the start)."""
        view = self.static_view(cam_id)
        floor = view.surface == FLOOR
        iy, ix = self.floor_map.index(view.points[..., 0], view.points[..., 1])
        return np.where(floor & self._reachable()[iy, ix], 255, 0).astype(np.uint8)

    def centre_region(self, cam_id: str) -> np.ndarray:
        """uint8 HxW, 255 where the robot's *detected centre* (``RobotTruth.center``, the
        base centre at the top of the base) can be seen with the robot standing clear of
        walls and furniture and connected to the start (scoring only).

        This is what a controller's planning mask would ideally be. It differs from
        :meth:`drivable_mask`, which is in floor points: the centre is ``base_height``
        above the floor, so in the image it lies above the floor point under it, over the
        foot of a far wall when the robot stands against it. A pixel belongs when its ray
        meets the plane at ``base_height`` over a reachable floor cell before it meets the
        static scene (not behind a wall or furniture), and the floor point under it is in
        view as well."""
        cam = self._cams[cam_id]
        view = self.static_view(cam_id)
        h, w = view.surface.shape
        uu, vv = np.meshgrid(np.arange(w), np.arange(h))
        rays = cam.pixel_rays(uu, vv)
        down = rays[..., 2] < -1e-9  # only rays going down meet the plane (t: 0 elsewhere)
        t = (self.scenario.robot.base_height - cam.center[2]) / np.where(down, rays[..., 2], -1.0)
        t = np.where(down, t, 0.0)
        p = cam.center + t[..., None] * rays
        before_scene = down & (t <= view.depth + 0.02)
        px, py = p[..., 0], p[..., 1]
        iy, ix = self.floor_map.index(px, py)
        region = before_scene & self._reachable()[iy, ix]
        # The floor point under the centre must be in view too: a robot hidden to its top
        # behind a wall's edge or a shelf nearer the camera is not one to plan with.
        vs, us = np.nonzero(region)
        foot = np.stack([px[vs, us], py[vs, us], np.zeros(len(us))], axis=1)
        uv, depth = cam.project(foot)
        col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        ok = (depth > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        dist = np.linalg.norm(foot - cam.center, axis=1)
        ok[ok] &= dist[ok] <= view.depth[row[ok], col[ok]] + 0.05
        region[vs[~ok], us[~ok]] = False
        return np.where(region, 255, 0).astype(np.uint8)

    def floor_mask(self, cam_id: str) -> np.ndarray:
        """uint8 HxW, 255 where the pixel shows floor connected to the robot's start through
        obstacle-free floor, *not* eroded by the robot radius.

        This is what an image segmenter can see of the drivable floor (scoring only).
        :meth:`drivable_mask` is this minus the band next to walls and furniture where the
        robot centre cannot go, a band invisible in the image and metric in the world.
        """
        if self._connected_cache is None:
            fm = self.floor_map
            free = ((fm.room >= 0) & (fm.clearance > 0)).astype(np.uint8)
            _, labels = cv2.connectedComponents(free, connectivity=8)
            iy, ix = fm.index(np.array(self.scenario.start_pose.x),
                              np.array(self.scenario.start_pose.y))
            self._connected_cache = (labels == labels[iy, ix]) & (free > 0)
        view = self.static_view(cam_id)
        iy, ix = self.floor_map.index(view.points[..., 0], view.points[..., 1])
        floor = (view.surface == FLOOR) & self._connected_cache[iy, ix]
        return np.where(floor, 255, 0).astype(np.uint8)

    def viewable_positions(self, cam_id: str, step: float = 0.05,
                           margin_px: float = 4.0) -> np.ndarray:
        """(N, 2) reachable floor points (m, on a ``step`` grid) where the whole robot would
        be inside the image by margin_px and unoccluded by the static scene."""
        key = f"{cam_id}:{step}:{margin_px}"
        if key in self._viewable:
            return self._viewable[key]
        fm = self.floor_map
        stride = max(1, round(step / fm.res))
        reach = self._reachable()[::stride, ::stride]
        iy, ix = np.nonzero(reach)
        xs = fm.x0 + (ix * stride + 0.5) * fm.res
        ys = fm.y0 + (iy * stride + 0.5) * fm.res
        r = self.scenario.robot
        top = r.deck_heights[-1] if r.deck_heights else r.base_height
        ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
        ring = np.stack([np.cos(ang) * r.radius, np.sin(ang) * r.radius], 1)
        offs = np.concatenate([np.c_[ring, np.zeros(12)], np.c_[ring, np.full(12, top)],
                               [[0.0, 0.0, r.mast_height]]])
        pts = np.stack([xs, ys, np.zeros_like(xs)], 1)[:, None, :] + offs[None]
        cam = self._cams[cam_id]
        view = self.static_view(cam_id)
        uv, depth = cam.project(pts.reshape(-1, 3))
        m = margin_px - 0.5
        ok = ((depth > 0.05) & (uv[:, 0] >= m) & (uv[:, 0] <= cam.width - 1 - m)
              & (uv[:, 1] >= m) & (uv[:, 1] <= cam.height - 1 - m))
        iu = np.clip(np.rint(np.nan_to_num(uv[:, 0])), 0, cam.width - 1).astype(int)
        iv = np.clip(np.rint(np.nan_to_num(uv[:, 1])), 0, cam.height - 1).astype(int)
        dist = np.linalg.norm(pts.reshape(-1, 3) - cam.center, axis=1)
        ok &= dist <= view.depth[iv, iu] + OCCLUSION_TOL
        full = ok.reshape(pts.shape[:2]).all(1)
        out = np.stack([xs[full], ys[full]], 1)
        self._viewable[key] = out
        return out

    def overlaps(self, step: float = 0.05) -> dict[tuple[str, str], float]:
        """Co-visible drivable floor area (m^2) per unordered camera pair.

        Keys are (a, b) with a before b in scenario camera order; only pairs with a
        positive area appear. A floor point counts when the robot centred there is
        reachable and fully visible (see :meth:`viewable_positions`) in both cameras.
        """
        cells = {c: {tuple(p) for p in np.round(self.viewable_positions(c, step) / step)
                     .astype(int)} for c in self.camera_ids}
        out: dict[tuple[str, str], float] = {}
        for i, a in enumerate(self.camera_ids):
            for b in self.camera_ids[i + 1:]:
                n = len(cells[a] & cells[b])
                if n:
                    out[(a, b)] = n * step * step
        return out


def robot_pixel(world: World, cam_id: str) -> tuple[float, float] | None:
    """Where the robot is in camera ``cam_id`` now: its truth centre pixel, None if not seen."""
    t = world.truth(cam_id)
    return t.center if t.visible else None
