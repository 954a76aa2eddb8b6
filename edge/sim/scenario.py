"""Scenario files for the simulated building: format, parsing and validation.

A scenario is a JSON5 file describing one building floor, its cameras and one robot. It is
parsed into frozen dataclasses; any problem raises :class:`ScenarioError` whose message
starts with the path of the offending field, e.g.
``cameras[2].fov_deg: must be in (10, 170), got 200``. Unknown keys are errors.

Conventions: world x, y lie on the floor, z points up, all lengths in metres. Angles in the
file are in degrees (fields end in ``_deg``); yaw is measured counter-clockwise about +z from
+x. Colours are ``[R, G, B]`` integers 0..255 (the renderer converts to OpenCV BGR). Pixel
coordinates are ``[u, v]`` with u to the right, v down, pixel centres at integer values.

Top level (``?`` marks optional fields, with their default):

- ``name``: str, free text.
- ``seed?``: int = 0. Seeds actuation noise and sensor noise.
- ``ceiling_height?``: m = 2.7. Height of the ceiling plane and default wall height.
- ``lighting?``: ``{direction?: [x, y, z] = [0.3, 0.2, 1.0]`` (unit-less vector pointing
  *towards* the light, normalised on load), ``ambient?: 0..1 = 0.45`` (share of light that
  is direction-independent), ``flicker_std?: >= 0 = 0.01`` (relative std of per-frame
  exposure gain)``}``.
- ``sensor?``: ``{noise_std?: >= 0 = 2.5`` (Gaussian pixel noise, std in 8-bit grey levels),
  ``jpeg_quality?: 1..100 = 80}``.
- ``rooms``: list, >= 1, of ``{id: str, polygon: [[x, y], ...]`` (m, simple polygon, >= 3
  vertices, either winding), ``floor: {color: RGB, texture: "tiles" | "planks" | "carpet" |
  "concrete", scale?: m = 0.5`` (tile edge / plank width / carpet and concrete blotch size),
  ``brightness?: (0, 3] = 1.0`` (multiplies all light falling in this room)``},
  wall?: {color?: RGB = [200, 200, 195], texture?: "plain" | "panels" | "bricks" =
  "plain"}}``. Room polygons are the floor: a point inside no room is not floor. Rooms
  should not overlap; where they do, the first listed wins. The corridor is a room too.
- ``walls``: list of ``{from: [x, y], to: [x, y]`` (m, centre line), ``thickness?: m =
  0.1``, ``height?: m = ceiling_height``, ``openings?: [[s0, s1], ...]`` (m, distances
  along the centre line from ``from``, doorway gaps; full height, 0 <= s0 < s1 <= length)
  ``}``. Walls are given explicitly, not derived from room polygons: each solid stretch
  between openings becomes a box. A wall face takes its appearance from the room it faces,
  so one wall between two rooms looks different from each side.
- ``furniture?``: list of ``{id: str, center: [x, y]`` (m), ``size: [sx, sy]`` (m, along
  the box's own axes before yaw), ``height: m, yaw_deg?: = 0, color: RGB}``. Boxes standing
  on the floor; they block both the robot and the view.
- ``cameras``: list, >= 1, of ``{id: str`` (unique, e.g. ``"3"``), ``position: [x, y]``
  (m), ``height: m`` (optical centre above the floor), ``yaw_deg`` (viewing direction),
  ``pitch_deg: [-89, 89]`` (down-tilt: positive looks down), ``roll_deg?: [-45, 45] = 0``
  (rotation about the optical axis, see :mod:`edge.sim.geometry`), ``fov_deg: (10, 170)``
  (horizontal field of view), ``resolution?: [w, h] = [640, 480]``, ``fps?: (0, 120] =
  10``, ``prompt: [u, v]`` (pixel an installer clicks on the drivable floor; must be inside
  the image), ``virtual?: [{id: str, polygon: [[u, v], ...]}]`` (virtual-camera splits of
  this view; pixel polygons inside the image; ids unique across all cameras)``}``.
- ``robot?``: Turtlebot2-like base, all optional: ``radius: m = 0.175, base_height: m =
  0.09, deck_heights: [m, ...] = [0.2, 0.4]`` (plates above the base, ascending),
  ``mast_height: m = 0.62`` (top of the rear mast, above the top deck), ``max_linear: m/s =
  0.3, max_angular: rad/s = 1.5, linear_accel: m/s^2 = 0.6, angular_accel: rad/s^2 = 4.0,
  noise_linear_std: m/s = 0.005, noise_angular_std: rad/s = 0.01`` (additive Gaussian
  actuation noise per 5 ms physics step while moving), ``start: {x: m, y: m, theta_deg: =
  0}`` (default: centroid of the first room).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import json5

FLOOR_TEXTURES = ("tiles", "planks", "carpet", "concrete")
WALL_TEXTURES = ("plain", "panels", "bricks")
SCENARIO_DIR = Path(__file__).parent / "scenarios"


class ScenarioError(ValueError):
    """A scenario file or dict is invalid; the message starts with the field path."""


Vec2 = tuple[float, float]
RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Lighting:
    direction: tuple[float, float, float] = (0.3, 0.2, 1.0)
    ambient: float = 0.45
    flicker_std: float = 0.01


@dataclass(frozen=True)
class Sensor:
    noise_std: float = 2.5
    jpeg_quality: int = 80


@dataclass(frozen=True)
class FloorLook:
    color: RGB
    texture: str
    scale: float = 0.5
    brightness: float = 1.0


@dataclass(frozen=True)
class WallLook:
    color: RGB = (200, 200, 195)
    texture: str = "plain"


@dataclass(frozen=True)
class Room:
    id: str
    polygon: tuple[Vec2, ...]
    floor: FloorLook
    wall: WallLook = field(default_factory=WallLook)


@dataclass(frozen=True)
class Wall:
    start: Vec2
    end: Vec2
    thickness: float
    height: float
    openings: tuple[Vec2, ...] = ()

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)


@dataclass(frozen=True)
class Furniture:
    id: str
    center: Vec2
    size: Vec2
    height: float
    yaw: float  # rad
    color: RGB


@dataclass(frozen=True)
class VirtualCamera:
    id: str
    polygon: tuple[Vec2, ...]


@dataclass(frozen=True)
class CameraSpec:
    id: str
    position: Vec2
    height: float
    yaw: float  # rad
    pitch: float  # rad, positive = looking down
    roll: float  # rad
    fov: float  # rad, horizontal
    width: int = 640
    height_px: int = 480
    fps: float = 10.0
    prompt: Vec2 = (320.0, 400.0)
    virtual: tuple[VirtualCamera, ...] = ()


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    theta: float  # rad


@dataclass(frozen=True)
class RobotSpec:
    radius: float = 0.175
    base_height: float = 0.09
    deck_heights: tuple[float, ...] = (0.2, 0.4)
    mast_height: float = 0.62
    max_linear: float = 0.3
    max_angular: float = 1.5
    linear_accel: float = 0.6
    angular_accel: float = 4.0
    noise_linear_std: float = 0.005
    noise_angular_std: float = 0.01
    start: Pose | None = None


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    ceiling_height: float
    lighting: Lighting
    sensor: Sensor
    rooms: tuple[Room, ...]
    walls: tuple[Wall, ...]
    furniture: tuple[Furniture, ...]
    cameras: tuple[CameraSpec, ...]
    robot: RobotSpec

    def camera(self, cam_id: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.id == cam_id:
                return cam
        raise KeyError(f"unknown camera {cam_id!r}")

    @property
    def start_pose(self) -> Pose:
        if self.robot.start is not None:
            return self.robot.start
        cx, cy = polygon_centroid(self.rooms[0].polygon)
        return Pose(cx, cy, 0.0)


# ---------------------------------------------------------------------------------------
# Geometry helpers used by validation (and by the renderer / world).


def polygon_area(poly: Sequence[Vec2]) -> float:
    """Signed area (m^2), positive when counter-clockwise."""
    s = 0.0
    for (x0, y0), (x1, y1) in zip(poly, [*poly[1:], poly[0]], strict=True):
        s += x0 * y1 - x1 * y0
    return 0.5 * s


def polygon_centroid(poly: Sequence[Vec2]) -> Vec2:
    a = polygon_area(poly)
    cx = cy = 0.0
    for (x0, y0), (x1, y1) in zip(poly, [*poly[1:], poly[0]], strict=True):
        c = x0 * y1 - x1 * y0
        cx += (x0 + x1) * c
        cy += (y0 + y1) * c
    return cx / (6 * a), cy / (6 * a)


def _segments_cross(a: Vec2, b: Vec2, c: Vec2, d: Vec2) -> bool:
    def orient(p: Vec2, q: Vec2, r: Vec2) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return o1 * o2 <= 0 and o3 * o4 <= 0 and not (o1 == o2 == 0)


def polygon_is_simple(poly: Sequence[Vec2]) -> bool:
    n = len(poly)
    edges = [(poly[i], poly[(i + 1) % n]) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # adjacent edges share a vertex
            if _segments_cross(*edges[i], *edges[j]):
                return False
    return abs(polygon_area(poly)) > 1e-9


# ---------------------------------------------------------------------------------------
# Parsing.

Conv = Callable[[Any, str], Any]


def _fail(path: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{path}: {msg}")


class _Obj:
    """A dict being read field by field, so unknown keys can be reported at the end."""

    def __init__(self, data: Any, path: str):
        if not isinstance(data, dict):
            raise _fail(path, f"must be an object, got {type(data).__name__}")
        self.data, self.path, self.used = data, path, set()

    def _sub(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def req(self, key: str, conv: Conv) -> Any:
        self.used.add(key)
        if key not in self.data:
            raise _fail(self._sub(key), "missing required field")
        return conv(self.data[key], self._sub(key))

    def opt(self, key: str, conv: Conv, default: Any) -> Any:
        self.used.add(key)
        if key not in self.data:
            return default
        return conv(self.data[key], self._sub(key))

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise _fail(self._sub(str(unknown[0])), "unknown key")


def _num(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
         hi_open: bool = False) -> Conv:
    def conv(v: Any, path: str) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _fail(path, f"must be a number, got {type(v).__name__}")
        v = float(v)
        if not math.isfinite(v):
            raise _fail(path, f"must be finite, got {v}")
        bad_lo = lo is not None and (v <= lo if lo_open else v < lo)
        bad_hi = hi is not None and (v >= hi if hi_open else v > hi)
        if bad_lo or bad_hi:
            lb = "(" if lo_open else "["
            rb = ")" if hi_open else "]"
            rng = f"{lb}{_fmt(lo, '-inf')}, {_fmt(hi, 'inf')}{rb}"
            raise _fail(path, f"must be in {rng}, got {_fmt(v, '')}")
        return v

    return conv


def _fmt(v: float | None, none: str) -> str:
    if v is None:
        return none
    return str(int(v)) if float(v).is_integer() else str(v)


def _int(lo: int, hi: int) -> Conv:
    def conv(v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise _fail(path, f"must be an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise _fail(path, f"must be in [{lo}, {hi}], got {v}")
        return v

    return conv


def _str(v: Any, path: str) -> str:
    if not isinstance(v, str) or not v:
        raise _fail(path, f"must be a non-empty string, got {v!r}")
    return v


def _choice(options: Sequence[str]) -> Conv:
    def conv(v: Any, path: str) -> str:
        if v not in options:
            raise _fail(path, f"must be one of {', '.join(options)}, got {v!r}")
        return v

    return conv


def _list(item: Conv, min_len: int = 0) -> Conv:
    def conv(v: Any, path: str) -> tuple:
        if not isinstance(v, list):
            raise _fail(path, f"must be a list, got {type(v).__name__}")
        if len(v) < min_len:
            raise _fail(path, f"needs at least {min_len} items, got {len(v)}")
        return tuple(item(x, f"{path}[{i}]") for i, x in enumerate(v))

    return conv


def _vec(n: int, item: Conv | None = None) -> Conv:
    item = item or _num()

    def conv(v: Any, path: str) -> tuple:
        if not isinstance(v, list) or len(v) != n:
            raise _fail(path, f"must be a list of {n} numbers, got {v!r}")
        return tuple(item(x, f"{path}[{i}]") for i, x in enumerate(v))

    return conv


_color = _vec(3, _int(0, 255))
_vec2 = _vec(2)


def _polygon(v: Any, path: str) -> tuple[Vec2, ...]:
    poly = _list(_vec2, 3)(v, path)
    if not polygon_is_simple(poly):
        raise _fail(path, "must be a simple (non-self-intersecting, non-degenerate) polygon")
    return poly


def _lighting(v: Any, path: str) -> Lighting:
    o = _Obj(v, path)
    d = o.opt("direction", _vec(3), Lighting.direction)
    norm = math.sqrt(sum(c * c for c in d))
    if norm < 1e-9:
        raise _fail(f"{path}.direction", "must be non-zero")
    out = Lighting(
        direction=tuple(c / norm for c in d),
        ambient=o.opt("ambient", _num(0, 1), Lighting.ambient),
        flicker_std=o.opt("flicker_std", _num(0, 0.5), Lighting.flicker_std),
    )
    o.done()
    return out


def _sensor(v: Any, path: str) -> Sensor:
    o = _Obj(v, path)
    out = Sensor(
        noise_std=o.opt("noise_std", _num(0, 50), Sensor.noise_std),
        jpeg_quality=o.opt("jpeg_quality", _int(1, 100), Sensor.jpeg_quality),
    )
    o.done()
    return out


def _room(v: Any, path: str) -> Room:
    o = _Obj(v, path)
    rid = o.req("id", _str)
    poly = o.req("polygon", _polygon)
    f = _Obj(o.req("floor", lambda x, _p: x), f"{path}.floor")
    floor = FloorLook(
        color=f.req("color", _color),
        texture=f.req("texture", _choice(FLOOR_TEXTURES)),
        scale=f.opt("scale", _num(0.02, 10), FloorLook.scale),
        brightness=f.opt("brightness", _num(0, 3, lo_open=True), FloorLook.brightness),
    )
    f.done()
    wall = WallLook()
    if "wall" in v:
        w = _Obj(o.req("wall", lambda x, _p: x), f"{path}.wall")
        wall = WallLook(
            color=w.opt("color", _color, WallLook.color),
            texture=w.opt("texture", _choice(WALL_TEXTURES), WallLook.texture),
        )
        w.done()
    o.done()
    return Room(rid, poly, floor, wall)


def _wall(ceiling: float) -> Conv:
    def conv(v: Any, path: str) -> Wall:
        o = _Obj(v, path)
        start = o.req("from", _vec2)
        end = o.req("to", _vec2)
        length = math.dist(start, end)
        if length < 1e-3:
            raise _fail(f"{path}.to", "wall must have non-zero length")
        thick = o.opt("thickness", _num(0.01, 1), 0.1)
        height = o.opt("height", _num(0.05, 20), ceiling)
        openings = o.opt("openings", _list(_vec2), ())
        prev = 0.0
        for i, (s0, s1) in enumerate(sorted(openings)):
            p = f"{path}.openings[{i}]"
            if not (0 <= s0 < s1 <= length + 1e-9):
                raise _fail(p, f"must satisfy 0 <= s0 < s1 <= {length:.3f}, got [{s0}, {s1}]")
            if s0 < prev:
                raise _fail(p, "openings overlap")
            prev = s1
        o.done()
        return Wall(start, end, thick, height, tuple(sorted(openings)))

    return conv


def _furniture(v: Any, path: str) -> Furniture:
    o = _Obj(v, path)
    out = Furniture(
        id=o.req("id", _str),
        center=o.req("center", _vec2),
        size=o.req("size", _vec(2, _num(0.01, 50))),
        height=o.req("height", _num(0.01, 20)),
        yaw=math.radians(o.opt("yaw_deg", _num(-360, 360), 0.0)),
        color=o.req("color", _color),
    )
    o.done()
    return out


def _camera(v: Any, path: str) -> CameraSpec:
    o = _Obj(v, path)
    cid = o.req("id", _str)
    pos = o.req("position", _vec2)
    height = o.req("height", _num(0.1, 20))
    yaw = o.req("yaw_deg", _num(-360, 360))
    pitch = o.req("pitch_deg", _num(-89, 89))
    roll = o.opt("roll_deg", _num(-45, 45), 0.0)
    fov = o.req("fov_deg", _num(10, 170, lo_open=True, hi_open=True))
    w, h = o.opt("resolution", _vec(2, _int(16, 8192)), (640, 480))
    fps = o.opt("fps", _num(0, 120, lo_open=True), 10.0)
    prompt = o.req("prompt", _vec2)
    if not (0 <= prompt[0] <= w - 1 and 0 <= prompt[1] <= h - 1):
        raise _fail(f"{path}.prompt", f"must be inside the {w}x{h} image, got {list(prompt)}")

    def virtual(x: Any, p: str) -> VirtualCamera:
        vo = _Obj(x, p)
        vid = vo.req("id", _str)
        poly = vo.req("polygon", _polygon)
        for i, (pu, pv) in enumerate(poly):
            if not (-0.5 <= pu <= w - 0.5 and -0.5 <= pv <= h - 0.5):
                raise _fail(f"{p}.polygon[{i}]", f"must be inside the {w}x{h} image")
        vo.done()
        return VirtualCamera(vid, poly)

    virt = o.opt("virtual", _list(virtual), ())
    o.done()
    return CameraSpec(
        id=cid, position=pos, height=height, yaw=math.radians(yaw),
        pitch=math.radians(pitch), roll=math.radians(roll), fov=math.radians(fov),
        width=w, height_px=h, fps=fps, prompt=prompt, virtual=virt,
    )


def _robot(v: Any, path: str) -> RobotSpec:
    o = _Obj(v, path)
    d = RobotSpec()
    pos = _num(0, lo_open=True)
    nonneg = _num(0)
    radius = o.opt("radius", _num(0.05, 1), d.radius)
    base_h = o.opt("base_height", _num(0.02, 1), d.base_height)
    decks = o.opt("deck_heights", _list(_num(0, 2, lo_open=True)), d.deck_heights)
    for i, z in enumerate(decks):
        if z <= (decks[i - 1] if i else base_h):
            raise _fail(f"{path}.deck_heights[{i}]", "must be ascending and above base_height")
    top = decks[-1] if decks else base_h
    mast = o.opt("mast_height", _num(0, 3, lo_open=True), d.mast_height)
    if mast <= top:
        raise _fail(f"{path}.mast_height", f"must be above the top deck ({top}), got {mast}")
    start = None
    if "start" in v:
        so = _Obj(o.req("start", lambda x, _p: x), f"{path}.start")
        start = Pose(so.req("x", _num()), so.req("y", _num()),
                     math.radians(so.opt("theta_deg", _num(-360, 360), 0.0)))
        so.done()
    out = RobotSpec(
        radius=radius, base_height=base_h, deck_heights=decks, mast_height=mast,
        max_linear=o.opt("max_linear", pos, d.max_linear),
        max_angular=o.opt("max_angular", pos, d.max_angular),
        linear_accel=o.opt("linear_accel", pos, d.linear_accel),
        angular_accel=o.opt("angular_accel", pos, d.angular_accel),
        noise_linear_std=o.opt("noise_linear_std", nonneg, d.noise_linear_std),
        noise_angular_std=o.opt("noise_angular_std", nonneg, d.noise_angular_std),
        start=start,
    )
    o.done()
    return out


def _unique(items: Sequence[Any], path: str, ids: Callable[[Any], list[str]]) -> None:
    seen: set[str] = set()
    for i, item in enumerate(items):
        for x in ids(item):
            if x in seen:
                raise _fail(f"{path}[{i}].id", f"duplicate id {x!r}")
            seen.add(x)


def parse_scenario(data: Any) -> Scenario:
    """Validate a decoded scenario dict and build the :class:`Scenario`."""
    o = _Obj(data, "")
    name = o.req("name", _str)
    seed = o.opt("seed", _int(0, 2**63 - 1), 0)
    ceiling = o.opt("ceiling_height", _num(0.5, 20), 2.7)
    lighting = o.opt("lighting", _lighting, Lighting())
    sensor = o.opt("sensor", _sensor, Sensor())
    rooms = o.req("rooms", _list(_room, 1))
    walls = o.req("walls", _list(_wall(ceiling)))
    furniture = o.opt("furniture", _list(_furniture), ())
    cameras = o.req("cameras", _list(_camera, 1))
    robot = o.opt("robot", _robot, RobotSpec())
    o.done()
    _unique(rooms, "rooms", lambda r: [r.id])
    _unique(furniture, "furniture", lambda f: [f.id])
    _unique(cameras, "cameras", lambda c: [c.id, *(vc.id for vc in c.virtual)])
    return Scenario(name, seed, ceiling, lighting, sensor, rooms, walls, furniture, cameras,
                    robot)


def load_scenario(source: str | Path) -> Scenario:
    """Load a scenario from a path, or a bare name of a shipped scenario (``"default"``)."""
    path = Path(source)
    if not path.exists() and (SCENARIO_DIR / f"{source}.json5").exists():
        path = SCENARIO_DIR / f"{source}.json5"
    try:
        data = json5.loads(path.read_text())
    except ValueError as e:
        raise ScenarioError(f"{path}: not valid JSON5: {e}") from e
    return parse_scenario(data)


def shipped_scenarios() -> list[Path]:
    return sorted(SCENARIO_DIR.glob("*.json5"))
