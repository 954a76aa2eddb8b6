"""Field construction time on 640x480 masks, one core, against a baseline of the same run.

    .venv/bin/python benchmarks/bench_field.py [--repeat N] [--no-sim]

Prints, per mask, the median and best construction time (ms) of each field kind and its
ratio to ``cv2.distanceTransform`` of the same mask (the baseline, timed in the same run, so
the ratios carry across machines). Masks: a synthetic office and, unless ``--no-sim``, the
simulator's drivable mask of every camera of the default scenario. Target: geodesic
<= 30 ms for a 640x480 view.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

from relay.field import GeodesicField, PotentialField

cv2.setNumThreads(1)


def office_mask() -> tuple[np.ndarray, tuple[float, float]]:
    """A 640x480 office: walls with doorways, desks, a round table; goal behind two walls."""
    m = np.zeros((480, 640), np.uint8)
    m[10:470, 10:630] = 255
    cv2.rectangle(m, (200, 0), (220, 350), 0, -1)
    cv2.rectangle(m, (400, 130), (420, 480), 0, -1)
    cv2.rectangle(m, (80, 300), (150, 360), 0, -1)
    cv2.rectangle(m, (260, 60), (340, 120), 0, -1)
    cv2.circle(m, (520, 100), 40, 0, -1)
    return m, (600.0, 420.0)


def sim_masks() -> list[tuple[str, np.ndarray, tuple[float, float]]]:
    from edge.sim.scenario import load_scenario
    from edge.sim.world import World

    world = World(load_scenario("default"))
    out = []
    for cam in world.scenario.cameras:
        mask = world.drivable_mask(cam.id)
        ys, xs = np.nonzero(mask)
        # goal: the drivable pixel farthest (in image rows) from the prompt point's row
        i = int(np.argmin(ys)) if cam.prompt[1] > mask.shape[0] / 2 else int(np.argmax(ys))
        out.append((f"sim cam {cam.id}", mask, (float(xs[i]), float(ys[i]))))
    return out


def timed(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    fn()  # warm caches (line orders per grid shape)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--no-sim", action="store_true", help="synthetic mask only")
    args = ap.parse_args()
    masks = [("office", *office_mask())]
    if not args.no_sim:
        masks += sim_masks()
    print(f"{'mask':<12} {'kind':<10} {'median ms':>9} {'best ms':>8} {'x baseline':>10}"
          f"  notes")
    for name, mask, goal in masks:
        base, base_best = timed(
            lambda m=mask: cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE),
            args.repeat)
        print(f"{name:<12} {'baseline':<10} {base:9.2f} {base_best:8.2f} {1.0:10.1f}"
              f"  cv2.distanceTransform")
        for kind, cls in (("potential", PotentialField), ("geodesic", GeodesicField)):
            med, best = timed(lambda c=cls, m=mask, g=goal: c(m, g), args.repeat)
            note = ""
            if cls is GeodesicField:
                f = GeodesicField(mask, goal)
                note = f"grid {f.grid.shape[1]}x{f.grid.shape[0]} ({f.scale} px/cell)"
            print(f"{name:<12} {kind:<10} {med:9.2f} {best:8.2f} {med / base:10.1f}  {note}")


if __name__ == "__main__":
    main()
