"""Camera frame capture with reconnects and rate limiting, around ``cv2.VideoCapture``.

A source is a device index (``0`` or ``"0"``), a video file path, or a stream URL
(``rtsp://``, ``http://``...). Frames are BGR ``uint8`` arrays as OpenCV returns them.

Stamps: ``capture_stamp_ns`` is taken from ``clock_ns`` (default ``time.time_ns``, so stamps
from different camera hosts are comparable under NTP) right after the frame is read, and is
forced strictly increasing per source so a clock step never reorders frames downstream.
Pacing and backoff use ``monotonic`` (seconds) and ``sleep``; all three are injectable so
tests run on a fake clock.

Failure handling: a live source (device or stream) that fails ``max_read_failures`` reads in
a row is released and reopened; every open is retried with exponential backoff
(``backoff_initial_s`` times ``backoff_factor`` per retry, capped at ``backoff_max_s``) and
:class:`CaptureError` is raised after ``max_open_attempts`` consecutive failed opens. A file
source ends at its last frame, or reopens at the start when ``loop_file`` is set.
"""

from __future__ import annotations

import enum
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

Frame = np.ndarray


class CaptureLike(Protocol):
    """The part of ``cv2.VideoCapture`` used here."""

    def isOpened(self) -> bool: ...

    def read(self) -> tuple[bool, Frame | None]: ...

    def release(self) -> None: ...


class CaptureError(RuntimeError):
    """The source could not be opened within the configured retries."""


class SourceKind(enum.Enum):
    DEVICE = "device"
    FILE = "file"
    STREAM = "stream"


def parse_source(source: int | str) -> tuple[int | str, SourceKind]:
    """Normalise ``source`` to what ``cv2.VideoCapture`` takes, and classify it."""
    if isinstance(source, bool):
        raise ValueError(f"source must be a device index, path or URL, got {source!r}")
    if isinstance(source, int):
        if source < 0:
            raise ValueError(f"device index must be >= 0, got {source}")
        return source, SourceKind.DEVICE
    text = source.strip()
    if not text:
        raise ValueError("source is empty")
    if text.isdigit():
        return int(text), SourceKind.DEVICE
    if "://" in text:
        return text, SourceKind.STREAM
    return text, SourceKind.FILE


@dataclass(frozen=True)
class CaptureConfig:
    target_fps: float | None = None  # Hz, next_frame() rate; None = as fast as frames come
    loop_file: bool = False  # file sources: restart at the first frame after the last
    max_read_failures: int = 3  # consecutive failed reads before a live source is reopened
    max_open_attempts: int = 5  # consecutive failed opens before CaptureError
    backoff_initial_s: float = 0.1  # s, wait before the first retry
    backoff_factor: float = 2.0  # growth of the wait per retry
    backoff_max_s: float = 5.0  # s, cap on one wait

    def __post_init__(self) -> None:
        if self.target_fps is not None and not (
            math.isfinite(self.target_fps) and self.target_fps > 0
        ):
            raise ValueError(f"target_fps must be None or > 0, got {self.target_fps!r}")
        for name in ("max_read_failures", "max_open_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("backoff_initial_s", "backoff_max_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (math.isfinite(self.backoff_factor) and self.backoff_factor >= 1):
            raise ValueError(f"backoff_factor must be >= 1, got {self.backoff_factor!r}")

    def backoff_s(self, retry: int) -> float:
        """Wait before retry number ``retry`` (0-based)."""
        return min(self.backoff_initial_s * self.backoff_factor**retry, self.backoff_max_s)


def _open_cv(source: int | str) -> CaptureLike:
    cap = cv2.VideoCapture(source)
    if not isinstance(source, str) or "://" in source:
        # Live sources: ask the backend to buffer one frame so reads are fresh; backends
        # without the property ignore it.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    return cap


class FrameSource:
    """Frames from one camera source; see the module docstring for the policies."""

    def __init__(
        self,
        source: int | str,
        config: CaptureConfig | None = None,
        *,
        capture_factory: Callable[[int | str], CaptureLike] = _open_cv,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.source, self.kind = parse_source(source)
        self.config = config if config is not None else CaptureConfig()
        self.frames = 0  # frames returned
        self.failures = 0  # failed reads and failed opens
        self.reconnects = 0  # successful reopens after a live source failed
        self.loops = 0  # file restarts (loop_file)
        self.exhausted = False  # a non-looping file has no more frames
        self._factory = capture_factory
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._sleep = sleep
        self._last_stamp_ns = 0
        self._next_due_s: float | None = None
        self._read_failures = 0
        self._dry_reconnects = 0  # reconnects since the last good frame
        self._cap: CaptureLike | None = self._open(start_retry=0)

    def read(self) -> tuple[bool, Frame | None, int]:
        """Read one frame: ``(ok, frame_bgr, capture_stamp_ns)``; frame is None when not ok.

        Raises :class:`CaptureError` when a reopen runs out of attempts, or when a source
        that keeps opening has delivered no frame over ``max_open_attempts`` reconnects.
        """
        if self.exhausted:
            return False, None, self._stamp()
        if self._cap is None:
            self._reconnect()
        assert self._cap is not None
        ok, frame = self._cap.read()
        if ok and frame is not None:
            self._read_failures = 0
            self._dry_reconnects = 0
            self.frames += 1
            return True, frame, self._stamp()
        if self.kind is SourceKind.FILE:
            return self._end_of_file()
        self.failures += 1
        self._read_failures += 1
        if self._read_failures >= self.config.max_read_failures:
            self._reconnect()
        return False, None, self._stamp()

    def next_frame(self) -> tuple[Frame, int] | None:
        """The newest frame, no sooner than ``1 / target_fps`` after the previous one.

        Live sources are read continuously until the slot is due and only the newest frame
        read is returned (they are also opened with a one-frame backend buffer where the
        backend supports it, so few frames queue while the caller is busy). A file is
        played at the target rate without skipping. Returns None once a non-looping file has ended;
        raises :class:`CaptureError` as :meth:`read` does.
        """
        fps = self.config.target_fps
        if fps is not None and self._next_due_s is not None and self.kind is SourceKind.FILE:
            wait = self._next_due_s - self._monotonic()
            if wait > 0:
                self._sleep(wait)
        newest: tuple[Frame, int] | None = None
        while True:
            ok, frame, stamp = self.read()
            if ok and frame is not None:
                newest = (frame, stamp)
            elif self.exhausted:
                break
            if newest is not None and (
                self.kind is SourceKind.FILE
                or self._next_due_s is None
                or self._monotonic() >= self._next_due_s
            ):
                break
        if newest is not None and fps is not None:
            period = 1.0 / fps
            now = self._monotonic()
            if self._next_due_s is None or now - self._next_due_s >= period:
                # First frame, or a stall longer than a period: restart the cadence.
                self._next_due_s = now + period
            else:
                self._next_due_s += period  # keep the cadence without drift
        return newest

    def close(self) -> None:
        self._release()
        self.exhausted = True

    def __enter__(self) -> FrameSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _end_of_file(self) -> tuple[bool, Frame | None, int]:
        if not self.config.loop_file:
            self.exhausted = True
            self._release()
            return False, None, self._stamp()
        self._release()
        self._cap = self._open(start_retry=0)
        self.loops += 1
        ok, frame = self._cap.read()
        if ok and frame is not None:
            self.frames += 1
            return True, frame, self._stamp()
        # A file that reopens but yields nothing would loop forever; treat it as ended.
        self.failures += 1
        self.exhausted = True
        self._release()
        return False, None, self._stamp()

    def _reconnect(self) -> None:
        self._release()
        self._dry_reconnects += 1
        if self._dry_reconnects > self.config.max_open_attempts:
            raise CaptureError(
                f"{self.kind.value} source {self.source!r} delivered no frame "
                f"over {self.config.max_open_attempts} reconnects"
            )
        # Wait before the first attempt (the source has only just gone away), longer after
        # each reconnect that brought no frame.
        self._cap = self._open(start_retry=self._dry_reconnects)
        self.reconnects += 1
        self._read_failures = 0

    def _open(self, start_retry: int) -> CaptureLike:
        cfg = self.config
        for attempt in range(cfg.max_open_attempts):
            retry = start_retry + attempt
            if retry > 0:
                self._sleep(cfg.backoff_s(retry - 1))
            cap = self._factory(self.source)
            if cap.isOpened():
                return cap
            cap.release()
            self.failures += 1
        hint = ""
        if self.kind is SourceKind.FILE and not os.path.exists(str(self.source)):
            hint = " (file does not exist)"
        raise CaptureError(
            f"cannot open {self.kind.value} source {self.source!r}{hint} "
            f"after {cfg.max_open_attempts} attempts"
        )

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _stamp(self) -> int:
        self._last_stamp_ns = max(self._clock_ns(), self._last_stamp_ns + 1)
        return self._last_stamp_ns


def encode_jpeg(frame_bgr: Frame, quality: int = 90) -> bytes:
    """JPEG bytes of a BGR (or grey) ``uint8`` frame; ``quality`` in [0, 100]."""
    if isinstance(quality, bool) or not isinstance(quality, int) or not 0 <= quality <= 100:
        raise ValueError(f"quality must be an int in [0, 100], got {quality!r}")
    if not isinstance(frame_bgr, np.ndarray) or frame_bgr.dtype != np.uint8:
        raise ValueError("frame_bgr must be a uint8 numpy array")
    if frame_bgr.ndim not in (2, 3) or (frame_bgr.ndim == 3 and frame_bgr.shape[2] != 3):
        raise ValueError(f"frame_bgr must be HxW or HxWx3, got shape {frame_bgr.shape}")
    if frame_bgr.size == 0:
        raise ValueError("frame_bgr is empty")
    ok, buf = cv2.imencode(".jpg", frame_bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
