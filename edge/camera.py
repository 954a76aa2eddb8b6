"""The camera edge: frames from a real source (device, file or stream) as JPEG ``Frame``\\ s.

``relay run edge-camera --cam ID --source SRC`` publishes :class:`relay.messages.Frame` on
``<prefix>/cam/<cam>/frame`` (latest-only), like the synthetic camera does.

* ``source`` is what :func:`edge.drivers.capture.parse_source` takes: a device index (``0``),
  a video file path, or a stream URL (``rtsp://``, ``http://``).
* ``seq`` counts published frames from 0; ``stamp_ns`` is the capture stamp of
  :class:`~edge.drivers.capture.FrameSource` (wall clock in ns, strictly increasing), never the
  publish time; ``width``/``height`` are those of the published (possibly resized) image, px.
* Pacing: a runner timer at ``fps`` asks the source for its next frame, and the source is
  configured with the same target rate, so a live source is drained between ticks (only the
  newest frame is sent) and a file plays at ``fps`` without skipping.
* Failures: bad reads and reconnects are counted by the source and logged here; while the
  source keeps recovering within its backoff policy the process keeps going. When the source
  gives up (:class:`~edge.drivers.capture.CaptureError`) the process logs one line and exits 1,
  so ``relay launch`` restarts it. A non-looping file that ends exits 0.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2

from edge.drivers.capture import (
    CaptureConfig,
    CaptureError,
    CaptureLike,
    FrameSource,
    SourceKind,
    encode_jpeg,
    parse_source,
)
from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import Frame

MAX_SIDE_PX = 16384  # largest width/height a Frame may carry


@dataclass(frozen=True)
class CameraSettings:
    cam: str = setting("", "camera id (required), one key chunk, e.g. 3 or 5a")
    source: str = setting("", "capture source (required): device index like 0, a video file "
                              "path, or an rtsp:// / http:// URL")
    fps: float = setting(15.0, "target publish rate (Hz)")
    jpeg_quality: int = setting(80, "JPEG quality (1-100)")
    width: int = setting(0, "published width (px); 0 = native, or keep the aspect ratio when "
                            "only height is set")
    height: int = setting(0, "published height (px); 0 = native, or keep the aspect ratio when "
                             "only width is set")
    loop: bool = setting(False, "file sources: restart at the first frame after the last")
    max_read_failures: int = setting(3, "consecutive failed reads before a live source is "
                                        "reopened (count)")
    open_attempts: int = setting(5, "consecutive failed opens (or reconnects without a frame) "
                                    "before the process gives up (count)")
    backoff_initial_s: float = setting(0.1, "wait before the first reopen retry (s)")
    backoff_factor: float = setting(2.0, "growth of the wait per retry (factor >= 1)")
    backoff_max_s: float = setting(5.0, "cap on one retry wait (s)")

    def __post_init__(self) -> None:
        if not self.cam:
            raise ValueError("cam must be set (--cam ID)")
        check_name(self.cam, "camera id")
        if not self.source.strip():
            raise ValueError("source must be set (--source 0, a file path or a URL)")
        parse_source(self.source)
        if not (math.isfinite(self.fps) and 0 < self.fps <= 1000):
            raise ValueError(f"fps must be in (0, 1000] Hz, got {self.fps}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not 0 <= value <= MAX_SIDE_PX:
                raise ValueError(f"{name} must be 0 (native) or 1..{MAX_SIDE_PX} px, got {value}")
        for name in ("max_read_failures", "open_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("backoff_initial_s", "backoff_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number of seconds >= 0, got {value}")
        if not (math.isfinite(self.backoff_factor) and self.backoff_factor >= 1):
            raise ValueError(f"backoff_factor must be >= 1, got {self.backoff_factor}")

    def capture_config(self) -> CaptureConfig:
        return CaptureConfig(
            target_fps=self.fps, loop_file=self.loop, max_read_failures=self.max_read_failures,
            max_open_attempts=self.open_attempts, backoff_initial_s=self.backoff_initial_s,
            backoff_factor=self.backoff_factor, backoff_max_s=self.backoff_max_s)


def output_size(native_w: int, native_h: int, width: int, height: int) -> tuple[int, int]:
    """Published (w, h) px for a native image and the width/height settings (0 = free)."""
    if width and height:
        return width, height
    if width:
        return width, max(1, min(MAX_SIDE_PX, round(native_h * width / native_w)))
    if height:
        return max(1, min(MAX_SIDE_PX, round(native_w * height / native_h))), height
    return native_w, native_h


class Camera:
    """The camera edge operator; the source is opened on the first tick and closed on stop."""

    role = "edge-camera"

    def __init__(
        self,
        settings: CameraSettings,
        *,
        capture_factory: Callable[[int | str], CaptureLike] | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings
        self.seq = 0
        self.source: FrameSource | None = None
        self._source_args: dict[str, Any] = dict(clock_ns=clock_ns, monotonic=monotonic,
                                                 sleep=sleep)
        if capture_factory is not None:  # else FrameSource's cv2.VideoCapture opener
            self._source_args["capture_factory"] = capture_factory
        self._failures_logged = 0  # source.failures already reported
        self._reconnects_logged = 0

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        self.key = ctx.keys.frame(self.settings.cam)
        ctx.every(1.0 / self.settings.fps, self.capture)
        if ctx.bus is not None:  # the camera's own token: the graph follows its availability
            self.cam_token = ctx.bus.token(ctx.keys.cam_alive(self.settings.cam))

    def capture(self) -> tuple[str, Frame] | None:
        if self.ctx.stop_code is not None:
            return None  # the harness (unlike the runner) may tick again after a stop
        s = self.settings
        try:
            if self.source is None:
                self.source = FrameSource(s.source, s.capture_config(), **self._source_args)
                self.ctx.log.info("camera %s: opened %s source %r", s.cam,
                                  self.source.kind.value, self.source.source)
            got = self.source.next_frame()
        except CaptureError as exc:
            self._report_failures()
            self.ctx.log.error("camera %s: giving up: %s", s.cam, exc)
            self.ctx.stop(1)
            return None
        self._report_failures()
        if got is None:  # only a non-looping file ends
            self.ctx.log.info("camera %s: end of file after %d frames", s.cam, self.seq)
            self.ctx.stop(0)
            return None
        image, stamp_ns = got
        native_h, native_w = image.shape[:2]
        w, h = output_size(native_w, native_h, s.width, s.height)
        if (w, h) != (native_w, native_h):
            shrink = w * h < native_w * native_h
            image = cv2.resize(image, (w, h),
                               interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        frame = Frame(cam=s.cam, seq=self.seq, stamp_ns=stamp_ns, width=w, height=h,
                      jpeg=encode_jpeg(image, s.jpeg_quality))
        self.seq += 1
        return self.key, frame

    def on_stop(self) -> None:
        if self.source is not None:
            self.source.close()
            self.ctx.log.info("camera %s: closed after %d frames, %d failures, %d reconnects",
                              self.settings.cam, self.seq, self.source.failures,
                              self.source.reconnects)

    def _report_failures(self) -> None:
        src = self.source
        if src is None:
            return
        # Log changes only, so a flapping source writes a line per incident, not per read.
        if src.failures > self._failures_logged or src.reconnects > self._reconnects_logged:
            self.ctx.log.warning("camera %s: source %r: %d failed reads/opens, %d reconnects "
                                 "so far", self.settings.cam, src.source, src.failures,
                                 src.reconnects)
            self._failures_logged = src.failures
            self._reconnects_logged = src.reconnects


def make_camera(settings: CameraSettings) -> Camera:
    """Factory for ``relay run``: a file that does not exist is a start-up error (exit 2)."""
    source, kind = parse_source(settings.source)
    if kind is SourceKind.FILE and not os.path.exists(str(source)):
        raise FileNotFoundError(f"camera {settings.cam}: source file {source!r} does not exist")
    return Camera(settings)


def main(argv: list[str] | None = None) -> int:
    return runtime.main(make_camera, argv, role="edge-camera", settings=CameraSettings,
                        description=__doc__)
