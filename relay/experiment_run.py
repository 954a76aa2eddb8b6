"""``relay experiment``: the paper's experiment end to end on the learned system, over the bus.

    relay experiment [--scenario default] [--dir DIR] [--cycles N] [--seed S]
                     [--cycle 7 5 3 ...] [--csv F] [--json F]

Preparation, each step cached under ``DIR`` (default ``experiment/<scenario>``) and skipped
when still valid:

1. detectors: ``relay install`` of every camera, in-process against the simulator
   (``DIR/models/<cam>.pt``; the installer's manifests decide what is reused);
2. drivable masks: :func:`relay.drivable.segment_drivable` from each camera's prompt pixel
   on frames the simulator renders with the robot out of that camera's view
   (``DIR/masks/<cam>.png`` + sidecar);
3. the handover graph: router + simulator (fast clock) + detector + co-detection + graph
   service over the bus; per camera the robot is set down where it and another camera
   see it (as an installer would start near a doorway) and random-walks in the camera's
   drivable region under that camera's learned detector (:func:`relay.install.network_walk`), until
   every camera has handover edges and the cycle's cameras reach each other, or
   ``--graph-wall-s`` passes (``DIR/graph/graph.json``).

Then the protocol (:func:`relay.experiment.run_protocol`) with the planner and the
controllers on the bus: the learned detectors, masks and graph only. The scorer
(:class:`BusRunner`) alone reads ground truth: it picks each destination (a free floor point
well inside the camera's view, its projected pixel), sets the robot down before the first
traversal (``sim/robot/<rid>/place``), counts ``sim/collision`` and measures the final
error on ``sim/truth``. Every process is stopped at the end and on Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import math
import os
import random
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relay.atomic import write_atomic
from relay.experiment import (
    DESTINATION_CYCLE,
    Destination,
    ExperimentError,
    ExperimentResult,
    Leg,
    TraversalRecord,
    run_protocol,
    thin_path,
)
from relay.interrupts import interrupts_handled

END_STATES = ("succeeded", "failed", "aborted")
ROBOT = "tb2"
GRAPH_STATE_VERSION = 1
GRAPH_WALK_MARGIN_PX = 12  # px the graph walks keep inside the learned masks (see _learn_graph)
MASK_FRAMES = 5  # frames whose median is segmented, as `relay run drivable-setup` does
# Frames of the mask are this far apart (s of simulated time): each its own sensor noise and
# flicker, as a live camera's are, so that their median suppresses the noise (five renders
# of one instant are one frame five times, and cost some cameras 20-35 % false floor).
MASK_FRAME_GAP_S = 0.1
# Stored with each mask: a cached mask made another way (before MASK_FRAME_GAP_S) is redone.
MASK_RECIPE = 2
TARGET_CLEARANCE_M = 0.45  # destinations this far from obstacles (eval_relay's choice)
TARGET_MARGIN_PX = 40.0  # and the whole robot this far inside the image
SETTLE_S = 1.0  # sim time watched after the outcome (the last stop acts) before scoring
PLACE_SETTLE_S = 0.3  # sim time after a placement shows before the robot is used, at least


class RunError(RuntimeError):
    """Something the experiment cannot do; the message is one user-facing line."""


@dataclass
class Settings:
    scenario: str = "default"
    dir: Path = Path("experiment/default")
    cycles: int = 1
    seed: int = 0
    cycle: tuple[str, ...] = ()  # default: the paper's for `default`, else every camera
    collect: list[str] = field(default_factory=list)  # relay install --collect KEY=VALUE
    train: list[str] = field(default_factory=list)  # relay install --train KEY=VALUE
    walk_frames: int = 300  # frames per graph-learning walk of one camera
    graph_wall_s: float = 900.0  # give up learning the graph after this (wall s)
    traversal_wall_s: float = 900.0  # one traversal longer than this (wall s) fails
    step_timeout_s: float = 5.0  # the simulator's lockstep wait (a loaded machine)
    csv: Path | None = None
    json: Path | None = None
    record: Path | None = None  # Rerun recording of the protocol (relay run viz --save)
    install_jobs: int | None = None  # cameras installed at once (None: one per core, <= 4)
    detector_args: tuple[str, ...] = ()  # extra flags of `relay run detector`
    controller_args: tuple[str, ...] = ()  # extra flags of `relay run controller`
    planner_args: tuple[str, ...] = ()  # extra flags of `relay run planner`


def default_cycle(scenario: str, cameras: Sequence[str]) -> tuple[str, ...]:
    """The paper's cycle where its cameras exist, else every camera once in order."""
    if set(DESTINATION_CYCLE) <= set(cameras):
        return DESTINATION_CYCLE
    return tuple(cameras)


# -- processes ------------------------------------------------------------------------------------

class Stack:
    """Child ``relay`` processes on one router, their output in ``log_dir/<name>.log``.

    :meth:`close` stops them in reverse order of start: SIGINT (a clean stop), then SIGKILL
    for any that has not exited after ``grace_s``. Once it has begun, an interrupt (SIGINT,
    SIGTERM: a second Ctrl-C, a kill after the first) cuts the grace short, but every child
    is still stopped and waited for before the interrupt is raised: raised at once, it
    would leave the rest running.
    """

    def __init__(self, log_dir: Path, grace_s: float = 10.0) -> None:
        self.log_dir = log_dir
        self.grace_s = grace_s
        self.procs: list[tuple[str, subprocess.Popen]] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def start(self, name: str, *args: str) -> subprocess.Popen:
        env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
        out = open(self.log_dir / f"{name}.log", "ab")  # noqa: SIM115 - the child owns it
        try:
            # A process group of its own: a Ctrl-C at the terminal reaches only us, and we
            # stop the children in order.
            proc = subprocess.Popen([sys.executable, "-m", "relay", *args], stdout=out,
                                    stderr=subprocess.STDOUT, env=env, start_new_session=True)
        finally:
            out.close()
        self.procs.append((name, proc))
        # For whoever checks afterwards that nothing was left running (the e2e test).
        write_atomic(self.log_dir / "pids.json", json.dumps(
            {n: p.pid for n, p in self.procs}).encode())
        return proc

    def check(self) -> None:
        """RunError naming a child that has exited."""
        for name, proc in self.procs:
            if proc.poll() is not None:
                raise RunError(f"process {name} exited with code {proc.returncode}; see "
                               f"{self.log_dir / (name + '.log')}")

    def stop(self, name: str) -> None:
        for i, (n, proc) in enumerate(self.procs):
            if n == name:
                self._stop([proc])
                del self.procs[i]
                return

    def _stop(self, procs: list[subprocess.Popen]) -> None:
        hurry = threading.Event()  # an interrupt came while stopping
        with interrupts_handled(hurry.set):
            for proc in procs:
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            deadline = time.monotonic() + self.grace_s
            for proc in procs:
                while (proc.poll() is None and not hurry.is_set()
                       and time.monotonic() < deadline):
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        proc.wait(0.1)
                if proc.poll() is None:
                    proc.kill()
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        proc.wait(10)  # one stuck in the kernel: go on with the others
        if hurry.is_set():
            raise KeyboardInterrupt

    def close(self) -> None:
        self._stop([p for _n, p in reversed(self.procs)])
        self.procs.clear()


# -- preparation ----------------------------------------------------------------------------------

def install_detectors(s: Settings, cameras: Sequence[str], say: Callable[[str], None]) -> None:
    from relay.detector.collect import CollectSettings
    from relay.detector.train import TrainSettings
    from relay.install import (
        ProgressBar,
        apply_overrides,
        check_settings,
        default_jobs,
        install_many,
    )

    collect = apply_overrides(CollectSettings(), s.collect, "--collect")
    train = apply_overrides(TrainSettings(), s.train, "--train")
    check_settings(collect, train)
    jobs = default_jobs() if s.install_jobs is None else s.install_jobs
    results = install_many(s.dir, list(cameras), collect, train, s.scenario, jobs, say,
                           ProgressBar())
    failed = {cam: r for cam, r in results.items() if isinstance(r, str)}
    if failed:
        raise RunError("install of " + "; ".join(f"camera {c}: {e}" for c, e in
                                                  failed.items()))


def detector_shards(cameras: Sequence[str], n: int) -> list[list[str]]:
    """``cameras`` dealt round-robin into at most ``n`` non-empty shards."""
    n = max(1, min(n, len(cameras)))
    return [list(cameras[i::n]) for i in range(n)]


def hide_robot(world: Any, cam: str) -> None:
    """Move the simulated robot to reachable floor where ``cam`` sees none of it."""
    fm = world.floor_map
    h, w = fm.room.shape
    for iy in range(0, h, max(1, round(0.5 / fm.res))):
        for ix in range(0, w, max(1, round(0.5 / fm.res))):
            x, y = fm.x0 + (ix + 0.5) * fm.res, fm.y0 + (iy + 0.5) * fm.res
            if not world.is_reachable(x, y):
                continue
            try:
                world.place_robot(x, y, 0.0)
            except ValueError:
                continue
            if not world.truth(cam).visible:
                return
    raise RunError(f"camera {cam} sees every reachable floor point; cannot segment its "
                   "floor without the robot in view")


def make_masks(s: Settings, world: Any, cameras: Sequence[str],
               say: Callable[[str], None]) -> None:
    """``DIR/masks/<cam>.png`` from the scenario's prompt pixel (kept when still valid)."""
    from relay.detector.collect import load_kind
    from relay.drivable import (
        DrivableError,
        RobotWidth,
        load_mask,
        save_mask,
        segment_drivable,
    )

    for cam in cameras:
        path = s.dir / "masks" / f"{cam}.png"
        spec = world.scenario.camera(cam)
        prompt = [float(spec.prompt[0]), float(spec.prompt[1])]
        # The robot's width per image row, from the install's labelled spins, goes into the
        # mask's sidecar: the controller keeps the robot's centre that far from the edge.
        spins = load_kind(s.dir / "data" / cam, "spins")
        try:
            width = RobotWidth.fit(np.concatenate([c["centers"] for c in spins]),
                                   np.concatenate([c["boxes"] for c in spins]))
        except (DrivableError, ValueError) as exc:
            raise RunError(f"camera {cam}: the robot's width from its spins: {exc}") from None
        robot_width = [round(width.a, 3), round(width.b, 5)]
        with contextlib.suppress(DrivableError):
            _mask, meta = load_mask(path)
            if (meta.get("cam"), meta.get("prompt"), meta.get("scenario"),
                    meta.get("robot_width"), meta.get("recipe")) == (
                        cam, prompt, s.scenario, robot_width, MASK_RECIPE):
                continue
        hide_robot(world, cam)
        world.set_command(0.0, 0.0)
        frames = []
        for _ in range(MASK_FRAMES):
            frames.append(world.render(cam))
            world.step(MASK_FRAME_GAP_S)  # the robot stands (hidden); new noise and flicker
        try:
            floor = segment_drivable(frames, prompt)
        except DrivableError as exc:
            raise RunError(f"drivable mask of camera {cam}: {exc}") from None
        save_mask(path, floor, {"cam": cam, "prompt": prompt, "backend": "region-grow",
                                "scenario": s.scenario, "robot_width": robot_width,
                                "recipe": MASK_RECIPE})
        say(f"camera {cam}: drivable mask {path} ({100 * np.count_nonzero(floor) / floor.size:.0f}"
            " % of the image)")


def model_versions(s: Settings, cameras: Sequence[str]) -> dict[str, Any]:
    from relay.install import checkpoint_output, file_digest

    out = {}
    for cam in cameras:
        path = s.dir / "models" / f"{cam}.pt"
        out[cam] = {**checkpoint_output(path, cam), "digest": file_digest(path)}
    return out


def mask_digests(s: Settings, cameras: Sequence[str]) -> dict[str, str]:
    from relay.install import file_digest

    return {cam: file_digest(s.dir / "masks" / f"{cam}.png") for cam in cameras}


def graph_complete(graph: Any, cycle: Sequence[str]) -> list[str]:
    """What the graph still lacks: cameras without edges, cycle cameras that do not reach
    each other ([] when complete)."""
    out_edges: dict[str, set[str]] = {n: set() for n in graph.nodes}
    for e in graph.edges:
        out_edges.setdefault(e.src, set()).add(e.dst)
    missing = [f"camera {n} has no edges" for n in graph.nodes if not out_edges.get(n)]
    for src in dict.fromkeys(cycle):
        seen, todo = {src}, [src]
        while todo:
            for nxt in out_edges.get(todo.pop(), ()):
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        missing += [f"no route {src}->{dst}" for dst in dict.fromkeys(cycle)
                    if dst not in seen]
    return missing


def next_walk_camera(cameras: Sequence[str], graph: Any, walks: dict[str, int]) -> str:
    """The camera the graph's next random walk drives in: one without handover edges while
    there is one, else any (routes still missing); among those the one walked least so far
    (``walks``: walks per camera), the first in ``cameras`` on a tie. Chosen again after
    every walk: a walk gives edges to both cameras of its co-detections, so a camera next
    in a fixed order often has its edges already, and walking it adds nothing."""
    linked = {e.src for e in graph.edges} if graph is not None else set()
    pool = [c for c in cameras if c not in linked] or list(cameras)
    return min(pool, key=lambda c: (walks.get(c, 0), cameras.index(c)))


# -- the bus side ---------------------------------------------------------------------------------

class Watch:
    """What the scorer follows on the bus: statuses, commands, truth, collisions."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.statuses: list[Any] = []
        self.status_wall: list[float] = []  # wall arrival of each of ``statuses``
        self.moves: list[tuple[float, Any]] = []  # (wall arrival, moving CmdVel)
        self.truth: Any = None
        self.collisions = 0
        # (stamp ns, x m, y m, theta rad) of every truth: the robot's true path, logged per
        # traversal against the human's (scoring only, as the rest of the truth here)
        self.poses: list[tuple[int, float, float, float]] = []

    def on_status(self, status: Any, wall: float | None = None) -> None:
        with self.cond:
            self.statuses.append(status)
            self.status_wall.append(time.perf_counter() if wall is None else wall)
            self.cond.notify_all()

    def on_cmd(self, cmd: Any, wall: float) -> None:
        if (cmd.v, cmd.w) != (0.0, 0.0):
            with self.cond:
                self.moves.append((wall, cmd))
                self.cond.notify_all()

    def on_truth(self, truth: Any) -> None:
        with self.cond:
            self.truth = truth
            self.poses.append((truth.stamp_ns, *truth.pose[:3]))
            self.cond.notify_all()

    def on_collision(self) -> None:
        with self.cond:
            self.collisions += 1
            self.cond.notify_all()

    def wait(self, predicate: Callable[[], Any], timeout_s: float) -> Any:
        with self.cond:
            return self.cond.wait_for(predicate, timeout_s)

    def _poses(self, start_ns: int, end_ns: int) -> list[tuple[int, float, float]]:
        with self.cond:
            return [(t, x, y) for t, x, y, _theta in self.poses if start_ns <= t <= end_ns]

    def first_at(self, x: float, y: float, theta: float, since_ns: int) -> int | None:
        """Stamp of the first truth at or after ``since_ns`` with the robot at pose (x, y m,
        theta rad), within 2 cm and 0.05 rad; None if there is none (yet)."""
        with self.cond:
            first = None
            for t, px, py, pth in reversed(self.poses):
                if t < since_ns:
                    break
                if (math.dist((px, py), (x, y)) < 0.02
                        and abs(math.remainder(pth - theta, 2 * math.pi)) < 0.05):
                    first = t
            return first

    def path(self, start_ns: int, end_ns: int) -> list[tuple[float, float]]:
        """The robot's true positions (x, y m) between two stamps."""
        return [(x, y) for _t, x, y in self._poses(start_ns, end_ns)]

    def stopped_s(self, start_ns: int, end_ns: int, speed_m_s: float = 0.02) -> float:
        """Time (s) between two stamps that the robot's true position moved slower than
        ``speed_m_s``: standing, or turning on the spot."""
        out = 0.0
        for (t0, x0, y0), (t1, x1, y1) in itertools.pairwise(self._poses(start_ns, end_ns)):
            dt = (t1 - t0) / 1e9
            if dt > 0 and math.dist((x0, y0), (x1, y1)) < speed_m_s * dt:
                out += dt
        return out

    def outcome(self, goal_id: str) -> Any:
        for st in self.statuses:
            if st.goal_id == goal_id and st.state in END_STATES:
                return st
        return None


def attach(bus: Any, keys: Any, watch: Watch, robot: str,
           clock: Callable[[], float] = time.perf_counter) -> list[Any]:
    """Subscriptions feeding ``watch`` (undeclare the returned handles)."""
    from relay.messages import CmdVel, DecodeError, SimCollision, SimTruth, Status, decode

    def decoder(cls, handler):
        def on_sample(_key: str, payload: bytes) -> None:
            try:
                handler(decode(payload, cls))
            except DecodeError:
                return  # the planner and the sim validate their own; a scorer skips noise
        return on_sample

    return [bus.subscribe(keys.status(robot), decoder(
                Status, lambda st: watch.on_status(st, clock()))),
            bus.subscribe(keys.cmd_vel(robot), decoder(
                CmdVel, lambda c: watch.on_cmd(c, clock()))),
            bus.subscribe(keys.sim("truth"), decoder(SimTruth, watch.on_truth)),
            bus.subscribe(keys.sim("collision"), decoder(SimCollision,
                                                         lambda _c: watch.on_collision()))]


def place(bus: Any, keys: Any, watch: Watch, robot: str, x: float, y: float, theta: float,
          settle_s: float = PLACE_SETTLE_S, timeout_s: float = 30.0) -> None:
    """Set the simulated robot down, and return once the simulator's truth is ``settle_s``
    of message time past the first truth that shows it there (:func:`placement_settled`;
    :func:`placement_settle_s` for a scenario): by then every camera's detector has
    answered frames of the new pose (the fast clock waits for them), so no camera's latest
    sighting is still of the robot where it was. A goal sent at once went to a camera that
    had seen it there: the planner started in that camera and re-planned when it lost the
    robot."""
    from relay.messages import SimPlace, encode

    with watch.cond:
        since_ns = watch.truth.stamp_ns if watch.truth is not None else 0
    bus.publish(keys.sim("robot", robot, "place"), encode(SimPlace(robot, x, y, theta)),
                latest_only=False)
    if not watch.wait(lambda: placement_settled(watch, x, y, theta, since_ns, settle_s),
                      timeout_s):
        raise RunError(f"the simulator did not place the robot at ({x:.2f}, {y:.2f}) m "
                       f"within {timeout_s:g} s")


def placement_settled(watch: Watch, x: float, y: float, theta: float, since_ns: int,
                      settle_s: float) -> bool:
    """Whether the newest truth is at least ``settle_s`` later than the first one since
    ``since_ns`` (the newest when the placement was sent) that shows the robot at the pose."""
    first = watch.first_at(x, y, theta, since_ns)
    return (first is not None and watch.truth is not None
            and watch.truth.stamp_ns >= first + settle_s * 1e9)


def placement_settle_s(scenario: Any) -> float:
    """How long after a placement shows to wait (s): PLACE_SETTLE_S, or two frame periods
    of the scenario's slowest camera where that is longer (its detector must have answered
    a frame taken after the placement)."""
    slowest = min((c.fps for c in scenario.cameras), default=0.0)
    return max(PLACE_SETTLE_S, 2.0 / slowest) if slowest > 0 else PLACE_SETTLE_S


def floor_points(world: Any, cam: str) -> list[tuple[float, float]]:
    """Reachable floor points well inside ``cam``'s view and clear of obstacles."""
    pts = world.viewable_positions(cam, step=0.1, margin_px=TARGET_MARGIN_PX)
    if len(pts) == 0:
        return []
    clear = world.floor_map.clearance_at(pts[:, 0], pts[:, 1]) >= TARGET_CLEARANCE_M
    return [(float(x), float(y)) for x, y in pts[clear]]


def shared_points(world: Any, cam: str, others: Sequence[str]) -> list[tuple[float, float]]:
    """:func:`floor_points` of ``cam`` that one of ``others`` sees whole too: where the
    installer sets the robot down to start a walk (near a handover, as a person would)."""
    shared: set[tuple[float, float]] = set()
    for other in others:
        pts = world.viewable_positions(other, step=0.1, margin_px=TARGET_MARGIN_PX)
        shared |= {(round(float(x), 2), round(float(y), 2)) for x, y in pts}
    return [p for p in floor_points(world, cam) if (round(p[0], 2), round(p[1], 2)) in shared]


def on_learned_floor(world: Any, cam: str, points: Sequence[tuple[float, float]],
                     mask: np.ndarray, clearance_px: float) -> list[tuple[float, float]]:
    """Those of ``points`` (floor, m) where ``cam`` sees the robot's centre at least
    ``clearance_px`` inside its learned drivable ``mask``; all of them when none is.

    A camera's mask can miss floor it sees: camera 7 of ``default`` sees the corridor
    through its door, a floor of another colour that its region grower does not take in,
    and 144 of the 173 places where camera 8 sees the robot too lie there. A graph walk set
    down there pairs detections whose handover point has no clearance in camera 7, which
    the graph service rightly refuses; the main job walked camera 7 four times (about 17 s
    each) before one of its walks crossed the threshold.
    """
    from relay.handover import clearance_map, sample_clearance

    if not points:
        return []
    # The robot's centre as the simulator's truth has it: its base's top, projected.
    z = world.scenario.robot.base_height
    pixels = [world.pixel_of(cam, x, y, z, occluded_ok=True) for x, y in points]
    seen = [i for i, px in enumerate(pixels) if px is not None]
    clear = sample_clearance(clearance_map(mask), np.array([pixels[i] for i in seen]
                                                           ).reshape(-1, 2))
    kept = [points[i] for i, c in zip(seen, clear, strict=True) if c >= clearance_px]
    return kept or list(points)


class BusRunner:
    """A :class:`relay.experiment.TraversalRunner` over the bus (planner + controllers +
    learned detectors), scored on the simulator's truth."""

    def __init__(self, bus: Any, keys: Any, world: Any, masks: dict[str, np.ndarray],
                 watch: Watch, robot: str = ROBOT, traversal_wall_s: float = 900.0,
                 log: Callable[[str], None] = print,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        from relay.human_baseline import HumanBaseline

        self.bus, self.keys, self.world, self.masks = bus, keys, world, masks
        self.watch, self.robot, self.log, self.clock = watch, robot, log, clock
        self.traversal_wall_s = traversal_wall_s
        self.human = HumanBaseline(world.scenario)
        self.destinations: list[Destination] = []
        self.human_row: list[float] | None = None

    def choose_destinations(self, cycle: Sequence[str],
                            rng: random.Random) -> list[Destination]:
        out = []
        for i, cam in enumerate(cycle):
            options = floor_points(self.world, cam)
            for _attempt in range(100):
                if not options:
                    break
                x, y = rng.choice(options)
                try:
                    self.world.place_robot(x, y, rng.uniform(-math.pi, math.pi))
                except ValueError:
                    continue
                t = self.world.truth(cam)
                if not (t.visible and t.visible_fraction >= 0.999):
                    continue
                u, v = map(float, t.center)
                mask = self.masks[cam]
                if mask[min(round(v), mask.shape[0] - 1), min(round(u), mask.shape[1] - 1)]:
                    out.append(Destination(i, cam, u, v, (x, y)))
                    break
            else:
                raise RunError(f"camera {cam}: no free floor point in its view is inside its "
                               "learned drivable region")
            if len(out) != i + 1:
                raise RunError(f"camera {cam} sees no free floor point")
        self.destinations = out
        return out

    def place_at(self, destination: Destination) -> None:
        """Set the robot down at ``destination`` facing as the human baseline's driver
        arrives there from the cycle's previous destination: the first traversal then
        starts as the human row's does, as every later one does."""
        assert destination.world is not None
        yaw = self.human.start_heading(self.destinations, destination.index)
        place(self.bus, self.keys, self.watch, self.robot, *destination.world, yaw,
              settle_s=placement_settle_s(self.world.scenario))

    def traverse(self, leg: Leg) -> TraversalRecord:
        from relay.messages import Goal, encode

        w, dst = self.watch, leg.dst
        goal_id = f"exp-r{leg.run}-{leg.index}-{time.time_ns() % 10**9}"
        with w.cond:
            collisions0, moves0, statuses0 = w.collisions, len(w.moves), len(w.statuses)
            stamp = w.truth.stamp_ns if w.truth is not None else 0
        sent = self.clock()
        self.bus.publish(self.keys.traverse(self.robot),
                         encode(Goal(self.robot, dst.cam, dst.u, dst.v, goal_id, stamp)),
                         latest_only=False)
        if not w.wait(lambda: w.outcome(goal_id), self.traversal_wall_s):
            self._abort(goal_id)
            raise RunError(f"traversal {leg.label} of run {leg.run}: no outcome from the "
                           f"planner within {self.traversal_wall_s:g} s")
        with w.cond:
            final = w.outcome(goal_id)
            moves = [m for m in w.moves[moves0:] if m[1].stamp_ns >= stamp]
            # The first step's controller announcing "driving": the route and its field are
            # computed (the planner's own status comes before the field is built).
            driving = [wall for st, wall in zip(w.statuses[statuses0:],
                                                w.status_wall[statuses0:], strict=True)
                       if st.state == "driving" and st.goal_id.startswith(goal_id + "#")]
        # The traversal ended with the stop at the target (ended_ns), not when the planner
        # judged its success settle_s later.
        end_ns = final.ended_ns or final.stamp_ns
        # The last stop acts after the command latency: score where the robot came to rest.
        w.wait(lambda: w.truth is not None
               and w.truth.stamp_ns >= final.stamp_ns + SETTLE_S * 1e9,
               60.0)
        with w.cond:
            truth = w.truth
            collisions = w.collisions - collisions0
        cam_truth = next((c for c in truth.cams if c.cam == dst.cam), None) if truth else None
        error = (math.dist(cam_truth.center, (dst.u, dst.v))
                 if cam_truth is not None and cam_truth.visible and cam_truth.center
                 else None)
        first_ns = moves[0][1].stamp_ns if moves else end_ns
        first_move_s = (moves[0][0] - sent) if moves else 0.0
        premove_s = (driving[0] - sent) if driving else first_move_s
        reason = final.detail.split(":", 1)[0].strip() if final.state == "failed" else ""
        true_path = w.path(first_ns, end_ns)
        human_m = None
        if leg.src.world is not None and leg.dst.world is not None:
            robot_m, human_m, extra_s = self.human.path_gap(leg.src.world, leg.dst.world,
                                                            true_path)
        record = TraversalRecord(leg.run, leg.index, leg.src.cam, dst.cam, final.state,
                                 max(0.0, (end_ns - first_ns) / 1e9), reason, error,
                                 collisions, max(0.0, premove_s), final.handovers,
                                 first_move_s=max(0.0, first_move_s),
                                 path=thin_path(true_path), human_path_m=human_m)
        self.log(f"run {leg.run} {leg.label}: {final.state} {reason} "
                 f"{record.traversal_s:.1f} s, error "
                 f"{'-' if error is None else f'{error:.1f}'} px, {collisions} collision(s), "
                 f"{final.handovers} handover(s), pre-move {1e3 * record.premove_s:.0f} ms "
                 f"(first move {1e3 * record.first_move_s:.0f} ms)"
                 + (f" ({final.detail})" if final.state != "succeeded" else ""))
        if human_m is not None:
            stopped_s = w.stopped_s(first_ns, end_ns)
            self.log(f"    true path {robot_m:.2f} m vs the human's {human_m:.2f} m "
                     f"({extra_s:+.1f} s at top speed); standing or turning on the spot "
                     f"{stopped_s:.1f} s")
        if final.state != "succeeded":
            with w.cond:
                trail = [st for st in w.statuses
                         if st.goal_id.split("#", 1)[0] == goal_id]
            for st in trail[-12:]:  # how it went wrong: the planner's last statuses
                self.log(f"    {st.state:<9} camera {st.cam or '-'} step {st.step}/{st.steps}: "
                         f"{st.detail}")
        return record

    def _abort(self, goal_id: str) -> None:
        from relay.messages import Goal, encode

        # A goal for no camera stops every controller (the planner's rule).
        with contextlib.suppress(Exception):
            self.bus.publish(self.keys.traverse(self.robot),
                             encode(Goal(self.robot, "", 0.0, 0.0, goal_id + "-stop")),
                             latest_only=False)

    def human_time_s(self, src: Destination, dst: Destination) -> float:
        if self.human_row is None:
            self.human_row = self.human.cycle_times(self.destinations)
        return self.human_row[src.index]


# -- orchestration --------------------------------------------------------------------------------

class Experiment:
    def __init__(self, s: Settings, say: Callable[[str], None] | None = None) -> None:
        from edge.sim.scenario import load_scenario
        from edge.sim.world import World
        from edge.sim_node import resolve_scenario

        if s.cycles < 1:
            raise RunError(f"--cycles must be >= 1, got {s.cycles}")
        for name in ("walk_frames",):
            if getattr(s, name) < 1:
                raise RunError(f"{name} must be >= 1")
        if s.install_jobs is not None and s.install_jobs < 1:
            raise RunError(f"--install-jobs must be >= 1, got {s.install_jobs}")
        for name in ("graph_wall_s", "traversal_wall_s", "step_timeout_s"):
            if not (math.isfinite(getattr(s, name)) and getattr(s, name) > 0):
                raise RunError(f"{name} must be > 0 s")
        self.s = s
        self.say = say or (lambda text: print(text, flush=True))
        self.scenario_path = resolve_scenario(s.scenario)
        self.world = World.from_scenario(load_scenario(self.scenario_path), s.seed)
        self.cameras = list(self.world.camera_ids)
        self.cycle = tuple(s.cycle) or default_cycle(s.scenario, self.cameras)
        unknown = sorted(set(self.cycle) - set(self.cameras))
        if unknown:
            raise RunError(f"cycle cameras {unknown} are not in scenario {s.scenario!r} "
                           f"(cameras: {', '.join(self.cameras)})")
        if len(self.cycle) < 2:
            raise RunError("a cycle needs at least two destinations")
        self.timings: dict[str, float] = {}
        self.graph_path = s.dir / "graph" / "graph.json"
        self.graph_state = s.dir / "graph" / "learned.json"

    # -- steps --------------------------------------------------------------------------------
    def run(self) -> ExperimentResult:
        from relay.bus import ZenohBus, ZenohOptions, free_loopback_endpoint, undeclare_all
        from relay.drivable import load_mask
        from relay.install import default_jobs
        from relay.keys import Keys

        s = self.s
        s.dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        install_detectors(s, self.cameras, self.say)
        self.timings["install_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        make_masks(s, self.world, self.cameras, self.say)
        self.timings["masks_s"] = time.perf_counter() - t1
        masks = {c: load_mask(s.dir / "masks" / f"{c}.png")[0] for c in self.cameras}
        inputs = {"version": GRAPH_STATE_VERSION, "scenario": s.scenario,
                  "models": model_versions(s, self.cameras),
                  "masks": mask_digests(s, self.cameras), "cycle": list(self.cycle)}
        learn = not self._graph_valid(inputs)
        if not learn:
            self.say(f"graph: {self.graph_path}: complete, reused")

        endpoint = free_loopback_endpoint()
        keys = Keys()
        stack = Stack(s.dir / "logs")
        bus = None
        handles: list[Any] = []
        try:
            t2 = time.perf_counter()
            stack.start("router", "router", "--listen", endpoint)
            net = ["--connect", endpoint, "--log-level", "warning"]
            bus = self._open_bus(ZenohBus, ZenohOptions, endpoint)
            watch = Watch()
            handles = attach(bus, keys, watch, ROBOT)
            # One detector process per core (at most 4), each serving a shard of the
            # cameras: inference runs on one thread per process, so shards use every core.
            shards = detector_shards(self.cameras, default_jobs())
            for i, shard in enumerate(shards):
                stack.start(f"detector-{i}" if len(shards) > 1 else "detector", "run",
                            "detector", *net, "--model-dir", str(s.dir / "models"),
                            "--threads", "1", "--cameras", *shard, *s.detector_args)
            for shard in shards:
                self._wait_subscribed(bus, stack, keys.frame(shard[0]), "detector", 120.0)
            graph_dir = s.dir / "graph"
            graph_dir.mkdir(parents=True, exist_ok=True)
            log_file = graph_dir / "codetect.log"
            if learn:
                for stale in (self.graph_path, log_file):
                    stale.unlink(missing_ok=True)  # a new install or masks: a new graph
                shutil.rmtree(graph_dir / "walks", ignore_errors=True)
                stack.start("codetect", "run", "codetect", *net, "--log", str(log_file))
                self._wait_subscribed(bus, stack, keys.detection(self.cameras[0]),
                                      "codetect", 60.0)
            stack.start("graph", "run", "graph", *net, "--graph-file", str(self.graph_path),
                        "--log", str(log_file), "--mask-dir", str(s.dir / "masks"),
                        "--cameras", *self.cameras)
            stack.start("sim", "run", "sim", str(self.scenario_path), *net, "--clock", "fast",
                        "--seed", str(s.seed), "--robot", ROBOT,
                        "--step-timeout-s", str(s.step_timeout_s))
            if not watch.wait(lambda: watch.truth is not None, 120.0):
                stack.check()
                raise RunError("the simulator published no truth within 120 s")
            self.timings["start_s"] = time.perf_counter() - t2
            if learn:
                t3 = time.perf_counter()
                self._learn_graph(bus, keys, watch, stack, masks)
                write_atomic(self.graph_state, json.dumps(inputs, indent=1).encode())
                self.timings["graph_s"] = time.perf_counter() - t3
            if s.record is not None:
                s.record.parent.mkdir(parents=True, exist_ok=True)
                stack.start("viz", "run", "viz", *net, "--save", str(s.record),
                            "--mask-dir", str(s.dir / "masks"), "--image-hz", "5")
                self._wait_ready(bus, keys, stack, "viz", 60.0)
            stack.start("controller", "run", "controller", *net, "--robot", ROBOT,
                        "--cam", *self.cameras, "--mask-dir", str(s.dir / "masks"),
                        "--linear-speed", str(self.world.scenario.robot.max_linear),
                        "--no-follow-plans", *s.controller_args)
            stack.start("planner", "run", "planner", *net, "--robot", ROBOT, *s.planner_args)
            # Ready, not merely subscribed: the viewer subscribes to goals too, so a goal
            # subscriber alone does not mean the controller is listening yet.
            self._wait_ready(bus, keys, stack, "planner", 60.0)
            self._wait_ready(bus, keys, stack, "controller", 60.0)
            t4 = time.perf_counter()
            runner = BusRunner(bus, keys, self.world, masks, watch, ROBOT,
                               s.traversal_wall_s, self.say)
            result = run_protocol(runner, cycle=self.cycle, runs=s.cycles, seed=s.seed)
            self.timings["protocol_s"] = time.perf_counter() - t4
            stack.check()
        finally:
            try:  # an interrupt in here must not skip stopping the processes
                undeclare_all(handles)
                if bus is not None:
                    with contextlib.suppress(Exception):
                        bus.close()
            finally:
                stack.close()
        return result

    def _open_bus(self, bus_cls: Any, options_cls: Any, endpoint: str) -> Any:
        deadline = time.monotonic() + 30.0
        while True:  # the router child takes a moment to listen
            try:
                return bus_cls.open(options_cls(mode="client", connect=(endpoint,),
                                                multicast_scouting=False), "experiment")
            except Exception as exc:
                if time.monotonic() > deadline:
                    raise RunError(f"cannot reach the experiment's router on {endpoint}: "
                                   f"{exc}") from None
                time.sleep(0.2)

    @staticmethod
    def _wait_until(stack: Stack, done: Any, failure: str, timeout_s: float,
                    pause_s: float = 0.0) -> None:
        """Call ``done()`` (it may block a while) until it is true; the operators' processes
        are checked in between, and RunError(failure) after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not done():
            stack.check()
            if time.monotonic() > deadline:
                raise RunError(failure)
            time.sleep(pause_s)

    def _wait_subscribed(self, bus: Any, stack: Stack, key: str, what: str,
                         timeout_s: float) -> None:
        self._wait_until(stack, lambda: bus.wait_for_subscribers(key, 1.0),
                         f"{what} did not subscribe to {key} within {timeout_s:g} s", timeout_s)

    def _wait_ready(self, bus: Any, keys: Any, stack: Stack, role: str,
                    timeout_s: float) -> None:
        """Until an operator of ``role`` answers on its stats key, which the runner serves
        after every subscription of the operator is declared."""
        self._wait_until(stack, lambda: bool(bus.query(keys.stats(role), timeout_s=1.0)),
                         f"the {role} was not ready within {timeout_s:g} s", timeout_s, 0.2)

    def _graph_valid(self, inputs: dict[str, Any]) -> bool:
        from relay.messages import CameraGraph, DecodeError

        try:
            state = json.loads(self.graph_state.read_text())
            graph = CameraGraph.from_json(self.graph_path.read_bytes())
        except (OSError, ValueError, DecodeError):
            return False
        return state == inputs and not graph_complete(graph, self.cycle)

    def _query_graph(self, bus: Any, keys: Any) -> Any:
        from relay.messages import CameraGraph, DecodeError

        for _key, payload in bus.query(keys.graph(), timeout_s=5.0):
            with contextlib.suppress(DecodeError, ValueError):
                return CameraGraph.from_json(payload)
        return None

    def _learn_graph(self, bus: Any, keys: Any, watch: Watch, stack: Stack,
                     masks: dict[str, np.ndarray]) -> None:
        import dataclasses

        from relay.detector.collect import CollectSettings
        from relay.detector.model import Detector, load_checkpoint
        from relay.install import ProgressBar, network_walk, walk_boundary
        from relay.messages import Status, encode

        s = self.s
        # The graph's walks keep the fixed margin the experiment's figures were measured
        # with (on learned masks); the install walk's margin in box widths is not theirs.
        base = CollectSettings(boundary_margin_px=GRAPH_WALK_MARGIN_PX,
                               boundary_margin_widths=0.0)
        rng = random.Random(s.seed)
        deadline = time.perf_counter() + s.graph_wall_s
        detectors = {}
        for cam in self.cameras:
            ck = load_checkpoint(s.dir / "models" / f"{cam}.pt")
            detectors[cam] = (Detector(ck.model, cam), (ck.config.frame_w, ck.config.frame_h))
        rounds = 0
        walks: dict[str, int] = {}
        missing = ["nothing learned yet"]
        graph = self._query_graph(bus, keys)
        while missing and time.perf_counter() < deadline:
            stack.check()
            cam = next_walk_camera(self.cameras, graph, walks)
            walks[cam] = walks.get(cam, 0) + 1
            rounds += 1
            linked = ({e.dst for e in graph.edges if e.src == cam} if graph is not None
                      else set())
            others = [c for c in self.cameras if c != cam and c not in linked]
            starts = (shared_points(self.world, cam, others or
                                    [c for c in self.cameras if c != cam])
                      or floor_points(self.world, cam))
            # Set down on floor the camera knows to be drivable, inside the walk's margin.
            starts = on_learned_floor(self.world, cam, starts, masks[cam],
                                      base.boundary_margin_px)
            if not starts:
                raise RunError(f"camera {cam} sees no free floor point to walk from")
            x, y = rng.choice(starts)
            place(bus, keys, watch, ROBOT, x, y, rng.uniform(-math.pi, math.pi),
                  settle_s=placement_settle_s(self.world.scenario))
            detector, size = detectors[cam]
            boundary = walk_boundary(s.dir / "masks" / f"{cam}.png", None, size,
                                     base.boundary_margin_px)
            # Announced as driving: the fast clock then waits for the walk's commands.
            self._status(bus, keys, watch, "driving", cam, encode, Status)
            try:
                walk = network_walk(
                    bus, keys, cam, ROBOT, s.dir / "graph" / "walks" / f"{rounds:03d}",
                    detector, boundary, dataclasses.replace(
                        base, walk_frames=s.walk_frames, seed=s.seed + rounds),
                    30.0, ProgressBar(), self.say)
            finally:
                self._status(bus, keys, watch, "idle", "", encode, Status)
            graph = self._fresh_graph(bus, keys)
            missing = graph_complete(graph, self.cycle) if graph else ["no graph"]
            self.say(f"graph: walk {rounds} in camera {cam} (robot seen in "
                     f"{walk['walk_seen_share']:.0%}): {len(graph.edges) if graph else 0} "
                     f"edges" + (f"; missing: {', '.join(missing[:4])}" if missing else
                                 "; complete"))
        if missing:
            raise RunError(f"the graph is incomplete after {s.graph_wall_s:g} s of walks "
                           f"({', '.join(missing[:4])}); raise --graph-wall-s or improve the "
                           "detectors")

    def _fresh_graph(self, bus: Any, keys: Any) -> Any:
        """The graph once the service has clustered the walk's co-detections."""
        time.sleep(0)  # yield to the subscriber threads
        before = self._query_graph(bus, keys)
        deadline = time.monotonic() + 5.0
        graph = before
        while time.monotonic() < deadline:
            graph = self._query_graph(bus, keys)
            if graph is not None and before is not None and graph.revision != before.revision:
                break
            time.sleep(0.5)  # the service rebuilds once a second (wall); nothing to await
        return graph

    def _status(self, bus: Any, keys: Any, watch: Watch, state: str, cam: str, encode: Any,
                status_cls: Any) -> None:
        stamp = watch.truth.stamp_ns if watch.truth is not None else 0
        bus.publish(keys.status(ROBOT), encode(status_cls(ROBOT, stamp, state, "graph-walk",
                                                          cam)), latest_only=False)


# -- command line ---------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    from relay.runtime import ArgumentParser
    from relay.viz import recording_arg

    p = ArgumentParser(prog="relay experiment", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="default", help="scenario file or shipped name")
    p.add_argument("--dir", type=Path, help="working directory, cached between runs "
                                            "(default: experiment/<scenario>)")
    p.add_argument("--cycles", type=int, default=1, help="runs of the destination cycle")
    p.add_argument("--seed", type=int, default=0, help="seed of destinations and walks")
    p.add_argument("--cycle", nargs="+", metavar="CAM", help="destination cameras (default: "
                   "the paper's 7 5 3 7 4 8 6 where they exist, else every camera)")
    p.add_argument("--collect", action="append", default=[], metavar="KEY=VALUE",
                   help="install data-collection setting (as relay install)")
    p.add_argument("--train", action="append", default=[], metavar="KEY=VALUE",
                   help="install training setting (as relay install)")
    p.add_argument("--install-jobs", type=int, default=None,
                   help="cameras installed at once, each in its own process (default: one "
                        "per core, at most 4)")
    p.add_argument("--walk-frames", type=int, default=300,
                   help="frames per graph-learning walk in one camera")
    p.add_argument("--graph-wall-s", type=float, default=900.0,
                   help="give up learning the graph after this long (wall s)")
    p.add_argument("--traversal-wall-s", type=float, default=900.0,
                   help="a traversal with no outcome after this long stops the run (wall s)")
    p.add_argument("--step-timeout-s", type=float, default=5.0,
                   help="the simulator's longest lockstep wait for the pipeline (wall s)")
    p.add_argument("--detector-args", default="", metavar="FLAGS",
                   help="extra flags for the detectors, e.g. \"--heading-track\"")
    p.add_argument("--controller-args", default="", metavar="FLAGS",
                   help="extra flags for the controllers, e.g. \"--braking-decel 0\" (see "
                        "relay run controller --help)")
    p.add_argument("--planner-args", default="", metavar="FLAGS",
                   help="extra flags for the planner, e.g. \"--early-handover-px 0\"")
    p.add_argument("--csv", type=Path, help="write one row per traversal here")
    p.add_argument("--json", type=Path, help="write the table, figures and records here")
    p.add_argument("--record", type=recording_arg, metavar="FILE.rrd",
                   help="record the protocol in Rerun (relay run viz --save FILE.rrd; '' "
                        "for none, the default)")
    return p


PASS_THROUGH_FLAGS = ("--detector-args", "--controller-args", "--planner-args")


def join_pass_through(argv: list[str]) -> list[str]:
    """``--detector-args --heading-track`` as ``--detector-args=--heading-track``: argparse
    takes a value that starts with a dash and has no space for another option, and would
    refuse the one-flag form the help shows."""
    out: list[str] = []
    it = iter(argv)
    for arg in it:
        value = next(it, None) if arg in PASS_THROUGH_FLAGS else None
        out.append(arg if value is None else f"{arg}={value}")
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(join_pass_through(sys.argv[1:] if argv is None
                                                       else list(argv)))
    s = Settings(scenario=args.scenario, dir=args.dir or Path("experiment") / Path(
        args.scenario).stem, cycles=args.cycles, seed=args.seed,
        cycle=tuple(args.cycle or ()), collect=args.collect, train=args.train,
        walk_frames=args.walk_frames, graph_wall_s=args.graph_wall_s,
        traversal_wall_s=args.traversal_wall_s, step_timeout_s=args.step_timeout_s,
        csv=args.csv, json=args.json, record=args.record, install_jobs=args.install_jobs,
        detector_args=tuple(shlex.split(args.detector_args)),
        controller_args=tuple(shlex.split(args.controller_args)),
        planner_args=tuple(shlex.split(args.planner_args)))
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    try:
        exp = Experiment(s)
        result = exp.run()
    except KeyboardInterrupt as exc:
        if isinstance(exc.__context__, (RunError, ExperimentError)):  # while failing anyway
            print(f"relay experiment: error: {exc.__context__}", file=sys.stderr, flush=True)
        print("relay experiment: interrupted; every process stopped, cached steps kept",
              file=sys.stderr, flush=True)
        return 130
    except (RunError, ExperimentError, ValueError, OSError) as exc:
        print(f"relay experiment: error: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    print()
    print(result.table_text())
    result.write(s.csv, s.json)
    wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
    steps = ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in exp.timings.items())
    print(f"\nwall {wall:.0f} s ({steps}); CPU {cpu:.0f} s (this process and its children)")
    if s.record is not None and s.record.is_file():
        from relay import viz

        print("relay experiment: " + viz.open_instructions(s.record))
    return 0


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _interrupt(_signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt


__all__ = ["BusRunner", "Experiment", "Settings", "Stack", "Watch", "main"]
