"""Ray-cast renderer of the simulated building: cached static views plus a per-frame robot.

The static scene (floor, ceiling, walls, furniture) of each camera is ray cast once with
numpy over all pixels and cached, together with its per-pixel ray length (m, along the unit
ray), surface kind, room index and world hit point. Each frame copies that image, ray
casts the robot only inside its projected bounding rectangle (depth-tested against the
static ray lengths, so furniture and walls occlude it), darkens the floor under it with a
soft contact shadow, then applies exposure flicker and Gaussian sensor noise in one pass.

Images are BGR uint8, HxWx3 (OpenCV). Textures are procedural functions of world
coordinates (metres), so perspective foreshortening is real. Shading is Lambertian from one
directional light plus ambient, scaled by the brightness of the room a point lies in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from edge.sim.geometry import CameraModel
from edge.sim.physics import Obstacle
from edge.sim.scenario import RobotSpec, Scenario

# Surface kinds in StaticView.surface.
NONE, FLOOR, WALL, FURNITURE, CEILING = 0, 1, 2, 3, 4

# Robot colours (RGB): dark Kobuki base, orange front bumper and deck arrow, blue mast cap.
ROBOT_BASE = (48, 48, 52)
ROBOT_BUMPER = (255, 120, 0)
ROBOT_DECK = (215, 215, 210)
ROBOT_ARROW = (235, 60, 20)
ROBOT_POLE = (170, 170, 175)
ROBOT_MAST = (40, 40, 44)
ROBOT_CAP = (30, 90, 230)


# ---------------------------------------------------------------------------------------
# Procedural noise and textures (all float32, values around 1 are brightness factors).


def _hash(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h ^= h >> 16
    return (h & 0xFFFF).astype(np.float32) / np.float32(65536.0)


def _value_noise(x: np.ndarray, y: np.ndarray, salt: int) -> np.ndarray:
    """Smooth lattice noise in [0, 1) with unit feature size."""
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = (x - ix).astype(np.float32), (y - iy).astype(np.float32)
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b = _hash(ix, iy, salt), _hash(ix + 1, iy, salt)
    c, d = _hash(ix, iy + 1, salt), _hash(ix + 1, iy + 1, salt)
    return (a + (b - a) * fx) + ((c + (d - c) * fx) - (a + (b - a) * fx)) * fy


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


def floor_texture(kind: str, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
    """Brightness factor of a floor texture at world points (m); s is the texture scale."""
    if kind == "tiles":
        u, v = x / s, y / s
        edge = np.minimum(np.minimum(_frac(u), 1 - _frac(u)), np.minimum(_frac(v), 1 - _frac(v)))
        tone = 0.9 + 0.16 * _hash(np.floor(u), np.floor(v), 1)
        tone *= 0.97 + 0.06 * _value_noise(x * 12, y * 12, 2)
        return np.where(edge < 0.025, 0.62, tone).astype(np.float32)
    if kind == "planks":
        length = 6 * s
        row = np.floor(y / s)
        xs = x / length + _hash(row, row * 7, 3)
        fu, fv = _frac(xs), _frac(y / s)
        tone = 0.78 + 0.32 * _hash(np.floor(xs), row, 4)
        grain = 1 + 0.07 * np.sin(fv * 40 + 5 * _value_noise(x * 1.5, y * 9, 5))
        seam = (fv < 0.035) | (fv > 0.965) | (fu < 0.006)
        return np.where(seam, 0.5, tone * grain).astype(np.float32)
    if kind == "carpet":
        u, v = x / (2 * s), y / (2 * s)
        quarter = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)  # carpet tiles
        blotch = _value_noise(x / s * 3, y / s * 3, 6)
        fibre = _hash(np.floor(x * 150), np.floor(y * 150), 7)
        return (0.88 + 0.07 * quarter + 0.12 * blotch + 0.12 * (fibre - 0.5)).astype(np.float32)
    if kind == "concrete":
        n = 0.6 * _value_noise(x / s, y / s, 8) + 0.4 * _value_noise(x / s * 4, y / s * 4, 9)
        joints = 8 * s
        ex = np.minimum(_frac(x / joints), 1 - _frac(x / joints)) * joints
        ey = np.minimum(_frac(y / joints), 1 - _frac(y / joints)) * joints
        tone = 0.82 + 0.26 * n
        return np.where(np.minimum(ex, ey) < 0.008, 0.6, tone).astype(np.float32)
    raise ValueError(f"unknown floor texture {kind!r}")


def wall_texture(kind: str, s: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Brightness factor on a wall face; s is the distance along the wall (m), z height (m)."""
    base = 0.97 + 0.06 * _value_noise(s * 2, z * 2, 10)
    if kind == "panels":
        lower = z < 1.0
        seam = lower & (_frac(s / 1.2) < 0.01)
        base = np.where(lower, base * 0.86, base)
        base = np.where(seam | ((z > 0.95) & (z < 1.0)), 0.62, base)
    elif kind == "bricks":
        row = np.floor(z / 0.1)
        ss = s / 0.3 + 0.5 * (row % 2)
        mortar = (_frac(z / 0.1) < 0.1) | (_frac(ss) < 0.04)
        tone = 0.86 + 0.2 * _hash(np.floor(ss), row, 11)
        base = np.where(mortar, 0.68, tone)
    elif kind != "plain":
        raise ValueError(f"unknown wall texture {kind!r}")
    return np.where(z < 0.09, 0.5, base).astype(np.float32)  # dark skirting board


# ---------------------------------------------------------------------------------------
# Floor map: rasterised rooms and obstacle clearance, for room look-ups and drivability.


class FloorMap:
    """Room index and obstacle clearance on a regular world grid (cell size ``res`` m)."""

    def __init__(self, scenario: Scenario, obstacles: list[Obstacle], res: float = 0.02):
        pts = np.array([p for r in scenario.rooms for p in r.polygon])
        self.res = res
        self.x0, self.y0 = pts.min(0) - 0.5
        x1, y1 = pts.max(0) + 0.5
        self.nx = math.ceil((x1 - self.x0) / res)
        self.ny = math.ceil((y1 - self.y0) / res)
        room = np.full((self.ny, self.nx), -1, np.int16)
        for i in reversed(range(len(scenario.rooms))):  # first listed room wins overlaps
            cv2.fillPoly(room, [self._cells(np.array(scenario.rooms[i].polygon))], i, shift=8)
        self.room = room
        free = np.ones((self.ny, self.nx), np.uint8)
        for o in obstacles:
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            corners = np.array([[o.cx + c * a - s * b, o.cy + s * a + c * b]
                                for a, b in ((-o.hx, -o.hy), (o.hx, -o.hy),
                                             (o.hx, o.hy), (-o.hx, o.hy))])
            cv2.fillPoly(free, [self._cells(corners)], 0, shift=8)
        # Distance from each cell centre to the nearest obstacle cell (m).
        self.clearance = cv2.distanceTransform(free, cv2.DIST_L2, 5).astype(np.float32) * res

    def _cells(self, xy: np.ndarray) -> np.ndarray:
        # cv2 polygons with 8 fractional bits keep sub-cell accuracy.
        g = (xy - (self.x0, self.y0)) / self.res - 0.5
        return np.round(g * 256).astype(np.int32).reshape(-1, 1, 2)

    def index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.clip(((np.asarray(x) - self.x0) / self.res).astype(np.int64), 0, self.nx - 1)
        iy = np.clip(((np.asarray(y) - self.y0) / self.res).astype(np.int64), 0, self.ny - 1)
        return iy, ix

    def room_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        iy, ix = self.index(x, y)
        inside = ((np.asarray(x) >= self.x0) & (np.asarray(x) < self.x0 + self.nx * self.res)
                  & (np.asarray(y) >= self.y0) & (np.asarray(y) < self.y0 + self.ny * self.res))
        return np.where(inside, self.room[iy, ix], -1)

    def clearance_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        iy, ix = self.index(x, y)
        return self.clearance[iy, ix]


# ---------------------------------------------------------------------------------------
# Ray casting primitives, vectorised over rays (origin o shared, directions d: (N, 3)).


def _ray_box(o: np.ndarray, d: np.ndarray, ob: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """Ray length to an obstacle box (inf on miss) and the hit face's local axis (0, 1, 2)."""
    c, s = math.cos(ob.yaw), math.sin(ob.yaw)
    ox = c * (o[0] - ob.cx) + s * (o[1] - ob.cy)
    oy = -s * (o[0] - ob.cx) + c * (o[1] - ob.cy)
    oz = o[2] - ob.height / 2
    dx = c * d[:, 0] + s * d[:, 1]
    dy = -s * d[:, 0] + c * d[:, 1]
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        near, far = [], []
        for oc, dc, h in ((ox, dx, ob.hx), (oy, dy, ob.hy), (oz, dz, ob.height / 2)):
            inv = np.float32(1) / dc
            t1, t2 = (-h - oc) * inv, (h - oc) * inv
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
    tn = np.maximum(np.maximum(near[0], near[1]), near[2])
    tf = np.minimum(np.minimum(far[0], far[1]), far[2])
    t = np.where((tn <= tf) & (tn > 0), tn, np.inf).astype(np.float32)
    axis = np.where(near[0] >= tn, 0, np.where(near[1] >= tn, 1, 2)).astype(np.int8)
    return t, axis


def _ray_cylinder(o: np.ndarray, d: np.ndarray, cx: float, cy: float, r: float, z0: float,
                  z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray length to a capped vertical cylinder (inf on miss) and whether the top cap was hit."""
    ox, oy = o[0] - cx, o[1] - cy
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    disc = b * b - a * (ox * ox + oy * oy - r * r)
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-b - np.sqrt(disc)) / a
        zs = o[2] + ts * dz
        side = np.where((disc >= 0) & (ts > 0) & (zs >= z0) & (zs <= z1), ts, np.inf)
        tt = (z1 - o[2]) / dz
    px, py = ox + tt * dx, oy + tt * dy
    top = np.where((tt > 0) & (px * px + py * py <= r * r), tt, np.inf)
    t = np.minimum(side, top)
    return t.astype(np.float32), top < side


# ---------------------------------------------------------------------------------------
# Static views.


@dataclass
class StaticView:
    """Cached render of the fixed scene for one camera."""

    image: np.ndarray  # HxWx3 uint8 BGR, noise-free
    depth: np.ndarray  # HxW float32, ray length to the static surface (m), inf for none
    surface: np.ndarray  # HxW uint8, NONE / FLOOR / WALL / FURNITURE / CEILING
    room: np.ndarray  # HxW int16, room index of the floor (or facing room of a wall), -1
    points: np.ndarray  # HxWx3 float32 world hit points (m)
    render_s: float  # wall seconds it took to build


def _shade(normals: np.ndarray, light: np.ndarray, ambient: float) -> np.ndarray:
    lam = np.clip(normals @ light.astype(np.float32), 0, None)
    return (ambient + (1 - ambient) * lam).astype(np.float32)


def render_static(cam: CameraModel, scenario: Scenario, obstacles: list[Obstacle],
                  floor_map: FloorMap) -> StaticView:
    """Ray cast the fixed scene once for every pixel of one camera."""
    t_start = cv2.getTickCount()
    h, w = cam.height, cam.width
    d = cam.ray_grid(0, 0, w, h).reshape(-1, 3)
    o = cam.center.astype(np.float32)
    n = d.shape[0]
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf).astype(np.float32)
        t_ceil = np.where(d[:, 2] > 0, (scenario.ceiling_height - o[2]) / d[:, 2], np.inf)
    best, surface = t_floor, np.where(np.isfinite(t_floor), FLOOR, NONE).astype(np.uint8)
    better = t_ceil < best
    best = np.where(better, t_ceil, best).astype(np.float32)
    surface[better] = CEILING
    box_id = np.full(n, -1, np.int32)
    box_axis = np.zeros(n, np.int8)
    for k, ob in enumerate(obstacles):
        if not _maybe_visible(cam, ob):
            continue
        t, axis = _ray_box(o, d, ob)
        better = t < best
        if not better.any():
            continue
        best = np.where(better, t, best)
        box_id[better] = k
        box_axis[better] = axis[better]
        surface[better] = WALL if ob.kind == "wall" else FURNITURE
    pts = o + np.where(np.isfinite(best), best, 0)[:, None] * d
    light = np.array(scenario.lighting.direction, np.float32)
    amb = scenario.lighting.ambient
    rgb = np.zeros((n, 3), np.float32)
    room = np.full(n, -1, np.int16)
    bright = np.array([r.floor.brightness for r in scenario.rooms] + [0.6], np.float32)

    m = surface == FLOOR
    x, y = pts[m, 0], pts[m, 1]
    rid = floor_map.room_at(x, y)
    room[m] = rid
    lum = (amb + (1 - amb) * max(light[2], 0)) * bright[rid]
    # Ambient occlusion: floor darkens close to walls and furniture.
    lum = lum * (1 - 0.3 * np.exp(-floor_map.clearance_at(x, y) / 0.12))
    col = np.full((x.size, 3), 40, np.float32)
    for i, r in enumerate(scenario.rooms):
        sel = rid == i
        if sel.any():
            tex = floor_texture(r.floor.texture, x[sel], y[sel], r.floor.scale)
            col[sel] = np.array(r.floor.color, np.float32) * tex[:, None]
    rgb[m] = col * lum[:, None]

    m = surface == CEILING
    if m.any():
        rid = floor_map.room_at(pts[m, 0], pts[m, 1])
        rgb[m] = np.float32(228) * (0.55 + 0.3 * bright[rid])[:, None]

    for k, ob in enumerate(obstacles):
        m = box_id == k
        if not m.any():
            continue
        p, axis = pts[m], box_axis[m]
        c, s = math.cos(ob.yaw), math.sin(ob.yaw)
        lx = c * (p[:, 0] - ob.cx) + s * (p[:, 1] - ob.cy)
        ly = -s * (p[:, 0] - ob.cx) + c * (p[:, 1] - ob.cy)
        nl = np.zeros((p.shape[0], 3), np.float32)
        nl[axis == 0, 0] = np.sign(lx[axis == 0])
        nl[axis == 1, 1] = np.sign(ly[axis == 1])
        nl[axis == 2, 2] = 1
        nw = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], 1)
        # The room in front of the face gives the wall look and the light level.
        rid = floor_map.room_at(p[:, 0] + 0.08 * nw[:, 0], p[:, 1] + 0.08 * nw[:, 1])
        room[m] = rid
        lum = _shade(nw, light, amb) * bright[rid]
        if ob.kind == "wall":
            along = p[:, 0] * -nw[:, 1] + p[:, 1] * nw[:, 0]
            col = np.zeros((p.shape[0], 3), np.float32)
            for i, r in enumerate(scenario.rooms):
                sel = rid == i
                if sel.any():
                    tex = wall_texture(r.wall.texture, along[sel], p[sel, 2])
                    col[sel] = np.array(r.wall.color, np.float32) * tex[:, None]
            col[rid < 0] = 150
        else:
            grain = 0.95 + 0.1 * _value_noise(lx * 8, (ly + p[:, 2]) * 8, 12)
            col = np.array(ob.color, np.float32) * grain[:, None]
            # Darker base band reads as a plinth / shadowed lower edge.
            col[p[:, 2] < 0.04] *= 0.6
        rgb[m] = col * lum[:, None]

    img = np.clip(rgb, 0, 255).reshape(h, w, 3)[..., ::-1]
    img = _vignette(img, cam)
    img = cv2.GaussianBlur(np.ascontiguousarray(img.astype(np.uint8)), (0, 0), 0.7)
    secs = (cv2.getTickCount() - t_start) / cv2.getTickFrequency()
    return StaticView(img, best.reshape(h, w).astype(np.float32), surface.reshape(h, w),
                      room.reshape(h, w), pts.reshape(h, w, 3).astype(np.float32), secs)


def _maybe_visible(cam: CameraModel, ob: Obstacle) -> bool:
    """Cheap culling: False only when the whole box lies behind the camera."""
    radius = math.sqrt(ob.hx**2 + ob.hy**2 + (ob.height / 2) ** 2)
    pc = cam.to_camera(np.array([ob.cx, ob.cy, ob.height / 2]))
    return pc[2] > -radius


def _vignette(img: np.ndarray, cam: CameraModel) -> np.ndarray:
    yy, xx = np.mgrid[0:cam.height, 0:cam.width].astype(np.float32)
    r2 = ((xx - cam.cx) ** 2 + (yy - cam.cy) ** 2) / (cam.cx**2 + cam.cy**2)
    return img * (1 - 0.25 * r2)[..., None]


# ---------------------------------------------------------------------------------------
# Robot.


@dataclass
class RobotLayer:
    """The robot as one camera sees it: an (unclipped) pixel rectangle and its contents."""

    u0: int
    v0: int
    u1: int
    v1: int
    silhouette: np.ndarray  # (v1-v0, u1-u0) bool: robot surface, ignoring occlusion/borders
    visible: np.ndarray  # same shape: silhouette pixels inside the image and not occluded
    color: np.ndarray  # same shape x 3 float32 BGR, robot colour where silhouette
    shadow: np.ndarray  # same shape float32 brightness factor for the floor, 1 = none


def robot_parts(spec: RobotSpec) -> list[tuple[str, float, float, float, float, float]]:
    """Robot-frame cylinders (name, x, y, radius, z0, z1); x is forward, heights in m."""
    r = spec.radius
    parts = [("base", 0.0, 0.0, r, 0.012, spec.base_height)]
    top = spec.deck_heights[-1] if spec.deck_heights else spec.base_height
    for i, z in enumerate(spec.deck_heights):
        parts.append((f"deck{i}", 0.0, 0.0, 0.92 * r, z - 0.012, z))
    if spec.deck_heights:
        for a in (45, 135, 225, 315):
            px, py = 0.75 * r * math.cos(math.radians(a)), 0.75 * r * math.sin(math.radians(a))
            parts.append(("pole", px, py, 0.008, spec.base_height, top - 0.012))
    # Mast near the rear with a coloured cap: a heading cue visible from any side.
    cap = min(0.05, 0.3 * (spec.mast_height - top))
    parts.append(("mast", -0.6 * r, 0.0, 0.018, top, spec.mast_height - cap))
    parts.append(("cap", -0.6 * r, 0.0, 0.04, spec.mast_height - cap, spec.mast_height))
    return parts


def robot_extent(spec: RobotSpec) -> tuple[float, float]:
    """Horizontal radius and height (m) bounding the robot and its contact shadow."""
    return spec.radius + 0.12, spec.mast_height


def _projected_box(cam: CameraModel, cx: float, cy: float, r: float, z0: float, z1: float
                   ) -> tuple[int, int, int, int] | None:
    """Pixel rectangle [u0, u1) x [v0, v1) holding the projection of the box around a
    vertical cylinder (a pixel of margin on each side); None when the box straddles the
    camera plane."""
    return _projected_boxes(cam, [(cx, cy, r, z0, z1)])[0]


def _projected_boxes(cam: CameraModel, cylinders: list[tuple[float, float, float, float,
                                                              float]]
                     ) -> list[tuple[int, int, int, int] | None]:
    """:func:`_projected_box` of each (cx, cy, r, z0, z1), their corners projected at once
    (one projection instead of one per robot part: a tenth of a frame's render time)."""
    cyl = np.array(cylinders, np.float64)
    cx, cy, r, z0, z1 = (cyl[:, k:k + 1] for k in range(5))
    # The eight corners of each, in the order (-x, -y, bottom), (-x, -y, top), (-x, +y, ...
    sx, sy, up = _CORNER_SIGNS
    corners = np.stack([cx + sx * r, cy + sy * r, np.where(up, z1, z0)], -1).reshape(-1, 3)
    uv, depth = cam.project(corners)
    uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
    lo = np.floor(uv.min(1)).astype(int) - 1
    hi = np.ceil(uv.max(1)).astype(int) + 2
    return [None if (depth[k] <= 0.02).any() else
            (int(lo[k, 0]), int(lo[k, 1]), int(hi[k, 0]), int(hi[k, 1]))
            for k in range(len(cylinders))]


_CORNER_SIGNS = (np.array([-1.0, -1, -1, -1, 1, 1, 1, 1]), np.array([-1.0, -1, 1, 1, -1, -1, 1, 1]),
                 np.array([False, True] * 4))


def _part_window(box: tuple[int, int, int, int] | None, origin: tuple[int, int],
                 grid: tuple[int, int]) -> tuple[range, range]:
    """Rows and columns of a ray grid (``grid`` = (rows, cols) starting at pixel ``origin``)
    inside a part's projected box (:func:`_projected_box`); the whole grid when that
    straddles the camera plane (None)."""
    hh, ww = grid
    if box is None:
        return range(hh), range(ww)
    ou, ov = origin
    u0, v0, u1, v1 = box[0] - ou, box[1] - ov, box[2] - ou, box[3] - ov
    return range(max(v0, 0), min(max(v1, 0), hh)), range(max(u0, 0), min(max(u1, 0), ww))


def render_robot(cam: CameraModel, view: StaticView, spec: RobotSpec,
                 pose: tuple[float, float, float], light: np.ndarray, ambient: float,
                 brightness: float, max_pixels: int = 4_000_000) -> RobotLayer | None:
    """Ray cast the robot inside its projected bounding rectangle; None if not in view."""
    x, y, th = pose
    rad, top = robot_extent(spec)
    c, s = math.cos(th), math.sin(th)
    parts = robot_parts(spec)
    centres = [(x + c * px - s * py, y + s * px + c * py) for _, px, py, *_ in parts]
    boxes = _projected_boxes(cam, [(x, y, rad, 0.0, top)] + [
        (pcx, pcy, r, z0, z1) for (pcx, pcy), (_, _, _, r, z0, z1) in zip(centres, parts,
                                                                         strict=True)])
    # Straddling the camera plane: the whole image.
    u0, v0, u1, v1 = boxes[0] or (0, 0, cam.width, cam.height)
    if u1 <= 0 or v1 <= 0 or u0 >= cam.width or v0 >= cam.height:
        return None
    if (u1 - u0) * (v1 - v0) > max_pixels:  # absurdly close: clip to the image
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, cam.width), min(v1, cam.height)
    d = cam.ray_grid(u0, v0, u1, v1)
    hh, ww = d.shape[:2]
    d = d.reshape(-1, 3)
    o = cam.center.astype(np.float32)
    best = np.full(d.shape[0], np.inf, np.float32)
    part = np.full(d.shape[0], -1, np.int8)
    is_top = np.zeros(d.shape[0], bool)
    grid = (hh, ww)
    for k, (_, _px, _py, r, z0, z1) in enumerate(parts):
        pcx, pcy = centres[k]
        # Only the rays through the part's own projected bounding box can hit it: the
        # smaller parts (pole, mast, cap) cover a fraction of the robot's rectangle.
        rows, cols = _part_window(boxes[1 + k], (u0, v0), grid)
        sel = (np.arange(rows.start, rows.stop)[:, None] * ww +
               np.arange(cols.start, cols.stop)).ravel()
        if not sel.size:
            continue
        t, topcap = _ray_cylinder(o, d[sel], pcx, pcy, r, z0, z1)
        better = t < best[sel]
        hit = sel[better]
        best[hit] = t[better]
        part[hit] = k
        is_top[hit] = topcap[better]
    sil = np.isfinite(best)

    # Which silhouette pixels are inside the image and in front of the static scene.
    uu = np.tile(np.arange(u0, u1), hh)
    vv = np.repeat(np.arange(v0, v1), ww)
    inside = (uu >= 0) & (uu < cam.width) & (vv >= 0) & (vv < cam.height)
    static_t = np.full(d.shape[0], -np.inf, np.float32)
    static_t[inside] = view.depth[vv[inside], uu[inside]]
    vis = sil & inside & (best < static_t)

    color = np.zeros((d.shape[0], 3), np.float32)
    idx = np.nonzero(vis)[0]
    if idx.size:
        p = o + best[idx, None] * d[idx]
        lx = c * (p[:, 0] - x) + s * (p[:, 1] - y)
        ly = -s * (p[:, 0] - x) + c * (p[:, 1] - y)
        pk = part[idx]
        rgb = np.empty((idx.size, 3), np.float32)
        # Side normals from each pixel's part axis, all parts at once; the centres float32 as
        # a float32 array minus a number takes them.
        axis = np.array(centres, np.float32)
        side = np.stack([p[:, 0] - axis[pk, 0], p[:, 1] - axis[pk, 1], np.zeros(idx.size)], 1)
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-6)
        normal = np.where(is_top[idx][:, None], np.array([0, 0, 1], np.float32),
                          side).astype(np.float32)
        for k, (name, _px, _py, _r, _z0, _z1) in enumerate(parts):
            sel = pk == k
            if not sel.any():
                continue
            top_sel = is_top[idx[sel]]
            rgb[sel] = {"base": ROBOT_BASE, "pole": ROBOT_POLE, "mast": ROBOT_MAST,
                        "cap": ROBOT_CAP}.get(name, ROBOT_DECK)
            if name == "base":
                front = ~top_sel & (np.abs(np.arctan2(ly[sel], lx[sel])) < math.radians(55))
                rgb[np.nonzero(sel)[0][front]] = ROBOT_BUMPER
            if name == f"deck{len(spec.deck_heights) - 1}":
                # Forward-pointing arrow on the top deck.
                ax, ay = lx[sel] / spec.radius, np.abs(ly[sel]) / spec.radius
                arrow = top_sel & (ax > -0.35) & (ax < 0.8) & (ay < 0.42 * (0.8 - ax))
                rgb[np.nonzero(sel)[0][arrow]] = ROBOT_ARROW
        lum = _shade(normal, light, ambient) * brightness
        color[idx] = (rgb * lum[:, None])[:, ::-1]

    # Soft contact shadow on floor pixels around the base.
    shadow = np.ones(d.shape[0], np.float32)
    fl = inside & ~vis
    fl[fl] = view.surface[vv[fl], uu[fl]] == FLOOR
    if fl.any():
        fp = view.points[vv[fl], uu[fl]]
        dist = np.hypot(fp[:, 0] - x, fp[:, 1] - y)
        fall = np.clip((dist - 0.6 * spec.radius) / (0.7 * spec.radius), 0, 1)
        shadow[fl] = 1 - 0.55 * (1 - fall) ** 2

    shp = (hh, ww)
    return RobotLayer(u0, v0, u1, v1, sil.reshape(shp), vis.reshape(shp),
                      color.reshape(hh, ww, 3), shadow.reshape(shp))


def composite(frame: np.ndarray, layer: RobotLayer) -> None:
    """Paint a robot layer into a BGR frame in place (clipped to the image)."""
    h, w = frame.shape[:2]
    a0, b0 = max(layer.u0, 0), max(layer.v0, 0)
    a1, b1 = min(layer.u1, w), min(layer.v1, h)
    if a0 >= a1 or b0 >= b1:
        return
    sl = (slice(b0 - layer.v0, b1 - layer.v0), slice(a0 - layer.u0, a1 - layer.u0))
    roi = frame[b0:b1, a0:a1].astype(np.float32) * layer.shadow[sl][..., None]
    vis = layer.visible[sl]
    roi[vis] = layer.color[sl][vis]
    roi = cv2.GaussianBlur(roi, (3, 3), 0.6)  # soften the aliased silhouette edge
    frame[b0:b1, a0:a1] = np.clip(roi, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Sensor noise and encoding.


class NoiseBank:
    """Pre-drawn Gaussian noise (stored as 128 + n in uint8), sliced at random offsets."""

    PAD = 48

    def __init__(self, height: int, width: int, std: float, rng: np.random.Generator):
        self.height, self.width, self.std = height, width, std
        shape = (height + self.PAD, width + self.PAD, 3)
        self.bank = np.clip(np.rint(128 + rng.standard_normal(shape) * std), 0, 255).astype(
            np.uint8) if std > 0 else None

    def apply(self, frame: np.ndarray, gain: float, rng: np.random.Generator) -> np.ndarray:
        """Return gain * frame + noise, saturated to uint8 (one OpenCV pass)."""
        if self.bank is None:
            return cv2.convertScaleAbs(frame, alpha=gain)
        dy, dx = rng.integers(0, self.PAD, 2)
        noise = self.bank[dy:dy + self.height, dx:dx + self.width]
        return cv2.addWeighted(frame, gain, noise, 1.0, -128.0)


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    """JPEG bytes of a BGR uint8 image."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
