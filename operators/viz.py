"""Live visualisation: ``relay run viz [--save F.rrd] [--spawn] [--serve] [--rerun-connect URL]``.

Subscribes to the whole dataflow and draws it in Rerun (the drawing lives in
:mod:`relay.viz`; this operator decides what to draw and keeps the state for it):

* per camera: the frame (its JPEG, logged as is, at most ``image_hz`` per camera), the
  detection's box, centre and heading arrow, the robot's recent track, the drivable mask
  (``--mask-dir DIR/<cam>.png``, else the ``cam/<cam>/info`` queryable's CameraInfo), the
  navigation field towards the current goal or plan target of that camera (colours and
  descent arrows, rebuilt only when the target or the mask changes), the handover points
  of the camera graph labelled with the camera they lead to, and recent co-detections;
* the camera graph (queried from ``graph`` at start, then each ``graph/update``) with the
  cameras of the current plan and the camera in control highlighted;
* commands (v, w) and latencies as time series; status changes and errors as a text log;
  the counters of every process (their ``stats`` queryables) as time series.

Every entry is logged at its message's capture stamp (``capture_time``) and, for frames
and detections, its ``frame_seq``: the recording replays in message time. Queries run on a
worker thread, so a slow or missing queryable never holds the dispatcher. The recording
is flushed and closed on stop (SIGINT/SIGTERM), so a saved file is complete.

Sinks combine freely; at least one is needed. ``--rerun-connect`` is the viewer's gRPC
URL (``--connect`` is the Zenoh endpoint, as for every process).
"""

from __future__ import annotations

import collections
import json
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relay import messages, runtime
from relay import viz as draw
from relay.config import merge_repeated_flag, setting
from relay.drivable import DrivableError, decode_mask_png, load_mask, sidecar_path
from relay.field import FieldError, make_field
from relay.keys import check_name
from relay.messages import (
    CameraGraph,
    CameraInfo,
    CmdVel,
    CoDetection,
    Detection,
    Frame,
    Goal,
    GraphUpdate,
    Plan,
    Status,
)

FIELD_KINDS = ("geodesic", "potential")
ENGAGED = ("driving", "handover")
_DETECTION_MEMORY = 512  # (cam, stamp) arrival times kept for the command latency


@dataclass(frozen=True)
class VizSettings:
    save: str = setting("", "write the recording to this .rrd file")
    spawn: bool = setting(False, "start a local Rerun viewer and stream to it")
    rerun_connect: tuple[str, ...] = setting(
        (), "stream to running Rerun viewers at these gRPC URLs "
            "(rerun+http://HOST:9876/proxy)")
    serve: bool = setting(False, "host a gRPC server and a web viewer here; prints the URL")
    grpc_port: int = setting(9876, "--serve: gRPC port")
    web_port: int = setting(9090, "--serve: web viewer HTTP port")
    spawn_port: int = setting(9876, "--spawn: port of the spawned viewer")
    bind: str = setting("127.0.0.1", "--serve: host name the printed URLs use")
    cam: tuple[str, ...] = setting((), "cameras to show (default: every camera on the bus)")
    robot: str = setting("*", "robot whose goals, plans, commands and status it shows")
    mask_dir: str = setting("", "directory of <cam>.png drivable masks (default: ask the "
                                "cameras' info queryables)")
    field: str = setting("geodesic", "field drawn towards targets: geodesic or potential")
    image_hz: float = setting(10.0, "most frames logged per camera per second of wall "
                                    "time (Hz); 0 = every frame handled")
    arrow_step_px: float = setting(32.0, "spacing of the field's arrow grid (px)")
    track_length: int = setting(300, "detected centres kept per camera for the track")
    codetect_points: int = setting(200, "co-detections kept per camera")
    stats_period_s: float = setting(2.0, "poll every process's counters this often (s); "
                                         "0 = never")
    query_timeout_s: float = setting(1.0, "timeout of graph, info and stats queries (s)")
    info_retry_s: float = setting(10.0, "ask again for masks still missing this often (s)")

    def __post_init__(self) -> None:
        for cam in self.cam:
            check_name(cam, "camera id")
        if self.robot != "*":
            check_name(self.robot, "robot id")
        if self.field not in FIELD_KINDS:
            raise ValueError(f"field must be one of {', '.join(FIELD_KINDS)}, "
                             f"got {self.field!r}")
        for name, low in (("image_hz", 0.0), ("stats_period_s", 0.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= low):
                raise ValueError(f"{name} must be finite and >= {low:g}, got {value}")
        for name in ("arrow_step_px", "query_timeout_s", "info_retry_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        if self.arrow_step_px < 4:
            raise ValueError(f"arrow_step_px must be >= 4 px, got {self.arrow_step_px}")
        for name in ("track_length", "codetect_points"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)}")
        self.sinks()  # validates the sink combination

    def sinks(self) -> draw.SinkSpec:
        try:
            return draw.SinkSpec(
                spawn=self.spawn, connect=self.rerun_connect, serve=self.serve, save=self.save,
                spawn_port=self.spawn_port, grpc_port=self.grpc_port, web_port=self.web_port,
                bind=self.bind)
        except draw.VizError as exc:
            raise ValueError(str(exc)) from None


@dataclass
class Camera:
    cam: str
    size: tuple[int, int] | None = None  # (width, height) px of its frames
    mask: np.ndarray | None = None
    mask_source: str = ""
    mask_from_file: bool = False  # --mask-dir masks win over what the camera serves
    mask_png: bytes = b""  # the CameraInfo mask last taken
    last_image_wall: float = -math.inf
    track: collections.deque = field(default_factory=collections.deque)
    codetect: collections.deque = field(default_factory=collections.deque)
    target: tuple[float, float] | None = None
    target_label: str = ""
    drawn_field: tuple | None = None  # (target, mask identity) the logged field shows
    size_warned: bool = False
    robot_shown: bool = False  # the last detection drawn was a seen one


class QueryWorker:
    """Runs queries off the dispatcher thread; results are collected by :meth:`done`."""

    def __init__(self, ctx: runtime.Context, timeout_s: float) -> None:
        self.ctx = ctx
        self.timeout_s = timeout_s
        self.jobs: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._run, name="viz-queries", daemon=True)
        self.thread.start()

    def submit(self, kind: str, selector: str, message_type: type | None = None) -> None:
        self.jobs.put((kind, selector, message_type))

    def _run(self) -> None:
        while (job := self.jobs.get()) is not None:
            kind, selector, message_type = job
            try:
                replies: Any = self.ctx.query(selector, message_type, self.timeout_s)
            except Exception as exc:  # a closed session at shutdown, an unreachable router
                replies = exc
            self.results.put((kind, selector, replies))

    def done(self) -> list[tuple[str, str, Any]]:
        out = []
        while True:
            try:
                out.append(self.results.get_nowait())
            except queue.Empty:
                return out

    def stop(self) -> None:
        self.jobs.put(None)
        self.thread.join(self.timeout_s + 1.0)


class Viz:
    role = "viz"

    def __init__(self, settings: VizSettings, recorder: draw.Recorder | None = None,
                 wall_clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.recorder = recorder
        self.wall_clock = wall_clock
        self.cams: dict[str, Camera] = {}
        self.graph: CameraGraph | None = None
        self.plan_cams: tuple[str, ...] = ()
        self.control = ""
        self.now_ns = 0  # newest message stamp: the time of entries that carry none
        self.detection_arrivals: collections.OrderedDict = collections.OrderedDict()
        self.states: dict[str, str] = {}  # robot -> latest Status state
        self.styled: set[str] = set()  # robots whose command series are named
        self.process_totals: dict[str, tuple[float, dict[str, int]]] = {}
        self.own_errors = 0
        self.shown_cams: tuple[str, ...] = ()
        self.worker: QueryWorker | None = None
        self.next_info_query = 0.0
        self.images_logged = 0
        self.images_skipped = 0

    # --- wiring ---------------------------------------------------------------------------
    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        s, k = self.settings, ctx.keys
        if self.recorder is None:
            self.recorder = draw.Recorder(s.sinks(), cameras=s.cam)
        self.shown_cams = tuple(s.cam)
        for cam in s.cam or ("*",):
            ctx.subscribe(k.frame(cam), Frame, self.on_frame)
            ctx.subscribe(k.detection(cam), Detection, self.on_detection)
        ctx.subscribe(k.codetect(), CoDetection, self.on_codetect)
        ctx.subscribe(k.graph_update(), GraphUpdate, self.on_graph_update)
        ctx.subscribe(k.goal(s.robot), Goal, self.on_goal)
        ctx.subscribe(k.plan(s.robot), Plan, self.on_plan)
        ctx.subscribe(k.cmd_vel(s.robot), CmdVel, self.on_cmd_vel)
        ctx.subscribe(k.status(s.robot), Status, self.on_status)
        ctx.every(0.1, self.housekeeping)
        if s.stats_period_s > 0:
            ctx.every(s.stats_period_s, self.poll_stats)
        for cam in s.cam:
            self._camera(cam)

    def on_start(self) -> None:
        assert self.recorder is not None
        for line in self.recorder.lines:
            print(f"relay run viz: {line}", flush=True)
        self.worker = QueryWorker(self.ctx, self.settings.query_timeout_s)
        self.worker.submit("graph", self.ctx.keys.graph())
        self._ask_for_masks()

    def on_stop(self) -> None:
        if self.worker is not None:
            self.worker.stop()
        assert self.recorder is not None
        self.recorder.text(self.now_ns, f"viz stopping: {self.images_logged} frames logged, "
                                        f"{self.images_skipped} skipped by the rate limit")
        self.recorder.close()
        self.ctx.log.info("recording closed (%d frames logged, %d skipped by the rate limit)",
                          self.images_logged, self.images_skipped)

    # --- cameras --------------------------------------------------------------------------
    def _camera(self, cam: str) -> Camera:
        state = self.cams.get(cam)
        if state is None:
            s = self.settings
            state = Camera(cam, track=collections.deque(maxlen=s.track_length),
                           codetect=collections.deque(maxlen=s.codetect_points))
            self.cams[cam] = state
            assert self.recorder is not None
            self.recorder.camera(cam)
            if s.mask_dir:
                self._load_mask_file(state)
            if state.mask is None and self.worker is not None:
                self.worker.submit("info", self.ctx.keys.info(cam), CameraInfo)
        return state

    def _load_mask_file(self, state: Camera) -> None:
        path = Path(self.settings.mask_dir) / f"{state.cam}.png"
        if not path.is_file():
            return
        try:
            mask, _meta = load_mask(path)
        except DrivableError as exc:
            if sidecar_path(path).exists():
                self._warn(f"camera {state.cam}: {exc}")
                return
            try:  # a bare PNG (no sidecar) is still a mask; only its size goes unchecked
                mask = decode_mask_png(path.read_bytes())
            except (DrivableError, OSError) as exc2:
                self._warn(f"camera {state.cam}: {exc2}")
                return
        self._set_mask(state, mask, str(path))
        state.mask_from_file = True

    def _set_mask(self, state: Camera, mask: np.ndarray, source: str) -> None:
        assert self.recorder is not None
        state.mask, state.mask_source = mask, source
        self.recorder.drivable(state.cam, mask)
        self.ctx.log.info("camera %s: drivable mask %dx%d from %s", state.cam, mask.shape[1],
                          mask.shape[0], source)
        self._check_size(state)
        self._draw_field(state, self.now_ns)

    def _check_size(self, state: Camera) -> None:
        if state.mask is None or state.size is None or state.size_warned:
            return
        h, w = state.mask.shape
        if (w, h) != state.size:
            state.size_warned = True
            self._warn(f"camera {state.cam}: drivable mask is {w}x{h} but its frames are "
                       f"{state.size[0]}x{state.size[1]}; the overlay and field do not line up")

    def _ask_for_masks(self) -> None:
        if self.worker is None:
            return
        self.next_info_query = self.wall_clock() + self.settings.info_retry_s
        if not self.cams or any(state.mask is None for state in self.cams.values()):
            # One query for every camera: replies for cameras not shown are ignored.
            self.worker.submit("info", self.ctx.keys.info(), CameraInfo)

    def _shown(self, cam: str) -> bool:
        return not self.settings.cam or cam in self.settings.cam

    # --- inputs ---------------------------------------------------------------------------
    def _advance(self, stamp_ns: int) -> None:
        self.now_ns = max(self.now_ns, stamp_ns)

    def on_frame(self, key: str, frame: Frame) -> None:
        assert self.recorder is not None
        state = self._camera(frame.cam)
        self._advance(frame.stamp_ns)
        if state.size != (frame.width, frame.height):
            state.size = (frame.width, frame.height)
            self._check_size(state)
        hz = self.settings.image_hz
        now = self.wall_clock()
        if hz > 0 and now - state.last_image_wall < 1.0 / hz:
            self.images_skipped += 1
            return
        state.last_image_wall = now
        self.images_logged += 1
        self.recorder.frame(frame.cam, frame.stamp_ns, frame.seq, frame.jpeg)

    def on_detection(self, key: str, det: Detection) -> None:
        assert self.recorder is not None
        state = self._camera(det.cam)
        self._advance(det.stamp_ns)
        self.detection_arrivals[(det.cam, det.stamp_ns)] = time.time_ns()
        while len(self.detection_arrivals) > _DETECTION_MEMORY:
            self.detection_arrivals.popitem(last=False)
        latency = draw.wall_latency_ms(det.stamp_ns, time.time_ns())
        if latency is not None:
            self.recorder.scalar(draw.latency_path(det.cam, "detection_ms"), det.stamp_ns,
                                 latency)
        seen = det.seen and det.bbox is not None and det.center is not None
        if seen:
            state.track.append(det.center)
        else:
            if not state.robot_shown:
                return  # nothing drawn to clear: most cameras see no robot most of the time
            state.track.append(None)  # the robot left: the next sighting starts a new strip
        state.robot_shown = seen
        strip = _last_strip(state.track)
        self.recorder.detection(det.cam, det.stamp_ns, det.seq, det.bbox if seen else None,
                                det.center if seen else None, det.heading, det.score, strip)

    def on_codetect(self, key: str, co: CoDetection) -> None:
        assert self.recorder is not None
        self._advance(co.stamp_ns)
        for cam, pixel, other in ((co.cam_a, co.pixel_a, co.cam_b),
                                  (co.cam_b, co.pixel_b, co.cam_a)):
            if not self._shown(cam):
                continue
            state = self._camera(cam)
            state.codetect.append((pixel, draw.camera_colour(other)))
            self.recorder.codetections(cam, co.stamp_ns, [p for p, _ in state.codetect],
                                       [c for _, c in state.codetect])

    def on_graph_update(self, key: str, update: GraphUpdate) -> None:
        self._take_graph(update.graph, update.reason)

    def on_goal(self, key: str, goal: Goal) -> None:
        self._advance(goal.stamp_ns)
        assert self.recorder is not None
        if not goal.cam:  # the planner stopping every controller: no target to draw
            self.plan_cams = ()
            self._retarget({}, goal.stamp_ns)
            self.recorder.text(goal.stamp_ns, f"{goal.robot}: stop ({goal.goal_id})")
            return
        self.plan_cams = (goal.cam,)
        self._retarget({goal.cam: ((goal.u, goal.v), f"goal {goal.goal_id}".strip())},
                       goal.stamp_ns)
        assert self.recorder is not None
        name = f"goal {goal.goal_id}" if goal.goal_id else "goal"
        self.recorder.text(goal.stamp_ns, f"{goal.robot}: {name} ({goal.u:.0f}, {goal.v:.0f}) "
                                          f"in camera {goal.cam}")

    def on_plan(self, key: str, plan: Plan) -> None:
        self._advance(plan.stamp_ns)
        self.plan_cams = plan.cameras
        targets: dict[str, tuple[tuple[float, float], str]] = {}
        for i, step in enumerate(plan.steps):
            if step.cam not in targets:  # a camera visited twice shows its first step
                nxt = f" -> {step.next_cam}" if step.next_cam else " (goal)"
                targets[step.cam] = ((step.u, step.v), f"step {i + 1}{nxt}")
        self._retarget(targets, plan.stamp_ns)
        assert self.recorder is not None
        self.recorder.text(plan.stamp_ns, f"{plan.robot}: plan {plan.goal_id} through "
                                          f"{' -> '.join(plan.cameras)} (cost {plan.cost:g})")

    def on_cmd_vel(self, key: str, cmd: CmdVel) -> None:
        assert self.recorder is not None
        self._advance(cmd.stamp_ns)
        rec = self.recorder
        v_path = draw.robot_path(cmd.robot, "cmd", "v")
        w_path = draw.robot_path(cmd.robot, "cmd", "w")
        if cmd.robot not in self.styled:
            self.styled.add(cmd.robot)
            rec.series_style(v_path, f"{cmd.robot} v (m/s)")
            rec.series_style(w_path, f"{cmd.robot} w (rad/s)")
        rec.scalar(v_path, cmd.stamp_ns, cmd.v)
        rec.scalar(w_path, cmd.stamp_ns, cmd.w)
        # Commands are stamped with the detection they answer: time from its arrival here.
        arrived = self.detection_arrivals.get((cmd.cam, cmd.stamp_ns))
        if arrived is not None:
            rec.scalar(draw.latency_path(cmd.robot, "command_ms"), cmd.stamp_ns,
                       (time.time_ns() - arrived) / 1e6)
        if cmd.cam and cmd.cam != self.control and self.states.get(cmd.robot) in ENGAGED:
            self.control = cmd.cam
            self._draw_graph(cmd.stamp_ns)

    def on_status(self, key: str, status: Status) -> None:
        assert self.recorder is not None
        self._advance(status.stamp_ns)
        self.states[status.robot] = status.state
        where = f" in camera {status.cam}" if status.cam else ""
        step = f", step {status.step + 1}/{status.steps}" if status.steps else ""
        detail = f": {status.detail}" if status.detail else ""
        self.recorder.text(status.stamp_ns,
                           f"{status.robot}: {status.state}{where}{step}{detail}",
                           draw.status_level(status.state))
        control = status.cam if status.state in ENGAGED else ""
        if control != self.control:
            self.control = control
            self._draw_graph(status.stamp_ns)

    # --- targets and fields ---------------------------------------------------------------
    def _retarget(self, targets: dict[str, tuple[tuple[float, float], str]],
                  stamp_ns: int) -> None:
        assert self.recorder is not None
        for state in self.cams.values():
            if state.target is not None and state.cam not in targets:
                state.target, state.drawn_field = None, None
                self.recorder.clear_target(state.cam, stamp_ns)
                self.recorder.clear_field(state.cam, stamp_ns)
        for cam, (uv, label) in targets.items():
            if not self._shown(cam):
                continue
            state = self._camera(cam)
            state.target, state.target_label = uv, label
            self.recorder.target(cam, stamp_ns, uv, label)
            self._draw_field(state, stamp_ns)
        self._draw_graph(stamp_ns)

    def _draw_field(self, state: Camera, stamp_ns: int) -> None:
        """Log the field towards the camera's target, unless the logged one already shows
        this target on this mask (building a field costs tens of ms)."""
        assert self.recorder is not None
        if state.target is None or state.mask is None:
            return
        drawn = (state.target, id(state.mask))
        if state.drawn_field == drawn:
            return
        state.drawn_field = drawn
        try:
            fld = make_field(self.settings.field, state.mask, state.target)
        except FieldError as exc:
            self._warn(f"camera {state.cam}: no field to draw for target "
                       f"({state.target[0]:.0f}, {state.target[1]:.0f}): {exc}", stamp_ns)
            self.recorder.clear_field(state.cam, stamp_ns)
            return
        origins, vectors = draw.arrow_grid(fld, self.settings.arrow_step_px)
        self.recorder.field(state.cam, stamp_ns, draw.field_classes(fld.values, fld.free),
                            origins, vectors)

    # --- graph ----------------------------------------------------------------------------
    def _take_graph(self, graph: CameraGraph, reason: str) -> None:
        assert self.recorder is not None
        if self.graph is not None and graph.revision < self.graph.revision:
            return  # an older answer than an update already taken
        previous = self.graph
        self.graph = graph
        stamp = graph.stamp_ns or self.now_ns
        self._advance(graph.stamp_ns)
        for cam in graph.nodes:
            if self._shown(cam):
                self._camera(cam)
        self.recorder.text(stamp, f"graph revision {graph.revision}: {len(graph.nodes)} "
                                  f"cameras, {len(graph.edges)} handover edges"
                                  + (f" ({reason})" if reason else ""))
        self._draw_graph(stamp)
        touched = {e.src for e in graph.edges} | {e.dst for e in graph.edges}
        if previous is not None:
            touched |= {e.src for e in previous.edges} | {e.dst for e in previous.edges}
        for cam in sorted(touched, key=draw.natural_key):
            if not self._shown(cam):
                continue
            points, labels, others = draw.handover_marks(graph, cam)
            colours = [draw.camera_colour(other) for other in others]
            self.recorder.handovers(cam, stamp, points, labels, colours)

    def _draw_graph(self, stamp_ns: int) -> None:
        assert self.recorder is not None
        cams = [c for c in self.cams if self._shown(c)]
        self.recorder.graph(stamp_ns, draw.graph_drawing(self.graph, cams, self.plan_cams,
                                                         self.control))

    # --- timers: query results, blueprint, counters ---------------------------------------
    def housekeeping(self) -> None:
        assert self.recorder is not None
        if self.worker is not None:
            for kind, selector, replies in self.worker.done():
                if isinstance(replies, Exception):
                    self.ctx.log.debug("query %s failed: %s", selector, replies)
                    continue
                handler = {"graph": self._graph_replies, "info": self._info_replies,
                           "stats": self._stats_replies}[kind]
                handler(replies)
            if self.wall_clock() >= self.next_info_query:
                self._ask_for_masks()
        shown = tuple(sorted((c for c in self.cams if self._shown(c)), key=draw.natural_key))
        if shown != self.shown_cams:  # a camera joined: lay out a view for it
            self.shown_cams = shown
            self.recorder.send_blueprint(shown)
            self._draw_graph(self.now_ns)
        errors = self.ctx.stats.total("decode_errors") + self.ctx.stats.total("handler_errors")
        if errors > self.own_errors:
            last = [f"{key}: {s['last_error']}" for key, s in self.ctx.stats.as_dict().items()
                    if s["last_error"]]
            self.recorder.text(self.now_ns, f"viz: {errors - self.own_errors} new errors"
                               + (f"; last {last[-1]}" if last else ""), "ERROR")
            self.own_errors = errors

    def poll_stats(self) -> None:
        if self.worker is not None:
            self.worker.submit("stats", self.ctx.keys.stats())

    def _graph_replies(self, replies: list[tuple[str, bytes]]) -> None:
        for key, payload in replies:
            try:
                graph = CameraGraph.from_json(payload)
            except messages.DecodeError as exc:
                try:  # a graph service may answer in the message codec instead of JSON
                    graph = messages.decode(payload, CameraGraph)
                except messages.DecodeError:
                    self._warn(f"graph reply on {key} unreadable: {exc}")
                    continue
            self._take_graph(graph, "queried at start")

    def _info_replies(self, replies: list[tuple[str, CameraInfo]]) -> None:
        for key, info in replies:
            if not info.drivable_png or not self._shown(info.cam):
                continue
            state = self._camera(info.cam)
            if state.mask_from_file or info.drivable_png == state.mask_png:
                continue  # --mask-dir wins; an unchanged mask is not drawn again
            state.mask_png = info.drivable_png
            try:
                mask = decode_mask_png(info.drivable_png)
            except DrivableError as exc:
                self._warn(f"camera {info.cam}: mask from {key} unreadable: {exc}")
                continue
            self._set_mask(state, mask, key)

    def _stats_replies(self, replies: list[tuple[str, bytes]]) -> None:
        assert self.recorder is not None
        now = self.wall_clock()
        for key, payload in replies:
            try:
                body = json.loads(payload)
                role, ident, per_key = body["role"], body["id"], body["keys"]
                totals = {name: sum(int(entry.get(name, 0)) for entry in per_key.values())
                          for name in ("handled", "stale_dropped", "decode_errors",
                                       "handler_errors")}
                errors_text = [entry["last_error"] for entry in per_key.values()
                               if entry.get("last_error")]
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                self._warn(f"stats reply on {key} unreadable: {exc}")
                continue
            name = f"{role}/{ident}"
            before = self.process_totals.get(name)
            self.process_totals[name] = (now, totals)
            errors = totals["decode_errors"] + totals["handler_errors"]
            self.recorder.scalar(draw.stats_path(role, ident, "stale_dropped"), self.now_ns,
                                 totals["stale_dropped"])
            self.recorder.scalar(draw.stats_path(role, ident, "errors"), self.now_ns, errors)
            if before is None:
                continue
            then, old = before
            if now > then:
                self.recorder.scalar(draw.stats_path(role, ident, "handled_per_s"),
                                     self.now_ns, (totals["handled"] - old["handled"])
                                     / (now - then))
            new_errors = errors - old["decode_errors"] - old["handler_errors"]
            if new_errors > 0 and ident != self.ctx.ident:  # own errors: see housekeeping
                last = f"; last: {errors_text[-1]}" if errors_text else ""
                self.recorder.text(self.now_ns, f"{name}: {new_errors} new errors{last}",
                                   "WARN")

    def _warn(self, text: str, stamp_ns: int | None = None) -> None:
        self.ctx.log.warning("%s", text)
        assert self.recorder is not None
        self.recorder.text(self.now_ns if stamp_ns is None else stamp_ns, text, "WARN")


def _last_strip(track: collections.deque) -> list[tuple[float, float]]:
    """The centres since the robot last came into view (the track is broken by None)."""
    strip: list[tuple[float, float]] = []
    for point in reversed(track):
        if point is None:
            if strip:
                break
            continue
        strip.append(point)
    strip.reverse()
    return strip




def main(argv: list[str] | None = None) -> int:
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    for flag in ("--cam", "--rerun-connect"):
        args = merge_repeated_flag(args, flag)

    def factory(cfg: VizSettings) -> Viz:
        spec = cfg.sinks()
        if spec.empty:
            raise ValueError("give at least one sink: --save FILE.rrd, --spawn, --serve or "
                             "--rerun-connect URL")
        try:
            return Viz(cfg, draw.Recorder(spec, cameras=cfg.cam))
        except draw.VizError as exc:
            raise ValueError(str(exc)) from None

    return runtime.main(factory, args, role="viz", settings=VizSettings, description=__doc__)
