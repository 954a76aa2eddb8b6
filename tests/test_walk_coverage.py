"""The install walk's turns at the boundary: aimed at the least visited part of the region
(once it has seen how turns show in the image), it covers more of the view than random
turns, for a camera looking down and for a mirrored one alike."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relay.detector.collect import CollectSettings, _Walker

FPS = 10.0
PX_PER_M = 100.0  # image px per metre of driving in this toy camera


def region() -> np.ndarray:
    """An L: a wide room at the bottom and a narrow arm going up on the right."""
    mask = np.zeros((300, 400), np.uint8)
    mask[200:290, 10:390] = 1
    mask[10:200, 330:390] = 1
    return mask


def walk(bias: float, yaw_sign: int, seed: int, frames: int = 3000) -> tuple[float, int]:
    """(share of the region's 20 px cells visited, the walker's yaw votes)."""
    mask = region()
    s = CollectSettings(coverage_bias=bias)
    walker = _Walker(mask, s, FPS, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    u, v, heading = 100.0, 240.0, float(rng.uniform(-math.pi, math.pi))
    visited = set()
    for _ in range(frames):
        lin, ang = walker.command(True, (u, v))
        heading += yaw_sign * ang / FPS
        u += lin * PX_PER_M / FPS * math.cos(heading)
        v += lin * PX_PER_M / FPS * math.sin(heading)
        u, v = min(max(u, 0.0), 399.0), min(max(v, 0.0), 299.0)  # walls stop the toy robot
        if mask[int(v), int(u)]:
            visited.add((int(v) // 20, int(u) // 20))
    cells = {(r // 20, c // 20) for r, c in zip(*np.nonzero(mask), strict=True)}
    return len(visited & cells) / len(cells), walker.yaw_votes


@pytest.mark.parametrize("yaw_sign", [-1, 1])
def test_aimed_turns_cover_more_of_the_region_than_random_ones(yaw_sign):
    aimed = [walk(0.7, yaw_sign, seed) for seed in range(4)]
    random_ = [walk(0.0, yaw_sign, seed) for seed in range(4)]
    assert np.mean([a for a, _ in aimed]) > np.mean([r for r, _ in random_]) + 0.05
    # It learnt how turns show in this image, from its own turns.
    assert all(np.sign(votes) == yaw_sign for _, votes in aimed)
