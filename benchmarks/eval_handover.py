"""Handover discovery against the simulator's true camera overlaps (issue 6, "Targets").

For each scenario the robot is installed camera by camera, in scenario order: it is placed
in the camera's view and random-walks there (straight runs at ``--speed``, random turns
back into the view when the point ``--lookahead`` m ahead leaves it or when it touches an
obstacle) until every edge the scenario should have at that camera has been found, or for
at most ``--max-minutes`` of simulated time. All cameras watch throughout, their frames
unsynchronised (each camera's frames at its own fps with a random phase).

Detector stand-in (pluggable): by default the simulator's truth-projected centre
(:meth:`World.truth`, seen when the robot is at least 30 % visible) with Gaussian noise of
``--noise-px``, a miss rate ``--miss-rate`` and outliers at ``--outlier-rate`` per frame
(a seen detection at a random drivable pixel, wherever the robot is). ``--models DIR``
renders frames and uses the learned detectors ``DIR/<cam>.pt``
(:meth:`relay.detector.model.Detector.load`) instead. Detections go through the same
:class:`relay.handover.CoDetectionPairer` (``--tolerance-ms``) as ``relay run codetect``
and the same :func:`relay.handover.edges_between` as the graph service; clearances come
from :meth:`World.drivable_mask`, or ``--masks DIR`` (``DIR/<cam>.png`` stored by
:func:`relay.drivable.save_mask`).

Scoring (ground truth is allowed here and only here):

* true overlaps: :meth:`World.overlaps` (floor area where the robot is fully visible in
  both cameras); a pair with at least ``--min-overlap-m2`` must give edges both ways
  (recall), a pair with no overlap must give none (precision); pairs in between are
  reported, not scored;
* every handover point: the edge's source pixel mapped through ground truth to the floor
  (ray at the robot's base height) and checked in the destination camera: inside the
  camera's fully-in-view positions (:meth:`World.viewable_positions`) and the visible
  fraction of the robot at 8 headings there (:meth:`World.truth`);
* walk time: simulated minutes of walking until all required edges were found, in total
  and per camera.

    .venv/bin/python benchmarks/eval_handover.py                       # default, two_rooms
    .venv/bin/python benchmarks/eval_handover.py --scenarios warehouse --max-minutes 10
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from edge.sim_node import resolve_scenario
from relay.drivable import load_mask
from relay.handover import (
    CoDetectionPairer,
    HandoverSettings,
    clearance_map,
    edges_between,
    pair_row,
)
from relay.messages import Detection, HandoverEdge

GRID = 0.05  # m, the viewable-position grid of World.viewable_positions
FULLY_VISIBLE = 0.99  # visible fraction that counts as the robot fully in view


# -- detectors ------------------------------------------------------------------------------

class TruthDetector:
    """Truth-projected centres with noise, misses and injected outliers."""

    def __init__(self, world: World, masks: dict[str, np.ndarray], noise_px: float,
                 miss_rate: float, outlier_rate: float, rng: np.random.Generator) -> None:
        self.world, self.noise, self.miss, self.outlier = world, noise_px, miss_rate, outlier_rate
        self.rng = rng
        self.drivable = {c: np.argwhere(m > 0) for c, m in masks.items()}  # (v, u) rows
        self.outliers = 0

    def detect(self, cam: str, seq: int, stamp_ns: int) -> Detection:
        w, rng = self.world, self.rng
        if rng.random() < self.outlier:
            self.outliers += 1
            v, u = self.drivable[cam][rng.integers(len(self.drivable[cam]))]
            half = float(rng.uniform(10, 40))
            return _seen(cam, seq, stamp_ns, (float(u), float(v)),
                         (u - half, v - half, u + half, v + half), 0.8)
        x, y, _th = w.robot_pose()
        model = w.camera(cam)
        uv = model.project_point(x, y, w.scenario.robot.base_height)
        if uv is None or not model.in_image(uv[0], uv[1], margin=-40):  # cheap: not near
            return Detection(cam=cam, seq=seq, stamp_ns=stamp_ns, seen=False)
        truth = w.truth(cam)
        if not truth.visible or rng.random() < self.miss:
            return Detection(cam=cam, seq=seq, stamp_ns=stamp_ns, seen=False)
        u, v = np.asarray(truth.center) + rng.normal(0.0, self.noise, 2)
        return _seen(cam, seq, stamp_ns, (float(u), float(v)), truth.bbox, 0.95)


class LearnedDetector:
    """The per-camera learned detectors on rendered frames (``--models DIR``)."""

    def __init__(self, world: World, model_dir: Path) -> None:
        from relay.detector.model import Detector

        self.world = world
        self.detectors = {c: Detector.load(model_dir / f"{c}.pt") for c in world.camera_ids}

    def detect(self, cam: str, seq: int, stamp_ns: int) -> Detection:
        return self.detectors[cam].detection(self.world.render(cam), cam, seq, stamp_ns)


def _seen(cam: str, seq: int, stamp_ns: int, center: tuple[float, float], bbox,
          score: float) -> Detection:
    return Detection(cam=cam, seq=seq, stamp_ns=stamp_ns, seen=True,
                     bbox=tuple(float(b) for b in bbox), center=center, heading=None,
                     score=score)


# -- the walk -------------------------------------------------------------------------------

@dataclass
class Walker:
    """World-space random walk kept inside one camera's fully-in-view positions."""

    region: set[tuple[int, int]]
    speed: float
    lookahead: float
    turn_rate: float
    rng: np.random.Generator
    turn_left_s: float = 0.0
    turn_w: float = 0.0
    collisions: int = 0

    def inside(self, x: float, y: float) -> bool:
        return (round(x / GRID), round(y / GRID)) in self.region

    def command(self, world: World, dt: float) -> tuple[float, float]:
        if self.turn_left_s > 0:
            self.turn_left_s -= dt
            return 0.0, self.turn_w
        x, y, th = world.robot_pose()
        ahead = self.inside(x + self.lookahead * math.cos(th), y + self.lookahead * math.sin(th))
        bumped = len(world.collisions) > self.collisions
        self.collisions = len(world.collisions)
        if not ahead or bumped:
            angle = self.rng.uniform(math.pi / 2, 3 * math.pi / 2)
            self.turn_w = math.copysign(self.turn_rate, self.rng.uniform(-1, 1))
            self.turn_left_s = angle / self.turn_rate
            return (-0.1 if bumped else 0.0), self.turn_w
        return self.speed, float(self.rng.normal(0.0, 0.15))  # a slight random meander


@dataclass
class CameraRun:
    cam: str
    walk_s: float = 0.0
    found_all: bool = False
    required: list[str] = field(default_factory=list)


def required_pairs(overlaps: dict[tuple[str, str], float], min_area: float
                   ) -> tuple[set[frozenset], set[frozenset]]:
    """(pairs that must have edges, pairs that overlap a little: not scored)."""
    must = {frozenset(k) for k, a in overlaps.items() if a >= min_area}
    small = {frozenset(k) for k, a in overlaps.items() if 0 < a < min_area}
    return must, small


def evaluate(name: str, args: argparse.Namespace) -> dict:
    t_wall = time.perf_counter()
    world = World.from_scenario(load_scenario(resolve_scenario(name)), args.seed)
    cams = list(world.camera_ids)
    rng = np.random.default_rng([args.seed, 11])
    masks = {}
    for c in cams:
        masks[c] = (load_mask(Path(args.masks) / f"{c}.png")[0] if args.masks
                    else world.drivable_mask(c))
    clear = {c: clearance_map(m) for c, m in masks.items()}
    overlaps = world.overlaps(GRID)
    must, small = required_pairs(overlaps, args.min_overlap_m2)
    regions = {c: {(round(x / GRID), round(y / GRID)) for x, y in world.viewable_positions(c)}
               for c in cams}
    detector = (LearnedDetector(world, Path(args.models)) if args.models else
                TruthDetector(world, masks, args.noise_px, args.miss_rate, args.outlier_rate,
                              rng))
    settings = HandoverSettings(eps_px=args.eps_px, min_support=args.min_support)
    pairer = CoDetectionPairer(round(args.tolerance_ms * 1e6), 0.3)
    pairs: dict[tuple[str, str], list[tuple[float, ...]]] = {}
    period = {c: round(1e9 / world.camera(c).fps) for c in cams}
    next_frame = {c: int(rng.integers(period[c])) for c in cams}  # unsynchronised phases
    seq = dict.fromkeys(cams, 0)
    codetections = 0

    def edges_now() -> dict[tuple[str, str], list[HandoverEdge]]:
        return {k: edges_between(k[0], k[1], np.asarray(v), clear[k[0]], clear[k[1]],
                                 settings)[0] for k, v in pairs.items()}

    def found(edges: dict[tuple[str, str], list[HandoverEdge]]) -> set[frozenset]:
        return {frozenset(k) for k, e in edges.items() if len(e) == 2}

    runs = []
    dt = 0.01
    control_every = 10  # steps: 10 Hz walk control
    for cam in cams:
        run = CameraRun(cam, required=sorted("-".join(sorted(p)) for p in must if cam in p))
        runs.append(run)
        needed = {p for p in must if cam in p}
        if needed <= found(edges_now()):
            run.found_all = True
            continue
        positions = world.viewable_positions(cam)
        for _try in range(100):  # the installer puts the robot down in this camera's view
            x, y = positions[rng.integers(len(positions))]
            try:
                world.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
                break
            except ValueError:
                continue
        walker = Walker(regions[cam], args.speed, args.lookahead, 1.2, rng,
                        collisions=len(world.collisions))
        start_ns = world.time_ns
        limit_ns = start_ns + round(args.max_minutes * 60e9)
        next_check = start_ns + round(args.check_s * 1e9)
        step = 0
        while world.time_ns < limit_ns:
            if step % control_every == 0:
                world.set_command(*walker.command(world, dt * control_every))
            step += 1
            world.step(dt)
            for c in cams:
                if next_frame[c] > world.time_ns:
                    continue
                # Frame stamps are this step's time (the frame event within dt of it).
                det = detector.detect(c, seq[c], world.time_ns)
                seq[c] += 1
                next_frame[c] += period[c]
                for p in pairer.add(det):
                    key, row = pair_row(p)
                    pairs.setdefault(key, []).append(row)
                    codetections += 1
            if world.time_ns >= next_check:
                next_check += round(args.check_s * 1e9)
                if needed <= found(edges_now()):
                    run.found_all = True
                    break
        run.walk_s = (world.time_ns - start_ns) / 1e9

    edges = edges_now()
    all_edges = [e for es in edges.values() for e in es]
    got = found(edges)
    tp = got & must
    fp = {p for p in got if p not in must and p not in small}
    scored_got = {p for p in got if p not in small}
    checks = [check_handover(world, e) for e in all_edges]
    result = {
        "scenario": name,
        "cameras": cams,
        "true_overlaps_m2": {"-".join(k): round(a, 2) for k, a in sorted(overlaps.items())},
        "required_pairs": sorted("-".join(sorted(p)) for p in must),
        "small_overlaps_not_scored": sorted("-".join(sorted(p)) for p in small),
        "found_pairs": sorted("-".join(sorted(p)) for p in got),
        "edge_precision": len(tp) / len(scored_got) if scored_got else 1.0,
        "edge_recall": len(tp) / len(must) if must else 1.0,
        "false_pairs": sorted("-".join(sorted(p)) for p in fp),
        "missed_pairs": sorted("-".join(sorted(p)) for p in must - got),
        "edges": [{"edge": f"{e.src}->{e.dst}", "support": e.support,
                   "clearance_px": round(e.clearance_px, 1),
                   "dst_clearance_px": round(e.dst_clearance_px, 1),
                   "src_px": [round(v, 1) for v in e.src_px],
                   "dst_px": [round(v, 1) for v in e.dst_px], **chk}
                  for e, chk in zip(all_edges, checks, strict=True)],
        "handover_points_fully_in_view": sum(c["dst_fully_in_view"] for c in checks),
        "handover_points": len(checks),
        "scored_handover_points_fully_in_view": sum(
            c["dst_fully_in_view"] for e, c in zip(all_edges, checks, strict=True)
            if frozenset((e.src, e.dst)) in must),
        "scored_handover_points": sum(frozenset((e.src, e.dst)) in must for e in all_edges),
        "walk_minutes_total": round(sum(r.walk_s for r in runs) / 60, 2),
        "walk_minutes_per_camera": {r.cam: round(r.walk_s / 60, 2) for r in runs},
        "cameras_all_edges_found": {r.cam: r.found_all for r in runs},
        "codetections": codetections,
        "outliers_injected": getattr(detector, "outliers", 0),
        "collisions": len(world.collisions),
        "wall_s": round(time.perf_counter() - t_wall, 1),
    }
    result["walk_minutes_mean_per_camera"] = round(result["walk_minutes_total"] / len(cams), 2)
    return result


def check_handover(world: World, e: HandoverEdge) -> dict:
    """Map e.src_px through ground truth to the floor and look at it from e.dst: the robot's
    visible fraction there at 8 headings, and whether the point is one of the camera's
    fully-in-view positions (World.viewable_positions, a 5 cm grid with a 4 px margin)."""
    z = world.scenario.robot.base_height
    xy = world.camera(e.src).floor_point(e.src_px[0], e.src_px[1], z)
    if xy is None:
        return {"dst_fully_in_view": False, "dst_visible_min": 0.0, "world_xy": None}
    cells = {(round(x / GRID), round(y / GRID)) for x, y in world.viewable_positions(e.dst)}
    in_view = (round(xy[0] / GRID), round(xy[1] / GRID)) in cells
    saved = world.robot_pose()
    fractions = []
    for k in range(8):
        try:
            world.place_robot(xy[0], xy[1], k * math.pi / 4)
        except ValueError:  # in collision there: not a usable point
            fractions.append(0.0)
            continue
        fractions.append(world.truth(e.dst).visible_fraction)
    world.place_robot(*saved)
    # Fully in view: the whole silhouette visible at every heading (World.truth's
    # visible_fraction counts off-image and occluded pixels as not visible).
    return {"dst_fully_in_view": min(fractions) >= FULLY_VISIBLE,
            "dst_visible_min": round(min(fractions), 3), "dst_in_viewable_grid": bool(in_view),
            "world_xy": [round(xy[0], 2), round(xy[1], 2)]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["default", "two_rooms"])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-minutes", type=float, default=10.0,
                   help="walk limit per camera (simulated minutes)")
    p.add_argument("--check-s", type=float, default=5.0,
                   help="how often (simulated s) the edges are rebuilt and checked")
    p.add_argument("--speed", type=float, default=0.25, help="walk speed (m/s)")
    p.add_argument("--lookahead", type=float, default=0.3, help="m ahead kept in view")
    p.add_argument("--noise-px", type=float, default=1.5)
    p.add_argument("--miss-rate", type=float, default=0.03)
    p.add_argument("--outlier-rate", type=float, default=0.005,
                   help="per frame and camera: a false seen detection at a random pixel")
    p.add_argument("--tolerance-ms", type=float, default=50.0)
    p.add_argument("--eps-px", type=float, default=24.0)
    p.add_argument("--min-support", type=int, default=12)
    p.add_argument("--min-overlap-m2", type=float, default=0.25,
                   help="true overlaps at least this large must yield edges")
    p.add_argument("--models", help="directory of learned detectors <cam>.pt")
    p.add_argument("--masks", help="directory of learned drivable masks <cam>.png")
    p.add_argument("--json", help="also write the results to this file")
    args = p.parse_args(argv)
    results = []
    for name in args.scenarios:
        r = evaluate(name, args)
        results.append(r)
        print(f"== {name}: cameras {' '.join(r['cameras'])}")
        print(f"   true overlaps (m^2): {r['true_overlaps_m2']}")
        print(f"   required pairs: {' '.join(r['required_pairs'])}; small, not scored: "
              f"{' '.join(r['small_overlaps_not_scored']) or '-'}")
        print(f"   edge precision {r['edge_precision']:.0%}  recall {r['edge_recall']:.0%}  "
              f"false: {r['false_pairs'] or '-'}  missed: {r['missed_pairs'] or '-'}")
        for e in r["edges"]:
            print(f"   {e['edge']:>7}  support {e['support']:5d}  clearance "
                  f"{e['clearance_px']:6.1f} px (dst {e['dst_clearance_px']:6.1f})  "
                  f"src {e['src_px']} -> dst {e['dst_px']}  fully in view in dst: "
                  f"{e['dst_fully_in_view']}  (visible >= {e['dst_visible_min']:.2f}, "
                  f"viewable grid {e['dst_in_viewable_grid']})")
        print(f"   handover points fully in view: {r['handover_points_fully_in_view']}/"
              f"{r['handover_points']} (of the required pairs' edges: "
              f"{r['scored_handover_points_fully_in_view']}/{r['scored_handover_points']})")
        print(f"   walk time: {r['walk_minutes_total']} simulated min in total, "
              f"{r['walk_minutes_mean_per_camera']} per camera; per camera "
              f"{r['walk_minutes_per_camera']}; all edges found per camera "
              f"{r['cameras_all_edges_found']}")
        print(f"   co-detections {r['codetections']}, outliers injected "
              f"{r['outliers_injected']}, collisions {r['collisions']}, wall {r['wall_s']} s")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
