"""High-level planner: a traversal goal -> camera route (A*) -> the relay between controllers.

``relay run planner --robot tb2 [--cost handovers|time] [--times-file FILE]``

Inputs:

* :class:`~relay.messages.Goal` on ``robot/<rid>/traverse`` -- a traversal: drive the robot
  until its detected centre is at pixel (u, v) of camera ``cam``, from wherever it is now.
  (The controllers take ``robot/<rid>/goal``: one target in one camera.)
* :class:`~relay.messages.Detection` of every camera: where the robot is seen now.
* :class:`~relay.messages.Status` on ``robot/<rid>/status``: the controllers' reports on the
  steps the planner gave them (matched by goal id), and ``failed`` / ``collision...`` from
  the robot.
* The camera graph: asked for on ``graph`` (retried every ``graph_retry_s`` until the graph
  service answers), then followed on ``graph/update``. Cameras the graph marks unavailable,
  or that left it, are not used.

Outputs (see :class:`relay.planner.Relay` for the rules):

* the :class:`~relay.messages.Plan` on ``robot/<rid>/plan`` (camera sequence, handover point
  per camera, final target), again after every re-plan;
* one :class:`~relay.messages.Goal` per plan step on ``robot/<rid>/goal``: the camera in
  control drives to its handover point (the last one to the target). Every controller drops
  its target when any goal arrives, so a new step's goal takes control away from the
  previous camera: one camera's controller is commanded at a time. A goal for no camera
  (``cam=""``) stops them all, with a zero ``cmd_vel`` of the planner's own beside it;
* the traversal :class:`~relay.messages.Status` on ``robot/<rid>/status`` (goal id = the
  traversal's): ``planning``, ``driving`` / ``handover`` with the camera in control, the
  plan step and the handovers done, then ``succeeded`` or ``failed`` whose detail starts
  with the reason (``collision``, ``lost``, ``timeout``, ``no path``), or ``aborted`` when a
  new goal replaces it.

Learned traversal times (the tie-break, and the cost of ``--cost time``) are kept in
``--times-file`` (JSON, written atomically after every traversal) when it is given.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from relay import runtime
from relay.config import setting
from relay.graph_client import GraphClient
from relay.keys import check_name
from relay.messages import (
    CameraGraph,
    CmdVel,
    Detection,
    Goal,
    GraphUpdate,
    Plan,
    Status,
)
from relay.planner import MODES, PlannerError, Relay, RelaySettings, TraversalTimes

log = logging.getLogger("relay.planner")
_RELAY = RelaySettings()


@dataclass(frozen=True)
class PlannerOperatorSettings:
    robot: str = setting("tb2", "robot id whose traversal goals it serves")
    cost: str = setting(_RELAY.mode, "route cost: handovers (the paper's; ties broken by "
                                     "learned time) or time (learned time first)")
    handover_radius_px: float = setting(
        _RELAY.handover_radius_px, "hand over within this distance of the handover point (px)")
    early_handover_px: float = setting(
        _RELAY.early_handover_px, "hand over already within this distance (px) when the next "
                                  "camera sees the robot ahead of the handover point (0 = off)")
    early_in_overlap: bool = setting(
        _RELAY.early_in_overlap, "within --early-handover-px, hand over as soon as the next "
        "camera sees the whole robot in the edge's overlap, ahead of the point or not")
    aim_through_overlap: bool = setting(
        _RELAY.aim_through_overlap, "drive on through the overlap towards the next target "
                                    "(the edge's homography) and hand over once the next "
                                    "camera sees the whole robot ahead of the handover point")
    handover_exits: bool = setting(
        _RELAY.handover_exits, "give a handover step's controller the edge's co-detections "
                               "as exits: it drives to the one where the whole way, on "
                               "through the next camera's field, is cheapest")
    max_exits: int = setting(_RELAY.max_exits, "at most this many exits per handover step")
    overlap_px: float = setting(
        _RELAY.overlap_px, "that early handover only within this distance (px) of one of the "
                           "edge's co-detections: in the overlap it was learned from")
    target_by_point_px: float = setting(
        _RELAY.target_by_point_px, "onto the last step with the target this close to the "
                                   "handover point (px), hand over as soon as the last "
                                   "camera sees the whole robot in the overlap (0 = off)")
    heading_map_px: float = setting(
        _RELAY.heading_map_px, "at a handover, pass the robot's heading on to the next camera "
                               "(through the edge's homography) where the map puts the robot "
                               "within this distance (px) of that camera's sighting (0 = off)")
    success_radius_px: float = setting(
        _RELAY.success_radius_px, "success within this distance of the target (px)")
    handover_timeout_s: float = setting(
        _RELAY.handover_timeout_s, "re-plan when the next camera has not seen the robot this "
                                   "long after it reached the handover region (s, message time)")
    lost_timeout_s: float = setting(
        _RELAY.lost_timeout_s, "lost after this long without any camera seeing the robot (s)")
    locate_timeout_s: float = setting(
        _RELAY.locate_timeout_s, "fail as lost when no camera sees the robot this long after a "
                                 "goal or re-plan (s)")
    fresh_s: float = setting(_RELAY.fresh_s, "a camera sees the robot now when its latest "
                                             "detection is seen and at most this old (s)")
    camera_silent_s: float = setting(
        _RELAY.camera_silent_s, "a camera silent this long while others report is "
                                "unavailable (s)")
    settle_s: float = setting(_RELAY.settle_s, "wait this long after the last stop before "
                                               "judging success (s)")
    ack_timeout_s: float = setting(
        _RELAY.ack_timeout_s, "avoid a camera whose controller has not answered a step this "
                              "long after it was given, and re-plan (s; 0 = off)")
    timeout_s: float = setting(_RELAY.timeout_s, "fail as timeout this long after the goal (s)")
    max_replans: int = setting(_RELAY.max_replans, "re-plans per traversal before it fails")
    weak_sighting_ratio: float = setting(
        _RELAY.weak_sighting_ratio, "plan only from cameras whose detection scores at least "
                                    "this fraction of the best current sighting (0 = any)")
    wall_timeout_s: float = setting(
        10.0, "fail as lost when no detection at all arrives for this much wall-clock time "
              "during a traversal (s; detections stopped, message time cannot advance)")
    check_period_s: float = setting(0.5, "period of the wall-clock checks (s)")
    graph_retry_s: float = setting(1.0, "ask the graph service again this often until it "
                                        "answers (s)")
    graph_query_timeout_s: float = setting(1.0, "wait this long for a graph reply (s)")
    times_file: str = setting("", "JSON file of learned traversal times (empty: not kept)")
    default_step_s: float = setting(20.0, "expected time of a step nothing is known about "
                                          "yet, before any traversal (s)")
    publish_plan: bool = setting(True, "publish the Plan on robot/<rid>/plan")

    def __post_init__(self) -> None:
        check_name(self.robot, "robot id")
        if self.cost not in MODES:
            raise ValueError(f"cost must be one of {', '.join(MODES)}, got {self.cost!r}")
        for name in ("wall_timeout_s", "check_period_s", "graph_retry_s",
                     "graph_query_timeout_s", "default_step_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0 s, got {value}")
        self.relay_settings()  # validates the radii and timeouts

    def relay_settings(self) -> RelaySettings:
        return RelaySettings(
            mode=self.cost, handover_radius_px=self.handover_radius_px,
            early_handover_px=self.early_handover_px,
            early_in_overlap=self.early_in_overlap,
            aim_through_overlap=self.aim_through_overlap, overlap_px=self.overlap_px,
            target_by_point_px=self.target_by_point_px, heading_map_px=self.heading_map_px,
            handover_exits=self.handover_exits, max_exits=self.max_exits,
            success_radius_px=self.success_radius_px,
            handover_timeout_s=self.handover_timeout_s, lost_timeout_s=self.lost_timeout_s,
            locate_timeout_s=self.locate_timeout_s, fresh_s=self.fresh_s,
            camera_silent_s=self.camera_silent_s, settle_s=self.settle_s,
            ack_timeout_s=self.ack_timeout_s,
            timeout_s=self.timeout_s, max_replans=self.max_replans,
            weak_sighting_ratio=self.weak_sighting_ratio)


class Planner:
    role = "planner"

    def __init__(self, settings: PlannerOperatorSettings,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        self.graphs = GraphClient(settings.graph_query_timeout_s)
        self.last_detection_wall = clock()
        self.saved_outcomes = 0
        times_kw = {"default_s": settings.default_step_s}
        self.times = (TraversalTimes.load(settings.times_file, **times_kw)
                      if settings.times_file else TraversalTimes(**times_kw))
        self.relay = Relay(settings.robot, settings.relay_settings(), self.times,
                           publish_plan=settings.publish_plan)

    # --- setup ------------------------------------------------------------------------------
    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        k, robot = ctx.keys, self.settings.robot
        ctx.subscribe(k.traverse(robot), Goal, self.on_goal)
        ctx.subscribe(k.detection(), Detection, self.on_detection)
        ctx.subscribe(k.status(robot), Status, self.on_status)
        ctx.subscribe(k.graph_update(), GraphUpdate, self.on_graph_update)
        ctx.every(self.settings.graph_retry_s, self.fetch_graph)
        ctx.every(self.settings.check_period_s, self.check)

    def on_start(self):
        """Ask for the graph at once: the first goal need not wait for the retry timer."""
        return self.fetch_graph()

    # --- the graph --------------------------------------------------------------------------
    def fetch_graph(self):
        """Ask the graph service until it answers; after that, updates keep the graph."""
        graph = self.graphs.fetch(self.ctx)
        return self._set_graph(graph) if graph is not None else None

    @property
    def graph_revision(self) -> int | None:
        return self.graphs.revision

    def on_graph_update(self, key: str, update: GraphUpdate):
        if not self.graphs.accept(update.graph):
            return []  # an older graph overtaken by a newer one
        return self._set_graph(update.graph)

    def _set_graph(self, graph: CameraGraph) -> list:
        return self._out(self.relay.set_graph(graph))

    # --- inputs -----------------------------------------------------------------------------
    def on_goal(self, key: str, goal: Goal):
        if goal.robot != self.settings.robot:
            return None
        self.last_detection_wall = self.clock()  # the wall-clock budget starts with the goal
        return self._out(self.relay.on_goal(goal))

    def on_detection(self, key: str, det: Detection):
        self.last_detection_wall = self.clock()
        return self._out(self.relay.on_detection(det))

    def on_status(self, key: str, status: Status):
        return self._out(self.relay.on_status(status))

    def check(self):
        """Wall-clock backstop: message time stands still when detections stop entirely."""
        if self.relay.active is None:
            return None
        quiet = self.clock() - self.last_detection_wall
        if quiet > self.settings.wall_timeout_s:
            return self._out(self.relay.abort(
                "lost", f"no detection from any camera for {quiet:.1f} s of wall-clock time"))
        return self._out(self.relay.tick())

    # --- outputs ----------------------------------------------------------------------------
    def _out(self, messages: list) -> list:
        k, robot = self.ctx.keys, self.settings.robot
        out = []
        for msg in messages:
            if isinstance(msg, Goal):
                out.append((k.goal(robot), msg))
            elif isinstance(msg, Plan):
                out.append((k.plan(robot), msg))
            elif isinstance(msg, Status):
                out.append((k.status(robot), msg))
                if msg.state in ("succeeded", "failed", "aborted"):
                    self.ctx.log.info("traversal %s %s: %s", msg.goal_id, msg.state,
                                      msg.detail)
            elif isinstance(msg, CmdVel):
                out.append((k.cmd_vel(robot), msg))
            else:  # pragma: no cover - Relay emits only the four types above
                raise TypeError(f"unexpected relay output {msg!r}")
        self._save_times()
        return out

    def _save_times(self) -> None:
        if self.relay.finished == self.saved_outcomes:
            return
        self.saved_outcomes = self.relay.finished
        if not self.settings.times_file:
            return
        try:
            self.times.save(Path(self.settings.times_file))
        except OSError as exc:  # learned times are a tie-break: keep serving without them
            self.ctx.log.warning("cannot write %s: %s", self.settings.times_file, exc)


def main(argv: list[str] | None = None) -> int:
    def factory(cfg: PlannerOperatorSettings) -> Planner:
        try:
            return Planner(cfg)
        except PlannerError as exc:
            raise ValueError(str(exc)) from None

    return runtime.main(factory, argv, role="planner", settings=PlannerOperatorSettings,
                        description=__doc__)
