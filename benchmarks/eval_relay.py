"""The paper's experiment on the planner and relay, with perfect detections and an oracle graph.

    .venv/bin/python benchmarks/eval_relay.py [--scenario default] [--runs 1] [--seed 0]
        [--cycle 7 5 3 7 4 8 6] [--field geodesic] [--linear-speed V] [--csv F] [--json F]
        [--planner KEY=VALUE ...] [--controller KEY=VALUE ...] [--graph FILE]
        [--masks DIR | --centre-masks] [--target-masks DIR] [--destinations F] [--breakdown]
        [--detectors DIR]

What it measures: the relay (operators/planner.py) and the in-camera controllers
(operators/controller.py, one per camera) driving the simulated robot through the
destination cycle, scored by relay/experiment.py against relay/human_baseline.py. What it
does not: the learned parts. Detections are the simulator's truth (centre, image heading,
box), the drivable masks are the simulator's, and the graph is an oracle: for every pair of
cameras that both see the whole robot somewhere, an edge both ways at the co-visible floor
point farthest from obstacles (the paper's rule, on true positions), with the homography
between the two images fitted on the co-visible points and those points as the edge's
cluster, as the graph service does with co-detections. ``--graph FILE`` uses a learned graph
instead (an experiment's ``DIR/graph/graph.json``) and ``--masks DIR`` learned masks with
their sidecars (``DIR/masks``; targets are then drawn inside them, as the experiment draws
them), to tell what the learned graph and masks cost from what the learned detections do.
``--centre-masks`` plans instead on the simulator's centre regions (``World.centre_region``:
where the detected centre can be, the best a planning mask could be) with no margin, and
``--target-masks DIR`` draws the targets inside other masks than those planned on, so that
two sets of masks are compared on the same targets.
``--destinations F`` takes the targets of an experiment's result (its ``--json``, or the
demo's ``demo.json``), so that the learned system's traversals are driven again with
perfect detections: with ``--graph`` and ``--masks`` of the same experiment, what is left
between the two is what the learned detections cost.
``--detectors DIR`` puts the learned detectors in the loop instead of the truth: every tick
each camera's frame is rendered and JPEG-coded as the simulator publishes it and handed to
the detector operator (operators/detector.py) with the checkpoints in ``DIR`` (an install's
``models``); with ``--graph``, ``--masks`` and ``--destinations`` of one experiment this is
that experiment driven again deterministically, without the bus's timing (each frame's
detection arrives before the next frame), so a traversal the learned detections slow down
can be run again and looked at. Everything runs in this process in
lockstep (the simulator's fast clock): frames of every camera each tick, commands acting
50 ms after they are published, the same operators and messages as on the bus.

Per traversal: time = the controller's stop - the first command that moves the robot
(turning included; message time, the pre-move computation excluded), pre-move = wall time
of handling the goal: the route search and the first step's field (the controllers only
announce Plans, as in the experiment on the bus, where the planner relays), success =
stopped within 5 px of the target with no collision. The human row: the shortest
collision-free path between the destinations' floor points at the robot's limits, starting
with the heading it arrived with (HumanBaseline.cycle_times).

``--breakdown`` says where each traversal's time goes against the human's, from the robot's
true path: its length and the human's (m), ``path`` = the extra length at top speed (s),
``stopped`` = time spent with the robot standing or turning on the spot (below 0.02 m/s),
and ``driving`` = the rest of the difference (slow-downs at turns, near obstacles and the
goal, less the human's own turn and acceleration).
With ``--breakdown`` the ``--json`` records carry the true path too, which
``benchmarks/plot_paths.py`` draws on the floor plan.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import random
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

from edge.sim.render import encode_jpeg
from edge.sim.scenario import load_scenario
from edge.sim.world import World
from operators.controller import Controller, ControllerOperatorSettings
from operators.detector import DetectorOperator, DetectorOperatorSettings
from operators.planner import Planner, PlannerOperatorSettings
from relay import config
from relay.camgraph import CamGraph, GraphError
from relay.drivable import DrivableError, load_mask, save_mask
from relay.experiment import (
    DESTINATION_CYCLE,
    Destination,
    Leg,
    TraversalRecord,
    run_protocol,
    thin_path,
)
from relay.fakebus import OperatorHarness
from relay.field import drivable_at
from relay.handover import fit_homography, invert_homography
from relay.human_baseline import HumanBaseline
from relay.install import InstallError, apply_overrides
from relay.keyexpr import intersects
from relay.keys import Keys
from relay.messages import (
    CameraGraph,
    CmdVel,
    Detection,
    Frame,
    Goal,
    GraphUpdate,
    HandoverEdge,
)

K = Keys()
R = "tb2"
LATENCY_NS = 50_000_000
STOPPED_M_S = 0.02  # --breakdown: slower than this the robot stands or turns on the spot
SCAN_STEP_M = 0.3
MIN_CLEARANCE_M = 0.35


def full_view(world: World, cam: str) -> bool:
    t = world.truth(cam)
    return bool(t.visible and t.visible_fraction >= 0.999)


def scan(world: World) -> list[tuple[float, float, float, frozenset[str]]]:
    """Reachable floor points (x, y, clearance) and the cameras that see all of the robot."""
    fm = world.floor_map
    xs = np.arange(fm.x0 + SCAN_STEP_M / 2, fm.x0 + fm.res * fm.room.shape[1], SCAN_STEP_M)
    ys = np.arange(fm.y0 + SCAN_STEP_M / 2, fm.y0 + fm.res * fm.room.shape[0], SCAN_STEP_M)
    out = []
    for x in xs:
        for y in ys:
            if not world.is_reachable(x, y):
                continue
            clearance = float(fm.clearance_at(np.array(x), np.array(y)))
            if clearance < MIN_CLEARANCE_M:
                continue
            world.place_robot(float(x), float(y), 0.0)
            cams = frozenset(c for c in world.camera_ids
                             if world.pixel_of(c, x, y, occluded_ok=True) is not None
                             and full_view(world, c))
            if cams:
                out.append((float(x), float(y), clearance, cams))
    return out


def covisible_centres(world: World, a: str, b: str, both, step_m: float = 0.1) -> np.ndarray:
    """Rows (u_a, v_a, u_b, v_b): the robot's true centre in both cameras at every reachable
    floor point within 0.6 m of the co-visible scan points ``both`` where both cameras see
    all of it, on a ``step_m`` grid (what co-detections give the graph service)."""
    xy = np.array([(p[0], p[1]) for p in both])
    lo, hi = xy.min(0) - 0.6, xy.max(0) + 0.6
    rows = []
    for x in np.arange(lo[0], hi[0], step_m):
        for y in np.arange(lo[1], hi[1], step_m):
            if not world.is_reachable(x, y):
                continue
            world.place_robot(float(x), float(y), 0.0)
            if full_view(world, a) and full_view(world, b):
                rows.append((*world.truth(a).center, *world.truth(b).center))
    return np.array(rows, np.float64).reshape(-1, 4)


def oracle_graph(world: World, points) -> CameraGraph:
    edges = []
    ids = list(world.camera_ids)
    for i, a in enumerate(ids):
        for b in ids[i + 1:]:
            both = [p for p in points if a in p[3] and b in p[3]]
            if not both:
                continue
            x, y, _c, _cams = max(both, key=lambda p: p[2])
            world.place_robot(x, y, 0.0)
            pa, pb = world.truth(a).center, world.truth(b).center
            seen = covisible_centres(world, a, b, both)
            h_ab = fit_homography(seen[:, :2], seen[:, 2:])
            h_ba = invert_homography(h_ab)
            px_a, px_b = (tuple((float(u), float(v)) for u, v in seen[:, k:k + 2])
                          for k in (0, 2))
            edges += [HandoverEdge(a, b, pa, pb, len(both), cluster_px=px_a,
                                   homography=h_ab if h_ba else ()),
                      HandoverEdge(b, a, pb, pa, len(both), cluster_px=px_b,
                                   homography=h_ba)]
    return CameraGraph(tuple(ids), tuple(edges), revision=1)


class SimRunner:
    """A :class:`relay.experiment.TraversalRunner` on an in-process World."""

    def __init__(self, world: World, points, graph: CameraGraph, mask_dir: Path,
                 field: str, linear_speed: float, log=print,
                 planner_overrides: dict | None = None,
                 controller_overrides: dict | None = None, breakdown: bool = False,
                 learned_masks: Path | None = None, centre_masks: bool = False,
                 target_masks: Path | None = None,
                 destinations: list[Destination] | None = None,
                 detectors: Path | None = None) -> None:
        self.world, self.points, self.log = world, points, log
        #: --detectors: the learned detectors, fed the rendered frames (None: the truth)
        self.detector = (None if detectors is None else OperatorHarness(DetectorOperator(
            config.load(DetectorOperatorSettings, model_dir=str(detectors)))))
        self.fixed_destinations = destinations  # --destinations: an experiment's targets
        self.breakdown = breakdown
        self.lost = collections.Counter()  # --breakdown: s against the human, by cause
        #: per tick: (x m, y m, v m/s, w rad/s)
        self.trace: list[tuple[float, float, float, float]] = []
        self.clock = lambda: world.time_ns / 1e9
        self.planner = Planner(config.load(PlannerOperatorSettings, robot=R,
                                           **(planner_overrides or {})),
                               clock=self.clock)
        self.harnesses = [OperatorHarness(self.planner)]
        #: masks the targets are drawn inside, by camera (none: the simulator's truth)
        self.masks: dict[str, np.ndarray] = {}
        for cam in world.camera_ids:
            if learned_masks is None:
                truth = world.centre_region(cam) if centre_masks else world.drivable_mask(cam)
                save_mask(mask_dir / f"{cam}.png", truth,
                          {"cam": cam, "prompt": [320, 400], "backend": "truth"})
            else:  # the learned mask and its sidecar (the robot's width: the margin)
                self.masks[cam], meta = load_mask(learned_masks / f"{cam}.png")
                save_mask(mask_dir / f"{cam}.png", self.masks[cam], meta)
            if target_masks is not None:
                self.masks[cam] = load_mask(target_masks / f"{cam}.png")[0]
            self.harnesses.append(OperatorHarness(Controller(config.load(
                ControllerOperatorSettings, robot=R, cam=(cam,), mask_dir=str(mask_dir),
                field=field, linear_speed=linear_speed, wall_timeout_s=1e6,
                follow_plans=False,
                **(controller_overrides or {})),
                clock=self.clock)))
        self.pending: list[tuple[int, CmdVel]] = []
        self.out: list = []
        self.seq = 0
        self.human = HumanBaseline(world.scenario)
        self.human_row: list[float] | None = None
        self.destinations: list[Destination] = []
        self.publish(K.graph_update(), GraphUpdate(graph))

    # --- wiring ------------------------------------------------------------------------------
    def publish(self, key, msg) -> None:
        queue = collections.deque([(key, msg)])
        while queue:
            key, msg = queue.popleft()
            self.out.append(msg)
            if isinstance(msg, CmdVel):
                self.pending.append((self.world.time_ns + LATENCY_NS, msg))
            for h in self.harnesses:
                if any(intersects(s.key_expr, key) for s in h.ctx.subscriptions):
                    queue.extend(h.send(key, msg))

    def tick(self) -> None:
        world = self.world
        x, y, _th = world.robot_pose()
        for cam in world.camera_ids:
            if self.detector is not None:
                self.detect(cam)
                continue
            t = world.truth(cam) if world.pixel_of(cam, x, y, occluded_ok=True) else None
            if t is None or not t.visible:
                det = Detection(cam, self.seq, world.time_ns, False)
            else:
                det = Detection(cam, self.seq, world.time_ns, True, t.bbox,
                                tuple(map(float, t.center)), t.heading_img, 1.0, 640, 480,
                                "truth")
            self.publish(K.detection(cam), det)
        self.seq += 1
        frame_end = world.time_ns + round(1e9 / world.camera(world.camera_ids[0]).fps)
        while world.time_ns < frame_end:
            due = [c for ts, c in self.pending if ts <= world.time_ns]
            self.pending = [(ts, c) for ts, c in self.pending if ts > world.time_ns]
            for c in due:
                world.set_command(c.v, c.w)
            world.step(0.01)
        if self.breakdown:
            x, y, _th = world.robot_pose()
            self.trace.append((x, y, *world.robot_velocity()))

    def detect(self, cam: str) -> None:
        """Camera ``cam``'s frame now, as the simulator publishes it, through the learned
        detector; its Detection goes on the bus (--detectors)."""
        assert self.detector is not None
        world, model = self.world, self.world.camera(cam)
        frame = Frame(cam=cam, seq=self.seq, stamp_ns=world.time_ns, width=model.width,
                      height=model.height,
                      jpeg=encode_jpeg(world.render(cam), world.scenario.sensor.jpeg_quality))
        replies = self.detector.send(K.frame(cam), frame)
        if not replies:
            raise SystemExit(f"eval_relay: error: --detectors: camera {cam}'s checkpoint "
                             "gave no detection (missing, corrupt, or made for another "
                             "camera or resolution: see the log above)")
        for key, det in replies:
            self.publish(key, det)

    # --- the protocol ------------------------------------------------------------------------
    def choose_destinations(self, cycle, rng: random.Random) -> list[Destination]:
        if self.fixed_destinations is not None:
            if [d.cam for d in self.fixed_destinations] != list(cycle):
                raise SystemExit("eval_relay: error: --destinations: their cameras "
                                 f"{[d.cam for d in self.fixed_destinations]} are not the "
                                 f"cycle {list(cycle)} (pass the experiment's --cycle)")
            self.destinations = list(self.fixed_destinations)
            return self.destinations
        out = []
        for i, cam in enumerate(cycle):
            options = sorted(p for p in self.points if cam in p[3] and p[2] >= 0.45)
            if not options:
                raise SystemExit(f"camera {cam} sees no free floor point")
            for _attempt in range(100):
                x, y, _c, _cams = rng.choice(options)
                self.world.place_robot(x, y, rng.uniform(-math.pi, math.pi))
                u, v = self.world.truth(cam).center
                # With learned masks, a target inside this camera's mask, as the experiment
                # chooses (the simulator's masks hold every point of ``options``).
                mask = self.masks.get(cam)
                if mask is None or drivable_at(mask, np.array([u, v]))[0]:
                    break
            else:
                raise SystemExit(f"camera {cam}: no free floor point inside its mask")
            out.append(Destination(i, cam, float(u), float(v), (x, y)))
        self.destinations = out
        return out

    def place_at(self, destination: Destination) -> None:
        """Set the robot down facing as the human row's driver arrives there from the
        cycle's previous destination (as `relay experiment` does): the first traversal's
        human time includes the turn from that heading, so the robot must make it too."""
        yaw = self.human.start_heading(self.destinations, destination.index)
        self.world.place_robot(*destination.world, yaw)
        self.tick()  # the cameras see it there before the first goal

    def traverse(self, leg: Leg) -> TraversalRecord:
        world, dst = self.world, leg.dst
        collisions0 = len(world.collisions)
        self.out.clear()
        goal_id = f"r{leg.run}-{leg.index}"
        started = time.perf_counter()
        # Synchronous here: the planner plans and the first step's controller builds its
        # field before this returns.
        self.publish(K.traverse(R), Goal(R, dst.cam, dst.u, dst.v, goal_id, world.time_ns))
        premove_s = time.perf_counter() - started
        first_move_ns = None
        self.trace.clear()
        end = world.time_ns + 300_000_000_000
        final = None
        while final is None and world.time_ns < end:
            if first_move_ns is None:
                moving = [m for m in self.out
                          if isinstance(m, CmdVel) and (m.v, m.w) != (0.0, 0.0)]
                if moving:
                    first_move_ns = moving[0].stamp_ns
            self.out.clear()
            self.tick()
            outcomes = self.planner.relay.outcomes
            if outcomes and outcomes[-1].goal_id == goal_id:
                final = outcomes[-1]
        for _ in range(10):  # let the last zero command act before scoring the position
            self.tick()
        if final is None:
            raise SystemExit(f"traversal {leg.label} of run {leg.run} never ended")
        truth = world.truth(dst.cam)
        error = math.dist(truth.center, (dst.u, dst.v)) if truth.visible else None
        start_ns = first_move_ns if first_move_ns is not None else final.start_ns
        trace = self.moving_trace()  # empty without --breakdown
        gap = (self.human.path_gap(leg.src.world, leg.dst.world, trace)
               if trace and leg.src.world and leg.dst.world else None)
        record = TraversalRecord(
            leg.run, leg.index, leg.src.cam, leg.dst.cam, final.state,
            max(0.0, (final.end_ns - start_ns) / 1e9), final.reason, error,
            len(world.collisions) - collisions0, premove_s, final.handovers,
            final.replans, path=thin_path([(x, y) for x, y, _v, _w in trace]),
            human_path_m=gap[1] if gap else None)
        self.log(f"run {leg.run} {leg.label}: {final.state} {final.reason} "
                 f"{record.traversal_s:.1f} s, error {error if error is None else round(error, 1)}"
                 f" px, {record.collisions} collision(s), {final.handovers} handover(s) via "
                 f"{'>'.join(final.cameras)}, pre-move {1e3 * record.premove_s:.0f} ms"
                 + (f" ({final.detail})" if final.state != "succeeded" else ""))
        if self.breakdown:
            self.log(self.time_breakdown(leg, record.traversal_s, trace, gap))
        return record

    def moving_trace(self) -> list[tuple[float, float, float, float]]:
        """The traversal's trace (``--breakdown``) from the first tick the robot moved (or
        turned) to the last."""
        moving = [i for i, (_x, _y, v, w) in enumerate(self.trace)
                  if abs(v) > 1e-3 or abs(w) > 1e-3]
        return self.trace[moving[0]:moving[-1] + 1] if moving else []

    def time_breakdown(self, leg: Leg, robot_s: float, trace, gap) -> str:
        """Where the traversal's time went against the human's (see the module docstring),
        from its moving trace and ``HumanBaseline.path_gap`` of it."""
        period = 1.0 / self.world.camera(self.world.camera_ids[0]).fps
        stopped = period * sum(abs(v) < STOPPED_M_S for _x, _y, v, _w in trace)
        human_s = self.human_time_s(leg.src, leg.dst)
        assert leg.src.world is not None and leg.dst.world is not None
        length, human_m, path = gap or self.human.path_gap(leg.src.world, leg.dst.world,
                                                           trace)
        self.lost.update({"path": path, "driving": robot_s - human_s - path,
                          "all": robot_s - human_s})
        return (f"    {leg.label}: {robot_s:.1f} s vs human {human_s:.1f} s; "
                f"{length:.2f} m vs {human_m:.2f} m: path {path:+.1f} s, stopped "
                f"{stopped:.1f} s, driving {robot_s - human_s - path:+.1f} s")

    def human_time_s(self, src: Destination, dst: Destination) -> float:
        if self.human_row is None:
            self.human_row = self.human.cycle_times(self.destinations)
        return self.human_row[src.index]


def changed(base, items: list[str], flag: str) -> dict:
    """The settings ``KEY=VALUE`` items change (type-checked against ``base``'s fields)."""
    new = apply_overrides(base, items, flag)
    return {f.name: getattr(new, f.name) for f in dataclasses.fields(new)
            if getattr(new, f.name) != getattr(base, f.name)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cycle", nargs="*", default=list(DESTINATION_CYCLE))
    ap.add_argument("--field", default="geodesic", choices=("geodesic", "potential"))
    ap.add_argument("--linear-speed", type=float,
                    help="controllers' cruise speed (m/s; default: the robot's maximum, the "
                         "speed the human baseline drives at)")
    ap.add_argument("--planner", action="append", default=[], metavar="KEY=VALUE",
                    help="a planner operator setting (repeatable), e.g. handover_radius_px=30")
    ap.add_argument("--controller", action="append", default=[], metavar="KEY=VALUE",
                    help="a controller operator setting (repeatable), e.g. braking_decel=0")
    ap.add_argument("--graph", metavar="FILE",
                    help="a learned graph file (e.g. an experiment's DIR/graph/graph.json) "
                         "instead of the oracle graph")
    masks = ap.add_mutually_exclusive_group()
    masks.add_argument("--masks", metavar="DIR", type=Path,
                       help="learned drivable masks (e.g. an experiment's DIR/masks, <cam>.png "
                            "with sidecars) instead of the simulator's")
    masks.add_argument("--centre-masks", action="store_true",
                       help="plan on the simulator's centre regions (where the detected "
                            "centre can be) instead of its floor-point drivable masks")
    ap.add_argument("--target-masks", metavar="DIR", type=Path,
                    help="draw the targets inside these masks (<cam>.png) instead of those "
                         "planned on")
    ap.add_argument("--destinations", metavar="FILE", type=Path,
                    help="the targets of an experiment's result (relay experiment --json, "
                         "or the demo's demo.json) instead of drawing them: the learned "
                         "system's traversals again with perfect detections")
    ap.add_argument("--detectors", metavar="DIR", type=Path,
                    help="learned detectors in the loop: <cam>.pt checkpoints (an install's "
                         "models directory) fed the rendered frames, instead of the truth")
    ap.add_argument("--breakdown", action="store_true",
                    help="per traversal: path length against the human's, time stopped "
                         "(see above)")
    ap.add_argument("--csv")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    try:
        planner_overrides = changed(PlannerOperatorSettings(robot=R), args.planner, "--planner")
        controller_overrides = changed(ControllerOperatorSettings(robot=R, cam=("x",),
                                                                  mask_dir="."),
                                       args.controller, "--controller")
    except InstallError as exc:
        print(f"eval_relay: error: {exc}", file=sys.stderr)
        return 2

    world = World(load_scenario(args.scenario))
    unknown = set(args.cycle) - set(world.camera_ids)
    if unknown:
        print(f"eval_relay: error: cameras {sorted(unknown)} are not in {args.scenario}",
              file=sys.stderr)
        return 2
    if args.detectors is not None:
        missing = [c for c in world.camera_ids if not (args.detectors / f"{c}.pt").is_file()]
        if missing:
            print(f"eval_relay: error: --detectors: no checkpoint for camera(s) "
                  f"{', '.join(missing)} in {args.detectors}", file=sys.stderr)
            return 2
    destinations = None
    if args.destinations:
        try:
            body = json.loads(args.destinations.read_text())
            destinations = [Destination(int(d["index"]), str(d["cam"]), float(d["u"]),
                                        float(d["v"]), tuple(d["world"]))
                            for d in body["destinations"]]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"eval_relay: error: --destinations {args.destinations}: {exc}",
                  file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    points = scan(world)
    if args.graph:
        if not Path(args.graph).is_file():
            print(f"eval_relay: error: --graph: no file {args.graph}", file=sys.stderr)
            return 2
        try:
            graph = CamGraph.load(args.graph).to_message(0)
        except (OSError, GraphError) as exc:
            print(f"eval_relay: error: --graph: {exc}", file=sys.stderr)
            return 2
        what = f"graph {args.graph}"
    else:
        graph = oracle_graph(world, points)
        what = f"oracle graph ({time.perf_counter() - t0:.0f} s to scan)"
    print(f"{what}: " + ", ".join(sorted(f"{e.src}>{e.dst}" for e in graph.edges)), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        speed = args.linear_speed or world.scenario.robot.max_linear
        print(f"controllers cruise at {speed:g} m/s, {args.field} field", flush=True)
        try:
            runner = SimRunner(world, points, graph, Path(tmp), args.field, speed,
                               log=lambda s: print(s, flush=True),
                               planner_overrides=planner_overrides,
                               controller_overrides=controller_overrides,
                               breakdown=args.breakdown, learned_masks=args.masks,
                               centre_masks=args.centre_masks,
                               target_masks=args.target_masks, destinations=destinations,
                               detectors=args.detectors)
        except DrivableError as exc:
            print(f"eval_relay: error: masks: {exc}", file=sys.stderr)
            return 2
        result = run_protocol(runner, cycle=args.cycle, runs=args.runs, seed=args.seed)
        if args.breakdown:
            lost = runner.lost
            print(f"breakdown: {lost['all']:+.1f} s against the human: path "
                  f"{lost['path']:+.1f} s, driving {lost['driving']:+.1f} s", flush=True)
    print()
    print(result.table_text())
    result.write(args.csv, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
