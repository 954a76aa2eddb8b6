"""One-shot drivable-region setup of one camera: frames + prompt pixel(s) -> stored mask.

``relay run drivable-setup --cam 7 --prompt 320 400 [--frames 5] [--mask-dir masks]``

The paper's installation step, done once per camera: the installer gives one pixel on the
floor (``--prompt U V``; more pairs for further floor surfaces, ``--prompt U1 V1 U2 V2``).
This process takes ``--frames`` frames of the camera from the bus, segments the drivable
region from their median (:func:`relay.drivable.segment_drivable`; ``--backend sam
--sam-checkpoint FILE`` for Segment Anything with a checkpoint you supply), stores it as
``<mask_dir>/<cam>.png`` with its JSON sidecar, publishes it as a CameraInfo on
``cam/<cam>/info`` (a ``relay run camera-info`` anywhere stores and serves it to every
operator, the controller included) and exits 0.

An existing mask is kept (exit 0 at once) unless ``--force``. A prompt off the floor, a bad
checkpoint or no frames within ``--timeout-s`` exit 1 with the reason; undecodable frames
are counted and skipped.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from relay import runtime
from relay.config import setting
from relay.drivable import (
    DrivableError,
    RegionGrowBackend,
    SamBackend,
    encode_mask_png,
    save_mask,
    segment_drivable,
)
from relay.keys import check_name
from relay.messages import CameraInfo, Frame

BACKENDS = ("region", "sam")


@dataclass(frozen=True)
class DrivableSetupSettings:
    cam: str = setting("", "camera id to set up")
    prompt: tuple[float, ...] = setting(
        (), "prompt pixel(s) on the floor: U V, or U1 V1 U2 V2 ... for further surfaces (px)")
    frames: int = setting(5, "frames whose median is segmented (distinct sequence numbers)")
    mask_dir: str = setting("masks", "directory where <cam>.png (+ sidecar) is stored")
    backend: str = setting("region", "region (no weights) or sam (needs --sam-checkpoint)")
    sam_checkpoint: str = setting("", "Segment Anything checkpoint file (backend sam)")
    sam_model: str = setting("vit_h", "Segment Anything model type of the checkpoint")
    force: bool = setting(False, "replace a mask already stored for this camera")
    timeout_s: float = setting(30.0, "give up after this long (wall clock, s) without frames")

    def __post_init__(self) -> None:
        if self.cam:  # required, but checked by the factory so that defaults load
            check_name(self.cam, "camera id")
        if len(self.prompt) % 2:
            raise ValueError(f"prompt: give U V pixel pairs, got {list(self.prompt)}")
        if not all(math.isfinite(x) for x in self.prompt):
            raise ValueError(f"prompt: pixels must be finite, got {list(self.prompt)}")
        if not 1 <= self.frames <= 100:
            raise ValueError(f"frames must be in 1..100, got {self.frames}")
        if not self.mask_dir:
            raise ValueError("mask_dir must be set")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, "
                             f"got {self.backend!r}")
        if self.backend == "sam" and not self.sam_checkpoint:
            raise ValueError("backend sam needs --sam-checkpoint FILE")
        if not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError(f"timeout_s must be finite and > 0 s, got {self.timeout_s}")

    @property
    def prompts(self) -> list[tuple[float, float]]:
        return [(self.prompt[i], self.prompt[i + 1]) for i in range(0, len(self.prompt), 2)]

    @property
    def path(self) -> Path:
        return Path(self.mask_dir) / f"{self.cam}.png"


class DrivableSetup:
    role = "drivable-setup"

    def __init__(self, settings: DrivableSetupSettings,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.clock = clock
        self.frames: dict[int, np.ndarray] = {}
        self.done = False

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        s = self.settings
        self.started = self.clock()
        ctx.subscribe(ctx.keys.frame(s.cam or "*"), Frame, self.on_frame)
        ctx.every(0.25, self.check_timeout)
        if not s.cam or not s.prompt:
            self._fail("give the camera (--cam) and its prompt pixel(s) (--prompt U V)")
            return
        if s.path.exists() and not s.force:
            ctx.log.info("camera %s already has a drivable mask %s (--force replaces it)",
                         s.cam, s.path)
            self.done = True
            ctx.stop(0)
            return
        try:  # a bad checkpoint fails now, before any frame is waited for
            self.backend = (SamBackend(s.sam_checkpoint, s.sam_model) if s.backend == "sam"
                            else RegionGrowBackend())
        except DrivableError as exc:
            self._fail(str(exc))

    def on_frame(self, key: str, frame: Frame) -> list | None:
        if self.done or frame.cam != self.settings.cam or frame.seq in self.frames:
            return None
        img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if img is None or img.shape[:2] != (frame.height, frame.width):
            raise ValueError(f"frame {frame.seq} of camera {frame.cam} is not a "
                             f"{frame.width}x{frame.height} JPEG image")
        if self.frames and img.shape != next(iter(self.frames.values())).shape:
            raise ValueError(f"frame {frame.seq} changed size to {img.shape[1]}x"
                             f"{img.shape[0]}")
        self.frames[frame.seq] = img
        if len(self.frames) >= self.settings.frames:
            return self._segment()
        return None

    def _segment(self) -> list:
        s = self.settings
        self.done = True
        frames = [self.frames[k] for k in sorted(self.frames)]
        try:
            mask = segment_drivable(frames, s.prompts, backend=self.backend)
            save_mask(s.path, mask, {"cam": s.cam, "prompt": list(s.prompts[0]),
                                     "prompts": [list(p) for p in s.prompts],
                                     "backend": self.backend.name, "frames": len(frames)})
        except DrivableError as exc:
            self._fail(str(exc))
            return []
        share = 100.0 * np.count_nonzero(mask) / mask.size
        self.ctx.log.info("camera %s: drivable mask stored in %s (%.1f%% of the image)",
                          s.cam, s.path, share)
        print(f"{s.path}: {mask.shape[1]}x{mask.shape[0]}, {share:.1f}% drivable", flush=True)
        self.ctx.stop(0)
        # Also published, so that a camera-info service elsewhere stores and serves it.
        info = CameraInfo(cam=s.cam, width=int(mask.shape[1]), height=int(mask.shape[0]),
                          prompt=s.prompts[0], drivable_png=encode_mask_png(mask))
        return [(self.ctx.keys.info(s.cam), info)]

    def check_timeout(self) -> None:
        if not self.done and self.clock() - self.started > self.settings.timeout_s:
            self._fail(f"only {len(self.frames)} of {self.settings.frames} frames of camera "
                       f"{self.settings.cam} within {self.settings.timeout_s:g} s")

    def _fail(self, reason: str) -> None:
        self.done = True
        self.ctx.log.error("camera %s: no drivable mask: %s", self.settings.cam, reason)
        self.ctx.stop(1)


def main(argv: list[str] | None = None) -> int:
    def factory(cfg: DrivableSetupSettings) -> DrivableSetup:
        if not cfg.cam or not cfg.prompt:
            raise ValueError("give the camera (--cam) and its prompt pixel(s) (--prompt U V)")
        return DrivableSetup(cfg)

    return runtime.main(factory, argv, role="drivable-setup",
                        settings=DrivableSetupSettings, description=__doc__)
