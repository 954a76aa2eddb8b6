"""The empty-scene gate of the detector (``Detector.is_empty_scene``): its margins and what
it saves, per camera, measured in one run.

Usage::

    .venv/bin/python benchmarks/bench_empty_scene.py --models experiment/default/models
    .venv/bin/python benchmarks/bench_empty_scene.py --models D --scenario two_rooms --frames 100

Frames come from a world with another seed than the install's (new sensor noise), through
JPEG at the scenario's quality: ``--frames`` with the robot out of view and as many with it
in view anywhere (partly visible at the image edges too). Per camera:

* the largest difference from the empty scene (grey levels, exposure matched, at the
  position net's resolution) over the frames without the robot (``empty_max``) and the
  smallest over the frames with it (``robot_min``): the gate's threshold must lie between;
* with the operator's threshold (``--levels``, its default): the share of frames without
  the robot that the gate answers (``gated%``) and the frames with the robot it would hide
  (``hidden``, must be 0);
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

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from operators.detector import EMPTY_SCENE_LEVELS
from relay.detector.collect import jpeg_roundtrip, out_of_view_positions
from relay.detector.model import Detector, _median_brightness, downscale, load_checkpoint


def difference(det: Detector, frame: np.ndarray) -> float:
    """The largest difference from the empty scene, as the gate measures it."""
    small = downscale(frame, det.cfg)
    empty = downscale(det.background, det.cfg)
    med = _median_brightness(np.stack([small, empty])) + np.float32(1.0)
    gain = med[0] / max(med[1], np.float32(1.0))
    return float(np.abs(small.astype(np.float32) - gain * empty.astype(np.float32)).max())


def camera_frames(world: World, cam: str, n: int, rng: np.random.Generator
                  ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    q = world.scenario.sensor.jpeg_quality
    fps = world.scenario.camera(cam).fps
    empty = []
    for x, y in out_of_view_positions(world, cam, n, rng):
        world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
        world.step(1.0 / fps)
        empty.append(jpeg_roundtrip(world.render(cam), q))
    robot = []
    pts = world.viewable_positions(cam)
    while len(robot) < n:
        x, y = pts[rng.integers(len(pts))]
        try:
            world.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
        except ValueError:  # in collision (a wall's edge): another place
            continue
        world.step(1.0 / fps)
        if world.truth(cam).visible:
            robot.append(jpeg_roundtrip(world.render(cam), q))
    return empty, robot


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
    print(f"{'cam':>4} {'empty_max':>9} {'robot_min':>9} {'gated%':>7} {'hidden':>6} "
          f"{'ungated_ms':>10} {'gated_ms':>8} {'ratio':>6}")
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
        empty, robot = camera_frames(world, cam, a.frames, rng)
        e_max = max(difference(gated, f) for f in empty)
        r_min = min(difference(gated, f) for f in robot)
        share = np.mean([gated.is_empty_scene(downscale(f, gated.cfg)) for f in empty])
        hidden = sum(gated.is_empty_scene(downscale(f, gated.cfg)) for f in robot)
        worst = max(worst, hidden)
        full_ms = gate_ms = 0.0
        for f in empty:  # interleaved: both see the same load
            full_ms += cpu_ms(full.detect, [f])
            gate_ms += cpu_ms(gated.detect, [f])
        full_ms, gate_ms = full_ms / len(empty), gate_ms / len(empty)
        print(f"{cam:>4} {e_max:9.1f} {r_min:9.1f} {100 * share:7.1f} {hidden:6d} "
              f"{full_ms:10.2f} {gate_ms:8.2f} {gate_ms / full_ms:6.2f}")
    return 1 if worst else 0


if __name__ == "__main__":
    raise SystemExit(main())
