"""The empty-scene gate of the detector (``Detector.is_empty_scene``): its margins and what
it saves, per camera, measured in one run.

Usage::

    .venv/bin/python benchmarks/bench_empty_scene.py --models experiment/default/models
    .venv/bin/python benchmarks/bench_empty_scene.py --models D --scenario two_rooms --frames 100

Frames come from a world with another seed than the install's (new sensor noise), through
JPEG at the scenario's quality: ``--frames`` with the robot out of view and as many with it
in view (half whole, half partly: at the image edges, behind furniture). Per camera:

* the largest difference from the empty scene (grey levels, exposure matched, at the
  position net's resolution) over the frames without the robot (``empty_max``) and the
  smallest over the frames with all of the robot in view (``whole_min``) and with part of it
  (``part_min``: at the image edge or behind furniture, with that frame's visible share; at
  least the 30 % of its silhouette the scorer counts as in view):
  the gate's threshold must lie between;
* with the operator's threshold (``--levels``, its default): the share of frames without
  the robot that the gate answers (``gated%``) and the frames with any of the robot in view
  it would hide (``hidden``; a sliver of a few pixels may be, as the networks too would
  miss it);
* CPU ms per frame without the robot, the networks run on every frame against the gate
  (one torch thread, frames decoded beforehand, interleaved frame by frame), and the ratio.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.render import FLOOR
from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from operators.detector import EMPTY_SCENE_LEVELS
from relay.detector.collect import jpeg_roundtrip, out_of_view_positions
from relay.detector.model import Detector, downscale, load_checkpoint


def difference(det: Detector, frame: np.ndarray) -> float:
    """The largest difference from the empty scene, as the gate measures it."""
    out = det.empty_scene_difference(downscale(frame, det.cfg))
    assert out is not None  # a gated detector
    return out


def camera_frames(world: World, cam: str, n: int, rng: np.random.Generator
                  ) -> tuple[list[np.ndarray], list[np.ndarray], list[tuple[np.ndarray, float]]]:
    """Frames without the robot; with all of it in view; with part of it (and how much)."""
    q = world.scenario.sensor.jpeg_quality
    fps = world.scenario.camera(cam).fps
    empty = []
    for x, y in out_of_view_positions(world, cam, n, rng):
        world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
        world.step(1.0 / fps)
        empty.append(jpeg_roundtrip(world.render(cam), q))
    # The robot anywhere on the floor any camera sees, so also just beyond this camera's
    # edges (a sliver in view) and behind furniture: half the frames with the whole robot
    # in view, half with part of it only.
    floor = np.concatenate([v.points[v.surface == FLOOR][::9, :2] for v in
                            (world.static_view(c) for c in world.camera_ids)])
    whole: list[np.ndarray] = []
    part: list[tuple[np.ndarray, float]] = []
    while len(whole) < n // 2 or len(part) < n - n // 2:
        x, y = floor[rng.integers(len(floor))]
        try:
            world.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
        except ValueError:  # in collision (a wall's edge): another place
            continue
        world.step(1.0 / fps)
        t = world.truth(cam)
        if not t.visible:
            continue
        if t.visible_fraction >= 0.99 and len(whole) < n // 2:
            whole.append(jpeg_roundtrip(world.render(cam), q))
        elif t.visible_fraction < 0.99 and len(part) < n - n // 2:
            part.append((jpeg_roundtrip(world.render(cam), q), t.visible_fraction))
    return empty, whole, part


def cpu_ms(fn, frames: list[np.ndarray]) -> float:
    t0 = time.thread_time()
    for f in frames:
        fn(f)
    return (time.thread_time() - t0) / len(frames) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, required=True, help="directory of <cam>.pt")
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--cameras", nargs="*")
    ap.add_argument("--frames", type=int, default=150, help="per camera, each kind")
    ap.add_argument("--levels", type=float, default=EMPTY_SCENE_LEVELS,
                    help="the gate's threshold (grey levels; the operator's default)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    path = Path(a.scenario)
    sc = load_scenario(path if path.exists() else SCENARIO_DIR / f"{a.scenario}.json5")
    world = World(sc, seed=sc.seed + 1000)
    rng = np.random.default_rng(5)
    print(f"scenario {sc.name}, threshold {a.levels:g} grey levels, {a.frames} frames of each "
          "kind per camera")
    print(f"{'cam':>4} {'empty_max':>9} {'whole_min':>9} {'part_min':>8} {'(vis)':>5} "
          f"{'gated%':>7} {'hidden':>6} {'ungated_ms':>10} {'gated_ms':>8} {'ratio':>6}")
    worst = 0
    for cam in a.cameras or world.camera_ids:
        ck_path = a.models / f"{cam}.pt"
        if not ck_path.is_file():
            print(f"{cam:>4} no {ck_path}")
            continue
        ck = load_checkpoint(ck_path)
        full = Detector(ck.model, cam, ck.version)
        gated = Detector(ck.model, cam, ck.version, empty_scene_levels=a.levels)
        if gated.background is None:
            print(f"{cam:>4} the checkpoint has no empty scene: no gate")
            continue
        empty, whole, part = camera_frames(world, cam, a.frames, rng)
        e_max = max(difference(gated, f) for f in empty)
        w_min = min(difference(gated, f) for f in whole)
        p_diff = [difference(gated, f) for f, _vis in part]
        p_min = min(p_diff)
        p_vis = part[int(np.argmin(p_diff))][1]
        share = np.mean([gated.is_empty_scene(downscale(f, gated.cfg)) for f in empty])
        robot = whole + [f for f, _vis in part]
        hidden = sum(gated.is_empty_scene(downscale(f, gated.cfg)) for f in robot)
        worst = max(worst, hidden)
        full_ms = gate_ms = 0.0
        for f in empty:  # interleaved: both see the same load
            full_ms += cpu_ms(full.detect, [f])
            gate_ms += cpu_ms(gated.detect, [f])
        full_ms, gate_ms = full_ms / len(empty), gate_ms / len(empty)
        print(f"{cam:>4} {e_max:9.1f} {w_min:9.1f} {p_min:8.1f} {p_vis:5.2f} "
              f"{100 * share:7.1f} {hidden:6d} "
              f"{full_ms:10.2f} {gate_ms:8.2f} {gate_ms / full_ms:6.2f}")
    return 1 if worst else 0


if __name__ == "__main__":
    raise SystemExit(main())
