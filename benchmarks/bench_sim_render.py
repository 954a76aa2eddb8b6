"""Simulator throughput: 60 s of simulated time, every camera at its fps, plus JPEG.

Run: ``.venv/bin/python benchmarks/bench_sim_render.py [--scenario default] [--seconds 60]``
Prints the one-time static-render cost per camera, then wall seconds, frames rendered,
mean ms per frame for rendering and for JPEG encoding, mean JPEG size and the ratio of
simulated to wall time. Target (default scenario, 2 cores): 60 s simulated in < 20 s wall.
"""

from __future__ import annotations

import argparse
import math
import time

from edge.sim.render import encode_jpeg
from edge.sim.scenario import load_scenario
from edge.sim.world import World

PHYSICS_DT = 0.02  # s between world.step calls; each is sub-stepped at 5 ms internally


def _steer(world: World, route: list[tuple[float, float]]) -> tuple[float, float]:
    x, y, th = world.robot_pose()
    if math.dist((x, y), route[0]) < 0.15 and len(route) > 1:
        route.append(route.pop(0))
    gx, gy = route[0]
    err = (math.atan2(gy - y, gx - x) - th + math.pi) % (2 * math.pi) - math.pi
    return (0.3 if abs(err) < 0.4 else 0.0), max(-1.5, min(1.5, 2.5 * err))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)

    t0 = time.perf_counter()
    world = World.from_scenario(sc)
    for cam in world.camera_ids:
        view = world.static_view(cam)
        print(f"static render cam {cam}: {view.render_s * 1e3:.0f} ms")
    print(f"world build incl. static renders: {time.perf_counter() - t0:.2f} s")

    # Scripted path (office): along the corridor past cameras 8, 4, 5 and 6 and back,
    # steered towards waypoints from the true pose.
    route = [(8.6, 0.9), (8.6, 4.8), (8.6, 0.9), (1.0, 0.9)] if sc.name == "office" else []
    if route:
        world.place_robot(1.0, 0.9, 0.0)
    next_frame = dict.fromkeys(world.camera_ids, 0.0)
    render_s = jpeg_s = 0.0
    frames = nbytes = 0
    steps = round(args.seconds / PHYSICS_DT)
    wall0 = time.perf_counter()
    for i in range(steps):
        t = i * PHYSICS_DT
        world.set_command(*_steer(world, route) if route else (0.2, 0.25 * math.sin(t / 2)))
        world.step(PHYSICS_DT)
        now = world.time_ns * 1e-9
        for cam in world.camera_ids:
            if now + 1e-9 < next_frame[cam]:
                continue
            next_frame[cam] += 1.0 / world.camera(cam).fps
            a = time.perf_counter()
            img = world.render(cam)
            b = time.perf_counter()
            nbytes += len(encode_jpeg(img, sc.sensor.jpeg_quality))
            jpeg_s += time.perf_counter() - b
            render_s += b - a
            frames += 1
    wall = time.perf_counter() - wall0
    print(f"simulated {args.seconds:.0f} s, {len(world.camera_ids)} cameras, "
          f"{frames} frames in {wall:.2f} s wall")
    print(f"render {render_s / frames * 1e3:.2f} ms/frame, jpeg {jpeg_s / frames * 1e3:.2f} "
          f"ms/frame, mean jpeg {nbytes / frames:.0f} bytes")
    print(f"sim/wall time ratio {args.seconds / wall:.2f}x; collisions {len(world.collisions)}; "
          f"final pose {tuple(round(p, 2) for p in world.robot_pose())}")


if __name__ == "__main__":
    main()
