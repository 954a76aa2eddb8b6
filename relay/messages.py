"""Every message Robot-Relay sends, as frozen dataclasses with one versioned msgpack codec.

Wire form: a msgpack map ``{"v": [major, minor], "t": <tag>, "d": {field: value}}``.

* A reader accepts any minor version of its own major: fields it does not know are ignored,
  fields added later carry defaults. A newer major is refused.
* Decoding never raises anything but :class:`DecodeError` (random bytes, wrong types, missing
  fields, non-finite numbers, a newer major, an oversized payload, the wrong message type).
* Messages validate themselves on construction, so a bad message cannot be built locally
  either.

Units: pixel coordinates are floats in the full-resolution image (u right, v down, the
centre of the top-left pixel at (0, 0) as in OpenCV, so that pixel spans -0.5..0.5 and a
box around pixels a..b spans a - 0.5 .. b + 0.5); image-space heading is ``atan2(dv, du)`` in
radians in (-pi, pi]; stamps are integer nanoseconds of the capture clock (simulated or
real), never the receiver's wall clock; speeds are m/s and rad/s (counter-clockwise positive).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack

WIRE_MAJOR = 1
WIRE_MINOR = 4  # 1: HandoverEdge.homography, Goal.aim; 2: Status.ended_ns; 3: Goal.exits;
#                4: Goal.heading
#: Largest payload :func:`decode` accepts by default (a 640x480 JPEG is ~60 KB).
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024

T = TypeVar("T")


class DecodeError(ValueError):
    """A payload that is not a valid Robot-Relay message; the message says why."""


# ---------------------------------------------------------------------------------------------
# Field conversion, derived once per class from its type hints.

Converter = Callable[[Any, str], Any]


def _conv_int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise DecodeError(f"{path}: expected an integer, got {type(value).__name__}")
    return value


def _conv_float(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DecodeError(f"{path}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise DecodeError(f"{path}: expected a finite number, got {value}")
    return value


def _conv_str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise DecodeError(f"{path}: expected a string, got {type(value).__name__}")
    return value


def _conv_bytes(value: Any, path: str) -> bytes:
    if not isinstance(value, bytes):
        raise DecodeError(f"{path}: expected bytes, got {type(value).__name__}")
    return value


def _conv_bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise DecodeError(f"{path}: expected true/false, got {type(value).__name__}")
    return value


_SCALARS: dict[Any, Converter] = {
    int: _conv_int, float: _conv_float, str: _conv_str, bytes: _conv_bytes, bool: _conv_bool,
}


def _converter(tp: Any) -> Converter:
    if tp in _SCALARS:
        return _SCALARS[tp]
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in args if a is not type(None)]
        if len(inner) != 1 or len(args) != 2:
            raise TypeError(f"unsupported union {tp}")
        conv = _converter(inner[0])
        return lambda v, p: None if v is None else conv(v, p)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item = _converter(args[0])

            def conv_var(v: Any, p: str) -> tuple:
                if not isinstance(v, list | tuple):
                    raise DecodeError(f"{p}: expected a list, got {type(v).__name__}")
                return tuple(item(x, f"{p}[{i}]") for i, x in enumerate(v))

            return conv_var
        items = [_converter(a) for a in args]

        def conv_fixed(v: Any, p: str) -> tuple:
            if not isinstance(v, list | tuple) or len(v) != len(items):
                raise DecodeError(f"{p}: expected a list of {len(items)} items")
            return tuple(c(x, f"{p}[{i}]") for i, (c, x) in enumerate(zip(items, v, strict=True)))

        return conv_fixed
    if dataclasses.is_dataclass(tp):
        return lambda v, p: _from_fields(tp, v, p)
    raise TypeError(f"unsupported field type {tp}")


_FIELDS: dict[type, list[tuple[str, Converter, bool]]] = {}


def _fields_of(cls: type) -> list[tuple[str, Converter, bool]]:
    spec = _FIELDS.get(cls)
    if spec is None:
        hints = typing.get_type_hints(cls)
        spec = [
            (f.name, _converter(hints[f.name]),
             f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
            for f in dataclasses.fields(cls)
        ]
        _FIELDS[cls] = spec
    return spec


def _from_fields(cls: type[T], data: Any, path: str) -> T:
    if not isinstance(data, dict):
        raise DecodeError(f"{path}: expected a map, got {type(data).__name__}")
    kwargs = {}
    for name, conv, required in _fields_of(cls):
        if name in data:
            kwargs[name] = conv(data[name], f"{path}.{name}")
        elif required:
            raise DecodeError(f"{path}.{name}: missing field")
    try:
        return cls(**kwargs)
    except DecodeError:
        raise
    except (ValueError, TypeError) as exc:
        raise DecodeError(f"{path}: {exc}") from None


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# Messages.

_REGISTRY: dict[str, type] = {}


def message(tag: str) -> Callable[[type[T]], type[T]]:
    """Register a frozen dataclass as a wire message with a stable tag."""

    def register(cls: type[T]) -> type[T]:
        if tag in _REGISTRY:
            raise TypeError(f"message tag {tag!r} registered twice")
        cls.TAG = tag  # type: ignore[attr-defined]
        _REGISTRY[tag] = cls
        return cls

    return register


def _require(cond: bool, text: str) -> None:
    if not cond:
        raise ValueError(text)


def _check_finite(name: str, *values: float) -> None:
    for v in values:
        _require(math.isfinite(v), f"{name} must be finite, got {v}")


@message("frame")
@dataclass(frozen=True)
class Frame:
    """One camera image, JPEG-encoded, stamped at capture."""

    cam: str
    seq: int  # per-camera frame counter, increasing
    stamp_ns: int  # capture time, ns
    width: int  # px
    height: int  # px
    jpeg: bytes = field(repr=False)
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(bool(self.cam), "cam must be non-empty")
        _require(self.seq >= 0 and self.stamp_ns >= 0, "seq and stamp_ns must be >= 0")
        _require(0 < self.width <= 16384 and 0 < self.height <= 16384, "bad frame size")
        _require(len(self.jpeg) > 0, "jpeg must be non-empty")


@message("detection")
@dataclass(frozen=True)
class Detection:
    """The robot in one frame, or ``seen=False``. Carries the frame's seq and stamp."""

    cam: str
    seq: int
    stamp_ns: int
    seen: bool
    bbox: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 px
    center: tuple[float, float] | None = None  # u, v px
    heading: float | None = None  # rad, image space atan2(dv, du); None if unknown
    score: float = 0.0  # detector confidence in [0, 1]
    width: int = 0  # px of the frame it came from (0 = unknown)
    height: int = 0
    detector: str = ""  # model version that produced it
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(bool(self.cam), "cam must be non-empty")
        _require(0.0 <= self.score <= 1.0, f"score must be in [0, 1], got {self.score}")
        if self.seen:
            _require(self.bbox is not None and self.center is not None,
                     "a seen detection needs bbox and center")
            x0, y0, x1, y1 = self.bbox  # type: ignore[misc]
            _require(x0 <= x1 and y0 <= y1, f"bbox must have x0<=x1 and y0<=y1, got {self.bbox}")
        if self.heading is not None:
            _require(-math.pi - 1e-9 <= self.heading <= math.pi + 1e-9,
                     f"heading must be in [-pi, pi], got {self.heading}")


@message("codetect")
@dataclass(frozen=True)
class CoDetection:
    """The robot seen in two cameras at the same instant: one pixel-to-pixel identity."""

    stamp_ns: int
    cam_a: str
    cam_b: str
    seq_a: int
    seq_b: int
    pixel_a: tuple[float, float]  # u, v px in cam_a
    pixel_b: tuple[float, float]  # u, v px in cam_b
    score: float = 1.0  # min of the two detection scores
    skew_ns: int = 0  # |stamp_a - stamp_b|
    extent_a: float = 0.0  # px, farthest the detection box in a reaches from pixel_a (0 = unknown)
    extent_b: float = 0.0  # px, the same in b
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(self.cam_a != self.cam_b, "a co-detection needs two different cameras")


@message("goal")
@dataclass(frozen=True)
class Goal:
    """Drive ``robot`` until its detected centre is at pixel (u, v) of camera ``cam``."""

    robot: str
    cam: str
    u: float
    v: float
    goal_id: str = ""
    stamp_ns: int = 0
    # A waypoint of a longer drive (a handover point): keep cruise speed up to it instead of
    # slowing down to stop there, because the planner hands over as the robot passes.
    through: bool = False
    # With ``through``: where the next target lies in this camera's image (px, possibly
    # off the image), so the controller may drive on past (u, v) towards it, through the
    # overlap with the next camera, instead of turning at the handover point. None: no aim.
    aim: tuple[float, float] | None = None
    # With ``through``, the crossing into the next camera ``next_cam``: ``exits``, pixels of
    # this camera where it saw the robot whole (the handover edge's co-detections),
    # ``homography`` from this camera's pixels to its pixels, and ``next_target``, its
    # target there. The controller then drives to the exit where the whole way, here and on
    # to ``next_target`` there, is cheapest. Empty: drive to (u, v) (or towards ``aim``).
    next_cam: str = ""
    next_target: tuple[float, float] | None = None
    homography: tuple[float, ...] = ()
    exits: tuple[tuple[float, float], ...] = ()
    # The robot's image heading in this camera when control passes to it (rad), carried
    # over by the planner from the camera that handed over (through the edge's homography):
    # the controller starts from it instead of from its own first estimates, which at the
    # edge of its view are the least reliable. None: not known.
    heading: float | None = None
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(len(self.homography) in (0, 9),
                 f"goal: a homography has 9 entries, got {len(self.homography)}")
        crossing = (bool(self.next_cam), self.next_target is not None,
                    bool(self.homography), bool(self.exits))
        _require(all(crossing) or not any(crossing),
                 "goal: next_cam, next_target, homography and exits come together")
        _require(not self.exits or self.through, "goal: exits need through")


@dataclass(frozen=True)
class PlanStep:
    """Drive to (u, v) in ``cam``; then ``next_cam`` takes over (None on the last step)."""

    cam: str
    u: float
    v: float
    next_cam: str | None = None


@message("plan")
@dataclass(frozen=True)
class Plan:
    robot: str
    goal_id: str
    stamp_ns: int
    steps: tuple[PlanStep, ...]
    cost: float = 0.0  # number of handovers, or the planner's cost
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(len(self.steps) > 0, "a plan needs at least one step")
        for here, there in zip(self.steps, self.steps[1:], strict=False):
            _require(here.next_cam == there.cam,
                     f"step in {here.cam} hands over to {here.next_cam}, but next is {there.cam}")

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(s.cam for s in self.steps)


@message("cmd_vel")
@dataclass(frozen=True)
class CmdVel:
    robot: str
    v: float  # m/s forward
    w: float  # rad/s counter-clockwise
    stamp_ns: int
    seq: int
    cam: str = ""  # camera whose controller issued it
    TAG: ClassVar[str]


STATUS_STATES = ("idle", "planning", "driving", "handover", "succeeded", "failed", "aborted")


@message("status")
@dataclass(frozen=True)
class Status:
    robot: str
    stamp_ns: int
    state: str  # one of STATUS_STATES
    goal_id: str = ""
    cam: str = ""  # camera in control
    step: int = 0  # index of the current plan step
    steps: int = 0  # steps in the plan
    detail: str = ""
    handovers: int = 0  # handovers done so far in this traversal (planner)
    #: a traversal's end (succeeded/failed): the stamp its driving ended, where that is
    #: earlier than this status (the stop at the target, before the success was judged
    #: ``settle_s`` later); 0 = at ``stamp_ns``
    ended_ns: int = 0
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(self.state in STATUS_STATES,
                 f"state must be one of {', '.join(STATUS_STATES)}, got {self.state!r}")
        _require(self.ended_ns >= 0, f"ended_ns must be >= 0, got {self.ended_ns}")


@message("camera_info")
@dataclass(frozen=True)
class CameraInfo:
    cam: str
    width: int
    height: int
    detector_version: str = ""
    prompt: tuple[float, float] | None = None  # u, v px of the drivable-region prompt
    drivable_png: bytes = field(default=b"", repr=False)  # PNG mask, 255 = drivable
    TAG: ClassVar[str]


@dataclass(frozen=True)
class HandoverEdge:
    """Drive to ``src_px`` in camera ``src`` and camera ``dst`` sees the robot at ``dst_px``."""

    src: str
    dst: str
    src_px: tuple[float, float]
    dst_px: tuple[float, float]
    support: int = 0  # co-detections in the cluster
    clearance_px: float = 0.0  # distance of src_px to the nearest obstacle in src
    dst_clearance_px: float = 0.0  # distance of dst_px to the nearest obstacle in dst
    cluster_px: tuple[tuple[float, float], ...] = ()  # u, v px in src of the cluster's pairs
    #: (a sample of at most a few hundred when the cluster is larger; support counts all)
    #: src px -> dst px on the plane of the detected centres: a 3x3 homography, row-major
    #: (9 floats), fitted on the cluster's pairs; () where they did not determine one
    homography: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _require(self.src != self.dst, f"edge {self.src}->{self.dst} is a self-loop")
        _require(self.support >= 0, "support must be >= 0")
        _require(len(self.homography) in (0, 9),
                 f"edge {self.src}->{self.dst}: a homography has 9 entries, got "
                 f"{len(self.homography)}")


GRAPH_FORMAT = "robot-relay/graph"
GRAPH_VERSION = 1


@message("graph")
@dataclass(frozen=True)
class CameraGraph:
    """The learned directed handover graph."""

    nodes: tuple[str, ...]
    edges: tuple[HandoverEdge, ...] = ()
    revision: int = 0  # increases with every change
    stamp_ns: int = 0
    unavailable: tuple[str, ...] = ()  # nodes whose camera is offline now (edges are kept)
    TAG: ClassVar[str]

    def __post_init__(self) -> None:
        _require(len(set(self.nodes)) == len(self.nodes), "graph nodes must be unique")
        known = set(self.nodes)
        _require(set(self.unavailable) <= known, "unavailable cameras must be graph nodes")
        seen: set[tuple[str, str]] = set()
        for e in self.edges:
            _require(e.src in known and e.dst in known,
                     f"edge {e.src}->{e.dst} names a camera that is not a node")
            _require((e.src, e.dst) not in seen, f"edge {e.src}->{e.dst} appears twice")
            seen.add((e.src, e.dst))

    def edge(self, src: str, dst: str) -> HandoverEdge | None:
        return next((e for e in self.edges if e.src == src and e.dst == dst), None)

    def to_json(self) -> str:
        body = {"format": GRAPH_FORMAT, "version": GRAPH_VERSION, **_to_plain(self)}
        return json.dumps(body, indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str | bytes) -> CameraGraph:
        try:
            body = json.loads(text)
        except (ValueError, UnicodeDecodeError) as exc:
            raise DecodeError(f"graph: not JSON ({exc})") from None
        if not isinstance(body, dict) or body.get("format") != GRAPH_FORMAT:
            raise DecodeError(f"graph: expected a map with format {GRAPH_FORMAT!r}")
        if body.get("version") != GRAPH_VERSION:
            raise DecodeError(f"graph: unsupported version {body.get('version')!r}, "
                              f"this build reads {GRAPH_VERSION}")
        return _from_fields(cls, body, "graph")


@message("graph_update")
@dataclass(frozen=True)
class GraphUpdate:
    """Pushed whenever the graph service changes the graph."""

    graph: CameraGraph
    reason: str = ""
    TAG: ClassVar[str]


# ---------------------------------------------------------------------------------------------
# Simulator-only messages: published under <prefix>/sim/** for scoring and tests. No operator
# may subscribe to them (a test enforces it); they exist here so one codec serves everything.


@dataclass(frozen=True)
class SimCameraTruth:
    cam: str
    visible: bool
    visible_fraction: float
    bbox: tuple[float, float, float, float] | None = None  # px, of the visible silhouette
    center: tuple[float, float] | None = None  # px
    heading: float | None = None  # rad, image space


@message("sim_truth")
@dataclass(frozen=True)
class SimTruth:
    robot: str
    stamp_ns: int  # simulated time of the frames published with it
    pose: tuple[float, float, float]  # world x, y (m), theta (rad)
    velocity: tuple[float, float]  # m/s, rad/s
    cams: tuple[SimCameraTruth, ...] = ()
    collisions: int = 0  # collision episodes so far
    TAG: ClassVar[str]


@message("sim_collision")
@dataclass(frozen=True)
class SimCollision:
    robot: str
    stamp_ns: int
    pose: tuple[float, float, float]
    obstacle: str
    TAG: ClassVar[str]


@message("sim_drive")
@dataclass(frozen=True)
class SimDrive:
    """A governed base command from an ``edge-robot --backend sim`` to the simulator."""

    robot: str
    v: float  # m/s
    w: float  # rad/s
    seq: int
    TAG: ClassVar[str]


@message("sim_place")
@dataclass(frozen=True)
class SimPlace:
    """Simulator only: put the robot at a pose, stopped (the experiment's scorer)."""

    robot: str
    x: float  # m
    y: float  # m
    theta: float  # rad
    TAG: ClassVar[str]


MESSAGE_TYPES: tuple[type, ...] = tuple(_REGISTRY.values())


# ---------------------------------------------------------------------------------------------
# Codec.


def encode(msg: Any) -> bytes:
    tag = getattr(type(msg), "TAG", None)
    if tag is None or _REGISTRY.get(tag) is not type(msg):
        raise TypeError(f"{type(msg).__name__} is not a registered message")
    return msgpack.packb(
        {"v": [WIRE_MAJOR, WIRE_MINOR], "t": tag, "d": _to_plain(msg)}, use_bin_type=True
    )


def decode(data: bytes | bytearray | memoryview, expected: type[T] | None = None,
           *, max_bytes: int = MAX_PAYLOAD_BYTES) -> T:
    """Decode one message; ``expected`` restricts the accepted type. Raises DecodeError only."""
    try:
        size = len(data)
    except TypeError:
        raise DecodeError(f"payload must be bytes, got {type(data).__name__}") from None
    if size > max_bytes:
        raise DecodeError(f"payload of {size} bytes exceeds the limit of {max_bytes}")
    try:
        body = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types for garbage; all mean one thing here
        raise DecodeError(f"not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(body, dict) or not {"v", "t", "d"} <= body.keys():
        raise DecodeError("not a Robot-Relay message (expected keys v, t, d)")
    version = body["v"]
    if (not isinstance(version, list) or len(version) != 2
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in version)):
        raise DecodeError(f"bad version field {version!r}")
    if version[0] != WIRE_MAJOR:
        raise DecodeError(f"message version {version[0]}.{version[1]} is not readable by this "
                          f"build (reads {WIRE_MAJOR}.x)")
    cls = _REGISTRY.get(body["t"]) if isinstance(body["t"], str) else None
    if cls is None:
        raise DecodeError(f"unknown message type {body['t']!r}")
    if expected is not None and cls is not expected:
        raise DecodeError(f"expected a {expected.TAG} message, got {cls.TAG}")  # type: ignore
    try:
        return _from_fields(cls, body["d"], cls.TAG)  # type: ignore[attr-defined]
    except DecodeError:
        raise
    except Exception as exc:  # defensive: a decoder must never crash its caller
        raise DecodeError(f"{cls.TAG}: {type(exc).__name__}: {exc}") from None
