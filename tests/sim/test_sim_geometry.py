import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.sim.geometry import CameraModel
from edge.sim.scenario import CameraSpec


def _cam(yaw=0.0, pitch=0.0, roll=0.0, fov=math.pi / 2):
    return CameraModel(CameraSpec("c", (1.0, 2.0), 2.5, yaw, pitch, roll, fov))


def test_axis_conventions():
    cam = _cam()
    u, v = cam.project_point(11.0, 2.0, 2.5)  # straight ahead along +x
    assert (u, v) == (cam.cx, cam.cy)
    u, _ = cam.project_point(11.0, 1.0, 2.5)  # world -y is image right
    assert u > cam.cx
    _, v = cam.project_point(11.0, 2.0, 1.5)  # world down is image down
    assert v > cam.cy
    # 90 deg fov: 45 deg off-axis lands on the image's outer edge.
    assert math.isclose(cam.project_point(11.0, -8.0, 2.5)[0], cam.width - 0.5)


def test_yaw_pitch_roll_senses():
    left = _cam(yaw=math.radians(90))  # looks along +y
    assert left.project_point(1.0, 12.0, 2.5) is not None
    assert left.project_point(1.0, -8.0, 2.5) is None
    down = _cam(pitch=math.radians(40))
    ground = down.floor_point(down.cx, down.cy)
    assert math.isclose(ground[0] - 1.0, 2.5 / math.tan(math.radians(40)), rel_tol=1e-9)
    rolled = _cam(roll=math.radians(10))
    # Camera rolled clockwise: a point to the right of centre appears higher in the image.
    assert rolled.project_point(11.0, 0.0, 2.5)[1] < rolled.cy


@settings(max_examples=50, deadline=None)
@given(st.floats(-180, 180), st.floats(20, 80), st.floats(-20, 20), st.floats(30, 120),
       st.floats(0, 639), st.floats(0, 479))
def test_floor_point_and_project_are_inverse(yaw, pitch, roll, fov, u, v):
    cam = _cam(math.radians(yaw), math.radians(pitch), math.radians(roll), math.radians(fov))
    p = cam.floor_point(u, v)
    if p is None:
        return
    uv = cam.project_point(p[0], p[1], 0.0)
    assert np.allclose(uv, (u, v), atol=1e-6)


def test_ray_grid_matches_pixel_rays():
    cam = _cam(0.3, 0.5, 0.1)
    grid = cam.ray_grid(-5, 10, 20, 30)
    assert grid.shape == (20, 25, 3)
    ref = cam.pixel_rays(np.array([-5.0, 19.0]), np.array([10.0, 29.0]))
    assert np.allclose(grid[0, 0], ref[0], atol=1e-6)
    assert np.allclose(grid[-1, -1], ref[1], atol=1e-6)


def test_ray_grid_cut_from_the_cached_image_rays_is_the_rectangles_own():
    """The rays cut from the cache are the rectangle's computed alone, bit for bit (inside
    the image, across its edges, beyond the cached margin), and the cache is not handed
    out: changing a returned grid changes no later one."""
    from edge.sim.geometry import RAY_GRID_MARGIN

    cam = _cam(0.3, 0.5, 0.1)
    m = RAY_GRID_MARGIN
    rng = np.random.default_rng(3)
    boxes = [(0, 0, cam.width, cam.height), (-m, -m, 5, 7), (cam.width - 3, 10, cam.width + m,
             40), (-m - 1, 0, 10, 10), (100, 100, 100, 120)]
    for _ in range(30):
        u0, v0 = rng.integers(-m, cam.width, 2)
        boxes.append((int(u0), int(v0), int(u0 + rng.integers(0, 90)),
                      int(v0 + rng.integers(0, 90))))
    for u0, v0, u1, v1 in boxes:
        got = cam.ray_grid(u0, v0, u1, v1)
        np.testing.assert_array_equal(got, cam._ray_grid(u0, v0, u1, v1))
        got[:] = 0.0
    assert cam.ray_grid(0, 0, 4, 4).any()
