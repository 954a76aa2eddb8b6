"""Score the controller's planning region against where the robot's centre can really be.

The controller plans in each camera on the stored drivable mask (the visible floor) eroded
by a margin: ``robot_margin_share`` times the robot's half-width at that image row (from the
mask sidecar's ``robot_width``, measured on the install's spins) plus
``robot_margin_extra_px`` (see ``operators/controller.py``). This script compares that
planning region, for several shares, with the simulator's :meth:`World.centre_region`: the
pixels where the detected centre (the top of the base) can be with the robot clear of
walls and furniture. Per camera and share it prints:

- ``missed %``: centre-region pixels the planning region leaves out (the robot is kept
  farther from walls than it needs to be; doorways look narrower);
- ``beyond px``: planning-region pixels outside the centre region (the robot is allowed
  where its body would touch a wall), with the 99th percentile and the maximum of their
  distance to the centre region (px).

Both count only pixels where a robot centred there is wholly in view (at least its
half-width from the image border): nearer the border the planning region's extent decides
nothing the detections could follow.

    python benchmarks/eval_margin.py --masks experiment/default/masks [--share 0.3 0.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from relay.drivable import DrivableError, RobotWidth, erode_for_robot, load_mask


def planning_region(mask: np.ndarray, width: RobotWidth | None, share: float,
                    extra_px: float) -> np.ndarray:
    """The controller's planning mask away from the goal: the stored mask eroded by
    ``share`` of the robot's half-width plus ``extra_px`` (the mask itself at share 0)."""
    if width is None or share <= 0:
        return mask > 0
    return erode_for_robot(mask, width.scaled(share), extra_px) > 0


def in_view(shape: tuple[int, int], width: RobotWidth | None) -> np.ndarray:
    """Pixels at least the robot's half-width at their row from the image border: where a
    robot centred there is wholly in view (the whole image without a width)."""
    h, w = shape
    rows, cols = np.arange(h)[:, None], np.arange(w)[None]
    half = width.at(rows) if width is not None else np.zeros((h, 1))
    return (cols >= half) & (cols <= w - 1 - half) & (rows >= half) & (rows <= h - 1 - half)


def score(region: np.ndarray, truth: np.ndarray,
          where: np.ndarray | None = None) -> dict[str, float]:
    """``missed`` share of ``truth`` outside ``region``; ``beyond`` pixels of ``region``
    outside ``truth`` and their distance to it (p99, max; px); both counted only
    ``where`` (default: everywhere)."""
    dist = cv2.distanceTransform((truth == 0).astype(np.uint8), cv2.DIST_L2, 5)
    where = np.ones(truth.shape, bool) if where is None else where
    region, truth = (region > 0) & where, (truth > 0) & where
    beyond = region & ~truth
    far = dist[beyond]
    return {"missed": float((truth & ~region).sum() / max(truth.sum(), 1)),
            "beyond": int(beyond.sum()),
            "beyond_p99": float(np.percentile(far, 99)) if far.size else 0.0,
            "beyond_max": float(far.max()) if far.size else 0.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="default")
    ap.add_argument("--masks", type=Path, required=True,
                    help="learned masks with sidecars (an experiment's DIR/masks)")
    ap.add_argument("--share", type=float, nargs="+", default=[0.0, 0.3, 0.5, 0.8],
                    help="robot_margin_share values to score")
    ap.add_argument("--extra-px", type=float, default=3.0, help="robot_margin_extra_px")
    args = ap.parse_args(argv)
    world = World(load_scenario(args.scenario))
    print(f"{'cam':>4} {'share':>5} {'missed %':>8} {'beyond px':>9} {'p99':>5} {'max':>5}")
    for cam in world.camera_ids:
        try:
            mask, meta = load_mask(args.masks / f"{cam}.png")
        except (DrivableError, OSError) as exc:
            print(f"eval_margin: camera {cam}: {exc}", file=sys.stderr)
            return 1
        width = RobotWidth(*meta["robot_width"]) if meta.get("robot_width") else None
        truth = world.centre_region(cam)
        for share in args.share:
            s = score(planning_region(mask, width, share, args.extra_px), truth,
                      in_view(truth.shape, width))
            print(f"{cam:>4} {share:5.2f} {100 * s['missed']:8.1f} {s['beyond']:9d} "
                  f"{s['beyond_p99']:5.1f} {s['beyond_max']:5.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
