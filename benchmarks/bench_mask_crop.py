"""Time of the crop masking (:func:`relay.detector.model.mask_crop`) against its plain numpy
definition, measured in the same run. Training the refiner masks every crop of every batch
(about 29,000 per camera at the main job's settings), and the detector masks two crops per
frame where the robot is seen.

Usage::

    .venv/bin/python benchmarks/bench_mask_crop.py [--side 64] [--crops 400] [--repeat 5]

Prints microseconds per crop for both, the ratio fast / plain (below 1: faster) and
whether every output was equal.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relay.detector.model import DetectorConfig, mask_crop, mask_crop_plain, mask_crops


def per_crop_us(fn: Callable[..., np.ndarray], crops: np.ndarray, bgs: np.ndarray,
                cfg: DetectorConfig, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):  # the best of several passes: the least disturbed by other work
        t0 = time.perf_counter()
        for crop, bg in zip(crops, bgs, strict=True):
            fn(crop, bg, cfg)
        best = min(best, time.perf_counter() - t0)
    return best / len(crops) * 1e6


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--side", type=int, default=DetectorConfig().crop, help="crop side, px")
    p.add_argument("--crops", type=int, default=400)
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args(argv)
    cfg = DetectorConfig()
    rng = np.random.default_rng(0)
    # A scene with texture and an exposure change, a dark "robot" in the middle.
    bgs = rng.integers(30, 220, (args.crops, args.side, args.side, 3), dtype=np.uint8)
    crops = np.clip(bgs * rng.uniform(0.9, 1.1, (args.crops, 1, 1, 1)), 0, 255).astype(np.uint8)
    q = args.side // 4
    crops[:, q:3 * q, q:3 * q] = (40, 60, 200)
    equal = all(np.array_equal(mask_crop(c, b, cfg), mask_crop_plain(c, b, cfg))
                for c, b in zip(crops, bgs, strict=True))
    plain = per_crop_us(mask_crop_plain, crops, bgs, cfg, args.repeat)
    fast = per_crop_us(mask_crop, crops, bgs, cfg, args.repeat)
    print(f"{args.crops} crops of {args.side} px, best of {args.repeat} passes")
    print(f"plain numpy   {plain:8.1f} us/crop")
    print(f"mask_crop     {fast:8.1f} us/crop")
    print(f"ratio fast / plain: {fast / plain:.2f}; outputs equal: {equal}")
    batch = 32  # a refiner training batch (masked MASK_CHUNK crops at a time)
    best = float("inf")
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out = [mask_crops(crops[i:i + batch], bgs[i:i + batch], cfg)
               for i in range(0, len(crops), batch)]
        best = min(best, time.perf_counter() - t0)
    batched = best / len(crops) * 1e6
    same = all(np.array_equal(m, mask_crop_plain(c, b, cfg))
               for m, c, b in zip(np.concatenate(out), crops, bgs, strict=True))
    print(f"mask_crops    {batched:8.1f} us/crop in batches of {batch}")
    print(f"ratio batched / plain: {batched / plain:.2f}; outputs equal: {same}")
    equal = equal and same
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
