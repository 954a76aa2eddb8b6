"""The install walk's turns at the boundary: aimed at the least visited part of the region
(once it has seen how turns show in the image), it covers more of the view than random
turns, for a camera looking down and for a mirrored one alike."""

from __future__ import annotations

import math

import cv2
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


def walk(bias: float, yaw_sign: int, seed: int, frames: int = 3000,
         px_per_m: float = PX_PER_M) -> tuple[float, int]:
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
        u += lin * px_per_m / FPS * math.cos(heading)
        v += lin * px_per_m / FPS * math.sin(heading)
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


@pytest.mark.parametrize("yaw_sign", [-1, 1])
def test_a_slow_moving_image_still_teaches_how_turns_show(yaw_sign):
    # 1.2 px per frame: three frames after a turn are too few to tell the new direction,
    # so the walker waits for more; its early random turns are ones whose sign shows.
    assert all(np.sign(walk(0.7, yaw_sign, seed, frames=1500, px_per_m=40.0)[1]) == yaw_sign
               for seed in range(4))


# A pinhole camera looking along the floor: floor (x, y) m, y the depth; the far half of
# the floor is a thin band at the top of the image.
FOCAL_PX, CAM_HEIGHT_M, HORIZON_V, ROBOT_HEIGHT_M = 300.0, 1.0, 40.0, 0.4
FLOOR_X, FLOOR_Y = (-2.0, 2.0), (1.0, 7.0)


def project(x: float, y: float) -> tuple[float, float]:
    return 200.0 + FOCAL_PX * x / y, HORIZON_V + FOCAL_PX * CAM_HEIGHT_M / y


def floor_region() -> np.ndarray:
    mask = np.zeros((340, 400), np.uint8)
    corners = [project(x, y) for x, y in ((FLOOR_X[0], FLOOR_Y[0]), (FLOOR_X[1], FLOOR_Y[0]),
                                          (FLOOR_X[1], FLOOR_Y[1]), (FLOOR_X[0], FLOOR_Y[1]))]
    cv2.fillPoly(mask, [np.round(corners).astype(np.int32)], 1)
    return mask


def test_turns_aimed_by_floor_area_weigh_the_far_floor_by_its_area():
    # Once the walk's boxes give the scale, a cell's weight is the floor area it shows
    # (the sum of 1/h^2 over its pixels): the far cells, a thin band of the image, weigh
    # far more per pixel than the near ones; by image area every cell weighs the same.
    mask = floor_region()
    walkers = {by_floor: _Walker(mask, CollectSettings(coverage_by_floor=by_floor), FPS,
                                 np.random.default_rng(0)) for by_floor in (True, False)}
    for walker in walkers.values():
        for k in range(40):
            x, y = -1.5 + 3.0 * (k % 5) / 4, 1.5 + 5.0 * (k // 5) / 7
            u, v = project(x, y)
            h = FOCAL_PX * ROBOT_HEIGHT_M / y
            walker.command(True, (u, v), (u - h / 2, v - h, u + h / 2, v))
    area = walkers[True]._cell_area()
    assert np.ndim(area) == 2 and walkers[False]._cell_area() == 1.0
    rows = np.nonzero(walkers[True].cell_free.any(1))[0]
    pixels = np.array([walkers[True].sample_cell[walkers[True].sample_cell // 6 == r].size
                       for r in rows], float)
    per_pixel = np.array([area[r][walkers[True].cell_free[r]].sum() for r in rows]) / pixels
    assert per_pixel[0] > 10 * per_pixel[-1]  # the top (far) row against the bottom (near)


def test_the_box_scale_model_is_linear_in_the_pixel_and_waits_for_enough_boxes():
    from relay.detector.collect import SCALE_MIN_BOXES, BoxScale

    scale = BoxScale()
    u, v = np.array([100.0, 300.0]), np.array([60.0, 300.0])
    seen = []
    for k in range(SCALE_MIN_BOXES):
        cu, cv = 50.0 + 10.0 * k, 80.0 + 7.0 * (k % 9)
        h = 0.2 * (cv - HORIZON_V) + 0.01 * cu  # a rolled camera: u matters a little
        seen.append(h)
        assert scale.heights(u, v) is None  # not before SCALE_MIN_BOXES boxes
        scale.add((cu, cv), (cu - h / 2, cv - h, cu + h / 2, cv))
    got = scale.heights(u, v)
    assert got is not None
    # Inside the range of heights seen it is the plane; beyond it clipped to 2x the most.
    assert got[0] == pytest.approx(0.2 * (60.0 - HORIZON_V) + 0.01 * 100.0, rel=1e-6)
    assert 2 * max(seen) < 0.2 * (300.0 - HORIZON_V) + 0.01 * 300.0
    assert got[1] == pytest.approx(2 * max(seen), rel=1e-9)
    scale.add((0.0, 0.0), (0.0, math.nan, 1.0, 1.0))  # a box without a height is ignored
    assert scale.n == SCALE_MIN_BOXES


def floor_walk_reach(margin_px: int, margin_widths: float, seed: int,
                     frames: int = 3000) -> tuple[float, int]:
    """(share of frames on the farthest sixth of the floor, frames past the floor's edge)
    for a walk with a boundary margin of ``margin_px`` plus ``margin_widths`` box widths."""
    mask = floor_region()
    # Cells only: aiming by direction too sends more runs along the floor's edges (a fifth
    # more frames past them in this toy), which is not what is compared here.
    s = CollectSettings(coverage_bias=0.9, boundary_margin_widths=margin_widths,
                        coverage_by_direction=0.0)
    # The walk boundary: the floor eroded by margin_px, as walk_boundary does.
    k = 2 * margin_px + 1
    region = cv2.erode(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    walker = _Walker(region, s, FPS, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 100)
    x, y, yaw = 0.0, 2.0, float(rng.uniform(-math.pi, math.pi))
    far = past = 0
    for _ in range(frames):
        u, v = project(x, y)
        h = FOCAL_PX * ROBOT_HEIGHT_M / y
        lin, ang = walker.command(True, (u, v), (u - h / 2, v - h, u + h / 2, v))
        yaw += ang / FPS
        # Walls 0.3 m past the floor's edge stop the toy robot, as in walk() above.
        x = min(max(x + lin / FPS * math.cos(yaw), FLOOR_X[0] - 0.3), FLOOR_X[1] + 0.3)
        y = min(max(y + lin / FPS * math.sin(yaw), FLOOR_Y[0] - 0.3), FLOOR_Y[1] + 0.3)
        far += y > FLOOR_Y[1] - (FLOOR_Y[1] - FLOOR_Y[0]) / 6
        past += not (FLOOR_X[0] <= x <= FLOOR_X[1] and FLOOR_Y[0] <= y <= FLOOR_Y[1])
    return far / frames, past


def test_a_margin_in_box_widths_walks_the_far_floor_a_fixed_one_keeps_off():
    # 12 px is 0.1 of the robot's width near the camera and 0.7 of it on the far edge.
    fixed = [floor_walk_reach(12, 0.0, seed) for seed in range(3)]
    scaled = [floor_walk_reach(2, 0.15, seed) for seed in range(3)]
    assert np.mean([f for f, _ in scaled]) > 1.3 * np.mean([f for f, _ in fixed]), (fixed, scaled)
    # ... and it does not drive past the floor's edge more for it.
    assert sum(p for _, p in scaled) <= sum(p for _, p in fixed) + 10, (fixed, scaled)


def test_after_a_turn_a_centre_going_further_out_turns_again_at_once():
    region = np.zeros((200, 200), np.uint8)
    region[20:180, 20:180] = 1
    walker = _Walker(region, CollectSettings(coverage_bias=0.0), FPS,
                     np.random.default_rng(0))
    u, v = 185.0, 100.0  # just past the right edge: the walker turns in place
    lin, ang = walker.command(True, (u, v))
    assert lin == 0.0 and ang != 0.0
    while ang != 0.0:  # the turn (the centre stays put)
        lin, ang = walker.command(True, (u, v))
    assert lin > 0.0  # driving again, still outside: allowed while it comes back ...
    back = _Walker(region, CollectSettings(coverage_bias=0.0), FPS, np.random.default_rng(0))
    # ... as a copy shows that sees the centre come back in: it never turns.
    lin2, ang2 = back.command(True, (u, v))
    while ang2 != 0.0:
        lin2, ang2 = back.command(True, (u, v))
    for k in range(8):
        lin2, ang2 = back.command(True, (u - 3.0 * (k + 1), v))
        assert ang2 == 0.0 and lin2 > 0.0
    # The first walker sees it go further out, 3 px a frame: it turns within two frames,
    # not after the whole grace period (1.5 s, 15 frames).
    for k in range(3):
        lin, ang = walker.command(True, (u + 3.0 * (k + 1), v))
        if ang != 0.0:
            break
    assert ang != 0.0 and lin == 0.0, k


def test_a_robot_that_does_not_move_while_driving_straight_turns_round():
    # Against a door jamb that the boundary does not show: the centre stays put inside.
    region = np.zeros((200, 200), np.uint8)
    region[20:180, 20:180] = 1
    walker = _Walker(region, CollectSettings(coverage_bias=0.0), FPS,
                     np.random.default_rng(0))
    box = (90.0, 80.0, 110.0, 100.0)  # 20 px wide: blocked below 2 px in a second
    commands = [walker.command(True, (100.0 + 0.05 * (k % 3), 100.0), box)
                for k in range(40)]
    first_turn = next(k for k, (_, ang) in enumerate(commands) if ang != 0.0)
    # Settling frames, then one second of straight driving that went nowhere.
    assert first_turn <= CollectSettings().settle_frames + 12, first_turn
    assert walker.blocked_turns >= 1
    # A robot that moves (0.5 px a frame, a far robot driving away) is not blocked.
    moving = _Walker(region, CollectSettings(coverage_bias=0.0), FPS, np.random.default_rng(0))
    assert all(moving.command(True, (100.0, 150.0 - 0.5 * k), box)[1] == 0.0
               for k in range(60))
    assert moving.blocked_turns == 0


def two_rooms_region() -> np.ndarray:
    """Two rooms side by side, joined by a door 30 px wide in the wall between them."""
    mask = np.zeros((200, 400), np.uint8)
    mask[20:180, 20:190] = 1
    mask[20:180, 210:380] = 1
    mask[85:115, 190:210] = 1  # the door
    return mask


def segment_inside(mask: np.ndarray, a: tuple[float, float], b: tuple[float, float],
                   slack_px: float) -> bool:
    n = max(2, math.ceil(math.dist(a, b)))
    for f in np.linspace(0.0, 1.0, n + 1):
        if f * math.dist(a, b) <= slack_px:
            continue
        u, v = a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])
        if not mask[round(v), round(u)]:
            return False
    return True


def test_turns_aim_only_at_pixels_a_straight_drive_reaches():
    # The left room walked a lot, the right one never: the aim goes through the door, to
    # right-room pixels in sight of the centre, never at the wall beside the door.
    from relay.detector.collect import AIM_START_SLACK_PX

    mask = two_rooms_region()
    walker = _Walker(mask, CollectSettings(), FPS, np.random.default_rng(0))
    for k in range(400):  # visits in the left room only
        walker.command(True, (40.0 + (k % 14) * 10.0, 30.0 + (k // 14) * 5.0))
    centre = (150.0, 100.0)  # facing the door, 40 px from it
    aims = [walker._aim_point(centre) for _ in range(200)]
    assert all(a is not None and segment_inside(mask, centre, a, AIM_START_SLACK_PX)
               for a in aims)
    right = [a for a in aims if a[0] > 210]
    assert len(right) > 100  # the unvisited room is where it aims, through the door
    # From the left room's top right corner, by the wall, the door is at too steep an
    # angle: no straight line reaches the right room, and it aims in the left one.
    corner = (185.0, 30.0)
    assert all(walker._aim_point(corner)[0] < 190 for _ in range(50))


def test_direction_bins_are_centred_on_the_image_axes():
    from relay.detector.collect import direction_bin

    angles = np.radians([0.0, 44.0, 46.0, 90.0, 180.0, -180.0, -90.0, -46.0, -44.0, 359.0])
    assert direction_bin(angles).tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 0, 0]


def aimed_directions(power: float, seed: int = 0) -> np.ndarray:
    """Image directions (bins) of 300 aims from the centre of a square region whose every
    cell was driven through up and down the image only."""
    from relay.detector.collect import direction_bin

    mask = np.zeros((240, 240), np.uint8)
    mask[10:230, 10:230] = 1
    walker = _Walker(mask, CollectSettings(coverage_by_direction=power), FPS,
                     np.random.default_rng(seed))
    for u in range(20, 230, 15):  # straight runs down the image, then up, in every column
        for v in [*range(15, 226, 3), *range(225, 14, -3)]:
            walker.command(True, (float(u), float(v)))
    centre = (120.0, 120.0)
    aims = [walker._aim_point(centre) for _ in range(300)]
    return direction_bin(np.array([math.atan2(a[1] - centre[1], a[0] - centre[0])
                                   for a in aims]))


def test_turns_aimed_by_direction_favour_directions_the_cells_lack():
    from relay.detector.collect import DIRECTION_BINS

    mask = np.zeros((240, 240), np.uint8)
    mask[10:230, 10:230] = 1
    walker = _Walker(mask, CollectSettings(), FPS, np.random.default_rng(0))
    for v in [*range(15, 226, 3), *range(225, 14, -3)]:
        walker.command(True, (120.0, float(v)))
    counts = walker.direction_visits.sum(0)
    # Only up and down counted: straight frames with a direction of motion, by bin.
    assert counts[1] > 0 and counts[3] > 0 and counts[0] == counts[2] == 0
    assert counts.sum() <= walker.visits.sum() and DIRECTION_BINS == 4
    by_direction = aimed_directions(1.0)
    by_cell = aimed_directions(0.0)
    sideways = lambda bins: float(np.mean((bins == 0) | (bins == 2)))  # noqa: E731
    # Every cell has been driven up and down only: by cell alone, aims go every way (about
    # half of them sideways); by direction, nearly all go across the image.
    assert 0.3 < sideways(by_cell) < 0.7
    assert sideways(by_direction) > 0.9
