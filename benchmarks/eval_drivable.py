"""Score drivable-region segmentation on every camera of a simulated scenario.

For each camera: render ``--frames`` noisy frames (sensor noise and flicker differ between
them), segment from the scenario's prompt pixel and print the IoU against two truths:

- ``floor``: :meth:`World.floor_mask`, the visible floor connected to the robot's start,
  which is what the image shows and what a segmenter can recover;
- ``drivable``: :meth:`World.drivable_mask`, the floor where the robot *centre* may stand
  (eroded by the robot radius in the world). The ``ceiling`` column is IoU(floor,
  drivable), the best any segmenter of the visible floor can score against it.

``--prompts scenario`` (default) segments from the scenario's one prompt pixel per camera.
The prompt's region grower follows one floor surface, so floor of *another room* seen
through a doorway (other colour and texture) is missed; the ``other room px`` column counts
that truth. ``--prompts per-floor`` stands in for an installer who clicks once on every
floor surface the camera shows: besides the scenario prompt, one point per other room whose
visible floor covers at least 0.2% of the image (its most interior pixel, from the
simulator's room map, as the person would choose it).

``--robot hidden`` (default) first moves the robot to a reachable pose that no part of the
robot shows in this camera; ``--robot start`` leaves it at the start pose, in view of the
cameras that see it (the ``robot px`` column says how many pixels it covers).

    python benchmarks/eval_drivable.py --scenario default
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from relay.drivable import DrivableError, DrivableSettings, segment_drivable


def iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 1.0


def floor_prompts(world: World, cam: str, prompt: tuple[float, float],
                  floor: np.ndarray) -> tuple[list[tuple[float, float]], int]:
    """The scenario prompt, then one pixel per other room's visible floor (>= 0.2% of the
    image; its most interior pixel), and how many floor pixels belong to other rooms."""
    view = world.static_view(cam)
    room = world.floor_map.room_at(view.points[..., 0], view.points[..., 1])
    own = room[round(prompt[1]), round(prompt[0])]
    prompts = [tuple(map(float, prompt))]
    other = (floor > 0) & (room != own)
    for rid in np.unique(room[other]):
        part = ((floor > 0) & (room == rid)).astype(np.uint8)
        if part.sum() < 0.002 * part.size:
            continue
        # Padded: the image border counts as an edge of the visible floor.
        inner = cv2.distanceTransform(np.pad(part, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
        v, u = np.unravel_index(int(np.argmax(inner)), inner.shape)
        prompts.append((float(u), float(v)))
    return prompts, int(np.count_nonzero(other))


def hide_robot(world: World, cam: str) -> bool:
    """Teleport the robot to a reachable pose that camera ``cam`` does not see at all."""
    fm = world.floor_map
    rng = np.random.default_rng(0)
    xs = fm.x0 + fm.res * rng.uniform(0, fm.nx, 4000)
    ys = fm.y0 + fm.res * rng.uniform(0, fm.ny, 4000)
    for x, y in zip(xs, ys, strict=True):
        if not world.is_reachable(float(x), float(y)):
            continue
        try:
            world.place_robot(float(x), float(y), 0.0)
        except ValueError:
            continue
        if world.truth(cam).bbox is None and not world.robot_mask(cam).any():
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="default", help="shipped name or json5 path")
    ap.add_argument("--frames", type=int, default=5, help="frames per camera (median)")
    ap.add_argument("--robot", choices=("hidden", "start"), default="hidden")
    ap.add_argument("--target", type=float, default=0.93, help="IoU target vs floor")
    ap.add_argument("--prompts", choices=("scenario", "per-floor"), default="scenario",
                    help="one prompt per camera, or one more per other visible floor")
    args = ap.parse_args(argv)

    sc = load_scenario(args.scenario)
    world = World(sc)
    settings = DrivableSettings()
    start = world.robot_pose()
    print(f"scenario {sc.name!r} ({args.scenario}), {args.frames} frame(s) per camera, "
          f"robot {args.robot}, prompts {args.prompts}")
    print(f"{'cam':>4} {'IoU floor':>9} {'IoU drivable':>12} {'ceiling':>7} "
          f"{'prec':>5} {'recall':>6} {'robot px':>8} {'other room px':>13} {'prompts':>7} "
          f"{'ms':>6}")
    worst = 1.0
    for spec in sc.cameras:
        cam = spec.id
        world.place_robot(*start)
        if args.robot == "hidden" and not hide_robot(world, cam):
            print(f"{cam:>4} (no pose hides the robot; it stays in view)")
        frames = []
        for _ in range(args.frames):
            frames.append(world.render(cam))
            world.step(0.1)  # new noise and flicker; the robot has no command and stays
        robot_px = int(np.count_nonzero(world.robot_mask(cam)))
        floor, drivable = world.floor_mask(cam), world.drivable_mask(cam)
        prompts, other_px = floor_prompts(world, cam, spec.prompt, floor)
        if args.prompts == "scenario":
            prompts = prompts[:1]
        t0 = time.perf_counter()
        try:
            mask = segment_drivable(frames, prompts, settings)
        except DrivableError as e:
            print(f"{cam:>4} FAILED: {e}")
            worst = 0.0
            continue
        ms = 1000 * (time.perf_counter() - t0)
        inter = np.count_nonzero((mask > 0) & (floor > 0))
        prec = inter / max(np.count_nonzero(mask), 1)
        rec = inter / max(np.count_nonzero(floor), 1)
        f_iou = iou(mask, floor)
        worst = min(worst, f_iou)
        print(f"{cam:>4} {f_iou:9.3f} {iou(mask, drivable):12.3f} {iou(floor, drivable):7.3f} "
              f"{prec:5.3f} {rec:6.3f} {robot_px:8d} {other_px:13d} {len(prompts):7d} "
              f"{ms:6.0f}")
    ok = worst >= args.target
    print(f"worst IoU vs floor {worst:.3f}: {'meets' if ok else 'misses'} the "
          f"{args.target:.2f} target")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
