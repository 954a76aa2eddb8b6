"""Camera info service: serves every stored drivable mask as a CameraInfo queryable.

``relay run camera-info --mask-dir masks [--detector-version NAME]``

Masks are computed once per camera (``relay drivable``) and stored as ``<mask_dir>/<cam>.png``
with a JSON sidecar (:func:`relay.drivable.save_mask`). This operator loads them and answers
queries on ``cam/<cam>/info`` with a :class:`~relay.messages.CameraInfo`: the mask's
resolution, the prompt pixel it was grown from and the mask itself as PNG bytes, so that
other operators (the controller, the graph service, viz) on any host get the same mask.

* Any key expression works: ``cam/*/info`` gets one reply per camera served.
* A query for an unknown camera, for a camera whose mask is missing or corrupt, or one
  that matches no camera gets an error reply that says why; a bad mask affects only its
  own camera.
* The directory is scanned again every ``rescan_period_s``: new, changed and removed masks
  are picked up without a restart (a file is reloaded when its modification time changes).
* A CameraInfo *published* on ``cam/<cam>/info`` (``relay run drivable-setup`` does so
  after segmenting a camera, from whichever host sees it) is stored in ``mask_dir`` and
  served from then on, so masks computed anywhere end up in one place.

Queries are answered on the transport thread from an immutable snapshot (replaced whole by
each rescan), so that a bad query can get a real error reply.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from relay import messages, runtime
from relay.bus import QueryRequest, answer_query, undeclare_all
from relay.config import require_finite, setting
from relay.drivable import (
    DrivableError,
    decode_mask_png,
    encode_mask_png,
    load_mask,
    save_mask,
    sidecar_path,
)
from relay.keyexpr import intersects
from relay.keys import KeySpaceError, check_name
from relay.messages import CameraInfo


class QueryError(ValueError):
    """A query the service cannot answer; the text is the error reply."""


@dataclass(frozen=True)
class CameraInfoSettings:
    mask_dir: str = setting("masks", "directory holding <cam>.png drivable masks (+ sidecars)")
    detector_version: str = setting("", "detector version reported in every CameraInfo")
    rescan_period_s: float = setting(2.0, "period of the mask directory rescan (s)")

    def __post_init__(self) -> None:
        if not self.mask_dir:
            raise ValueError("mask_dir must be set")
        require_finite(self, "rescan_period_s", above=0, unit=" s")


@dataclass(frozen=True)
class Entry:
    """One camera's stored mask: its info, or why it cannot be served."""

    stamp: tuple[int, int]  # (mtime_ns of the PNG, of the sidecar): reload when it changes
    info: CameraInfo | None = None
    payload: bytes = b""
    error: str = ""


def load_entry(cam: str, png: Path, detector_version: str = "") -> Entry:
    """The :class:`Entry` for camera ``cam`` stored at ``png`` (an error entry if bad)."""
    stamp = (_mtime(png), _mtime(sidecar_path(png)))
    try:
        mask, meta = load_mask(png)
    except DrivableError as exc:
        return Entry(stamp, error=str(exc))
    if meta.get("cam", cam) != cam:
        return Entry(stamp, error=f"drivable mask {png} is for camera {meta.get('cam')!r}, "
                                  f"not {cam!r}")
    prompt = _prompt(meta.get("prompt"))
    info = CameraInfo(cam=cam, width=int(mask.shape[1]), height=int(mask.shape[0]),
                      detector_version=detector_version, prompt=prompt,
                      drivable_png=encode_mask_png(mask))
    return Entry(stamp, info=info, payload=messages.encode(info))


def _mtime(path: Path) -> int:
    try:
        return os.stat(path).st_mtime_ns
    except OSError:
        return -1


def _prompt(value: Any) -> tuple[float, float] | None:
    """The sidecar's [u, v] prompt, or None when absent or not two numbers."""
    try:
        u, v = (float(x) for x in value)
    except (TypeError, ValueError):
        return None
    return (u, v)


class CameraInfoService:
    role = "camera-info"

    def __init__(self, settings: CameraInfoSettings) -> None:
        self.settings = settings
        self.entries: MappingProxyType[str, Entry] = MappingProxyType({})
        self.handles: list[Any] = []

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        if not Path(self.settings.mask_dir).is_dir():
            ctx.log.warning("mask directory %s does not exist (yet): serving no camera",
                            self.settings.mask_dir)
        self.rescan()
        ctx.every(self.settings.rescan_period_s, self.rescan)
        ctx.subscribe(ctx.keys.info("*"), CameraInfo, self.on_info)
        expr = ctx.keys.info("*")
        if ctx.bus is not None:
            # Served on the transport thread so that a bad query gets an error reply (the
            # runner's queryables only reply values).
            self.handles.append(ctx.bus.serve(expr, self._on_query))
        else:  # OperatorHarness: the same answers through the runner's queryable path
            ctx.serve(expr, lambda key, params: self.answer(key))

    def on_stop(self) -> None:
        undeclare_all(self.handles)
        self.handles.clear()

    # --- masks ---------------------------------------------------------------------------
    def rescan(self) -> None:
        """Load new or changed masks, drop removed ones; swap in a new snapshot."""
        folder = Path(self.settings.mask_dir)
        old = self.entries
        new: dict[str, Entry] = {}
        try:
            pngs = sorted(folder.glob("*.png")) if folder.is_dir() else []
        except OSError as exc:
            self.ctx.log.error("cannot list mask directory %s: %s", folder, exc)
            return
        for png in pngs:
            cam = png.stem
            try:
                check_name(cam, "camera id")
            except KeySpaceError as exc:
                self.ctx.log.warning("ignoring %s: %s", png, exc)
                continue
            stamp = (_mtime(png), _mtime(sidecar_path(png)))
            prev = old.get(cam)
            if prev is not None and prev.stamp == stamp:
                new[cam] = prev
                continue
            entry = load_entry(cam, png, self.settings.detector_version)
            new[cam] = entry
            if entry.error:
                self.ctx.log.warning("camera %s not served: %s", cam, entry.error)
            else:
                assert entry.info is not None
                self.ctx.log.info("camera %s: serving a %dx%d drivable mask", cam,
                                  entry.info.width, entry.info.height)
        for cam in sorted(set(old) - set(new)):
            self.ctx.log.info("camera %s: mask removed, no longer served", cam)
        self.entries = MappingProxyType(new)

    def on_info(self, key: str, info: CameraInfo) -> None:
        """Store a published CameraInfo's mask as ``<mask_dir>/<cam>.png`` and serve it."""
        if key != self.ctx.keys.info(info.cam):
            raise ValueError(f"CameraInfo of camera {info.cam!r} published on {key}")
        mask = decode_mask_png(info.drivable_png)
        if mask.shape != (info.height, info.width):
            raise ValueError(f"CameraInfo of camera {info.cam} says {info.width}x"
                             f"{info.height} but its mask is {mask.shape[1]}x{mask.shape[0]}")
        meta = {"cam": info.cam, "backend": "published",
                "prompt": list(info.prompt) if info.prompt is not None else None}
        save_mask(Path(self.settings.mask_dir) / f"{info.cam}.png", mask, meta)
        self.ctx.log.info("camera %s: published drivable mask stored", info.cam)
        self.rescan()

    # --- queries -------------------------------------------------------------------------
    def answer(self, key_expr: str) -> list[tuple[str, bytes]]:
        """Replies to a query on ``key_expr`` (may hold wildcards); QueryError if none."""
        entries = self.entries  # one snapshot for the whole answer
        keys = self.ctx.keys
        hits = [(cam, e) for cam, e in entries.items() if intersects(key_expr, keys.info(cam))]
        good = [(keys.info(cam), e.payload) for cam, e in hits if e.info is not None]
        if good:
            return good
        if hits:
            reasons = "; ".join(f"camera {cam}: {e.error}" for cam, e in hits)
            raise QueryError(f"no drivable mask to serve: {reasons}")
        served = ", ".join(sorted(entries)) or "none"
        raise QueryError(f"unknown camera for {key_expr}: no mask stored in "
                         f"{self.settings.mask_dir} (cameras served: {served})")

    def _on_query(self, request: QueryRequest) -> None:  # Zenoh thread
        counter = f"query:{self.ctx.keys.info('*')}"
        answer_query(request, lambda: self.answer(request.key), QueryError, "camera-info",
                     lambda kind, detail: self.ctx.stats.bump(counter, kind, detail))


def main(argv: list[str] | None = None) -> int:
    return runtime.main(CameraInfoService, argv, role="camera-info",
                        settings=CameraInfoSettings, description=__doc__)
