import math

import numpy as np
import pytest

from edge.sim.render import FLOOR, FURNITURE, WALL, encode_jpeg
from edge.sim.world import World, robot_pixel

DEFAULT_CAMS = ["3", "4", "5", "6", "7", "8"]


def _place_in_view(world: World, cam: str) -> tuple[float, float, float]:
    """A pose the camera fully sees, with 0.15 m of free floor straight ahead."""
    pts = world.viewable_positions(cam)
    assert len(pts), f"camera {cam} sees no floor the robot can reach"
    x, y = pts[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))]
    for th in np.arange(8) * math.pi / 4 + 0.3:
        if world.is_reachable(x + 0.15 * math.cos(th), y + 0.15 * math.sin(th)):
            world.place_robot(float(x), float(y), float(th))
            return float(x), float(y), float(th)
    raise AssertionError("no free heading")


@pytest.mark.parametrize("cam", DEFAULT_CAMS)
def test_truth_matches_rendered_robot(default_world, cam):
    w = default_world
    _place_in_view(w, cam)
    t = w.truth(cam)
    assert t.visible and t.visible_fraction > 0.95
    u, v = t.center
    mask = w.robot_mask(cam)
    assert mask[round(v), round(u)], "centre pixel is not on the robot"
    clean = w.render_clean(cam).astype(int)
    static = w.static_view(cam).image.astype(int)
    changed = np.abs(clean - static).sum(2) > 30
    assert changed[mask].mean() > 0.5  # the robot really is drawn where truth says
    x0, y0, x1, y1 = t.bbox
    near = np.zeros_like(mask)  # only the robot, its blur and its contact shadow change
    pad = 0.5 * max(x1 - x0, y1 - y0)
    near[max(0, int(y0 - pad)):int(y1 + pad) + 1, max(0, int(x0 - pad)):int(x1 + pad) + 1] = True
    assert not changed[~near].any()
    assert x0 <= u <= x1 and y0 <= v <= y1
    vv, uu = np.nonzero(mask)
    assert (x0, y0, x1, y1) == (uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5)
    assert robot_pixel(w, cam) == t.center
    frame = w.render(cam)
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize("cam", DEFAULT_CAMS)
def test_heading_matches_projected_motion(default_world, cam):
    w = default_world
    _place_in_view(w, cam)
    before = w.truth(cam)
    n_hits = len(w.collisions)
    w.set_command(0.2, 0.0)
    w.step(0.6)
    w.set_command(0.0, 0.0)
    w.step(1.0)  # come to rest
    after = w.truth(cam)
    assert len(w.collisions) == n_hits
    du, dv = after.center[0] - before.center[0], after.center[1] - before.center[1]
    assert math.hypot(du, dv) > 2.0
    err = (math.atan2(dv, du) - before.heading_img + math.pi) % (2 * math.pi) - math.pi
    assert abs(err) < math.radians(6)


def test_robot_behind_furniture_is_not_visible(make_room):
    w = World.from_scenario(make_room())
    w.place_robot(6.0, 3.0, 0.0)  # the 1 m box at x = 4.5..5.5 hides it from the camera
    t = w.truth("c")
    assert w.camera("c").in_image(*t.center)
    assert not t.visible and t.visible_fraction < 0.05
    assert w.pixel_of("c", 6.0, 3.0) is None
    assert w.pixel_of("c", 6.0, 3.0, occluded_ok=True) is not None
    region = w.centre_region("c") > 0
    u, v = t.center
    assert not region[round(v), round(u)]  # its centre is behind the box: not to plan on
    w.place_robot(6.0, 1.2, 0.0)
    t = w.truth("c")
    assert t.visible and t.visible_fraction > 0.95
    u, v = t.center
    assert region[round(v), round(u)]


def test_robot_at_image_border_is_partly_visible(make_room):
    w = World.from_scenario(make_room())
    x, y = w.camera("c").floor_point(-0.5, 330)  # floor point on the left image edge
    w.place_robot(x, y, 1.0)
    t = w.truth("c")
    assert 0.25 < t.visible_fraction < 0.75
    assert t.bbox[0] == -0.5


def test_static_maps_and_floor_lookups(default_world):
    w = default_world
    view = w.static_view("4")
    assert {FLOOR, WALL, FURNITURE} <= set(np.unique(view.surface).tolist())
    assert len(np.unique(view.room[view.surface == FLOOR])) >= 2  # sees the corridor too
    mask = w.drivable_mask("4")
    assert mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255}
    assert not mask[view.surface == FURNITURE].any()
    vs, us = np.nonzero(mask)
    for i in range(0, len(us), len(us) // 20):
        x, y = w.floor_of("4", float(us[i]), float(vs[i]))
        assert w.is_reachable(x, y)
        assert np.allclose(w.pixel_of("4", x, y), (us[i], vs[i]), atol=1e-6)
    fv, fu = np.nonzero(view.surface == FURNITURE)
    assert w.floor_of("4", float(fu[0]), float(fv[0])) is None


@pytest.mark.parametrize("cam", ["4", "8"])
def test_centre_region_holds_the_truth_centres_of_reachable_poses(default_world, cam):
    w = default_world
    region = w.centre_region(cam) > 0
    assert region.dtype == bool and region.any()
    rng = np.random.default_rng(3)
    pts = w.viewable_positions(cam)
    placed = inside = 0
    for x, y in pts[rng.choice(len(pts), 40, replace=False)]:
        try:
            w.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
        except ValueError:
            continue  # the physics keeps a little more clearance than the floor map
        u, v = w.truth(cam).center
        placed += 1
        inside += bool(region[round(v), round(u)])
    assert placed >= 30 and inside == placed
    view = w.static_view(cam)
    # Never on furniture seen from the camera (the centre would be behind it) nor on the
    # ceiling; and the centre stands above its floor point: over the foot of far walls,
    # so the region reaches pixels that show wall, which the floor-point mask never does.
    assert not region[view.surface == FURNITURE].any()
    assert region[view.surface == WALL].any()
    assert not (w.drivable_mask(cam)[view.surface == WALL] > 0).any()


def test_noise_flicker_and_jpeg(default_world):
    w = default_world
    clean = w.render_clean("7").astype(float)
    frame = w.render("7").astype(float)
    resid = frame - clean * (frame.mean() / clean.mean())
    assert 1.5 < resid.std() < 4.0  # scenario noise_std = 2.5
    assert np.array_equal(w.render("7"), w.render("7"))  # a function of the state
    w.step(0.1)
    assert not np.array_equal(w.render("7"), frame.astype(np.uint8))
    jpg = encode_jpeg(w.render("7"), 80)
    assert jpg[:2] == b"\xff\xd8" and 5_000 < len(jpg) < 100_000


def _run(seed: int, default_scenario) -> tuple[list, list]:
    w = World.from_scenario(default_scenario, seed=seed)
    w.place_robot(1.0, 0.9, 0.0)
    poses, frames = [], []
    for i in range(20):
        w.set_command(0.25, 0.3 * math.sin(i / 4))
        w.step(0.1)
        poses.append(w.robot_pose())
        if i % 5 == 4:
            frames.append(w.render("8"))
    return poses, frames


def test_determinism(default_scenario):
    p1, f1 = _run(5, default_scenario)
    p2, f2 = _run(5, default_scenario)
    p3, f3 = _run(6, default_scenario)
    assert p1 == p2
    assert all(np.array_equal(a, b) for a, b in zip(f1, f2, strict=True))
    assert p1 != p3
    assert not any(np.array_equal(a, b) for a, b in zip(f1, f3, strict=True))


def test_each_robot_part_is_ray_cast_only_where_it_can_be_hit(default_world):
    """render_robot casts each part's rays inside the part's projected box only: over the
    whole robot rectangle, no ray outside that window hits the part (poses all over each
    view of three cameras, close to them and far)."""
    from edge.sim.render import (
        _part_window,
        _projected_box,
        _ray_cylinder,
        robot_extent,
        robot_parts,
    )

    w = default_world
    spec = w.scenario.robot
    rng = np.random.default_rng(3)
    rad, top = robot_extent(spec)
    checked = 0
    for cam_id in ("3", "5", "8"):  # near and far, from above and from the side
        cam = w.camera(cam_id)
        pts = w.viewable_positions(cam_id)
        for x, y in pts[rng.choice(len(pts), 8, replace=False)]:
            th = rng.uniform(-math.pi, math.pi)
            u0, v0, u1, v1 = _projected_box(cam, x, y, rad, 0.0, top)
            d = cam.ray_grid(u0, v0, u1, v1)
            hh, ww = d.shape[:2]
            rays = d.reshape(-1, 3)
            c, s = math.cos(th), math.sin(th)
            for name, px, py, r, z0, z1 in robot_parts(spec):
                pcx, pcy = x + c * px - s * py, y + s * px + c * py
                t, _top = _ray_cylinder(cam.center.astype(np.float32), rays, pcx, pcy, r,
                                        z0, z1)
                hit = np.isfinite(t).reshape(hh, ww)
                rows, cols = _part_window(_projected_box(cam, pcx, pcy, r, z0, z1), (u0, v0),
                                          (hh, ww))
                outside = hit.copy()
                outside[rows.start:rows.stop, cols.start:cols.stop] = False
                assert not outside.any(), (cam_id, name, (x, y, th))
                checked += int(hit.any())
    assert checked > 80  # the parts were really seen
