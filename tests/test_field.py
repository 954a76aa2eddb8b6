"""Image-space fields on synthetic masks: values, gradients, the L corner, bad goals."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from relay.config import ConfigError, load
from relay.field import (
    Field,
    FieldError,
    GeodesicField,
    GeodesicSettings,
    GoalNotDrivableError,
    GoalOutsideImageError,
    InvalidMaskError,
    PotentialField,
    PotentialSettings,
    make_field,
)

H, W = 480, 640


def room(margin: int = 10) -> np.ndarray:
    m = np.zeros((H, W), np.uint8)
    m[margin:H - margin, margin:W - margin] = 255
    return m


def l_corridor() -> np.ndarray:
    """An L-shaped corridor corner as a camera sees it: a wide leg along the top (near the
    camera) that turns down the right side into a leg narrowed by perspective (30 px)."""
    m = np.zeros((H, W), np.uint8)
    m[20:120, 20:620] = 255
    m[20:460, 560:590] = 255
    return m


def office() -> np.ndarray:
    m = room()
    cv2.rectangle(m, (200, 0), (220, 350), 0, -1)
    cv2.rectangle(m, (400, 130), (420, 480), 0, -1)
    cv2.rectangle(m, (80, 300), (150, 360), 0, -1)
    cv2.circle(m, (520, 100), 40, 0, -1)
    return m


def follow(field: Field, start: tuple[float, float], step: float = 1.0,
           max_steps: int = 3000) -> np.ndarray:
    """Points visited by following the descent direction with fixed-length steps."""
    p = np.array(start, dtype=float)
    path = [p.copy()]
    for _ in range(max_steps):
        d = field.direction(*p)
        if d is None or field.goal_distance(*p) < 2.0:
            break
        p = p + step * np.array(d)
        path.append(p.copy())
    return np.array(path)


def free_along(mask: np.ndarray, path: np.ndarray) -> bool:
    cols, rows = np.rint(path[:, 0]).astype(int), np.rint(path[:, 1]).astype(int)
    inside = (cols >= 0) & (cols < mask.shape[1]) & (rows >= 0) & (rows < mask.shape[0])
    return bool(inside.all() and (mask[rows, cols] == 255).all())


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


# ------------------------------------------------------------------------ potential field


def test_potential_values_match_the_paper_formula() -> None:
    s = PotentialSettings(attractive_weight=2.0, repulsive_weight=30.0, repulsive_cutoff_px=25)
    f = PotentialField(room(), (320, 240), s)
    # far from walls: only attraction, 2 * sqrt(100)
    assert f.value(420, 240) == pytest.approx(20.0, abs=1e-4)
    # 14.5 px from the left wall (mask starts at col 10: nearest obstacle col 9)
    u = 9 + 15
    r = math.hypot(u - 320, 0)
    assert f.value(u, 240) == pytest.approx(2.0 * math.sqrt(r) + 30.0 / 15.0, rel=1e-3)
    assert f.values.shape == (H, W)
    assert f.values[240, 420] == pytest.approx(20.0, abs=1e-3)


def test_potential_descent_points_at_goal_in_open_room() -> None:
    f = PotentialField(room(), (320, 240))
    for p in [(100, 100), (500, 400), (320, 100), (250, 300), (321.5, 240.5)]:
        d = np.array(f.direction(*p))
        assert angle_between(d, np.array([320, 240]) - np.array(p)) < 0.5
    assert f.direction(320, 240) is None
    assert f.direction(-5, 240) is None


def test_potential_direction_is_negative_gradient_of_values() -> None:
    f = PotentialField(office(), (600, 420))
    for p in [(300, 100), (250, 400), (100, 200)]:
        h = 0.5
        gx = (f.value(p[0] + h, p[1]) - f.value(p[0] - h, p[1])) / (2 * h)
        gy = (f.value(p[0], p[1] + h) - f.value(p[0], p[1] - h)) / (2 * h)
        assert angle_between(np.array(f.direction(*p)), -np.array([gx, gy])) < 2.0


def test_potential_repulsion_points_away_from_a_wall() -> None:
    m = room()
    goal = (600, 240)
    near_wall = (300, 16)  # 7 px below the top wall (mask starts at row 10)
    with_rep = PotentialField(m, goal, PotentialSettings(repulsive_weight=200.0))
    without = PotentialField(m, goal, PotentialSettings(repulsive_weight=0.0))
    d_rep = np.array(with_rep.direction(*near_wall))
    d_att = np.array(without.direction(*near_wall))
    assert d_rep[1] > d_att[1] + 0.2  # pushed down, away from the top wall
    assert with_rep.value(300, 12) > with_rep.value(300, 20)


# ------------------------------------------------------------------------- geodesic field


def test_geodesic_open_room_points_at_goal_and_is_close_to_euclidean() -> None:
    f = GeodesicField(room(), (320.3, 240.7))
    for p in [(100, 100), (500, 400), (320, 100), (250, 300), (400, 240), (322, 241)]:
        d = np.array(f.direction(*p))
        assert angle_between(d, np.array(f.goal) - np.array(p)) < 12.0
        r = f.goal_distance(*p)
        assert f.value(*p) == pytest.approx(r, rel=0.04, abs=1.0)
    assert f.direction(320.3, 240.7) is None
    assert 0.0 <= f.value(320.3, 240.7) <= f.scale  # cone sampled at cell centres


def test_geodesic_values_decrease_monotonically_along_the_path() -> None:
    m = office()
    f = GeodesicField(m, (600, 420))
    path = follow(f, (40, 40))
    assert f.goal_distance(*path[-1]) < 5.0
    assert free_along(m, path)
    vals = f.values_at(path[:-1])
    assert np.all(np.diff(vals) < 1e-6)
    assert vals[0] > vals[-1] + 500  # it went around both walls


def test_l_corner_geodesic_reaches_goal_potential_does_not() -> None:
    m = l_corridor()
    goal, start = (575.0, 420.0), (50.0, 70.0)
    geo = GeodesicField(m, goal)
    path = follow(geo, start)
    assert geo.goal_distance(*path[-1]) < 5.0
    assert free_along(m, path)
    assert path[:, 0].max() > 560  # it went along the top corridor first

    pot = PotentialField(m, goal)
    ppath = follow(pot, start)
    stuck = pot.goal_distance(*ppath[-1]) > 100
    hits = not free_along(m, ppath)
    assert stuck or hits
    assert min(pot.goal_distance(*p) for p in ppath) > 5.0


def test_geodesic_direction_never_points_into_an_obstacle() -> None:
    m = office()
    s = GeodesicSettings()
    f = GeodesicField(m, (600, 420), s)
    rng = np.random.default_rng(3)
    pts = rng.uniform([0, 0], [W - 1, H - 1], size=(4000, 2))
    clear = np.array([f.clearance(*p) for p in pts])
    pts = pts[clear >= 2.0]
    d = f.directions(pts)
    ok = np.isfinite(d).all(axis=1)
    assert ok.mean() > 0.99  # NaN only exactly at the goal
    ahead = pts[ok] + s.lookahead_px * d[ok]
    assert free_along(m, ahead)


def test_directions_vectorised_matches_scalar() -> None:
    for f in (GeodesicField(office(), (600, 420)), PotentialField(office(), (600, 420))):
        pts = np.array([[40.5, 40.25], [300, 200], [599, 421], [600, 420], [-3, 5]])
        vec = f.directions(pts)
        for p, d in zip(pts, vec, strict=True):
            one = f.direction(*p)
            if one is None:
                assert np.isnan(d).all()
            else:
                assert np.allclose(one, d)


def test_clearances_vectorised_matches_scalar() -> None:
    f = GeodesicField(office(), (600, 420))
    pts = np.array([[40.5, 40.25], [300, 200], [599, 421], [-3, 5], [700, 10]])
    clear = f.clearances(pts)
    assert clear.tolist() == [f.clearance(*p) for p in pts]
    assert clear[3] == clear[4] == 0.0 and clear[1] > 0  # off the image: 0


def test_unreachable_region_gives_none_and_inf() -> None:
    m = room()
    m[:, 318:322] = 0  # a full-height wall: two disconnected rooms
    f = GeodesicField(m, (500, 240))
    assert f.direction(100, 240) is None
    assert math.isinf(f.value(100, 240))
    assert np.isnan(f.directions(np.array([[100.0, 240.0]]))).all()
    assert math.isinf(f.values[240, 100])
    assert f.direction(450, 240) is not None
    assert math.isfinite(f.values[240, 450])


@pytest.mark.parametrize(("rows", "refined"), [
    ((200, 203), False),  # a 3 px doorway through a row of cell centres (4c + 2): kept
    ((200, 201), True),  # 1 px: no free segment between cell centres at 4 px, refined
])
def test_thin_passage_is_kept(rows: tuple[int, int], refined: bool) -> None:
    m = room()
    m[:, 318:322] = 0
    m[rows[0]:rows[1], 318:322] = 255
    f = GeodesicField(m, (500, 240), GeodesicSettings(downscale=4))
    assert (f.scale < 4) == refined
    assert math.isfinite(f.value(100, 240))
    path = follow(f, (100, 240), step=0.5, max_steps=4000)
    assert f.goal_distance(*path[-1]) < 5.0
    assert free_along(m, path)


@pytest.mark.parametrize("angle", [0.0, 30.0, 45.0, 63.4])
def test_coarse_grid_never_steps_across_a_thin_wall(angle: float) -> None:
    """A 2 px wall (at several slopes), thinner than a 4 px cell: the field goes round its
    end. (A 1 px 8-connected line leaves diagonal gaps that 8-connected free space crosses.)"""
    m = room()
    c, s_ = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    a = (320 - 400 * c, 240 - 400 * s_)
    cv2.line(m, (round(a[0]), round(a[1])), (320, 240), 0, 2)  # ends at the image centre
    goal = (320 - 30 * s_ - 30 * c, 240 + 30 * c - 30 * s_)  # beside the wall, one side
    start = (320 + 30 * s_ - 30 * c, 240 - 30 * c - 30 * s_)  # mirror image, other side
    f = GeodesicField(m, goal, GeodesicSettings(downscale=4))
    assert f.scale == 4
    # Round the wall's end (at the centre): much longer than the 60 px straight line.
    assert f.value(*start) > 1.4 * math.dist(start, goal)
    path = follow(f, start, step=0.5, max_steps=4000)
    assert f.goal_distance(*path[-1]) < 5.0
    assert free_along(m, path)


def test_goal_on_obstacle_or_outside_is_a_clear_error() -> None:
    m = office()
    for kind in ("geodesic", "potential"):
        with pytest.raises(GoalNotDrivableError, match="obstacle"):
            make_field(kind, m, (210, 100))
        with pytest.raises(GoalOutsideImageError, match="outside"):
            make_field(kind, m, (700, 100))
        with pytest.raises(GoalOutsideImageError):
            make_field(kind, m, (float("nan"), 100))
        with pytest.raises(InvalidMaskError):
            make_field(kind, m.astype(np.float32), (300, 100))
    assert issubclass(GoalNotDrivableError, FieldError)
    assert issubclass(FieldError, ValueError)
    with pytest.raises(ValueError, match="unknown field kind"):
        make_field("voronoi", m, (300, 100))


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError):
        PotentialSettings(repulsive_cutoff_px=0.5)
    with pytest.raises(ValueError):
        PotentialSettings(attractive_weight=0.0)
    with pytest.raises(ValueError):
        GeodesicSettings(downscale=3)
    with pytest.raises(ValueError):
        GeodesicSettings(clearance_weight_px=-1.0)
    with pytest.raises(ConfigError, match="repulsive_weight"):
        load(PotentialSettings, repulsive_weight=-2.0)
    assert load(GeodesicSettings, downscale=2).downscale == 2


def test_goal_near_a_wall_and_subpixel_goal() -> None:
    m = room()
    goal = (13.4, 240.6)  # 4 px from the left wall: no free 4 px cell contains it
    f = GeodesicField(m, goal)
    d = np.array(f.direction(16.0, 240.0))
    assert angle_between(d, np.array(goal) - np.array([16.0, 240.0])) < 1.0
    path = follow(f, (300, 100))
    assert f.goal_distance(*path[-1]) < 5.0
    assert free_along(m, path)


def test_exits_with_a_cost_to_go_pull_the_path_to_the_cheapest_way_out() -> None:
    """Exits are extra places the travel may end, each with a cost to go from there: the
    value is the least of the travel to the goal and, over the exits, the travel there plus
    its cost, and the descent leads to whichever is cheapest from where the robot is."""
    m = room()
    goal = (600.0, 240.0)
    exits = np.array([[100.0, 60.0, 50.0], [100.0, 420.0, 0.0], [5.0, 5.0, 0.0]])
    plain = GeodesicField(m, goal, GeodesicSettings(clearance_weight_px=0))
    f = GeodesicField(m, goal, GeodesicSettings(clearance_weight_px=0), exits=exits)
    assert len(f.exits) == 2  # (5, 5) is off the drivable region: ignored
    # Far from every exit the goal is nearest: unchanged values.
    assert f.value(590.0, 240.0) == pytest.approx(plain.value(590.0, 240.0), abs=1.0)
    # Next to an exit: its cost plus the short way there.
    assert f.value(100.0, 430.0) == pytest.approx(10.0, abs=2.5)
    assert f.value(100.0, 70.0) == pytest.approx(60.0, abs=2.5)
    # From (150, 240) the robot heads for the free exit below, not the goal nor the one above.
    path = follow(f, (150.0, 240.0))
    assert math.dist(path[-1], (100.0, 420.0)) < 6.0
    # The travel ends at the goal and at both exits (from each, its own cost is the least
    # way on): a robot there has arrived (goal_distance 0).
    assert sorted(map(tuple, f.ends)) == [(100.0, 60.0), (100.0, 420.0)]
    assert f.goal_distance(100.0, 420.0) == 0.0 and f.goal_distance(100.0, 65.0) == 5.0
    assert f.goal_distance(600.0, 250.0) == pytest.approx(10.0)
    # An exit whose cost is more than the way on to the goal or the other exit is passed
    # through, not stopped at.
    through = GeodesicField(m, goal, GeodesicSettings(clearance_weight_px=0),
                            exits=np.array([[100.0, 60.0, 2000.0], [100.0, 420.0, 0.0]]))
    assert [tuple(e) for e in through.ends] == [(100.0, 420.0)]
    assert through.goal_distance(100.0, 60.0) == pytest.approx(360.0)
    # An exit the goal's region cannot reach (beyond a wall across the room) is no end:
    # the controller must not report arriving there.
    split = room()
    split[:, 300:310] = 0
    walled = GeodesicField(split, goal, GeodesicSettings(clearance_weight_px=0),
                           exits=np.array([[100.0, 420.0, 0.0], [500.0, 60.0, 0.0]]))
    assert [tuple(e) for e in walled.ends] == [(500.0, 60.0)]
    with pytest.raises(FieldError, match="exits"):
        GeodesicField(m, goal, exits=np.array([[100.0, 60.0, -1.0]]))
    with pytest.raises(FieldError, match="exits"):
        GeodesicField(m, goal, exits=np.array([[100.0, 60.0]]))
