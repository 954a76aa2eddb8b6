"""The robot detector: frames of one, several or all cameras -> one Detection per frame.

``relay run detector [--cameras 7 8 | --cameras '*'] --model-dir DIR``

Model directory layout: one checkpoint per camera, ``DIR/<cam>.pt``, as written by
:func:`relay.detector.model.save_checkpoint` (``relay install camera C --dir D`` writes
``D/models/<C>.pt``, so serve ``--model-dir D/models``). A checkpoint carries its camera id,
config (resolution), data summary and metrics.

* A camera's checkpoint is loaded on that camera's first frame and loaded again whenever
  the file changes (its mtime, size or inode: installs replace it atomically), so a
  re-install is picked up without a restart.
* Every processed frame gets a :class:`~relay.messages.Detection` on
  ``cam/<cam>/detection``, seen or not, with the frame's cam, seq and stamp. Its
  ``detector`` field is the checkpoint's version (``<cam>-<weights hash>``). A checkpoint
  whose data summary lists ``stages`` without ``orientation`` (a position-only install)
  gives detections with ``heading`` None (unknown) rather than an untrained guess.
* Frames are delivered latest-only by the runner: a detector that falls behind handles
  the newest frame of each camera and skips the stale ones (counted as ``stale_dropped``
  on the frame key).
* A camera whose checkpoint is missing, corrupt, for another camera id, or trained for
  another resolution than its frames is logged as one error naming the camera, the path
  and the reason (again only when the reason changes or every ``error_log_period_s``),
  counted (``handler_errors`` on ``checkpoint:<cam>``, one per frame not served), and gets
  no detections at all (never a misleading "not seen"); the other cameras are served as
  usual, and the camera recovers as soon as a valid checkpoint file appears.
* With ``--heading-track`` the published heading is the camera's heading track
  (:mod:`relay.detector.track`), not the estimator's raw per-frame answer: a heading
  about 180 deg off a confident track (a front/back confusion of the small robot crop)
  is turned around, an implausible jump is limited to ``max_turn_rate``, and the track
  restarts after ``heading_track_gap_s`` without the robot, when it disagrees with the
  estimator for several frames in a row, and when the camera's checkpoint is (re)loaded.
  While the robot moves, the direction of motion of its detected centres settles
  front/back and replaces an estimate far from it (the robot drives forwards).
  Off by default: it cuts the open-loop p95 heading error (the t_ columns of the
  detector evaluation benchmark), but in the closed-loop end-to-end experiment test both
  traversals missed their target with it and one succeeded without it (the motion
  direction lags while the robot turns).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from relay import runtime
from relay.config import require_finite, setting
from relay.detector.model import (
    Checkpoint,
    Detector,
    DetectorError,
    empty_scene_known,
    load_checkpoint,
)
from relay.detector.track import HeadingTrack, HeadingTrackSettings
from relay.keys import check_name
from relay.messages import Detection, Frame

EMPTY_SCENE_LEVELS = 30.0  # grey levels: see Detector.is_empty_scene


@dataclass(frozen=True)
class DetectorOperatorSettings:
    cameras: tuple[str, ...] = setting(("*",), "camera ids to serve, or * for all "
                                               "(one wildcard subscription)")
    model_dir: str = setting("models", "directory holding one <cam>.pt checkpoint per camera")
    threads: int = setting(1, "torch threads for inference (CPU cores)")
    error_log_period_s: float = setting(
        30.0, "a camera's unchanged checkpoint problem is logged again at most this often (s)")
    heading_track: bool = setting(
        False, "publish the tracked heading (front/back confusions undone), not the raw one "
               "(off by default: it fails the closed-loop e2e experiment, see the module doc)")
    max_turn_rate: float = setting(HeadingTrackSettings().max_turn_rate,
                                   "fastest plausible change of the image heading (rad/s)")
    heading_track_gap_s: float = setting(
        HeadingTrackSettings().max_gap_s,
        "a camera's heading track restarts after the robot was unseen this long (s)")
    empty_scene_levels: float = setting(
        EMPTY_SCENE_LEVELS, "a frame differing from the camera's empty scene by less than "
                            "this everywhere (grey levels, exposure matched) is 'not seen' "
                            "without running the networks; 0 runs them on every frame")

    def __post_init__(self) -> None:
        if not self.cameras:
            raise ValueError("cameras: give camera ids or *")
        if "*" in self.cameras and len(self.cameras) > 1:
            raise ValueError(f"cameras: * already means all cameras, got {self.cameras}")
        if "*" not in self.cameras:
            for cam in self.cameras:
                check_name(cam, "camera id")
            if len(set(self.cameras)) != len(self.cameras):
                raise ValueError(f"cameras: listed twice in {self.cameras}")
        if not self.model_dir:
            raise ValueError("model_dir must be set")
        if isinstance(self.threads, bool) or not 1 <= self.threads <= 256:
            raise ValueError(f"threads must be in 1..256, got {self.threads}")
        require_finite(self, "error_log_period_s", above=0, unit=" s")
        require_finite(self, "empty_scene_levels", at_least=0)
        self.track_settings()  # checks the track's settings

    def track_settings(self) -> HeadingTrackSettings:
        return HeadingTrackSettings(max_turn_rate=self.max_turn_rate,
                                    max_gap_s=self.heading_track_gap_s)


def file_signature(path: Path) -> tuple[int, int, int] | None:
    """(mtime ns, size, inode) of a file, None when there is none."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size, st.st_ino)


def heading_trained(data_summary: dict[str, Any]) -> bool:
    """Whether a checkpoint's orientation estimator was trained (``stages`` in its summary;
    checkpoints without that entry come from a whole install and have one)."""
    stages = data_summary.get("stages") if isinstance(data_summary, dict) else None
    return stages is None or "orientation" in stages


@dataclass
class CameraModel:
    """One camera's checkpoint as last seen on disk."""

    path: Path
    signature: tuple[int, int, int] | None = None
    checked: bool = False
    detector: Detector | None = None
    with_heading: bool = True
    problem: str = ""  # why the file on disk cannot be used ("" when it can)
    logged: str = ""  # the last problem logged, and when
    logged_at: float = -float("inf")
    loads: int = 0
    track: HeadingTrack | None = None  # the heading track, restarted with each load


class DetectorOperator:
    role = "detector"

    def __init__(self, settings: DetectorOperatorSettings, *,
                 load: Callable[[Path], Checkpoint] = load_checkpoint,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.model_dir = Path(settings.model_dir)
        self.models: dict[str, CameraModel] = {}
        self._load = load
        self._clock = clock  # wall clock, only to rate-limit error logs

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        torch.set_num_threads(self.settings.threads)
        for cam in self.settings.cameras:
            ctx.subscribe(ctx.keys.frame(cam), Frame, self.on_frame)
        if not self.model_dir.is_dir():
            ctx.log.warning("model directory %s does not exist (yet): cameras are served "
                            "once their <cam>.pt appears there", self.model_dir)

    def on_frame(self, key: str, frame: Frame):
        cam = frame.cam
        if self.ctx.keys.frame(cam) != key:
            raise ValueError(f"frame of camera {cam!r} arrived on {key}")
        entry = self._model(cam)
        problem = entry.problem
        if not problem and entry.detector is not None:
            cfg = entry.detector.cfg
            if (frame.width, frame.height) != (cfg.frame_w, cfg.frame_h):
                problem = (f"trained for {cfg.frame_w}x{cfg.frame_h} px but the camera "
                           f"sends {frame.width}x{frame.height} px frames")
        if problem:
            self._report(cam, entry, problem)
            return None
        assert entry.detector is not None
        image = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"frame {cam}/{frame.seq} is not a decodable JPEG")
        if image.shape[:2] != (frame.height, frame.width):
            raise ValueError(f"frame {cam}/{frame.seq}: header says {frame.width}x"
                             f"{frame.height} px, the JPEG is {image.shape[1]}x"
                             f"{image.shape[0]} px")
        out = entry.detector.detect(image, with_heading=entry.with_heading)
        heading = out.heading if entry.with_heading else None
        if heading is not None and entry.track is not None:
            heading = entry.track.update(frame.stamp_ns * 1e-9, heading,
                                         out.extra.get("opposite_mass"), out.center,
                                         out.bbox[3] - out.bbox[1] if out.bbox else None
                                         ).heading
        return self.ctx.keys.detection(cam), Detection(
            cam=cam, seq=frame.seq, stamp_ns=frame.stamp_ns, seen=out.seen, bbox=out.bbox,
            center=out.center, heading=heading,
            score=out.score, width=frame.width, height=frame.height,
            detector=entry.detector.version)

    # --- checkpoints ---------------------------------------------------------------------
    def _model(self, cam: str) -> CameraModel:
        """The camera's entry, (re)loaded if its file appeared, changed or went away."""
        entry = self.models.get(cam)
        if entry is None:
            entry = self.models[cam] = CameraModel(self.model_dir / f"{cam}.pt")
        signature = file_signature(entry.path)
        if entry.checked and signature == entry.signature:
            return entry
        entry.checked, entry.signature = True, signature
        entry.detector = None
        if signature is None:
            entry.problem = "no checkpoint file"
            return entry
        try:
            ck = self._load(entry.path)
        except DetectorError as exc:
            text = str(exc)
            entry.problem = text.removeprefix(f"{entry.path}: ")
            return entry
        if ck.camera_id != cam:
            entry.problem = f"the checkpoint is for camera {ck.camera_id!r}"
            return entry
        entry.problem = ""
        # The gate only where the empty scene is known to be empty (made from negatives).
        levels = self.settings.empty_scene_levels if empty_scene_known(ck.data_summary) else 0.0
        entry.detector = Detector(ck.model, ck.camera_id, ck.version,
                                  empty_scene_levels=levels)
        entry.with_heading = heading_trained(ck.data_summary)
        entry.track = (HeadingTrack(self.settings.track_settings())
                       if self.settings.heading_track else None)
        entry.loads += 1
        self.ctx.stats.bump(f"checkpoint:{cam}", "handled")
        what = "loaded" if entry.loads == 1 else "reloaded"
        if entry.logged:  # an error was logged for this camera: say it is over
            what += " (recovered)"
        entry.logged = ""
        self.ctx.log.info("camera %s: %s %s, version %s%s", cam, what, entry.path, ck.version,
                          "" if entry.with_heading else ", position only (no heading)")
        return entry

    def _report(self, cam: str, entry: CameraModel, problem: str) -> None:
        self.ctx.stats.bump(f"checkpoint:{cam}", "handler_errors", problem)
        now = self._clock()
        if problem != entry.logged or now - entry.logged_at >= self.settings.error_log_period_s:
            entry.logged, entry.logged_at = problem, now
            self.ctx.log.error("camera %s: cannot use checkpoint %s: %s; its frames get no "
                               "detections until a valid checkpoint is there", cam,
                               entry.path, problem)


def main(argv: list[str] | None = None) -> int:
    return runtime.main(DetectorOperator, argv, role="detector",
                        settings=DetectorOperatorSettings, description=__doc__)
