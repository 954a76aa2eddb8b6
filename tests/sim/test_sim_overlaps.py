from collections import deque
from itertools import pairwise

import cv2
import numpy as np
import pytest

from edge.sim.scenario import load_scenario, shipped_scenarios
from edge.sim.world import World

MIN_OVERLAP_M2 = 0.5  # co-visible area that counts as a usable handover region


def _graph(world: World) -> dict[str, set[str]]:
    g: dict[str, set[str]] = {c: set() for c in world.camera_ids}
    for (a, b), area in world.overlaps().items():
        if area >= MIN_OVERLAP_M2:
            g[a].add(b)
            g[b].add(a)
    return g


def _path(g: dict[str, set[str]], a: str, b: str) -> list[str]:
    prev, todo = {a: None}, deque([a])
    while todo:
        n = todo.popleft()
        for m in sorted(g[n]):
            if m not in prev:
                prev[m] = n
                todo.append(m)
    out, n = [], b
    while n is not None:
        out.append(n)
        n = prev[n]
    return out[::-1] if out[-1] == a else []


def test_default_overlap_graph_matches_the_paper(default_world):
    w = default_world
    ov = w.overlaps()
    assert ("4", "7") not in ov and ("7", "4") not in ov  # 7 and 4 share no floor at all
    g = _graph(w)
    assert {tuple(sorted((a, b))) for a in g for b in g[a]} == {
        ("3", "6"), ("4", "5"), ("4", "8"), ("5", "6"), ("5", "8"), ("7", "8")}
    assert _path(g, "7", "4") == ["7", "8", "4"]
    cycle = ["7", "5", "3", "7", "4", "8", "6"]
    hops = [len(_path(g, a, b)) - 1 for a, b in pairwise(cycle)]
    assert all(h >= 1 for h in hops) and sum(h > 1 for h in hops) >= 4


def test_camera_5_sees_the_corner_and_its_split(default_world):
    w = default_world
    pts = w.viewable_positions("5")
    assert (pts[:, 0] < 7.6).any() and (pts[:, 1] > 1.9).any()  # both corridor arms
    cam = w.camera("5")
    polys = {v.id: np.array(v.polygon, np.float32) for v in cam.spec.virtual}

    def share_in(poly: np.ndarray, other: str) -> float:
        mine = {tuple(p) for p in np.round(pts / 0.05).astype(int)}
        theirs = {tuple(p) for p in np.round(w.viewable_positions(other) / 0.05).astype(int)}
        both = np.array(sorted(mine & theirs)) * 0.05
        uv = [w.pixel_of("5", x, y) for x, y in both]
        inside = [cv2.pointPolygonTest(poly, (float(u), float(v)), False) >= 0 for u, v in uv]
        return float(np.mean(inside))

    assert share_in(polys["5a"], "8") > 0.9 and share_in(polys["5a"], "4") > 0.9
    assert share_in(polys["5b"], "6") > 0.9


@pytest.mark.parametrize("path", shipped_scenarios(), ids=lambda p: p.stem)
def test_every_camera_overlaps_and_graph_is_connected(path):
    w = World.from_scenario(load_scenario(path))
    g = _graph(w)
    assert all(g[c] for c in g), {c: n for c, n in g.items() if not n}
    first = w.camera_ids[0]
    assert all(_path(g, first, c) for c in w.camera_ids)
