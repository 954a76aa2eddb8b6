"""Pinhole camera model of the simulated building.

World frame: x, y on the floor, z up, metres. Camera frame (OpenCV): x right, y down,
z forward along the optical axis. Pixels: u right, v down; pixel centres sit at integer
coordinates, so the image spans [-0.5, w - 0.5] x [-0.5, h - 0.5] and the principal
point is the image centre ((w - 1) / 2, (h - 1) / 2). Pixels are square.

Pose: ``yaw`` turns the viewing direction counter-clockwise about world +z from +x;
``pitch`` is the down-tilt (positive looks down); ``roll`` turns the camera about its
optical axis, positive clockwise as seen from behind the camera (the scene then appears
turned counter-clockwise in the image). With yaw = pitch = roll = 0 the camera looks along
+x, image right is world -y and image down is world -z.
"""

from __future__ import annotations

import math

import numpy as np

from edge.sim.scenario import CameraSpec


def camera_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """3x3 matrix whose columns are the camera's right, down and forward axes in world."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    fwd = np.array([cp * cy, cp * sy, -sp])
    right0 = np.array([sy, -cy, 0.0])
    down0 = np.cross(fwd, right0)
    cr, sr = math.cos(roll), math.sin(roll)
    right = cr * right0 + sr * down0
    down = -sr * right0 + cr * down0
    return np.stack([right, down, fwd], axis=1)


RAY_GRID_MARGIN = 64  # px around the image whose rays CameraModel.ray_grid keeps


class CameraModel:
    """Intrinsics and pose of one simulated camera, with projection helpers."""

    def __init__(self, spec: CameraSpec):
        self.spec = spec
        self.id = spec.id
        self.width, self.height, self.fps = spec.width, spec.height_px, spec.fps
        self.fx = self.fy = (self.width / 2) / math.tan(spec.fov / 2)
        self.cx, self.cy = (self.width - 1) / 2, (self.height - 1) / 2
        self.K = np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])
        self.R = camera_rotation(spec.yaw, spec.pitch, spec.roll)  # camera -> world
        self.center = np.array([spec.position[0], spec.position[1], spec.height])
        self._rays: np.ndarray | None = None  # ray_grid's cache

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3)."""
        return (np.asarray(points, dtype=np.float64) - self.center) @ self.R

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixels (N, 2) and depth along the optical axis (N,).

        Points with depth <= 0 are behind the camera; their pixels are meaningless.
        """
        pc = self.to_camera(points)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * pc[..., 0] / z + self.cx
            v = self.fy * pc[..., 1] / z + self.cy
        return np.stack([u, v], axis=-1), z

    def project_point(self, x: float, y: float, z: float = 0.0) -> tuple[float, float] | None:
        """Pixel of one world point, or None if it is behind the camera (not clipped)."""
        uv, depth = self.project(np.array([[x, y, z]]))
        if depth[0] <= 1e-6:
            return None
        return float(uv[0, 0]), float(uv[0, 1])

    def in_image(self, u: float, v: float, margin: float = 0.0) -> bool:
        return (-0.5 + margin <= u <= self.width - 0.5 - margin
                and -0.5 + margin <= v <= self.height - 0.5 - margin)

    def pixel_rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Unit world ray directions (..., 3) through pixels (u, v)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        d = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        d = d @ self.R.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def ray_grid(self, u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
        """float32 unit rays (v1 - v0, u1 - u0, 3) for integer pixels [u0, u1) x [v0, v1).

        The rectangle may extend beyond the image (used to measure off-image silhouettes).
        A copy cut from the rays of the whole image and ``RAY_GRID_MARGIN`` px around it,
        made once (every frame of the robot needs the rays of its rectangle; each ray is
        computed alone, so the cut is the rectangle's rays bit for bit); computed afresh for
        a rectangle reaching further out.
        """
        m = RAY_GRID_MARGIN
        if -m <= u0 <= u1 <= self.width + m and -m <= v0 <= v1 <= self.height + m:
            if self._rays is None:
                self._rays = self._ray_grid(-m, -m, self.width + m, self.height + m)
            return self._rays[v0 + m:v1 + m, u0 + m:u1 + m].copy()
        return self._ray_grid(u0, v0, u1, v1)

    def _ray_grid(self, u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
        uu, vv = np.meshgrid(np.arange(u0, u1, dtype=np.float32),
                             np.arange(v0, v1, dtype=np.float32))
        xs = (uu - np.float32(self.cx)) / np.float32(self.fx)
        ys = (vv - np.float32(self.cy)) / np.float32(self.fy)
        r = self.R.astype(np.float32)
        d = xs[..., None] * r[:, 0] + ys[..., None] * r[:, 1] + r[:, 2]
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return d

    def floor_point(self, u: float, v: float, z: float = 0.0) -> tuple[float, float] | None:
        """Where the ray through pixel (u, v) meets the plane at height z, ignoring occlusion.

        None when the ray points at or above the horizon.
        """
        d = self.pixel_rays(np.array(u), np.array(v))
        if d[2] >= -1e-9:
            return None
        t = (z - self.center[2]) / d[2]
        p = self.center + t * d
        return float(p[0]), float(p[1])
