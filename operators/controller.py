"""In-camera controller: drives one robot to a pixel target with the detections of a camera.

``relay run controller --robot tb2 --cam 7 [--cam 8 ...] --mask-dir DIR``

For each camera it controls it holds the drivable mask and, while it has one, the current
target. Masks come from ``DIR/<cam>.png`` with its sidecar, as stored by
:func:`relay.drivable.save_mask` (``--masks-from dir``), from the camera-info queryable
``cam/<cam>/info`` served by ``relay run camera-info`` on the host that stores them
(``--masks-from query``), or, by default (``auto``), from the directory when it holds the
camera's mask and from the queryable otherwise. A camera whose mask is missing or corrupt
is reported (logged at start, and a goal for it fails with the loader's message); the mask
is loaded again on the next goal for that camera, so masks stored after start are picked
up. The other cameras work normally.

Targets:

* a :class:`~relay.messages.Goal` on ``robot/<rid>/goal`` for a camera this controller
  controls becomes the target (a goal on an obstacle or outside the mask fails at once);
* a :class:`~relay.messages.Plan` on ``robot/<rid>/plan``: simplification, the target is the
  **first step whose camera this controller controls**. If that is step 0 it is taken at
  once; a later step is armed and taken when its camera first sees the robot (after the
  previous camera's controller handed over). When a step is reached and the next step's
  camera is also controlled here, the next step is taken directly; when the next camera
  belongs to another controller this one publishes ``handover`` and stops commanding.
  With ``--no-follow-plans`` (when ``relay run planner`` relays the robot with one Goal per
  step) Plans are only announcements and are ignored here;
* any new Goal or Plan for the robot replaces the current target; if that target was being
  driven a zero command is published first (so a new goal that fails, or one for cameras of
  another controller, leaves the robot stopped, not running on the last command). The one
  exception is a planner's hand-over: a Goal ``<traversal>#<step>`` for another camera of
  the same traversal sends no zero, so the robot does not brake between cameras (the robot
  edge's watchdog stops it if the next camera's controller never commands).

The field towards the target is built once per target pixel and kept (``--field-cache``
per camera) for the same pixel met again (``--field geodesic`` by default,
``--field potential`` for the paper's). With ``--prepare-handovers`` (the default) it also
follows the camera graph (asked for on ``graph`` until the service answers, then
``graph/update``) and, while no target is driven, builds the fields towards the graph's
handover points in its cameras ahead, one per timer tick: a traversal that starts with a
handover moves without building one (with the planner's defaults: an aimed or crossing
step's field depends on the next target and is built when the step comes; a camera whose
mask is not loaded yet is prepared after its first goal loads it). On every seen
detection of the camera in control it runs :class:`relay.control.HeadingController` and
publishes a
:class:`~relay.messages.CmdVel` stamped with the detection's stamp (seq increasing). A
detection without a heading uses the direction of motion since the previous seen detection
(when the robot moved at least 1 px); without either, it publishes nothing for that
detection. Detections older than the last one handled (stale) are ignored.

Status on ``robot/<rid>/status``: ``driving`` when it takes a target; ``succeeded`` when
the robot's centre is within ``goal_radius_px`` of it (a zero command, then no more
commands); ``failed`` with detail ``lost`` when the camera in control reports no seen
detection for ``lost_timeout_s`` of message time (last seen stamp to newest unseen stamp),
or when no seen detection at all arrives for ``wall_timeout_s`` of wall-clock time (checked
by a timer; covers detections that stop entirely); a zero command is published on lost.
A robot whose pixel cannot reach the target (another free region) gets zero commands and
fails with detail ``unreachable ...`` after ``lost_timeout_s`` of message time.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from relay import runtime
from relay.config import merge_repeated_flag, require_finite, setting
from relay.control import (
    ControllerSettings,
    HeadingController,
    along_track_scale,
    foreshortening,
    wrap_angle,
)
from relay.drivable import (
    DrivableError,
    RobotWidth,
    decode_mask_png,
    erode_for_robot,
    load_mask,
)
from relay.field import (
    Field,
    FieldError,
    GeodesicSettings,
    clearance_map,
    drivable_at,
    make_field,
    pixel_values,
)
from relay.graph_client import GraphClient
from relay.handover import map_points
from relay.keys import check_name
from relay.messages import (
    CameraGraph,
    CameraInfo,
    CmdVel,
    Detection,
    Goal,
    GraphUpdate,
    Plan,
    Status,
)

log = logging.getLogger("relay.controller")
_CTRL = ControllerSettings()
_GEODESIC = GeodesicSettings()
FIELD_KINDS = ("geodesic", "potential")
MASK_SOURCES = ("auto", "dir", "query")
MOTION_MIN_SPEED_SHARE = 0.3  # commands this share of the cruise speed count as driving
CRUISE_SHARE = 0.98  # commands this share of the cruise speed count as cruising
STUCK_WINDOW_S = 1.0  # the detector's headings are checked against the commanded turn ...
STUCK_SHARE = 0.35  # ... and are stuck when they followed less than this share of it
FORESHORTENING_SAMPLES = 300  # cruise measures of a camera's foreshortening kept (median)
MIN_FORESHORTENING_SAMPLES = 5  # ... needed before the braking curve uses them
INHERIT_STRAIGHTNESS = 0.7  # a track inherited at a take-over: net move / path length, least


@dataclass(frozen=True)
class ControllerOperatorSettings:
    robot: str = setting("tb2", "robot id whose goals and plans it serves")
    cam: tuple[str, ...] = setting((), "camera id(s) it controls; repeat --cam or list them")
    mask_dir: str = setting("masks", "directory holding <cam>.png drivable masks (+ sidecars)")
    masks_from: str = setting(
        "auto", "where masks come from: dir (mask_dir), query (the camera-info queryable) "
                "or auto (mask_dir when it holds the camera's mask, else the queryable)")
    query_timeout_s: float = setting(2.0, "wait this long for a camera-info reply (s)")
    field: str = setting("geodesic", "navigation field: geodesic (no local minima) or "
                                     "potential (the paper's)")
    clearance_weight_px: float = setting(
        2.0, "geodesic field: extra travel cost near obstacles, k in cost = 1 + "
             "k*max(0, 1/clearance - 1/cutoff) (px; 0 = shortest paths, larger = wider "
             "berth; the field's own default is 6, the relay's paths are shorter at 2)")
    clearance_cutoff_px: float = setting(
        _GEODESIC.clearance_cutoff_px, "geodesic field: the cutoff in that cost, the clearance "
                                       "(px) beyond which travel costs no extra")
    lost_timeout_s: float = setting(
        1.0, "fail as lost after this much message time (s, detection stamps) without a "
             "seen detection from the camera in control")
    wall_timeout_s: float = setting(
        3.0, "fail as lost after this much wall-clock time (s) without a seen detection "
             "from the camera in control (detections stopped entirely)")
    check_period_s: float = setting(0.25, "period of the wall-clock lost check (s)")
    stall_s: float = setting(
        8.0, "fail as stuck when the distance to the target has not shrunk by stall_px for "
             "this long while commanding (s, message time; the robot is blocked, or the "
             "detection it steers by is false); 0 = off")
    stall_px: float = setting(5.0, "progress that resets the stall clock (px)")
    near_goal_px: float = setting(
        4.0, "also reached when within this distance and no closer for near_goal_s: far "
             "from the camera a few px are less than the robot can steer to (px)")
    near_goal_s: float = setting(1.0, "see near_goal_px (s, message time)")
    motion_window_s: float = setting(
        0.5, "while the robot has driven forward this long (s, message time), the direction "
             "its detected centre moved over that time is its heading; 0 = off")
    motion_min_px: float = setting(3.0, "least displacement over the window that gives a "
                                        "heading from motion (px)")
    motion_override_deg: float = setting(
        45.0, "use the heading from motion instead of the detector's when they differ by "
              "more than this (deg): a front/back confusion or a bad estimate far away")
    probe_after_s: float = setting(
        3.0, "when the robot has come no closer for this long without driving forward (s, "
             "message time), drive it straight ahead slowly for probe_s: the way it moves "
             "is its heading, where an estimator wrong at this place keeps it turning on "
             "the spot; 0 = off")
    probe_s: float = setting(1.0, "length of a forward probe (s, message time)")
    probe_speed: float = setting(0.1, "linear speed of a forward probe (m/s)")
    probe_clearance_widths: float = setting(
        0.6, "probe only where the planning mask's clearance at the robot is at least this "
             "many robot widths (it moves a few cm in a direction not yet known)")
    offset_radius_px: float = setting(
        60.0, "a heading correction learnt from motion (the estimate was more than "
              "motion_override_deg off) applies to the detector's headings within this "
              "distance of where it was learnt, turning on the spot included (px)")
    heading_gain: float = setting(
        0.5, "weight of a detection's heading against the heading predicted from the last "
             "one and the commanded turn rate (1 = the detection's alone)")
    heading_gate_deg: float = setting(
        60.0, "a detection's heading further than this from the heading predicted from the "
              "last one and the commanded turn is an outlier (a front/back confusion, a bad "
              "estimate of the small robot far from the camera) and is not used, until "
              "heading_relock_frames in a row agree with each other against the prediction "
              "(then the prediction was the wrong one); applies while the robot drives "
              "forward, and not to the heading from motion (deg; 0 = off)")
    heading_relock_frames: int = setting(5, "see heading_gate_deg (detections)")
    stuck_turn_deg: float = setting(
        45.0, "when the robot was commanded to turn at least this much in the last second "
              "and the detector's heading followed less than a third of it (an estimator "
              "stuck on a few bins, far from the camera), steer by the commanded turn "
              "alone until it follows again or motion gives the heading (deg; 0 = off)")
    learn_foreshortening: bool = setting(
        True, "measure the camera's foreshortening while the robot cruises and brake for the "
              "goal on the floor's scale down the image, not the robot width's across it "
              "(relay.control.scale_along)")
    coast_s: float = setting(
        0.3, "when the camera in control misses the robot, repeat the last command this "
             "long (s, message time) and then command a stop; every detection of that camera "
             "is answered, so the robot's watchdog and a lockstep simulator never wait")
    linear_speed: float = setting(_CTRL.linear_speed, "cruise linear speed (m/s)")
    max_angular_speed: float = setting(_CTRL.max_angular_speed, "|w| limit (rad/s)")
    kp: float = setting(_CTRL.kp, "proportional gain (rad/s of w per rad of heading error)")
    kd: float = setting(_CTRL.kd, "derivative gain (rad/s of w per rad/s of error rate)")
    goal_radius_px: float = setting(_CTRL.goal_radius_px, "reached within this distance (px)")
    rejoin_px: float = setting(_CTRL.rejoin_px, "a robot just off the planning mask or the "
                                                "image drives back onto it from this close "
                                                "(px, or half its width; 0 = off)")
    pursuit_m: float = setting(
        0.15, "steer towards the point this far ahead along the field's path (m; turns into "
              "bends while driving; 0 = along the field at the robot, the heading "
              "controller's own default)")
    orbit_guard: bool = setting(_CTRL.orbit_guard, "near the goal, slow down so that the "
                                                   "robot cannot circle it (see "
                                                   "relay.control)")
    slowdown_radius_px: float = setting(
        _CTRL.slowdown_radius_px, "speed scales down inside this distance to the goal when "
                                  "the robot's image width is unknown (px)")
    full_speed_rad: float = setting(
        _CTRL.full_speed_rad, "heading errors up to this keep the full speed (rad)")
    turn_in_place_rad: float = setting(
        _CTRL.turn_in_place_rad, "at and above this heading error the robot turns on the "
                                 "spot (rad; the speed falls cos-shaped from full_speed_rad)")
    robot_diameter_m: float = setting(_CTRL.robot_diameter_m, "the robot's width across (m)")
    braking_decel: float = setting(
        _CTRL.braking_decel, "deceleration the goal approach plans with (m/s^2; 0 = linear "
                             "slow-down)")
    latency_s: float = setting(_CTRL.latency_s, "frame period plus command latency (s)")
    image_yaw_sign: int = setting(
        _CTRL.image_yaw_sign, "-1 for a camera looking down with v down, +1 if mirrored")
    guard: bool = setting(_CTRL.guard, "slow-down guards on (off = the paper's law)")
    follow_plans: bool = setting(
        True, "drive Plans by itself (no planner running); off when a planner relays the "
              "robot with one Goal per step, so Plans are only announcements")
    field_cache: int = setting(8, "fields kept per camera for targets met again (count)")
    prepare_handovers: bool = setting(
        True, "follow the camera graph and build the fields towards its handover points in "
              "these cameras ahead, while no target is driven, so a traversal that starts "
              "with a handover moves without building one")
    graph_retry_s: float = setting(2.0, "ask the graph service again this often until it "
                                        "answers (s; with prepare_handovers)")
    graph_query_timeout_s: float = setting(1.0, "wait this long for a graph reply (s)")
    aim_clearance_px: float = setting(
        15.0, "a waypoint Goal with an aim is driven on past towards the aim up to the last "
              "point this clear of obstacles and the image border, and a crossing's exits "
              "less clear are left out while others are this clear (px; 0 = ignore aims, "
              "drive to the waypoint, and keep every exit)")
    mask_margin_px: float = setting(
        0.0, "keep the detected centre this far (px) inside the stored mask: 0 for a mask of "
             "where the robot centre may stand; for a mask of the visible floor, about the "
             "robot's half-width in px plus the 5-10 px between the detected top-of-base "
             "centre and the floor point under it")

    robot_margin_share: float = setting(
        0.0, "keep the detected centre this share of the robot's half-width (at its image "
             "row, from the mask sidecar's robot_width, measured on the install's spins) plus "
             "robot_margin_extra_px inside the mask, except near the goal; 0 = off (the "
             "default: the field's clearance cost keeps paths off walls, and any margin also "
             "keeps the robot off floor it may use: 0.3 cost 2.5 % of the default building's "
             "time; raise it where a touch costs more than time)")
    robot_margin_extra_px: float = setting(3.0, "added to the robot-width margin (px)")

    def __post_init__(self) -> None:
        check_name(self.robot, "robot id")
        for cam in self.cam:
            check_name(cam, "camera id")
        if len(set(self.cam)) != len(self.cam):
            raise ValueError(f"cam: cameras listed twice in {self.cam}")
        if self.masks_from not in MASK_SOURCES:
            raise ValueError(f"masks_from must be one of {', '.join(MASK_SOURCES)}, "
                             f"got {self.masks_from!r}")
        if not self.mask_dir and self.masks_from == "dir":
            raise ValueError("mask_dir must be set")
        if self.field not in FIELD_KINDS:
            raise ValueError(f"field must be one of {', '.join(FIELD_KINDS)}, "
                             f"got {self.field!r}")
        if not (math.isfinite(self.mask_margin_px) and 0 <= self.mask_margin_px <= 100):
            raise ValueError(f"mask_margin_px must be in [0, 100] px, got {self.mask_margin_px}")
        if not 0 <= self.robot_margin_share <= 2:
            raise ValueError(f"robot_margin_share must be in [0, 2], got "
                             f"{self.robot_margin_share}")
        if not (math.isfinite(self.robot_margin_extra_px) and
                0 <= self.robot_margin_extra_px <= 50):
            raise ValueError(f"robot_margin_extra_px must be in [0, 50] px, got "
                             f"{self.robot_margin_extra_px}")
        self.field_settings()  # validates clearance_weight_px
        if not 0 <= self.field_cache <= 256:
            raise ValueError(f"field_cache must be in [0, 256], got {self.field_cache}")
        if not (math.isfinite(self.aim_clearance_px) and self.aim_clearance_px >= 0):
            raise ValueError(f"aim_clearance_px must be finite and >= 0 px, got "
                             f"{self.aim_clearance_px}")
        for name in ("lost_timeout_s", "wall_timeout_s", "check_period_s", "query_timeout_s",
                     "near_goal_s", "graph_retry_s", "graph_query_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0 s, got {value}")
        if not (math.isfinite(self.stall_s) and self.stall_s >= 0):
            raise ValueError(f"stall_s must be finite and >= 0 s, got {self.stall_s}")
        if not (math.isfinite(self.near_goal_px) and self.near_goal_px >= 0):
            raise ValueError(f"near_goal_px must be finite and >= 0 px, got {self.near_goal_px}")
        if not (math.isfinite(self.stall_px) and self.stall_px > 0):
            raise ValueError(f"stall_px must be finite and > 0 px, got {self.stall_px}")
        if not (math.isfinite(self.motion_window_s) and self.motion_window_s >= 0):
            raise ValueError(f"motion_window_s must be finite and >= 0 s, got "
                             f"{self.motion_window_s}")
        if not (math.isfinite(self.motion_min_px) and self.motion_min_px > 0):
            raise ValueError(f"motion_min_px must be > 0 px, got {self.motion_min_px}")
        require_finite(self, "probe_after_s", "probe_s", "probe_speed",
                       "probe_clearance_widths", "offset_radius_px", "stuck_turn_deg",
                       at_least=0)
        if self.probe_after_s > 0 and not 0 < self.probe_speed <= self.linear_speed:
            raise ValueError(f"probe_speed must be in (0, linear_speed], got "
                             f"{self.probe_speed}")
        if not 0 <= self.heading_gate_deg <= 180:
            raise ValueError(f"heading_gate_deg must be in [0, 180], got "
                             f"{self.heading_gate_deg}")
        if not 1 <= self.heading_relock_frames <= 1000:
            raise ValueError(f"heading_relock_frames must be in [1, 1000], got "
                             f"{self.heading_relock_frames}")
        if not 0 <= self.motion_override_deg <= 180:
            raise ValueError(f"motion_override_deg must be in [0, 180], got "
                             f"{self.motion_override_deg}")
        if not 0 < self.heading_gain <= 1:
            raise ValueError(f"heading_gain must be in (0, 1], got {self.heading_gain}")
        if not (math.isfinite(self.coast_s) and self.coast_s >= 0):
            raise ValueError(f"coast_s must be finite and >= 0 s, got {self.coast_s}")
        self.controller_settings()  # validates the gains, speeds and radii

    def controller_settings(self) -> ControllerSettings:
        return ControllerSettings(
            kp=self.kp, kd=self.kd, linear_speed=self.linear_speed,
            max_angular_speed=self.max_angular_speed, goal_radius_px=self.goal_radius_px,
            slowdown_radius_px=self.slowdown_radius_px, image_yaw_sign=self.image_yaw_sign,
            guard=self.guard, full_speed_rad=self.full_speed_rad,
            turn_in_place_rad=self.turn_in_place_rad, robot_diameter_m=self.robot_diameter_m,
            braking_decel=self.braking_decel, latency_s=self.latency_s,
            rejoin_px=self.rejoin_px, orbit_guard=self.orbit_guard, pursuit_m=self.pursuit_m)

    def field_settings(self) -> GeodesicSettings | None:
        """The geodesic field's settings (None for the potential field: its defaults)."""
        if self.field != "geodesic":
            return None
        return GeodesicSettings(clearance_weight_px=self.clearance_weight_px,
                                clearance_cutoff_px=self.clearance_cutoff_px)


@dataclass
class Target:
    """The pixel the robot drives to in one camera, and the progress towards it."""

    cam: str
    u: float
    v: float
    goal_id: str
    field: Field
    plan: Plan | None = None
    step: int = 0
    active: bool = True  # False: a later plan step waiting for the robot to appear
    ref_stamp: int | None = None  # last seen stamp (or first stamp after taking it)
    ref_wall: float = 0.0  # wall clock of the last seen detection (or of taking it)
    last_stamp: int = 0  # newest detection stamp of this camera
    last_center: tuple[float, float] | None = None
    motion_heading: float | None = None
    through: bool = False  # a waypoint passed at cruise speed (see Goal.through)
    #: px, least distance to the target so far, or on a crossing least field value (the
    #: measure _stalled counts progress in)
    best_progress: float = math.inf
    progress_stamp: int | None = None  # detection stamp when best_progress last shrank
    driving_since: int | None = None  # stamp since which every command drove forward
    track: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))
    last_cmd: tuple[float, float] = (0.0, 0.0)  # (v, w) of the last steering command
    last_cmd_stamp: int | None = None  # detection stamp it answered
    sent_w: float = 0.0  # w (rad/s) of the last command sent: steering, coasting or stop
    heading_est: float | None = None  # filtered image heading (rad), see _filtered_heading
    heading_stamp: int | None = None  # detection stamp of heading_est
    outliers: int = 0  # detections in a row whose heading the gate rejected ...
    outlier_heading: float | None = None  # ... and the last of them (rad)
    probe_stamp: int | None = None  # stamp of the last forward probe's start (see probe_s)
    heading_offset: float | None = None  # rad, motion minus estimate where it was learnt
    offset_at: tuple[float, float] | None = None  # px, where heading_offset was learnt
    cruise_since: int | None = None  # stamp since which every command was at cruise speed
    turned: float = 0.0  # rad, image heading change the commands since taking it asked for
    #: (stamp_ns, detector heading or None, turned) per detection: see _estimate_stuck
    turn_log: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))


@dataclass
class CameraState:
    cam: str
    mask: np.ndarray | None = None
    robot_width: RobotWidth | None = None  # from the mask's sidecar, when it has one
    error: str = ""
    controller: HeadingController = field(default_factory=HeadingController)
    #: (u, v) of the target (with a hash of the exits for a crossing) -> its field, newest
    #: last; emptied when the mask changes
    fields: dict[tuple, Field] = field(default_factory=dict)
    #: the mask eroded by the planning margin: it does not depend on the goal, so it is made
    #: once per mask and reused by every field and aim (None: not made yet)
    eroded: np.ndarray | None = None
    #: the eroded mask's clearance map (px), for choosing exits (None: not made yet)
    clearance: np.ndarray | None = None
    #: fields towards the camera graph's handover points here (prepare_handovers), built
    #: ahead while idle and kept outside the ``fields`` cache so targets never evict them;
    #: emptied when the mask or the graph changes. None: that point's field cannot be built
    #: (its goal is not drivable): a goal there fails as it would without preparing.
    handover_fields: dict[tuple, Field | None] = field(default_factory=dict)
    #: the camera's foreshortening measured on cruises (1/px, relay.control.scale_along),
    #: kept across targets: a property of the view, learnt while driving
    foreshortening: collections.deque = field(
        default_factory=lambda: collections.deque(maxlen=FORESHORTENING_SAMPLES))
    #: (stamp_ns, centre) of this camera's latest run of seen detections, in control or
    #: not: a target taken here inherits the motion the robot was making (see _inherit)
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64))

    def forget_derived(self) -> None:
        """Drop everything made from the mask (a new mask, or none): its erosion, clearance
        map and fields."""
        self.eroded = self.clearance = None
        self.fields.clear()
        self.handover_fields.clear()


class Controller:
    role = "controller"

    def __init__(self, settings: ControllerOperatorSettings,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        self._field_settings = settings.field_settings()
        self.cams: dict[str, CameraState] = {}
        #: masks and fields of cameras this controller does not control, for crossings
        self.peers: dict[str, CameraState] = {}
        self.target: Target | None = None
        self.seq = 0
        self.heading_overrides = 0  # detections steered by the heading from motion
        self.heading_outliers = 0  # detection headings the gate rejected (heading_gate_deg)
        self.heading_relocks = 0  # times the gate's rejected headings replaced the estimate
        #: the newest detection of each camera served, to act on at once when a goal for
        #: that camera arrives (a handover): it may have come just before the goal
        self.latest: dict[str, Detection] = {}
        self.graphs = GraphClient(settings.graph_query_timeout_s)
        #: camera -> field keys of the graph's handover points in it (prepare_handovers)
        self.handover_points: dict[str, dict[tuple, tuple[float, float]]] = {}

    # --- setup ------------------------------------------------------------------------------
    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        s = self.settings
        if not s.cam:
            ctx.log.warning("no --cam given: this controller controls no camera")
        elif s.masks_from == "dir" and not Path(s.mask_dir).is_dir():
            ctx.log.warning("mask directory %s does not exist: no camera controllable yet "
                            "(masks are looked for again on each goal)", s.mask_dir)
        for cam in s.cam:
            state = CameraState(cam, controller=HeadingController(s.controller_settings()))
            self.cams[cam] = state
            self._load(state)
            ctx.subscribe(ctx.keys.detection(cam), Detection, self.on_detection)
        ctx.subscribe(ctx.keys.goal(s.robot), Goal, self.on_goal)
        ctx.subscribe(ctx.keys.plan(s.robot), Plan, self.on_plan)
        ctx.every(s.check_period_s, self.check_lost)
        if s.prepare_handovers and s.cam:
            ctx.subscribe(ctx.keys.graph_update(), GraphUpdate, self.on_graph_update)
            ctx.every(s.graph_retry_s, self.fetch_graph)
            ctx.every(PREPARE_PERIOD_S, self.prepare_handover_field)

    def on_start(self):
        """Ask for the graph at once and build every handover point's field (with
        prepare_handovers): the runner reports the controller ready only after this, so a
        first goal finds them built. Later graphs are prepared by the timer."""
        if not (self.settings.prepare_handovers and self.cams):
            return
        self.fetch_graph()
        while self._prepare_one():
            pass

    def _load(self, state: CameraState) -> bool:
        s = self.settings
        path = Path(s.mask_dir) / f"{state.cam}.png" if s.mask_dir else None
        use_dir = s.masks_from == "dir" or (
            s.masks_from == "auto" and path is not None and path.is_file())
        try:
            if use_dir:
                assert path is not None
                if not path.parent.is_dir():
                    raise DrivableError(f"mask directory {s.mask_dir} does not exist")
                state.mask, meta = load_mask(path)
                state.robot_width = _robot_width(meta)
                source = str(path)
            else:
                state.mask = self._query_mask(state.cam)
                source = self.ctx.keys.info(state.cam)
        except DrivableError as exc:
            state.mask, state.error = None, str(exc)
            state.forget_derived()
            self.ctx.log.warning("camera %s is not controllable: %s", state.cam, exc)
            return False
        state.error = ""
        state.forget_derived()  # handover fields: built again by prepare_handover_field
        self.ctx.log.info("camera %s: drivable mask %dx%d loaded from %s", state.cam,
                          state.mask.shape[1], state.mask.shape[0], source)
        return True

    def _query_mask(self, cam: str) -> np.ndarray:
        """The mask camera-info serves for ``cam``; DrivableError if none or a bad one."""
        key = self.ctx.keys.info(cam)
        hint = "" if self.settings.masks_from == "query" else \
            f" and {self.settings.mask_dir}/{cam}.png does not exist"
        if self.ctx.bus is None:
            raise DrivableError(f"no network to query {key}{hint}")
        replies = [info for k, info in self.ctx.query(key, CameraInfo,
                                                      self.settings.query_timeout_s)
                   if isinstance(info, CameraInfo) and info.cam == cam]
        if not replies:
            raise DrivableError(f"no CameraInfo reply on {key} within "
                                f"{self.settings.query_timeout_s:g} s (is `relay run "
                                f"camera-info` serving this camera's mask?){hint}")
        info = replies[0]
        mask = decode_mask_png(info.drivable_png)
        if mask.shape != (info.height, info.width):
            raise DrivableError(f"CameraInfo of camera {cam} says {info.width}x{info.height} "
                                f"but its mask is {mask.shape[1]}x{mask.shape[0]}")
        return mask

    # --- helpers ----------------------------------------------------------------------------
    def _status(self, state: str, stamp_ns: int, *, goal_id: str = "", cam: str = "",
                step: int = 0, steps: int = 0, detail: str = ""):
        return self.ctx.keys.status(self.settings.robot), Status(
            robot=self.settings.robot, stamp_ns=stamp_ns, state=state, goal_id=goal_id,
            cam=cam, step=step, steps=steps, detail=detail)

    def _target_status(self, t: Target, state: str, stamp_ns: int, detail: str = ""):
        return self._status(state, stamp_ns, goal_id=t.goal_id, cam=t.cam, step=t.step,
                            steps=len(t.plan.steps) if t.plan else 0, detail=detail)

    def _cmd(self, v: float, w: float, stamp_ns: int, cam: str):
        self.seq += 1
        if self.target is not None:
            self.target.sent_w = w
        return self.ctx.keys.cmd_vel(self.settings.robot), CmdVel(
            robot=self.settings.robot, v=v, w=w, stamp_ns=stamp_ns, seq=self.seq, cam=cam)

    def _take(self, cam: str, u: float, v: float, goal_id: str, stamp_ns: int,
              plan: Plan | None = None, step: int = 0, active: bool = True,
              through: bool = False, aim: tuple[float, float] | None = None,
              crossing: Goal | None = None, heading: float | None = None) -> list:
        """Build the field and make (u, v) in ``cam`` the target (or, for a waypoint with an
        ``aim``, the point on the way from (u, v) to it: :meth:`_aimed`; for a Goal with
        exits, the exit :meth:`_crossing_field` picks); publications to send."""
        state = self.cams[cam]
        steps = len(plan.steps) if plan else 0
        if state.mask is None and not self._load(state):
            return [self._status("failed", stamp_ns, goal_id=goal_id, cam=cam, step=step,
                                 steps=steps, detail=f"camera {cam} has no drivable mask: "
                                                     f"{state.error}")]
        crossed = self._crossing_field(state, crossing) if crossing is not None else None
        if crossed is not None:
            u, v = crossed.goal
        elif through and aim is not None and self.settings.aim_clearance_px > 0:
            u, v = self._aimed(state, u, v, aim)
        try:
            fld = crossed or self._field(state, u, v)
        except FieldError as exc:
            return [self._status("failed", stamp_ns, goal_id=goal_id, cam=cam, step=step,
                                 steps=steps, detail=f"bad target in camera {cam}: {exc}")]
        state.controller.reset()
        self.target = Target(cam, u, v, goal_id, fld, plan, step, active,
                             ref_wall=self.clock(), through=through)
        if not active:
            return []
        self._inherit(self.target, state)
        if heading is not None:  # carried over a handover (Goal.heading)
            self._carry_heading(self.target, heading, stamp_ns)
        return [self._target_status(self.target, "driving", stamp_ns)]

    def _carry_heading(self, t: Target, heading: float, stamp_ns: int) -> None:
        """Start ``t``'s heading estimate at ``heading`` (rad), the robot's heading as the
        camera that handed over saw it, mapped into this image by the planner: the robot
        drove through the handover point, so detections here that disagree with it by more
        than ``heading_gate_deg`` are outliers from the first frame on (until
        ``heading_relock_frames`` of them agree), as on any drive forward. Stamped just
        before the goal or this camera's latest detection, whichever is older: the goal
        answers that detection at once, and its stamp may be older than the goal's (the
        planner stamps with the newest detection of any camera, and cameras are not in
        step), so that it too is judged against the carried heading."""
        latest = self.latest.get(t.cam)
        ref = stamp_ns if latest is None else min(stamp_ns, latest.stamp_ns)
        t.heading_est, t.heading_stamp = wrap_angle(heading), ref - 1
        if t.driving_since is None:
            t.driving_since = ref

    def _inherit(self, t: Target, state: CameraState) -> None:
        """Start ``t`` with the motion the robot was making in its camera: when this camera
        saw it drive (its centre moved at least twice ``motion_min_px``, near straight,
        over the last motion window), as it does when control passes on at a handover
        point, that track is the target's and the robot counts as driving forward since its
        start, so the direction of motion corrects the detector's heading from the first
        frame (the robot only drives forwards). A camera taking over often sees the robot
        at the edge of its view, where its estimator is least reliable: without this the
        first half-second is steered by that estimate alone (one handover to camera 8 of the
        default building: four frames 120-165 deg off, the robot turned on the spot and
        looped before its target)."""
        s = self.settings
        window = round(s.motion_window_s * 1e9)
        if window <= 0 or len(state.recent) < 3:
            return
        newest = state.recent[-1][0]
        run = [(stamp, c) for stamp, c in state.recent if stamp >= newest - window]
        if len(run) < 3 or newest - run[0][0] < 0.8 * window:
            return  # not seen long enough
        points = np.array([c for _stamp, c in run], np.float64)
        net = float(np.hypot(*(points[-1] - points[0])))
        length = float(np.hypot(*np.diff(points, axis=0).T).sum())
        if net < 2.0 * s.motion_min_px or net < INHERIT_STRAIGHTNESS * length:
            return  # standing (detection jitter) or turning, not driving on
        t.track.extend(run[:-1])  # the newest is the detection the take answers next
        t.driving_since = run[0][0]

    def _field(self, state: CameraState, u: float, v: float) -> Field:
        """The field towards (u, v), built once per target: a Plan and the planner's step
        Goal for the same pixel, or a target met again, reuse it (~10-30 ms each), and a
        handover point's is usually built ahead (:meth:`prepare_handover_field`)."""
        assert state.mask is not None
        key = _field_key(u, v)
        prepared = state.handover_fields.get(key)
        if prepared is not None:
            return prepared
        return self._cached(state, key, lambda: self._build_field(state, u, v))

    def _build_field(self, state: CameraState, u: float, v: float) -> Field:
        return make_field(self.settings.field, self._planning_mask(state, u, v), (u, v),
                          self._field_settings)

    # --- fields built ahead: the camera graph's handover points ---------------------------
    def fetch_graph(self):
        """Ask the graph service until it answers; after that, updates keep the graph. Not
        while a target is driven: a slow reply would hold up the detections steered by."""
        if self.target is not None and self.target.active:
            return
        graph = self.graphs.fetch(self.ctx)
        if graph is not None:
            self._set_handover_points(graph)

    def on_graph_update(self, key: str, update: GraphUpdate):
        if self.graphs.accept(update.graph):
            self._set_handover_points(update.graph)

    def _set_handover_points(self, graph: CameraGraph) -> None:
        """The handover points of ``graph`` in this controller's cameras (where the planner's
        handover steps lead); fields of points no longer in it are dropped."""
        points: dict[str, dict[tuple, tuple[float, float]]] = {cam: {} for cam in self.cams}
        for edge in graph.edges:
            if edge.src in points:
                u, v = (float(x) for x in edge.src_px)
                points[edge.src][_field_key(u, v)] = (u, v)
        self.handover_points = points
        for cam, state in self.cams.items():
            for key in [k for k in state.handover_fields if k not in points[cam]]:
                del state.handover_fields[key]

    def prepare_handover_field(self) -> None:
        """Build one missing handover-point field while no target is driven (timer): one
        per tick, so detections and goals wait at most one field build for it."""
        self._prepare_one()

    def _prepare_one(self) -> bool:
        """Build one missing handover-point field unless a target is driven; whether one was
        built (or failed to build)."""
        if self.target is not None and self.target.active:
            return False
        for cam, points in self.handover_points.items():
            state = self.cams[cam]
            if state.mask is None:
                continue  # reloaded on the next goal for the camera; prepared after that
            for key, (u, v) in points.items():
                if key in state.handover_fields:
                    continue
                built = state.fields.pop(key, None)  # met as a target already
                if built is None:
                    try:
                        built = self._build_field(state, u, v)
                    except Exception as exc:  # a bad point must not fail every tick
                        self.ctx.log.warning("camera %s: no field towards the handover point "
                                             "(%.1f, %.1f): %s", cam, u, v, exc)
                state.handover_fields[key] = built
                return True
        return False

    def _cached(self, state: CameraState, key: tuple, build: Callable[[], Field]) -> Field:
        """The field cached under ``key``, or ``build()``'s, kept as the newest of at most
        ``field_cache``."""
        fld = state.fields.pop(key, None)
        if fld is None:
            fld = build()
        if self.settings.field_cache > 0:
            state.fields[key] = fld  # newest last
            while len(state.fields) > self.settings.field_cache:
                state.fields.pop(next(iter(state.fields)))
        return fld

    def _crossing_field(self, state: CameraState, goal: Goal) -> Field | None:
        """The field of a handover step towards the cheapest of its exits (see
        :class:`~relay.messages.Goal`): each exit's cost to go is the next camera's field
        value towards its target at the exit's pixel there (through the homography),
        turned into this camera's px by the homography's local scale. The field's goal is
        the exit with the least, every other exit a source with its extra cost, so the
        robot heads for whichever way is cheapest from where it is. None (drive to the
        step's point instead) when the next camera has no mask, its target is not
        drivable, or no exit is drivable in both cameras."""
        if self.settings.field != "geodesic" or goal.next_target is None:
            return None
        peer = self.cams.get(goal.next_cam) or self.peers.get(goal.next_cam)
        if peer is None:
            peer = self.peers[goal.next_cam] = CameraState(goal.next_cam)
        if peer.mask is None and not self._load(peer):
            return None
        try:
            ahead = self._field(peer, *goal.next_target)
        except FieldError as exc:
            self.ctx.log.warning("goal %s: no crossing into camera %s: %s", goal.goal_id,
                                 goal.next_cam, exc)
            return None
        a = np.asarray(goal.exits, np.float64)
        there, scale = map_points(goal.homography, a)  # NaN: behind the next camera
        ok = np.isfinite(there).all(axis=1)
        to_go = np.where(ok, ahead.values_at(np.where(ok[:, None], there, 0.0)), np.inf) / \
            np.maximum(np.nan_to_num(scale, nan=1.0), 1e-9)
        mask = self._eroded(state)
        keep = np.isfinite(to_go) & drivable_at(mask, a)  # to_go is inf where not ok
        if not keep.any():
            return None
        # Only exits as clear of obstacles and the image border as an aim must be (where
        # none is, those at least half as clear as the clearest): a co-detection by a wall
        # is where the learned mask is least to be trusted, and one by the border is a robot
        # partly out of view.
        clear = pixel_values(self._clearance(state), a, outside=0.0)
        best_clear = float(clear[keep].max())
        need = self.settings.aim_clearance_px
        keep &= clear >= (need if best_clear >= need else 0.5 * best_clear)
        exits = np.c_[a[keep], to_go[keep]]
        best = int(np.argmin(exits[:, 2]))
        exits[:, 2] -= exits[best, 2]
        goal_px = (float(exits[best, 0]), float(exits[best, 1]))
        try:
            return self._cached(state, (*goal_px, hash(exits.tobytes())), lambda: make_field(
                self.settings.field, self._planning_mask(state, *goal_px), goal_px,
                self._field_settings, exits=exits))
        except FieldError:
            return None

    def _aimed(self, state: CameraState, u: float, v: float,
               aim: tuple[float, float]) -> tuple[float, float]:
        """The target of a waypoint (u, v) with an aim: on from (u, v) straight towards
        ``aim`` (the next camera's target seen in this image, possibly off it) for as long
        as the planning mask is free, up to the last point there at least
        ``aim_clearance_px`` from obstacles and the image border (or as clear as (u, v) is,
        if less), and at most to ``aim`` itself. The robot then drives through the overlap
        on the way to the next target rather than to the handover point and round; where
        the way on is blocked at once, it is (u, v) as before."""
        length = math.hypot(aim[0] - u, aim[1] - v)
        if not math.isfinite(length) or length < 1.0:
            return u, v
        free = (self._planning_mask(state, u, v) > 0).astype(np.uint8)
        h, w = free.shape
        if not (0 <= round(u) < w and 0 <= round(v) < h) or not free[round(v), round(u)]:
            return u, v
        clear = clearance_map(free)  # to obstacles and to the image border
        need = min(self.settings.aim_clearance_px, float(clear[round(v), round(u)]))
        # 1 px steps, aim itself last; past the image's diagonal every step is off it (an
        # aim near the homography's horizon can be very far away).
        steps = min(math.floor(length), math.ceil(math.hypot(w, h)))
        t = np.arange(1, steps + 1) / length
        pu, pv = u + t * (aim[0] - u), v + t * (aim[1] - v)
        col, row = np.round(pu).astype(np.int64), np.round(pv).astype(np.int64)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        ok = np.zeros(len(t), bool)
        ok[inside] = free[row[inside], col[inside]] > 0
        blocked = np.flatnonzero(~ok)
        n = int(blocked[0]) if len(blocked) else len(t)  # the free run from (u, v)
        clear_enough = np.flatnonzero(clear[row[:n], col[:n]] >= need) if n else []
        if not len(clear_enough):
            return u, v
        last = int(clear_enough[-1])
        return float(pu[last]), float(pv[last])

    def _clearance(self, state: CameraState) -> np.ndarray:
        """Distance (px) of every pixel to the nearest obstacle or image border of the
        eroded mask, made once per mask."""
        if state.clearance is None:
            state.clearance = clearance_map((self._eroded(state) > 0).astype(np.uint8))
        return state.clearance

    def _eroded(self, state: CameraState) -> np.ndarray:
        """The stored mask eroded by the planning margin (made once per mask), or the mask
        itself without a margin."""
        mask = state.mask
        assert mask is not None
        s = self.settings
        if state.eroded is None:
            scaled = self._scaled_width(state)
            if scaled is not None:
                state.eroded = erode_for_robot(mask, scaled, s.robot_margin_extra_px)
            elif s.mask_margin_px > 0:
                size = 2 * math.ceil(s.mask_margin_px) + 1
                state.eroded = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE,
                                                                         (size, size)))
            else:
                return mask
        return state.eroded

    def _scaled_width(self, state: CameraState) -> RobotWidth | None:
        """The robot's width scaled by ``robot_margin_share``: the planning margin's, when
        the mask's sidecar has the width and the share is on."""
        s, w = self.settings, state.robot_width
        if w is None or s.robot_margin_share <= 0:
            return None
        return w.scaled(s.robot_margin_share)

    def _margin_px(self, state: CameraState, v: float) -> float:
        """The margin the planning mask keeps at image row ``v`` (px; 0 without one)."""
        s = self.settings
        if state.robot_width is not None and s.robot_margin_share > 0:
            return s.robot_margin_share * float(state.robot_width.at(v)) + \
                s.robot_margin_extra_px
        return max(s.mask_margin_px, 0.0)

    def _planning_mask(self, state: CameraState, u: float, v: float) -> np.ndarray:
        """The stored mask eroded by ``mask_margin_px``, or by the robot's width at each row
        (``robot_margin_share``, when the sidecar has it), except around the goal: a target
        near a wall (a handover point, say) stays reachable from the eroded region. If the
        erosion would cut the goal off from most of its floor (a narrow doorway on the
        way), the stored mask is used as it is."""
        mask = state.mask
        assert mask is not None
        eroded = self._eroded(state)
        if eroded is mask:
            return mask
        scaled = self._scaled_width(state)
        margin = (float(scaled.at(v)) + self.settings.robot_margin_extra_px
                  if scaled is not None else self.settings.mask_margin_px)
        near_goal = np.zeros_like(mask)
        cv2.circle(near_goal, (round(u), round(v)), math.ceil(2 * margin), 255, -1)
        planned = np.where((eroded > 0) | ((near_goal > 0) & (mask > 0)), mask, 0)
        planned = planned.astype(np.uint8)
        if _goal_region_area(planned, u, v) < KEEP_GOAL_REGION * _goal_region_area(mask, u, v):
            self.ctx.log.info("camera %s: the margin would cut the goal (%.0f, %.0f) off; "
                              "planning on the stored mask", state.cam, u, v)
            return mask
        return planned

    def _finish(self, state: str, stamp_ns: int, detail: str = "") -> list:
        t = self.target
        assert t is not None
        self.target = None
        return [self._cmd(0.0, 0.0, stamp_ns, t.cam),
                self._target_status(t, state, stamp_ns, detail)]

    # --- targets ----------------------------------------------------------------------------
    def _drop(self, stamp_ns: int, handed_over: bool = False) -> list:
        """Forget the current target; a zero command if it was driving (superseded), except
        when the same traversal hands over to another camera: the next camera's controller
        commands on its next detection, and a zero in between only brakes the robot (the
        robot edge's watchdog still stops it if no command follows)."""
        t, self.target = self.target, None
        if t is None or not t.active or handed_over:
            return []
        return [self._cmd(0.0, 0.0, max(stamp_ns, t.last_stamp), t.cam)]

    def on_goal(self, key: str, goal: Goal):
        if goal.robot != self.settings.robot:
            return None
        t = self.target
        out = self._drop(goal.stamp_ns, handed_over=t is not None and goal.cam != t.cam
                         and bool(goal.cam) and _traversal(goal.goal_id) is not None
                         and _traversal(goal.goal_id) == _traversal(t.goal_id))
        if goal.cam not in self.cams:
            return out  # another camera's controller drives now
        out += self._take(goal.cam, goal.u, goal.v, goal.goal_id, goal.stamp_ns,
                          through=goal.through, aim=goal.aim,
                          crossing=goal if goal.exits else None, heading=goal.heading)
        # The detection that made the planner hand over has usually reached this controller
        # before the goal did: answer it now rather than one frame later (and a simulator in
        # lockstep, waiting for the command of this frame, does not stall).
        det = self.latest.get(goal.cam)
        t = self.target
        if (det is not None and t is not None and t.cam == goal.cam and t.goal_id == goal.goal_id
                and det.stamp_ns >= goal.stamp_ns - GOAL_DETECTION_AGE_NS):
            out += self.on_detection(self.ctx.keys.detection(goal.cam), det) or []
        return out

    def on_plan(self, key: str, plan: Plan):
        if plan.robot != self.settings.robot or not self.settings.follow_plans:
            return None
        out = self._drop(plan.stamp_ns)
        index = next((i for i, s in enumerate(plan.steps) if s.cam in self.cams), None)
        if index is None:
            return out  # no step for a camera of ours
        step = plan.steps[index]
        return out + self._take(step.cam, step.u, step.v, plan.goal_id, plan.stamp_ns, plan,
                                index, active=index == 0,
                                through=index < len(plan.steps) - 1)

    # --- control ----------------------------------------------------------------------------
    def on_detection(self, key: str, det: Detection):
        if det.cam in self.cams:
            newest = self.latest.get(det.cam)
            if newest is None or det.stamp_ns >= newest.stamp_ns:
                self.latest[det.cam] = det
                recent = self.cams[det.cam].recent
                if det.seen and det.center is not None:
                    recent.append((det.stamp_ns, det.center))
                else:
                    recent.clear()
        t = self.target
        if t is None or det.cam != t.cam:
            return None
        if det.stamp_ns < t.last_stamp:
            return None  # stale: older than what was already handled
        t.last_stamp = det.stamp_ns
        out: list = []
        if not t.active:
            if not det.seen:
                return None
            t.active = True  # the robot appeared in the camera of the armed step
            self._inherit(t, self.cams[t.cam])
            t.ref_wall = self.clock()
            out.append(self._target_status(t, "driving", det.stamp_ns))
        if not det.seen or det.center is None:
            timeout = self._check_stamp_timeout(det.stamp_ns, "lost")
            return out + (timeout or self._hold(det.stamp_ns))
        t.track.append((det.stamp_ns, det.center))
        heading, from_motion = self._fused_heading(t, det)
        if t.last_center is not None:
            du, dv = det.center[0] - t.last_center[0], det.center[1] - t.last_center[1]
            if math.hypot(du, dv) >= 1.0:
                t.motion_heading = math.atan2(dv, du)
        t.last_center = det.center
        if heading is None:
            heading, from_motion = t.motion_heading, True
        state = self.cams[t.cam]
        if heading is None:  # no heading yet: cannot steer, but the robot is not lost
            t.ref_stamp, t.ref_wall = det.stamp_ns, self.clock()
            return out + self._hold(det.stamp_ns)
        stuck = self._estimate_stuck(t, det)  # every frame: it logs the commanded turn
        heading = self._filtered_heading(t, heading, det.stamp_ns,
                                         trust=from_motion or not stuck,
                                         gate=not from_motion and t.driving_since is not None)
        width_px = _robot_width_px(state, det)
        probe = self._probe(t, det, width_px)
        if probe is not None:
            return out + probe
        cmd = state.controller.step(det.center, heading, det.stamp_ns, t.field,
                                    through=t.through,
                                    clearance_bonus_px=self._margin_px(state, det.center[1]),
                                    robot_width_px=width_px,
                                    foreshortening=self._foreshortening(t, state, det,
                                                                        width_px))
        if cmd.status == "stale":
            return out
        if cmd.status == "reached":
            return out + self._reached(det.stamp_ns)
        if cmd.status == "unreachable":
            out.append(self._cmd(0.0, 0.0, det.stamp_ns, t.cam))
            return out + self._check_stamp_timeout(
                det.stamp_ns, f"unreachable: robot at ({det.center[0]:.1f}, "
                              f"{det.center[1]:.1f}) cannot reach the target in {t.cam}")
        t.ref_stamp, t.ref_wall = det.stamp_ns, self.clock()
        # On a crossing the robot may be bound for any exit it ends at, and the straight
        # distance to the nearest can grow on the way: progress is the field's value there.
        progress = t.field.value(*det.center) if len(t.field.ends) else None
        stalled = self._stalled(t, cmd.distance_px, det.stamp_ns, progress)
        if stalled:
            return out + stalled
        t.last_cmd, t.last_cmd_stamp = (cmd.v, cmd.w), det.stamp_ns
        forward = cmd.v >= MOTION_MIN_SPEED_SHARE * self.settings.linear_speed
        if not forward:
            t.driving_since = None
        elif t.driving_since is None:
            t.driving_since = det.stamp_ns
        if cmd.v < CRUISE_SHARE * self.settings.linear_speed:
            t.cruise_since = None
        elif t.cruise_since is None:
            t.cruise_since = det.stamp_ns
        out.append(self._cmd(cmd.v, cmd.w, det.stamp_ns, t.cam))
        return out

    def _fused_heading(self, t: Target, det: Detection) -> tuple[float | None, bool]:
        """The detector's heading, unless the robot has been driving forward for the motion
        window and its centre moved another way (more than ``motion_override_deg``): then
        the direction of motion, the same evidence the installation labelled headings with.
        The detector's estimate is kept otherwise: it follows turns without lag. Returns
        (heading or None, whether it is the direction of motion)."""
        s = self.settings
        estimate = self._corrected(t, det)
        window = round(s.motion_window_s * 1e9)
        if window <= 0 or t.driving_since is None or det.stamp_ns - t.driving_since < window:
            return estimate, False
        start = next((c for stamp, c in t.track if stamp >= det.stamp_ns - window), None)
        if start is None:
            return estimate, False
        du, dv = det.center[0] - start[0], det.center[1] - start[1]
        if math.hypot(du, dv) < s.motion_min_px:
            return estimate, False
        motion = math.atan2(dv, du)
        if det.heading is not None and abs(wrap_angle(det.heading - motion)) <= math.radians(
                s.motion_override_deg):
            t.heading_offset = t.offset_at = None  # the estimator is right here
            return det.heading, False
        if det.heading is not None:  # remembered for turning on the spot nearby
            t.heading_offset, t.offset_at = wrap_angle(motion - det.heading), det.center
        self.heading_overrides += 1
        return motion, True

    def _foreshortening(self, t: Target, state: CameraState, det: Detection,
                        width_px: float | None) -> float | None:
        """The camera's foreshortening (median of its cruise measures; None until there are
        enough), first measured again when the robot has cruised for a motion window after
        the time the base needs to reach the cruise speed (the latency and an acceleration
        at ``braking_decel``)."""
        s = self.settings
        if not s.learn_foreshortening:
            return None
        window = round(s.motion_window_s * 1e9)
        if window > 0 and t.cruise_since is not None and width_px:
            settle = s.latency_s + (s.linear_speed / s.braking_decel
                                    if s.braking_decel > 0 else 0.0)
            if det.stamp_ns - t.cruise_since >= window + round(settle * 1e9):
                along = along_track_scale(t.track, det.stamp_ns - window, s.linear_speed,
                                          s.motion_min_px)
                if along is not None:
                    k = foreshortening(along[0], along[1], width_px / s.robot_diameter_m)
                    if k is not None:
                        state.foreshortening.append(k)
        if len(state.foreshortening) < MIN_FORESHORTENING_SAMPLES:
            return None
        return float(np.median(state.foreshortening))

    def _corrected(self, t: Target, det: Detection) -> float | None:
        """The detector's heading, with the correction learnt from motion nearby (an
        estimator wrong at one place is wrong the same way while the robot turns there)."""
        if (det.heading is None or t.heading_offset is None or t.offset_at is None
                or math.dist(det.center, t.offset_at) > self.settings.offset_radius_px):
            return det.heading
        return wrap_angle(det.heading + t.heading_offset)

    def _probe(self, t: Target, det: Detection, width: float | None) -> list | None:
        """A forward probe's command, while one runs or when one starts (see
        ``probe_after_s``; ``width``: the robot's width in px there); None to steer as
        usual."""
        s = self.settings
        stamp = det.stamp_ns
        since_probe = math.inf if t.probe_stamp is None else stamp - t.probe_stamp
        if since_probe < round(s.probe_s * 1e9):
            return self._probe_cmd(t, stamp)  # one is running
        wait = round(s.probe_after_s * 1e9)
        if (wait <= 0 or t.progress_stamp is None or t.driving_since is not None
                or stamp - t.progress_stamp < wait or since_probe < wait):
            return None
        if width is None or t.field.clearance(*det.center) < s.probe_clearance_widths * width:
            return None
        self.ctx.log.info("camera %s: no progress for %.1f s at (%.0f, %.0f): probing "
                          "forward to see the heading", t.cam, s.probe_after_s,
                          det.center[0], det.center[1])
        t.probe_stamp = stamp
        return self._probe_cmd(t, stamp)

    def _probe_cmd(self, t: Target, stamp: int) -> list:
        v = self.settings.probe_speed
        if v >= MOTION_MIN_SPEED_SHARE * self.settings.linear_speed and t.driving_since is None:
            t.driving_since = stamp
        t.last_cmd, t.last_cmd_stamp = (v, 0.0), stamp
        return [self._cmd(v, 0.0, stamp, t.cam)]

    def _estimate_stuck(self, t: Target, det: Detection) -> bool:
        """Whether the detector's heading failed to follow the turn the controller commanded
        over the last ``STUCK_WINDOW_S`` (at least ``stuck_turn_deg`` asked, less than
        ``STUCK_SHARE`` of it shown). Logs this detection's heading and the turn asked for
        since the last one (the turn rate last sent: steering, a coast or a stop)."""
        s = self.settings
        if t.turn_log:
            dt = (det.stamp_ns - t.turn_log[-1][0]) * 1e-9
            if 0.0 < dt <= 1.0:
                t.turned += s.image_yaw_sign * t.sent_w * dt
        t.turn_log.append((det.stamp_ns, det.heading, t.turned))
        if s.stuck_turn_deg <= 0 or det.heading is None:
            return False
        since = det.stamp_ns - round(STUCK_WINDOW_S * 1e9)
        then = next(((h, turned) for stamp, h, turned in t.turn_log
                     if stamp >= since and h is not None), None)
        if then is None:
            return False
        asked = t.turned - then[1]
        if abs(asked) < math.radians(s.stuck_turn_deg):
            return False
        return abs(wrap_angle(det.heading - then[0])) < STUCK_SHARE * abs(asked)

    def _filtered_heading(self, t: Target, measured: float, stamp_ns: int,
                          trust: bool = True, gate: bool = True) -> float:
        """The heading predicted from the last one and the commanded turn rate, corrected by
        ``heading_gain`` of the measurement's difference. A detector whose estimate sticks
        to a few bins at some place (or lags) otherwise makes the robot swing from side
        to side; the turn the controller itself commanded is known. ``trust=False`` (the
        estimate is stuck: :meth:`_estimate_stuck`): the prediction alone.

        With ``gate`` (a detector's heading, not one from motion, while the robot drives
        forward: then the prediction is the last heading, give or take the small steering
        turns) a measurement further than ``heading_gate_deg`` from the prediction is an
        outlier: the prediction alone, until ``heading_relock_frames`` outliers in a row
        agree with each other, which then replace the estimate. One flipped estimate of a
        far robot would otherwise stop it a few px from the goal to turn on the spot, where
        the estimates are no better. Turning on the spot, the image heading need not turn
        at the commanded rate (perspective), and the measurements are used as before."""
        s = self.settings
        gain = s.heading_gain if trust else 0.0
        dt = (stamp_ns - t.heading_stamp) * 1e-9 if t.heading_stamp is not None else math.inf
        if gain >= 1.0 or t.heading_est is None or not 0.0 < dt <= 1.0:
            estimate = measured  # nothing to predict from (or no filter): the measurement
            t.outliers, t.outlier_heading = 0, None
        else:  # the turn rate last sent: a steering command, a coast's repeat or a stop
            predicted = t.heading_est + s.image_yaw_sign * t.sent_w * dt
            gate_rad = math.radians(s.heading_gate_deg)
            if (gate and gate_rad > 0
                    and abs(wrap_angle(measured - predicted)) > gate_rad):
                agrees = (t.outlier_heading is not None
                          and abs(wrap_angle(measured - t.outlier_heading)) <= gate_rad)
                t.outliers = t.outliers + 1 if agrees else 1
                t.outlier_heading = measured
                if t.outliers >= s.heading_relock_frames:
                    estimate = measured  # the prediction was the wrong one
                    t.outliers, t.outlier_heading = 0, None
                    self.heading_relocks += 1
                else:
                    estimate = wrap_angle(predicted)
                    self.heading_outliers += 1
            else:
                t.outliers, t.outlier_heading = 0, None
                estimate = wrap_angle(predicted + gain * wrap_angle(measured - predicted))
        t.heading_est, t.heading_stamp = estimate, stamp_ns
        return estimate

    def _stalled(self, t: Target, distance_px: float, stamp_ns: int,
                 progress: float | None = None) -> list:
        """Fail as stuck when commanding has not brought the robot ``stall_px`` closer for
        ``stall_s``: a blocked robot, or a false detection that no command moves. Closer by
        ``progress`` (px-equivalent, lower is closer) where given, else by the distance."""
        s = self.settings
        # Near the goal the robot slows down: less progress is expected there.
        needed = min(s.stall_px, max(1.0, 0.25 * (distance_px - s.goal_radius_px)))
        measure = distance_px if progress is None or not math.isfinite(progress) else progress
        if t.progress_stamp is None or measure < t.best_progress - needed:
            t.best_progress, t.progress_stamp = measure, stamp_ns
            return []
        if (distance_px <= s.near_goal_px
                and stamp_ns - t.progress_stamp > round(s.near_goal_s * 1e9)):
            return self._reached(stamp_ns)  # as close as it gets
        if s.stall_s > 0 and stamp_ns - t.progress_stamp > round(s.stall_s * 1e9):
            detail = (f"stuck: no progress towards the target in {t.cam} for {s.stall_s:g} s "
                      f"({distance_px:.0f} px to go)")
            self.ctx.log.warning("%s", detail)
            return self._finish("failed", stamp_ns, detail)
        return []

    def _hold(self, stamp_ns: int) -> list:
        """The answer to a detection the controller cannot steer from (robot missed, no
        heading yet): the last command while it is at most ``coast_s`` old, so one missed
        frame does not jerk the robot, then a stop."""
        t = self.target
        assert t is not None
        fresh = (t.last_cmd_stamp is not None
                 and stamp_ns - t.last_cmd_stamp <= round(self.settings.coast_s * 1e9))
        v, w = t.last_cmd if fresh else (0.0, 0.0)
        if not fresh:  # stopped: motion no longer tells the heading or the scale
            t.driving_since = t.cruise_since = None
        return [self._cmd(v, w, stamp_ns, t.cam)]

    def _check_stamp_timeout(self, stamp_ns: int, detail: str) -> list:
        t = self.target
        assert t is not None
        if t.ref_stamp is None:
            t.ref_stamp = stamp_ns  # first detection since the target: start counting here
            return []
        if (stamp_ns - t.ref_stamp) * 1e-9 > self.settings.lost_timeout_s:
            self.ctx.log.warning("%s: %s", t.cam, detail)
            return self._finish("failed", stamp_ns, detail)
        return []

    def _reached(self, stamp_ns: int) -> list:
        t = self.target
        assert t is not None
        plan = t.plan
        if plan is None or t.step == len(plan.steps) - 1:
            return self._finish("succeeded", stamp_ns)
        nxt = plan.steps[t.step + 1]
        if nxt.cam in self.cams:  # this controller drives the next step too
            out = [self._cmd(0.0, 0.0, stamp_ns, t.cam)]
            self.target = None
            return out + self._take(nxt.cam, nxt.u, nxt.v, plan.goal_id, stamp_ns, plan,
                                    t.step + 1, through=t.step + 2 < len(plan.steps))
        return self._finish("handover", stamp_ns,
                            f"reached step {t.step} in {t.cam}; {nxt.cam} takes over")

    def check_lost(self):
        t = self.target
        if t is None or not t.active:
            return None
        if self.clock() - t.ref_wall > self.settings.wall_timeout_s:
            self.ctx.log.warning("%s: no seen detection for %.1f s of wall-clock time", t.cam,
                                 self.settings.wall_timeout_s)
            return self._finish("failed", t.last_stamp, "lost")
        return None


PREPARE_PERIOD_S = 0.05  # s, between two handover-point fields built ahead while idle


def _field_key(u: float, v: float) -> tuple[float, float]:
    """The key a target pixel's field is kept under (a Plan's step and the planner's Goal
    for the same point, through msgpack, round to the same key)."""
    return round(u, 2), round(v, 2)


GOAL_DETECTION_AGE_NS = 500_000_000  # a detection this much older than a goal is not acted on

KEEP_GOAL_REGION = 0.5  # the eroded goal region must keep this share of the stored one


def _goal_region_area(mask: np.ndarray, u: float, v: float) -> int:
    """Pixels of the connected free region of ``mask`` that holds (or is nearest) (u, v)."""
    _n, labels = cv2.connectedComponents((mask > 0).astype(np.uint8), connectivity=8)
    row = min(max(round(v), 0), mask.shape[0] - 1)
    col = min(max(round(u), 0), mask.shape[1] - 1)
    label = labels[row, col]
    if label == 0:
        free = np.argwhere(labels > 0)
        if not len(free):
            return 0
        nearest = free[np.argmin(((free - (row, col)) ** 2).sum(1))]
        label = labels[tuple(nearest)]
    return int(np.count_nonzero(labels == label))


def _robot_width_px(state: CameraState, det: Detection) -> float | None:
    """The robot's width in px where it is: the install's measure at its row (robust to a box
    cut by the image border), else the detected box's width."""
    if state.robot_width is not None:
        width = 2.0 * float(state.robot_width.at(det.center[1]))
        if width > 0:
            return width
    if det.bbox is None:
        return None
    return max(0.0, det.bbox[2] - det.bbox[0]) or None


def _robot_width(meta: dict) -> RobotWidth | None:
    """The sidecar's ``robot_width`` [a, b] (half-width a + b * row px), if well formed."""
    value = meta.get("robot_width")
    if (isinstance(value, list) and len(value) == 2
            and all(isinstance(x, int | float) and math.isfinite(x) for x in value)):
        return RobotWidth(float(value[0]), float(value[1]))
    return None


def _traversal(goal_id: str) -> str | None:
    """The traversal a planner's step goal belongs to (``<traversal>#<step>``), else None."""
    head, sep, _step = goal_id.partition("#")
    return head if sep and head else None




def main(argv: list[str] | None = None) -> int:
    import sys

    args = merge_repeated_flag(list(sys.argv[1:] if argv is None else argv), "--cam")

    def factory(cfg: ControllerOperatorSettings) -> Controller:
        if not cfg.cam:
            raise ValueError("give at least one --cam to control")
        return Controller(cfg)

    return runtime.main(factory, args, role="controller", settings=ControllerOperatorSettings,
                        description=__doc__)
