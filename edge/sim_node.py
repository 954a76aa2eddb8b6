"""``relay run sim SCENARIO``: the simulated building as a process on the bus.

It stands in for every camera edge and for the robot edge at once, on exactly their keys:

* frames: each camera publishes :class:`Frame` on ``<prefix>/cam/<cam>/frame`` at its own
  frame rate, stamped with the *simulated* capture time;
* commands: the robot takes :class:`CmdVel` on ``<prefix>/robot/<rid>/cmd_vel`` through the
  same :class:`SafetyGovernor` (speed limits, 0.5 s watchdog) a real robot edge uses, after
  a configurable command latency;
* ground truth goes only to ``<prefix>/sim/**`` (``sim/truth`` with every frame tick,
  ``sim/collision`` on contact), for scoring and tests. The system never reads it.

Clocks:

* ``realtime``: simulated time follows the wall clock; frames come at each camera's rate.
* ``fast``: simulated time runs as fast as the pipeline keeps up, in lockstep. After the
  frames of one tick are published the simulator waits (at most ``step_timeout_s`` of wall
  time, counted when exceeded) until (a) every published frame of a camera whose
  detector answers has its :class:`Detection` (same camera and seq), and (b) while the
  robot's :class:`Status` says it is being driven, a :class:`CmdVel` from the camera in
  control stamped at or after the tick has arrived whenever that camera was in the tick.
  Then physics advances to the next tick. Commands take effect ``command_latency_s`` of
  simulated time after they arrive, so with one seed two runs produce the same trajectory.
  Frames are published reliably in this mode (lockstep keeps at most one tick in flight).

  "A camera whose detector answers": one with a frame subscriber at start-up (the
  simulator waits up to ``step_timeout_s`` for them), or one whose detections have been
  seen since. A camera whose detections stop coming costs one timeout and is then no
  longer awaited until they resume; a subscriber that never answers (a viewer, a
  recorder) costs at most one timeout.

  Engagement counts from the tick after the status arrives, so whoever drives announces
  ``driving`` at least one frame before its first command (the planner does, with the
  plan); the runtime keeps the arrival order across keys, so a status sent before a
  detection is seen before it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

from edge.drivers.base import GovernorConfig, SafetyGovernor
from edge.robot import RobotEdgeCore
from edge.sim.render import encode_jpeg
from edge.sim.scenario import SCENARIO_DIR, load_scenario, shipped_scenarios
from edge.sim.world import World
from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import (
    CmdVel,
    Detection,
    Frame,
    SimCameraTruth,
    SimCollision,
    SimDrive,
    SimPlace,
    SimTruth,
    Status,
)

CLOCKS = ("realtime", "fast")
ENGAGED_STATES = ("driving", "handover")
CONTROL_PERIOD_NS = 10_000_000  # governor/physics control step: 10 ms


def resolve_scenario(name: str) -> Path:
    """A path, or the name of a shipped scenario (``default``, ``two_rooms``, ...)."""
    path = Path(name)
    if path.is_file() or (SCENARIO_DIR / f"{name}.json5").is_file():
        return path if path.is_file() else SCENARIO_DIR / f"{name}.json5"
    known = ", ".join(p.stem for p in shipped_scenarios())
    raise ValueError(f"scenario {name!r} is neither a file nor a shipped scenario ({known})")


@dataclass(frozen=True)
class SimSettings:
    scenario: str = setting("default", "scenario file, or a shipped scenario's name")
    robot: str = setting("tb2", "robot id (its cmd_vel key)")
    clock: str = setting("realtime", "realtime | fast (lockstep with the pipeline)")
    seed: int | None = setting(None, "random seed (default: the scenario's)")
    cameras: tuple[str, ...] = setting((), "publish only these cameras (default: all)")
    command_latency_s: float = setting(0.05, "delay before a command acts (s, sim time)")
    watchdog_s: float = setting(0.5, "stop the base after this long without commands (s)")
    step_timeout_s: float = setting(2.0, "fast clock: longest wall wait for the pipeline (s)")
    duration_s: float = setting(0.0, "stop after this much simulated time (s); 0 = never")
    start: tuple[float, ...] = setting((), "start pose x y theta_deg (m, m, deg)")
    publish_truth: bool = setting(True, "publish ground truth under <prefix>/sim/")
    robot_edge: str = setting("internal", "internal: take cmd_vel here; external: take "
                              "governed commands from `relay run edge-robot --backend sim`")

    def __post_init__(self) -> None:
        check_name(self.robot, "robot id")
        if self.robot_edge not in ("internal", "external"):
            raise ValueError(f"robot_edge must be internal or external, got {self.robot_edge!r}")
        if self.robot_edge == "external" and self.clock != "realtime":
            # The external edge's watchdog runs on its own wall clock.
            raise ValueError("robot_edge external needs clock realtime")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        for name in ("command_latency_s", "duration_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 s")
        if self.watchdog_s <= 0 or self.step_timeout_s <= 0:
            raise ValueError("watchdog_s and step_timeout_s must be > 0 s")
        if self.start and len(self.start) != 3:
            raise ValueError("start needs three numbers: x (m) y (m) theta (deg)")


class SimNode:
    role = "sim"

    def __init__(self, settings: SimSettings, world: World | None = None,
                 wall_clock=time.monotonic) -> None:
        self.settings = settings
        self.world = world or World.from_scenario(
            load_scenario(resolve_scenario(settings.scenario)), settings.seed)
        unknown = sorted(set(settings.cameras) - set(self.world.camera_ids))
        if unknown:
            raise ValueError(f"unknown camera(s) {', '.join(unknown)}; this scenario has "
                             f"{', '.join(self.world.camera_ids)}")
        self.cams = list(settings.cameras or self.world.camera_ids)
        if settings.start:
            x, y, theta_deg = settings.start
            self.world.place_robot(x, y, math.radians(theta_deg))
        spec = self.world.scenario.robot
        # The simulated robot's edge: the same ordering, limits and watchdog as a real one.
        self.edge_core = RobotEdgeCore(SafetyGovernor(GovernorConfig(
            max_linear=spec.max_linear, max_angular=spec.max_angular,
            timeout_s=settings.watchdog_s)), WorldBase(self.world))
        self.wall_clock = wall_clock
        self.seq = dict.fromkeys(self.cams, 0)
        self.cam_order = {cam: i for i, cam in enumerate(self.cams)}  # a tick's truth order
        self.period_ns = {c: round(1e9 / self.world.camera(c).fps) for c in self.cams}
        self.next_frame_ns = dict.fromkeys(self.cams, self.world.time_ns)
        self.pending_cmds: list[tuple[int, CmdVel | SimDrive]] = []  # (apply at sim ns, cmd)
        self.last_drive_ns = 0  # external robot edge: when its last command acted
        self.next_control_ns = self.world.time_ns
        self.reported_collisions = 0
        self.engaged = False
        self.control_cam = ""
        # fast clock barrier
        self.awaiting: set[tuple[str, int]] = set()
        self.detected_cams: set[str] = set()  # cameras whose detector has answered
        self.await_cmd_from: int | None = None  # tick stamp a command must reach
        self.barrier_since = 0.0
        # fast clock: the cameras of the tick being published, one frame per pump, the camera
        # in control first (its detector and controller work while the others render)
        self.tick_queue: list[str] = []
        self.tick_truths: list[SimCameraTruth] = []
        self.lockstep_timeouts = 0
        self.ticks = 0
        self.wall_start: float | None = None
        self.first_pump_wall: float | None = None

    # --- wiring --------------------------------------------------------------------------
    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        k = ctx.keys
        if self.settings.robot_edge == "external":
            ctx.subscribe(k.sim("robot", self.settings.robot, "drive"), SimDrive,
                          self.on_drive)
        else:
            ctx.subscribe(k.cmd_vel(self.settings.robot), CmdVel, self.on_cmd_vel)
        ctx.subscribe(k.status(self.settings.robot), Status, self.on_status)
        # Scorer/installer only: put the robot somewhere (a sim key, never an operator's).
        ctx.subscribe(k.sim("robot", self.settings.robot, "place"), SimPlace, self.on_place)
        if ctx.bus is not None:  # a token per camera: the graph follows each one's availability
            self.cam_tokens = [ctx.bus.token(k.cam_alive(cam)) for cam in self.cams]
        if self.settings.clock == "fast":
            ctx.reliable_frames = True  # lockstep paces the frames: losing one stalls a tick
            ctx.subscribe(k.detection(), Detection, self.on_detection)
            ctx.every(0.0005, self.pump_fast)
        else:
            ctx.every(0.005, self.pump_realtime)

    def on_start(self) -> None:
        if self.settings.clock != "fast":
            return
        # Give an already running pipeline the chance to be seen before the first tick, so
        # that tick is awaited like every other (a pipeline that joins later is awaited from
        # the tick after it is seen).
        deadline = self.wall_clock() + self.settings.step_timeout_s
        for cam in self.cams:
            remaining = max(0.0, deadline - self.wall_clock())
            if self.ctx.wait_for_subscribers(self.ctx.keys.frame(cam), remaining):
                self.detected_cams.add(cam)  # presumed to answer until a timeout says not
            else:
                self.ctx.log.info("no subscriber for camera %s yet; not waiting for it", cam)

    def on_stop(self) -> None:
        wall = self.wall_clock() - self.first_pump_wall if self.first_pump_wall else 0.0
        self.ctx.log.info("simulated %.2f s in %.2f s wall: %d ticks, %d lockstep timeouts",
                          self.world.time_ns / 1e9, wall, self.ticks, self.lockstep_timeouts)

    # --- inputs --------------------------------------------------------------------------
    def on_cmd_vel(self, key: str, cmd: CmdVel) -> None:
        if cmd.robot != self.settings.robot:
            raise ValueError(f"command for robot {cmd.robot!r} on {key}")
        apply_at = self.world.time_ns + round(self.settings.command_latency_s * 1e9)
        self.pending_cmds.append((apply_at, cmd))  # ordering is checked when it acts
        from_control = not self.control_cam or cmd.cam == self.control_cam
        if (self.await_cmd_from is not None and from_control
                and cmd.stamp_ns >= self.await_cmd_from):
            self.await_cmd_from = None
        self.control_cam = cmd.cam or self.control_cam

    def on_drive(self, key: str, drive: SimDrive) -> None:
        """A governed command from an external robot edge: acts after the latency."""
        if drive.robot != self.settings.robot:
            raise ValueError(f"drive command for robot {drive.robot!r} on {key}")
        apply_at = self.world.time_ns + round(self.settings.command_latency_s * 1e9)
        self.pending_cmds.append((apply_at, drive))

    def on_status(self, key: str, status: Status) -> None:
        # Engagement counts from the next tick on (see the module docstring).
        self.engaged = status.state in ENGAGED_STATES
        if self.engaged:
            self.control_cam = status.cam or self.control_cam
        else:
            self.await_cmd_from = None

    def on_place(self, key: str, place: SimPlace) -> None:
        if place.robot != self.settings.robot:
            raise ValueError(f"place for robot {place.robot!r} on {key}")
        if not all(math.isfinite(c) for c in (place.x, place.y, place.theta)):
            raise ValueError(f"place: pose must be finite, got {place}")
        if not self.world.is_reachable(place.x, place.y):
            raise ValueError(f"place: ({place.x:.2f}, {place.y:.2f}) m is not reachable floor")
        self.pending_cmds.clear()  # commands sent before the move do not act after it
        self.world.place_robot(place.x, place.y, place.theta)
        self.world.set_command(0.0, 0.0)

    def on_detection(self, key: str, det: Detection) -> None:
        self.awaiting.discard((det.cam, det.seq))
        self.detected_cams.add(det.cam)

    # --- clocks --------------------------------------------------------------------------
    def pump_realtime(self):
        now = self.wall_clock()
        self.first_pump_wall = self.first_pump_wall or now
        if self.wall_start is None:
            self.wall_start = now - self.world.time_ns / 1e9
        target_ns = round((now - self.wall_start) * 1e9)
        return self._advance_to(target_ns)

    def pump_fast(self):
        self.first_pump_wall = self.first_pump_wall or self.wall_clock()
        if self.tick_queue:  # the tick's next frame, published before the next is rendered
            out = self._next_frame()
            self.barrier_since = self.wall_clock()
            return out
        if self.awaiting or self.await_cmd_from is not None:
            if self.wall_clock() - self.barrier_since < self.settings.step_timeout_s:
                return None
            self.lockstep_timeouts += 1
            if self.lockstep_timeouts <= 3 or self.lockstep_timeouts % 100 == 0:
                self.ctx.log.warning(
                    "lockstep timeout #%d at t=%.2f s: still waiting for %s%s",
                    self.lockstep_timeouts, self.world.time_ns / 1e9,
                    sorted(self.awaiting) or "", " and a command" if self.await_cmd_from
                    is not None else "")
            # A detector that stopped answering is awaited again once it answers again.
            self.detected_cams -= {cam for cam, _seq in self.awaiting}
            self.awaiting.clear()
            self.await_cmd_from = None
        target_ns = min(self.next_frame_ns.values())
        out = self._advance_to(target_ns)
        self.barrier_since = self.wall_clock()
        return out

    # --- simulation ----------------------------------------------------------------------
    def _advance_to(self, target_ns: int) -> list:
        """Step physics to ``target_ns`` and publish every frame that falls due."""
        out: list = []
        world = self.world
        while True:
            due_cams = [c for c in self.cams if self.next_frame_ns[c] <= world.time_ns]
            if due_cams and self.settings.clock == "fast":
                # Physics waits for the tick: its frames come from the next pumps, one each.
                self._begin_tick(due_cams)
                out.extend(self._next_frame())
                break
            if due_cams:
                out.extend(self._publish_tick(due_cams))
            if world.time_ns >= target_ns:
                break
            next_event = min(target_ns, self.next_control_ns, min(self.next_frame_ns.values()),
                             *(t for t, _ in self.pending_cmds))
            next_event = max(next_event, world.time_ns + 1)
            if world.time_ns >= self.next_control_ns or any(
                    t <= world.time_ns for t, _ in self.pending_cmds):
                self._control()
            world.step((next_event - world.time_ns) / 1e9)
            world.time_ns = next_event  # integer schedule: no float drift
            if self._stop_due():
                break
        out.extend(self._collisions())
        return out

    def _control(self) -> None:
        now_ns = self.world.time_ns
        due = [c for t, c in self.pending_cmds if t <= now_ns]
        self.pending_cmds = [(t, c) for t, c in self.pending_cmds if t > now_ns]
        for cmd in due:
            if isinstance(cmd, SimDrive):
                self.last_drive_ns = now_ns
                self.world.set_command(cmd.v, cmd.w)
            else:
                self.edge_core.on_command(cmd, now_ns / 1e9)
        if self.settings.robot_edge == "internal":
            self.edge_core.tick(now_ns / 1e9)
        elif now_ns - self.last_drive_ns > self.settings.watchdog_s * 1e9:
            self.world.set_command(0.0, 0.0)  # the external edge went quiet
        while self.next_control_ns <= now_ns:
            self.next_control_ns += CONTROL_PERIOD_NS

    def _stop_due(self) -> bool:
        limit = self.settings.duration_s
        if limit and self.world.time_ns >= round(limit * 1e9):
            self.ctx.log.info("simulated %.1f s; stopping", self.world.time_ns / 1e9)
            self.ctx.stop(0)
            return True
        return False

    def _publish_tick(self, cams: list[str]) -> list:
        """Every frame of a tick at once (the realtime clock)."""
        self._begin_tick(cams)
        out = []
        while self.tick_queue:
            out.extend(self._next_frame())
        return out

    def _begin_tick(self, cams: list[str]) -> None:
        """Queue a tick's frames (the camera in control first) and, on the fast clock, await
        a command for it when that camera is among them."""
        control = self.control_cam if self.control_cam in cams else None
        self.tick_queue = ([control] if control else []) + [c for c in cams if c != control]
        self.tick_truths = []
        if self.settings.clock == "fast" and self.engaged and control:
            self.await_cmd_from = self.world.time_ns

    def _next_frame(self) -> list:
        """The queued tick's next frame, and its truth after the last one."""
        out = self._publish_frame(self.tick_queue.pop(0))
        if not self.tick_queue:
            out.extend(self._end_tick())
        return out

    def _publish_frame(self, cam: str) -> list:
        world = self.world
        model = world.camera(cam)
        jpeg = encode_jpeg(world.render(cam), world.scenario.sensor.jpeg_quality)
        frame = Frame(cam=cam, seq=self.seq[cam], stamp_ns=world.time_ns, width=model.width,
                      height=model.height, jpeg=jpeg)
        key = self.ctx.keys.frame(cam)
        if (self.settings.clock == "fast" and cam in self.detected_cams
                and self.ctx.has_subscribers(key)):
            self.awaiting.add((cam, frame.seq))
        self.seq[cam] += 1
        self.next_frame_ns[cam] += self.period_ns[cam]
        if self.settings.publish_truth:
            t = world.truth(cam)
            self.tick_truths.append(SimCameraTruth(
                cam=cam, visible=t.visible, visible_fraction=float(t.visible_fraction),
                bbox=tuple(map(float, t.bbox)) if t.bbox else None,
                center=tuple(map(float, t.center)) if t.center else None,
                heading=float(t.heading_img) if t.heading_img is not None else None))
        return [(key, frame)]

    def _end_tick(self) -> list:
        world = self.world
        self.ticks += 1
        if not self.settings.publish_truth:
            return []
        truths = tuple(sorted(self.tick_truths, key=lambda t: self.cam_order[t.cam]))
        return [(self.ctx.keys.sim("truth"), SimTruth(
            robot=self.settings.robot, stamp_ns=world.time_ns,
            pose=tuple(map(float, world.robot_pose())),
            velocity=tuple(map(float, world.robot_velocity())), cams=truths,
            collisions=len(world.collisions)))]

    def _collisions(self) -> list:
        new = self.world.collisions[self.reported_collisions:]
        self.reported_collisions = len(self.world.collisions)
        out = []
        for c in new:
            self.ctx.log.warning("collision at t=%.2f s with %s", c.time_ns / 1e9, c.obstacle)
            if self.settings.publish_truth:
                out.append((self.ctx.keys.sim("collision"), SimCollision(
                    robot=self.settings.robot, stamp_ns=c.time_ns,
                    pose=tuple(map(float, c.pose)), obstacle=c.obstacle)))
        return out


class WorldBase:
    """The simulated base as a :class:`~edge.drivers.base.BaseDriver`."""

    def __init__(self, world: World) -> None:
        self.world = world

    def send(self, v: float, w: float) -> None:
        self.world.set_command(v, w)

    def stop(self) -> None:
        self.world.set_command(0.0, 0.0)

    def close(self) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-"):  # `relay run sim SCENARIO [...]`
        argv = ["--scenario", argv[0], *argv[1:]]
    return runtime.main(SimNode, argv, role="sim", settings=SimSettings, description=__doc__)
