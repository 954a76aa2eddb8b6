"""Draw an experiment's traversals on the simulated building's floor plan.

    .venv/bin/python benchmarks/plot_paths.py RESULT.json --out DIR [--scenario default]
        [--graph experiment/default/graph/graph.json] [--run N] [--scale PX_PER_M]

One PNG per traversal (``r<run>_<index>_<src>_<dst>.png``): the rooms and furniture, the
human's shortest path between the two destinations (green), the robot's true path (red,
``path`` of the result's records, which `relay experiment` writes from the simulator's
truth) from its start (orange ring) and, with ``--graph``, each
handover point (blue, the edge's source pixel cast onto the plane of the robot's top, so
it lies where the robot's centre was). It prints each traversal's true length against the
human's. This is the scorer's view: it reads the scenario's ground truth and is never part
of the system.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from edge.sim.physics import scenario_obstacles
from edge.sim.scenario import load_scenario
from edge.sim.world import World
from relay.human_baseline import HumanBaseline

GREEN, RED, BLUE, GREY, ORANGE = (0, 150, 0), (0, 0, 230), (200, 60, 0), (130, 130, 130), \
    (0, 140, 255)


class Canvas:
    """World metres -> image pixels over the scenario's rooms, y up."""

    def __init__(self, world: World, scale: float, pad_m: float = 0.5) -> None:
        pts = np.array([p for r in world.scenario.rooms for p in r.polygon], float)
        self.x0, self.y1 = pts[:, 0].min() - pad_m, pts[:, 1].max() + pad_m
        self.scale = scale
        w = int((pts[:, 0].max() + pad_m - self.x0) * scale)
        h = int((self.y1 - pts[:, 1].min() + pad_m) * scale)
        self.img = np.full((h, w, 3), 255, np.uint8)

    def px(self, x: float, y: float) -> tuple[int, int]:
        return round((x - self.x0) * self.scale), round((self.y1 - y) * self.scale)

    def polyline(self, points, colour, thickness: int = 1, closed: bool = False) -> None:
        if len(points) > 1:
            pts = np.array([self.px(*p) for p in points], np.int32)
            cv2.polylines(self.img, [pts], closed, colour, thickness, cv2.LINE_AA)


def base_plan(world: World, scale: float) -> Canvas:
    canvas = Canvas(world, scale)
    for room in world.scenario.rooms:
        canvas.polyline(room.polygon, (200, 200, 200), 1, closed=True)
    for ob in scenario_obstacles(world.scenario):
        c, s = math.cos(ob.yaw), math.sin(ob.yaw)
        corners = [(ob.cx + sx * ob.hx * c - sy * ob.hy * s,
                    ob.cy + sx * ob.hx * s + sy * ob.hy * c)
                   for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        cv2.fillPoly(canvas.img, [np.array([canvas.px(*p) for p in corners], np.int32)], GREY)
    return canvas


def handover_points(world: World, graph_file: Path) -> list[tuple[str, tuple[float, float]]]:
    """(label, floor point) of each edge of a saved graph: its source pixel on the plane of
    the robot's top, where the detected centre is."""
    body = json.loads(graph_file.read_text())
    top = world.scenario.robot.base_height
    out = []
    for e in body.get("edges", []):
        p = world.camera(str(e["src"])).floor_point(*map(float, e["src_px"]), z=top)
        if p is not None:
            out.append((f"{e['src']}>{e['dst']}", p))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("result", type=Path, help="an experiment's JSON (relay experiment --json)")
    ap.add_argument("--out", type=Path, required=True, help="folder for the PNGs")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--graph", type=Path, help="the experiment's graph/graph.json")
    ap.add_argument("--run", type=int, help="only this run")
    ap.add_argument("--scale", type=float, default=60.0, help="image px per metre")
    args = ap.parse_args(argv)
    try:
        body = json.loads(args.result.read_text())
    except (OSError, ValueError) as exc:
        print(f"plot_paths: error: cannot read {args.result}: {exc}", file=sys.stderr)
        return 2
    if body.get("format") != "robot-relay/experiment":
        print(f"plot_paths: error: {args.result} is not an experiment's result", file=sys.stderr)
        return 2
    world = World(load_scenario(args.scenario))
    human = HumanBaseline(world.scenario)
    world_of = {str(d["index"]): d.get("world") for d in body["destinations"]}
    legs = body["legs"]
    points = handover_points(world, args.graph) if args.graph else []
    args.out.mkdir(parents=True, exist_ok=True)
    drawn = 0
    for rec in body["records"]:
        if args.run is not None and rec["run"] != args.run:
            continue
        path = [tuple(p) for p in rec.get("path") or []]
        if not path:
            continue
        i = rec["index"]
        src, dst = world_of.get(str(i)), world_of.get(str((i + 1) % len(legs)))
        canvas = base_plan(world, args.scale)
        if src and dst:
            canvas.polyline(human.plan.shortest_path(tuple(src), tuple(dst))[1], GREEN, 2)
        canvas.polyline(path, RED, 1)
        cv2.circle(canvas.img, canvas.px(*path[0]), 6, ORANGE, 2, cv2.LINE_AA)
        for label, p in points:
            q = canvas.px(*p)
            cv2.circle(canvas.img, q, 4, BLUE, -1, cv2.LINE_AA)
            cv2.putText(canvas.img, label, (q[0] + 5, q[1] - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        BLUE, 1, cv2.LINE_AA)
        name = f"r{rec['run']}_{i}_{rec['src']}_{rec['dst']}.png"
        cv2.imwrite(str(args.out / name), canvas.img)
        drawn += 1
        human_m = rec.get("human_path_m")
        print(f"run {rec['run']} {rec['src']}->{rec['dst']}: {rec['state']}, true path "
              f"{rec.get('path_m') or 0:.2f} m vs the human's "
              f"{'-' if human_m is None else f'{human_m:.2f}'} m -> {args.out / name}")
    if not drawn:
        print(f"plot_paths: error: no record of {args.result} has a path "
              "(written by relay experiment in the simulator)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
