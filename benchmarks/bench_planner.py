"""Pre-move computation of a traversal: the route (A*) and the fields of its cameras.

    .venv/bin/python benchmarks/bench_planner.py [--repeat N] [--grid N]

Graph: the default scenario's cameras with an edge both ways wherever the simulator's true
co-visible area is >= 0.5 m^2, the handover point at the centroid of that area (an oracle
standing in for the learned graph; only the benchmark reads the simulator). For every
ordered pair of cameras it times

* the relay's start of a traversal (:class:`relay.planner.Relay`: locate the robot, A* from
  every camera that sees it, the Plan and the first step's goal), against networkx's
  unweighted shortest path on the same graph (the baseline, timed in the same run);
* the geodesic field of every camera on the route, towards its handover point (the last
  one towards a target), on the simulator's 640x480 drivable masks, against
  ``cv2.distanceTransform`` of the same masks (the baseline of bench_field.py).

Pre-move = route + the field of the first camera: what is computed before the robot moves
(the controllers build the later fields at the handovers, while driving; the paper's
pre-move is also "a route ... and the required potential field"). Also printed: route + all
fields of the route, the bound if every field were built before moving. Target: <= 100 ms
per traversal. The ``--grid``
graph (N x N cameras, 4-neighbour handovers) shows how the route search scales.
Timings on a shared machine are noisy: medians of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import networkx as nx
import numpy as np

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from relay.field import make_field
from relay.messages import CameraGraph, Detection, Goal, HandoverEdge
from relay.planner import Relay, plan_route

cv2.setNumThreads(1)
MIN_OVERLAP_M2 = 0.5


def oracle_graph(world: World) -> CameraGraph:
    step = 0.05
    cells = {c: {tuple(p) for p in np.round(world.viewable_positions(c, step) / step)
                 .astype(int)} for c in world.camera_ids}
    edges = []
    for (a, b), area in sorted(world.overlaps(step).items()):
        if area < MIN_OVERLAP_M2:
            continue
        common = np.array(sorted(cells[a] & cells[b]), dtype=float) * step
        # The co-visible cell nearest the centroid (the centroid of an L may lie outside).
        centre = common[np.argmin(np.linalg.norm(common - common.mean(0), axis=1))]
        pa, pb = world.pixel_of(a, *centre), world.pixel_of(b, *centre)
        if pa is None or pb is None:
            continue
        edges += [HandoverEdge(a, b, tuple(map(float, pa)), tuple(map(float, pb)), 50),
                  HandoverEdge(b, a, tuple(map(float, pb)), tuple(map(float, pa)), 50)]
    return CameraGraph(tuple(world.camera_ids), tuple(edges), revision=1)


def grid_graph(n: int) -> CameraGraph:
    name = [[f"g{i}-{j}" for j in range(n)] for i in range(n)]
    edges = []
    for i in range(n):
        for j in range(n):
            for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                if 0 <= i + di < n and 0 <= j + dj < n:
                    edges.append(HandoverEdge(name[i][j], name[i + di][j + dj], (1.0, 1.0),
                                              (2.0, 2.0)))
    return CameraGraph(tuple(x for row in name for x in row), tuple(edges))


def median_s(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def relay_start(graph: CameraGraph, start: str, goal_cam: str, target) -> None:
    relay = Relay("tb2")
    relay.set_graph(graph)
    relay.on_detection(Detection(start, 1, 10**9, True, (0, 0, 9, 9), (4.0, 4.0), 0.0, 0.9))
    out = relay.on_goal(Goal("tb2", goal_cam, *target, goal_id="b"))
    assert any(isinstance(m, Goal) for m in out), out


def to_nx(graph: CameraGraph) -> nx.DiGraph:
    g = nx.DiGraph()
    g.add_nodes_from(graph.nodes)
    g.add_edges_from((e.src, e.dst) for e in graph.edges)
    return g


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--grid", type=int, default=20)
    args = ap.parse_args()

    world = World(load_scenario("default"))
    graph = oracle_graph(world)
    g = to_nx(graph)
    print(f"default scenario graph: {len(graph.nodes)} cameras, {len(graph.edges)} edges: "
          + ", ".join(sorted(f"{e.src}>{e.dst}" for e in graph.edges)))
    masks = {c: world.drivable_mask(c) for c in world.camera_ids}
    targets = {}
    for c, m in masks.items():  # a target in each camera: its drivable pixel nearest centre
        ys, xs = np.nonzero(m)
        k = int(np.argmin((xs - m.shape[1] / 2) ** 2 + (ys - m.shape[0] / 2) ** 2))
        targets[c] = (float(xs[k]), float(ys[k]))
    field_s = {}
    base_field_s = {}
    for c, m in masks.items():
        field_s[c] = median_s(lambda m=m, c=c: make_field("geodesic", m, targets[c]),
                              max(3, args.repeat // 4))
        base_field_s[c] = median_s(lambda m=m: cv2.distanceTransform(m, cv2.DIST_L2, 5),
                                   args.repeat)

    rows = []
    for a in graph.nodes:
        for b in graph.nodes:
            if a == b:
                continue
            route = plan_route(graph, a, b)
            if not route:
                print(f"  {a}->{b}: {route.reason}")
                continue
            relay_s = median_s(lambda a=a, b=b: relay_start(graph, a, b, targets[b]),
                               args.repeat)
            bfs_s = median_s(lambda a=a, b=b: nx.shortest_path(g, a, b), args.repeat)
            fields = sum(field_s[c] for c in route.cameras)
            base_fields = sum(base_field_s[c] for c in route.cameras)
            first = field_s[route.cameras[0]]
            rows.append((route.cameras, relay_s, bfs_s, first, fields, base_fields))
    print(f"\n{'route':<16} {'relay ms':>9} {'bfs ms':>8} {'ratio':>6} {'1st field':>10} "
          f"{'all fields':>11} {'dt ms':>7} {'ratio':>6} {'pre-move ms':>12}")
    for cams, relay_s, bfs_s, first, fields, base in rows:
        print(f"{'>'.join(cams):<16} {relay_s * 1e3:9.3f} {bfs_s * 1e3:8.3f} "
              f"{relay_s / bfs_s:6.1f} {first * 1e3:10.1f} {fields * 1e3:11.1f} "
              f"{base * 1e3:7.2f} {fields / base:6.1f} {(relay_s + first) * 1e3:12.1f}")
    pre = [r[1] + r[3] for r in rows]
    bound = [r[1] + r[4] for r in rows]
    print(f"\npre-move (route + first field): median {statistics.median(pre) * 1e3:.1f} ms, "
          f"max {max(pre) * 1e3:.1f} ms over {len(rows)} camera pairs (target <= 100 ms)")
    print(f"route + all fields of the route: median {statistics.median(bound) * 1e3:.1f} ms, "
          f"max {max(bound) * 1e3:.1f} ms")
    print(f"route search alone: max {max(r[1] for r in rows) * 1e3:.2f} ms; "
          f"relay/bfs ratio median {statistics.median(r[1] / r[2] for r in rows):.1f}; "
          f"geodesic field / distanceTransform ratio median "
          f"{statistics.median(field_s[c] / base_field_s[c] for c in masks):.1f}")

    grid = grid_graph(args.grid)
    corner_a, corner_b = grid.nodes[0], grid.nodes[-1]
    gg = to_nx(grid)
    astar_s = median_s(lambda: plan_route(grid, corner_a, corner_b), max(3, args.repeat // 4))
    bfs_s = median_s(lambda: nx.shortest_path(gg, corner_a, corner_b), args.repeat)
    print(f"{args.grid}x{args.grid} grid ({len(grid.nodes)} cameras, {len(grid.edges)} edges), "
          f"corner to corner: A* {astar_s * 1e3:.1f} ms, networkx BFS {bfs_s * 1e3:.2f} ms, "
          f"ratio {astar_s / bfs_s:.1f}")


if __name__ == "__main__":
    main()
