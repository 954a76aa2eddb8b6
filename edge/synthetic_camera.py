"""A camera edge with a synthetic source: a bright disc circling on a gradient.

Used by the smoke dataflow and the transport benchmark, where a real scene is not the point:
it publishes :class:`relay.messages.Frame` on ``<prefix>/cam/<cam>/frame`` exactly as the
OpenCV camera edge does, stamped with the wall clock at capture.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import Frame


@dataclass(frozen=True)
class SyntheticCameraSettings:
    cam: str = setting("synthetic", "camera id")
    fps: float = setting(30.0, "frames per second (Hz)")
    count: int = setting(0, "frames to publish before exiting; 0 = run until stopped")
    width: int = setting(640, "image width (px)")
    height: int = setting(480, "image height (px)")
    jpeg_quality: int = setting(80, "JPEG quality (1-100)")
    noise: float = setting(8.0, "sensor noise std (grey levels); raises the JPEG size")
    wait_for_subscribers: bool = setting(True, "hold the first frame until a subscriber exists")
    seed: int = setting(0, "noise seed")

    def __post_init__(self) -> None:
        check_name(self.cam, "camera id")
        if not 0 < self.fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000] Hz, got {self.fps}")
        if self.count < 0:
            raise ValueError(f"count must be >= 0, got {self.count}")
        if not (16 <= self.width <= 8192 and 16 <= self.height <= 8192):
            raise ValueError(f"image size {self.width}x{self.height} is out of range")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")


def render_disc(width: int, height: int, t: float, noise: np.ndarray | None) -> tuple[
        np.ndarray, tuple[float, float]]:
    """Frame at phase ``t`` (radians) and the disc centre it shows."""
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.empty((height, width, 3), np.uint8)
    img[..., 0] = (xx * 120 // width + 40).astype(np.uint8)
    img[..., 1] = (yy * 120 // height + 40).astype(np.uint8)
    img[..., 2] = 60
    cu = width / 2 + 0.35 * width * math.cos(t)
    cv = height / 2 + 0.35 * height * math.sin(t)
    cv2.circle(img, (round(cu), round(cv)), max(4, width // 32), (255, 255, 255), -1)
    if noise is not None:
        img = cv2.add(img, noise, dtype=cv2.CV_8U)
    return img, (cu, cv)


class SyntheticCamera:
    role = "edge-camera"

    def __init__(self, settings: SyntheticCameraSettings) -> None:
        self.settings = settings
        self.seq = 0
        rng = np.random.default_rng(settings.seed)
        self.noise = (np.abs(rng.normal(0, settings.noise, (settings.height, settings.width, 3)))
                      .astype(np.uint8) if settings.noise > 0 else None)

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        self.key = ctx.keys.frame(self.settings.cam)
        ctx.every(1.0 / self.settings.fps, self.capture)

    def capture(self):
        s = self.settings
        if self.seq == 0 and s.wait_for_subscribers and not self.ctx.has_subscribers(self.key):
            return None
        img, _centre = render_disc(s.width, s.height, self.seq * 0.05, self.noise)
        ok, jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, s.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        frame = Frame(cam=s.cam, seq=self.seq, stamp_ns=time.time_ns(), width=s.width,
                      height=s.height, jpeg=jpeg.tobytes())
        self.seq += 1
        if s.count and self.seq >= s.count:
            self.ctx.stop(0)
        return self.key, frame


def main(argv: list[str] | None = None) -> int:
    return runtime.main(SyntheticCamera, argv, role="edge-camera",
                        settings=SyntheticCameraSettings, description=__doc__)
