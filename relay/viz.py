"""Live Rerun visualisation: entity paths, drawing helpers, the blueprint and the sinks.

This is the one module that uses the Rerun SDK, and it imports ``rerun`` only inside the
functions and classes that need it, so ``import relay.viz`` works without Rerun installed
(the pure helpers below are tested that way). ``operators/viz.py`` decides *what* to draw
from the dataflow's messages; :class:`Recorder` turns that into Rerun archetypes.

Entity layout (camera and robot names escaped as Rerun path parts)::

    cams/<cam>/image             EncodedImage (the frame's JPEG, never decoded here)
    cams/<cam>                   AnnotationContext: the overlay classes' colours
    cams/<cam>/drivable          SegmentationImage (class 1 = drivable)
    cams/<cam>/field             SegmentationImage (the field's value in 32 colour levels)
    cams/<cam>/field/arrows      Arrows2D (descent directions on a grid)
    cams/<cam>/target            Points2D (the goal / plan step target in this camera)
    cams/<cam>/handover          Points2D (handover points, labelled with the next camera)
    cams/<cam>/codetect          Points2D (recent co-detections, coloured by the partner)
    cams/<cam>/robot/box|centre|heading   Boxes2D, Points2D, Arrows2D of the detection
    cams/<cam>/track             LineStrips2D (recent detected centres)
    graph                        GraphNodes + GraphEdges (directed; support on label nodes)
    robots/<rid>/cmd/v|w         Scalars (m/s, rad/s)
    latency/<cam>/detection_ms   Scalars: detection receive time - capture stamp (wall clocks)
    latency/<rid>/command_ms     Scalars: cmd_vel arrival - arrival of its detection
    stats/<role>/<id>/<counter>  Scalars from each process's stats queryable
    log                          TextLog: status changes, errors

Time: every entry is logged at its message's capture stamp on the ``capture_time``
timeline (a timestamp), and frames and detections also at their ``frame_seq``.
"""

from __future__ import annotations

import argparse
import itertools
import math
import shutil
import sys
import urllib.parse
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # only for annotations; nothing here needs Rerun at import time
    from relay.field import Field
    from relay.messages import CameraGraph

APPLICATION_ID = "robot-relay"
TIMELINE_STAMP = "capture_time"  # timestamp timeline: message capture stamps
TIMELINE_SEQ = "frame_seq"  # sequence timeline: frame / detection seq
LOG_PATH = "log"
GRAPH_PATH = "graph"

# Draw order inside a camera view: image at the bottom, markers on top.
_ORDER_IMAGE, _ORDER_MASK, _ORDER_FIELD = 0.0, 1.0, 2.0
_ORDER_ARROWS, _ORDER_TRACK, _ORDER_MARKS, _ORDER_ROBOT = 3.0, 4.0, 5.0, 6.0

RGBA = tuple[int, int, int, int]
CONTROL_COLOUR: RGBA = (255, 140, 0, 255)  # camera in control
PLAN_COLOUR: RGBA = (60, 140, 255, 255)  # cameras on the current plan
IDLE_COLOUR: RGBA = (150, 150, 150, 255)
OFFLINE_COLOUR: RGBA = (200, 60, 60, 255)  # a graph node whose camera is not publishing
LABEL_COLOUR: RGBA = (210, 210, 210, 255)
DRIVABLE_COLOUR: RGBA = (40, 220, 90, 110)
_PALETTE: tuple[RGBA, ...] = (
    (230, 25, 75, 255), (60, 180, 75, 255), (255, 225, 25, 255), (0, 130, 200, 255),
    (245, 130, 48, 255), (145, 30, 180, 255), (70, 240, 240, 255), (240, 50, 230, 255),
    (210, 245, 60, 255), (250, 190, 212, 255), (0, 128, 128, 255), (170, 110, 40, 255),
)


class VizError(ValueError):
    """Sinks or drawing inputs that cannot be used; the message says why."""


# --------------------------------------------------------------------------- entity paths


def path_part(name: str) -> str:
    """``name`` as one Rerun entity path part (Rerun's escaping: ``\\`` before specials)."""
    if not isinstance(name, str) or not name:
        raise VizError(f"an entity path part must be a non-empty string, got {name!r}")
    return "".join(c if c.isalnum() or c in "-_." else "\\" + c for c in name)


def cam_path(cam: str, *sub: str) -> str:
    """``cams/<cam>[/sub...]``; ``sub`` are fixed names (image, robot/box, ...)."""
    return "/".join(("cams", path_part(cam), *sub))


def robot_path(robot: str, *sub: str) -> str:
    return "/".join(("robots", path_part(robot), *sub))


def latency_path(owner: str, name: str) -> str:
    return "/".join(("latency", path_part(owner), name))


def stats_path(role: str, ident: str, counter: str) -> str:
    return "/".join(("stats", path_part(role), path_part(ident), counter))


# ------------------------------------------------------------------------ pure drawing


def camera_colour(cam: str) -> RGBA:
    """A stable colour per camera name (the same in every run and process)."""
    return _PALETTE[zlib.crc32(cam.encode()) % len(_PALETTE)]


def natural_key(name: str) -> tuple:
    """Sort key that puts camera ``10`` after ``9`` and ``5a`` after ``5``."""
    out: list[tuple[int, Any]] = []
    digits = ""
    for ch in name + "\0":
        if ch.isdigit():
            digits += ch
            continue
        if digits:
            out.append((0, int(digits)))
            digits = ""
        if ch != "\0":
            out.append((1, ch))
    return tuple(out)


def _turbo(t: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB of the turbo colour map at ``t`` in [0, 1] (blue = low, red = high)."""
    import cv2

    grey = np.clip(np.rint(t * 255.0), 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(grey.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(*t.shape, 3)
    return bgr[..., ::-1]


#: Class ids of a camera's overlays, one annotation context per camera: 0 shows nothing,
#: 1 is the drivable mask, FIELD_FIRST.. FIELD_FIRST + FIELD_LEVELS - 1 the field's levels
#: from low (blue, at the goal) to high (red). Segmentation images blend per class colour,
#: which RGBA images do not (the viewer ignores their alpha), and are a quarter the size.
DRIVABLE_CLASS = 1
FIELD_FIRST = 2
FIELD_LEVELS = 32


def overlay_classes() -> list[tuple[int, str, RGBA]]:
    """(class id, label, colour) of every overlay class, for the camera's annotation context."""
    levels = _turbo(np.linspace(0.0, 1.0, FIELD_LEVELS))
    out: list[tuple[int, str, RGBA]] = [(0, "none", (0, 0, 0, 0)),
                                         (DRIVABLE_CLASS, "drivable", DRIVABLE_COLOUR)]
    for i, (r, g, b) in enumerate(levels.tolist()):
        out.append((FIELD_FIRST + i, f"field level {i + 1}/{FIELD_LEVELS}", (r, g, b, 255)))
    return out


def field_classes(values: np.ndarray, free: np.ndarray, *,
                  high_percentile: float = 98.0) -> np.ndarray:
    """HxW uint8 overlay classes picturing a field: level FIELD_FIRST at its lowest value
    (the goal) up to the top level; 0 (nothing shown) where not drivable or unreachable.
    Values above the ``high_percentile`` of the drivable ones saturate, so a few huge values
    near walls (the potential field's repulsion) do not wash out the rest."""
    values = np.asarray(values)
    free = np.asarray(free, dtype=bool)
    if values.ndim != 2 or values.shape != free.shape:
        raise VizError(f"field values {values.shape} and mask {free.shape} must be equal HxW")
    shown = free & np.isfinite(values)
    out = np.zeros(values.shape, np.uint8)
    if not shown.any():
        return out
    vals = values[shown].astype(np.float64)
    lo = float(vals.min())
    hi = float(np.percentile(vals, high_percentile))
    span = hi - lo if hi > lo else 1.0
    level = np.clip(np.floor((vals - lo) / span * FIELD_LEVELS), 0, FIELD_LEVELS - 1)
    out[shown] = FIELD_FIRST + level.astype(np.uint8)
    return out


def grid_points(shape: tuple[int, int], step_px: float) -> np.ndarray:
    """(N, 2) pixel centres (u, v) of a regular grid with spacing ``step_px``, inset half a
    step from the borders."""
    h, w = shape
    if not (math.isfinite(step_px) and step_px >= 1):
        raise VizError(f"arrow grid step must be >= 1 px, got {step_px}")
    us = np.arange(step_px / 2, w, step_px)
    vs = np.arange(step_px / 2, h, step_px)
    uu, vv = np.meshgrid(us, vs)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def arrow_grid(fld: Field, step_px: float, length_px: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """(origins, vectors), each (N, 2): the field's descent direction at every drivable grid
    point where it is defined, ``length_px`` long (default 0.7 of the step)."""
    length = 0.7 * step_px if length_px is None else length_px
    points = grid_points(fld.shape, step_px)
    free = fld.free
    cols = np.clip(np.rint(points[:, 0]).astype(int), 0, fld.shape[1] - 1)
    rows = np.clip(np.rint(points[:, 1]).astype(int), 0, fld.shape[0] - 1)
    points = points[free[rows, cols]]
    if len(points) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    dirs = fld.directions(points)
    ok = np.isfinite(dirs).all(axis=1)
    return points[ok], dirs[ok] * length


def heading_vector(heading: float, length_px: float) -> tuple[float, float]:
    """Image-space arrow (du, dv) for a heading ``atan2(dv, du)``."""
    return (length_px * math.cos(heading), length_px * math.sin(heading))


def status_level(state: str) -> str:
    """Rerun text-log level of a Status state."""
    if state in ("failed", "aborted"):
        return "ERROR"
    if state == "handover":
        return "INFO"
    return "INFO" if state != "idle" else "DEBUG"


def wall_latency_ms(stamp_ns: int, received_ns: int, max_skew_s: float = 60.0) -> float | None:
    """Receive time minus capture stamp (ms), if both look like the same wall clock.

    Stamps of a simulated clock (which starts at 0 and may run faster than real time) are
    not comparable with the receiver's clock; those give None rather than a silly number.
    """
    delta = received_ns - stamp_ns
    if abs(delta) > max_skew_s * 1e9:
        return None
    return delta / 1e6


@dataclass(frozen=True)
class GraphDrawing:
    """What the graph view shows: camera nodes, one small label node per connected camera
    pair carrying the handover support (Rerun graph edges have no labels), and the edges,
    each drawn through its pair's label node."""

    node_ids: tuple[str, ...]
    labels: tuple[str, ...]
    colors: tuple[RGBA, ...]
    radii: tuple[float, ...]
    positions: tuple[tuple[float, float], ...]
    edges: tuple[tuple[str, str], ...]


def edge_label_id(a: str, b: str) -> str:
    """Label node of the camera pair {a, b} (one for both directions)."""
    first, second = sorted((a, b), key=natural_key)
    return f"{first}<>{second}"


def graph_drawing(graph: CameraGraph | None, cameras: Iterable[str] = (),
                  plan: Sequence[str] = (), control: str = "", radius: float = 120.0
                  ) -> GraphDrawing:
    """The camera graph for the graph view, laid out on a circle (stable from update to
    update): every camera of ``graph`` and ``cameras`` a node, the camera in ``control``
    orange, the cameras of the ``plan`` blue, cameras the graph marks unavailable red.
    Each connected pair gets a label node at the middle of its edges, ``n=<support>``
    (``n=<a->b>/<b->a>`` when the two directions differ), blue when the plan crosses it;
    each edge a->b is drawn a -> label -> b."""
    nodes = set(cameras) | set(graph.nodes if graph else ())
    order = sorted(nodes, key=natural_key)
    n = max(len(order), 1)
    pos = {cam: (radius * math.cos(2 * math.pi * i / n - math.pi / 2),
                 radius * math.sin(2 * math.pi * i / n - math.pi / 2))
           for i, cam in enumerate(order)}
    on_plan = set(itertools.pairwise(plan))
    offline = set(getattr(graph, "unavailable", ()) or ())
    ids, labels, colors, radii, positions = [], [], [], [], []
    for cam in order:
        ids.append(cam)
        labels.append(f"{cam} (offline)" if cam in offline else cam)
        colors.append(CONTROL_COLOUR if cam == control else
                      PLAN_COLOUR if cam in plan else
                      OFFLINE_COLOUR if cam in offline else IDLE_COLOUR)
        radii.append(12.0 if cam == control else 9.0)
        positions.append(pos[cam])
    support: dict[tuple[str, str], int] = {}
    for e in graph.edges if graph else ():
        support[(e.src, e.dst)] = e.support
    pairs = sorted({tuple(sorted(k, key=natural_key)) for k in support},
                   key=lambda p: (natural_key(p[0]), natural_key(p[1])))
    edges = []
    for a, b in pairs:
        label = edge_label_id(a, b)
        both = [support[k] for k in ((a, b), (b, a)) if k in support]
        text = f"n={both[0]}" if len(set(both)) == 1 else f"n={both[0]}/{both[1]}"
        (x0, y0), (x1, y1) = pos[a], pos[b]
        ids.append(label)
        labels.append(text)
        crossed = (a, b) in on_plan or (b, a) in on_plan
        colors.append(PLAN_COLOUR if crossed else LABEL_COLOUR)
        radii.append(2.5)
        positions.append(((x0 + x1) / 2, (y0 + y1) / 2))
        for src, dst in ((a, b), (b, a)):
            if (src, dst) in support:
                edges += [(src, label), (label, dst)]
    return GraphDrawing(tuple(ids), tuple(labels), tuple(colors), tuple(radii),
                        tuple(positions), tuple(edges))


def handover_marks(graph: CameraGraph, cam: str
                   ) -> tuple[list[tuple[float, float]], list[str], list[str]]:
    """(points, labels, the camera each leads to or comes from) of ``cam``'s handover
    points: where to drive to hand over to each next camera (``-> 8 (n=12)``), and where
    the robot appears coming from a camera it cannot hand back to (``from 7``)."""
    points, labels, others = [], [], []
    exits = {e.dst for e in graph.edges if e.src == cam}
    for e in sorted(graph.edges, key=lambda e: (natural_key(e.src), natural_key(e.dst))):
        if e.src == cam:
            points.append(e.src_px)
            labels.append(f"-> {e.dst} (n={e.support})")
            others.append(e.dst)
        elif e.dst == cam and e.src not in exits:
            points.append(e.dst_px)
            labels.append(f"from {e.src}")
            others.append(e.src)
    return points, labels, others


# ----------------------------------------------------------------------------------- sinks


@dataclass(frozen=True)
class SinkSpec:
    """Where the recording goes; several may be combined."""

    spawn: bool = False  # start a local native viewer and stream to it
    connect: tuple[str, ...] = ()  # gRPC URLs of running viewers, rerun+http://host:port/proxy
    serve: bool = False  # host a gRPC server and a web viewer in this process
    save: str = ""  # .rrd file to write
    spawn_port: int = 9876
    grpc_port: int = 9876
    web_port: int = 9090
    bind: str = "127.0.0.1"  # address the served gRPC/web viewer URLs name

    def __post_init__(self) -> None:
        for url in self.connect:
            if not url.startswith(("rerun+http://", "rerun+https://", "rerun://")):
                raise VizError(f"viewer URL {url!r} must look like "
                               "rerun+http://HOST:PORT/proxy")
        if len(set(self.connect)) != len(self.connect):
            raise VizError(f"viewer URL given twice in {self.connect}")
        for name in ("spawn_port", "grpc_port", "web_port"):
            port = getattr(self, name)
            if not 0 < port < 65536:
                raise VizError(f"{name} must be in 1..65535, got {port}")
        if self.spawn and self.serve and self.spawn_port == self.grpc_port:
            raise VizError(f"spawn_port and grpc_port are both {self.grpc_port}: the spawned "
                           "viewer and the served gRPC server need different ports")
        if self.serve and self.grpc_port == self.web_port:
            raise VizError("grpc_port and web_port must differ")
        if self.save and (problem := recording_name_problem(self.save)):
            raise VizError(f"save: {problem}")

    @property
    def empty(self) -> bool:
        return not (self.spawn or self.connect or self.serve or self.save)

    def served_grpc_url(self) -> str:
        return f"rerun+http://{self.bind}:{self.grpc_port}/proxy"

    def web_viewer_url(self) -> str:
        return (f"http://{self.bind}:{self.web_port}/?url="
                + urllib.parse.quote(self.served_grpc_url(), safe=""))


def recording_name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a recording file (None if it can)."""
    return None if name.endswith(".rrd") else f"recording file {name!r} should end in .rrd"


def recording_arg(text: str) -> Path | None:
    """A ``--record FILE.rrd`` value: None for '' (no recording); a clear error, before any
    work starts, for a name the viewer's recorder (:class:`SinkSpec`) would refuse at the
    end."""
    if not text:
        return None
    if problem := recording_name_problem(text):
        raise argparse.ArgumentTypeError(f"{problem} ('' for none)")
    return Path(text)


def open_instructions(path: str | Path) -> str:
    """How a user opens a saved recording (for the demo to print)."""
    return (f"recording written to {path}; open it with `rerun {path}` (native viewer) or "
            f"`rerun --web-viewer {path}` (in a browser)")


def demo_process(path: str | Path, *, host: str = "hub", extra: Sequence[str] = ()) -> dict:
    """The fields of a dataflow process (``relay.launch.ProcessSpec(**demo_process(p))``)
    that records the whole dataflow to ``path``; the launch's SIGTERM at the end flushes it."""
    return {"name": "viz", "run": "viz", "host": host,
            "args": ("--save", str(path), *extra)}


# ----------------------------------------------------------------------------- blueprint


def blueprint(cameras: Sequence[str]) -> Any:
    """The default layout: a grid of camera views on the left; the graph, time series and
    the text log on the right; the time panel on the capture-time timeline."""
    import rerun.blueprint as rrb

    cams = sorted(cameras, key=natural_key)
    views = [rrb.Spatial2DView(origin=cam_path(cam), name=f"camera {cam}") for cam in cams]
    if not views:
        views = [rrb.Spatial2DView(origin="cams", name="cameras")]
    side = rrb.Vertical(
        rrb.GraphView(origin=GRAPH_PATH, name="camera graph"),
        rrb.TimeSeriesView(origin="robots", name="commands (v m/s, w rad/s)"),
        rrb.Tabs(rrb.TimeSeriesView(origin="latency", name="latency (ms)"),
                 rrb.TimeSeriesView(origin="stats", name="process counters")),
        rrb.TextLogView(origin=LOG_PATH, name="status and errors"),
        row_shares=[3, 2, 2, 2],
    )
    columns = max(1, math.ceil(math.sqrt(len(views))))
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Grid(*views, grid_columns=columns, name="cameras"), side,
                       column_shares=[3, 1.4]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE_STAMP),
    )


# ------------------------------------------------------------------------------ recorder


def _viewer_executable() -> str | None:
    """The ``rerun`` viewer binary: next to this interpreter (the venv) or on PATH."""
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.is_file() else shutil.which("rerun")


class Recorder:
    """One Rerun recording stream with the sinks of a :class:`SinkSpec`.

    All methods log at a message stamp; call them from one thread (the operator's
    dispatcher), since the time cursor is per thread. ``memory=True`` (tests) keeps
    everything in memory, readable with :meth:`drain_rrd`.
    """

    def __init__(self, spec: SinkSpec, *, cameras: Sequence[str] = (),
                 recording_id: str | None = None, memory: bool = False) -> None:
        try:
            import rerun as rr
        except ImportError as exc:  # a clear message instead of a traceback
            raise VizError(f"the Rerun SDK is not installed ({exc}); "
                           "pip install rerun-sdk") from None
        self._rr = rr
        self.spec = spec
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
        self.lines: list[str] = []  # how to watch, for the operator to print
        if memory and not spec.empty:
            raise VizError("a memory recording takes no other sinks")
        self._memory = self.rec.memory_recording() if memory else None
        self._closed = False
        bp = blueprint(cameras)
        sinks = self._sinks()
        if sinks:  # replaces the stream's default buffer: nothing is kept twice
            self.rec.set_sinks(*sinks, default_blueprint=bp)
        self.rec.send_blueprint(bp, make_active=True, make_default=True)
        if spec.serve:
            try:
                rr.serve_web_viewer(web_port=spec.web_port, open_browser=False,
                                    connect_to=spec.served_grpc_url())
            except Exception as exc:  # e.g. the port is taken
                raise VizError(f"cannot serve the web viewer on port {spec.web_port}: "
                               f"{exc}") from None
            self.lines.append(f"web viewer: open {spec.web_viewer_url()}")
            self.lines.append(f"native viewer: rerun {spec.served_grpc_url()}")

    def _sinks(self) -> list[Any]:
        rr, spec = self._rr, self.spec
        sinks: list[Any] = []
        if spec.save:
            parent = Path(spec.save).resolve().parent
            if not parent.is_dir():
                raise VizError(f"save: directory {parent} does not exist")
            sinks.append(rr.FileSink(spec.save))
            self.lines.append(open_instructions(spec.save))
        if spec.spawn:
            exe = _viewer_executable()
            if exe is None:
                raise VizError("spawn: no `rerun` viewer executable found (pip install "
                               "rerun-sdk puts one next to python)")
            rr.spawn(port=spec.spawn_port, connect=False, executable_path=exe)
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{spec.spawn_port}/proxy"))
            self.lines.append(f"spawned the Rerun viewer on port {spec.spawn_port}")
        for url in spec.connect:
            sinks.append(rr.GrpcSink(url))
            self.lines.append(f"streaming to the viewer at {url}")
        if spec.serve:
            try:
                sinks.append(rr.GrpcServerSink(port=spec.grpc_port))
            except Exception as exc:
                raise VizError(f"cannot serve gRPC on port {spec.grpc_port}: {exc}") from None
        return sinks

    # --- time ------------------------------------------------------------------------------
    def at(self, stamp_ns: int, seq: int | None = None) -> None:
        """Move the time cursor to a message's stamp (and frame seq, else none)."""
        self.rec.reset_time()
        self.rec.set_time(TIMELINE_STAMP, timestamp=np.datetime64(int(stamp_ns), "ns"))
        if seq is not None:
            self.rec.set_time(TIMELINE_SEQ, sequence=int(seq))

    def log(self, path: str, *items: Any, static: bool = False) -> None:
        self.rec.log(path, *items, static=static)

    def send_blueprint(self, cameras: Sequence[str]) -> None:
        self.rec.send_blueprint(blueprint(cameras), make_active=True, make_default=True)

    # --- cameras ---------------------------------------------------------------------------
    def frame(self, cam: str, stamp_ns: int, seq: int, jpeg: bytes) -> None:
        rr = self._rr
        self.at(stamp_ns, seq)
        # Opaque: the viewer makes every image but one half transparent by default, and
        # the overlays above are images too.
        self.log(cam_path(cam, "image"), rr.EncodedImage(
            contents=jpeg, media_type="image/jpeg", opacity=1.0, draw_order=_ORDER_IMAGE))

    def detection(self, cam: str, stamp_ns: int, seq: int,
                  bbox: tuple[float, float, float, float] | None,
                  center: tuple[float, float] | None, heading: float | None, score: float,
                  track: Sequence[tuple[float, float]]) -> None:
        rr = self._rr
        self.at(stamp_ns, seq)
        robot = cam_path(cam, "robot")
        if bbox is None or center is None:
            self._clear_flat(robot, ("box", "centre", "heading"))
            return
        colour = camera_colour(cam)
        self.log(f"{robot}/box", rr.Boxes2D(
            array=[bbox], array_format=rr.Box2DFormat.XYXY, colors=[colour],
            labels=[f"robot {score:.2f}"], draw_order=_ORDER_ROBOT))
        self.log(f"{robot}/centre", rr.Points2D([center], radii=[4.0], colors=[colour],
                                                draw_order=_ORDER_ROBOT))
        if heading is None:
            self.log(f"{robot}/heading", rr.Clear(recursive=False))
        else:
            x0, y0, x1, y1 = bbox
            length = max(20.0, 0.6 * math.hypot(x1 - x0, y1 - y0))
            self.log(f"{robot}/heading", rr.Arrows2D(
                origins=[center], vectors=[heading_vector(heading, length)],
                colors=[CONTROL_COLOUR], radii=[2.0], draw_order=_ORDER_ROBOT))
        if len(track) >= 2:
            self.log(cam_path(cam, "track"), rr.LineStrips2D(
                [np.asarray(track, dtype=np.float32)], colors=[colour], radii=[1.5],
                draw_order=_ORDER_TRACK))

    def camera(self, cam: str) -> None:
        """Static per-camera set-up: the overlay classes' colours."""
        rr = self._rr
        self.log(cam_path(cam), rr.AnnotationContext([
            rr.AnnotationInfo(id=i, label=label, color=colour)
            for i, label, colour in overlay_classes()]), static=True)

    def drivable(self, cam: str, mask: np.ndarray) -> None:
        """The drivable mask as a segmentation overlay (static: it is not timed)."""
        classes = np.where(np.asarray(mask) > 0, DRIVABLE_CLASS, 0).astype(np.uint8)
        self.log(cam_path(cam, "drivable"), self._rr.SegmentationImage(
            classes, opacity=0.3, draw_order=_ORDER_MASK), static=True)

    def field(self, cam: str, stamp_ns: int, classes: np.ndarray, origins: np.ndarray,
              vectors: np.ndarray) -> None:
        rr = self._rr
        self.at(stamp_ns)
        self.log(cam_path(cam, "field"), rr.SegmentationImage(
            classes, opacity=0.45, draw_order=_ORDER_FIELD))
        self.log(cam_path(cam, "field", "arrows"), rr.Arrows2D(
            origins=origins, vectors=vectors, colors=[(255, 255, 255, 220)], radii=[0.8],
            draw_order=_ORDER_ARROWS))

    def target(self, cam: str, stamp_ns: int, uv: tuple[float, float], label: str) -> None:
        rr = self._rr
        self.at(stamp_ns)
        self.log(cam_path(cam, "target"), rr.Points2D(
            [uv], radii=[7.0], colors=[CONTROL_COLOUR], labels=[label], show_labels=True,
            draw_order=_ORDER_MARKS))

    def _clear_flat(self, path: str, children: Sequence[str]) -> None:
        # Flat clears on the entity and each child this module logs under it: recursive
        # clears are deprecated from rerun-sdk 0.46.
        for entity in (path, *(f"{path}/{child}" for child in children)):
            self.log(entity, self._rr.Clear(recursive=False))

    def clear_target(self, cam: str, stamp_ns: int) -> None:
        self.at(stamp_ns)
        self._clear_flat(cam_path(cam, "target"), ())

    def clear_field(self, cam: str, stamp_ns: int) -> None:
        self.at(stamp_ns)
        self._clear_flat(cam_path(cam, "field"), ("arrows",))

    def handovers(self, cam: str, stamp_ns: int, points: Sequence[tuple[float, float]],
                  labels: Sequence[str], colours: Sequence[RGBA]) -> None:
        rr = self._rr
        self.at(stamp_ns)
        if not points:
            self.log(cam_path(cam, "handover"), rr.Clear(recursive=False))
            return
        self.log(cam_path(cam, "handover"), rr.Points2D(
            points, radii=[6.0], colors=colours, labels=labels, show_labels=True,
            draw_order=_ORDER_MARKS))

    def codetections(self, cam: str, stamp_ns: int, points: Sequence[tuple[float, float]],
                     colours: Sequence[RGBA]) -> None:
        self.at(stamp_ns)
        self.log(cam_path(cam, "codetect"), self._rr.Points2D(
            points, radii=[2.5], colors=colours, draw_order=_ORDER_MARKS))

    # --- graph, series, text ---------------------------------------------------------------
    def graph(self, stamp_ns: int, drawing: GraphDrawing) -> None:
        rr = self._rr
        self.at(stamp_ns)
        self.log(GRAPH_PATH,
                 rr.GraphNodes(list(drawing.node_ids), labels=list(drawing.labels),
                               colors=list(drawing.colors), radii=list(drawing.radii),
                               positions=list(drawing.positions) or None, show_labels=True),
                 rr.GraphEdges(list(drawing.edges), graph_type="directed"))

    def series_style(self, path: str, name: str, colour: RGBA | None = None) -> None:
        rr = self._rr
        self.log(path, rr.SeriesLines(names=[name], colors=[colour] if colour else None),
                 static=True)

    def scalar(self, path: str, stamp_ns: int, value: float) -> None:
        self.at(stamp_ns)
        self.log(path, self._rr.Scalars([value]))

    def text(self, stamp_ns: int, text: str, level: str = "INFO") -> None:
        self.at(stamp_ns)
        self.log(LOG_PATH, self._rr.TextLog(text, level=level))

    # --- end -------------------------------------------------------------------------------
    def drain_rrd(self) -> bytes:
        """Everything logged so far as .rrd bytes (``memory=True`` only)."""
        if self._memory is None:
            raise VizError("drain_rrd needs a Recorder made with memory=True")
        self.rec.flush()
        return self._memory.drain_as_bytes()

    def close(self) -> None:
        """Flush every sink (the .rrd file gets its footer) and disconnect."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush(timeout_sec=10.0)
        if self._memory is None:
            self.rec.disconnect()
