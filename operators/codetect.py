"""Co-detection: the robot seen by two cameras at once -> pixel-to-pixel identities.

``relay run codetect [--tolerance-ms 50] [--log relay-state/codetect.log] [--virtual FILE]``

Subscribes to the detections of every camera. Frames of different cameras are not
synchronised, so each new seen detection is matched against the most recent seen detection
of every other camera; a pair whose capture stamps differ by at most ``tolerance_ms``
becomes a :class:`~relay.messages.CoDetection` (see
:class:`relay.handover.CoDetectionPairer`), published reliably on
``codetect/<a>/<b>`` (``a < b``) and appended to the co-detection log
(:mod:`relay.codetect_store`, which survives a kill at any moment). With ``--virtual`` a
split physical camera's detections are mapped into its virtual cameras by polygon, and
pairs name the virtual cameras.

A log that cannot be opened or written is logged and counted; pairs are still published.
"""

from __future__ import annotations

from dataclasses import dataclass

from relay import runtime
from relay.codetect_store import CodetectStore, StoreError
from relay.config import require_finite, setting
from relay.handover import CoDetectionPairer
from relay.messages import CoDetection, Detection
from relay.virtual import load_virtual


@dataclass(frozen=True)
class CodetectSettings:
    tolerance_ms: float = setting(
        50.0, "largest capture-stamp difference of two detections that count as the same "
              "instant (ms); half a frame period of the slowest camera is a good choice")
    min_score: float = setting(0.3, "ignore detections scoring below this (0-1)")
    log: str = setting("relay-state/codetect.log",
                       "append-only co-detection log file ('' = do not store)")
    fsync_every: int = setting(0, "fsync the log every N records (0 = never; a killed "
                                  "process loses nothing already written either way)")
    virtual: str = setting("", "virtual-camera json5 file splitting physical cameras "
                               "('' = none)")

    def __post_init__(self) -> None:
        require_finite(self, "tolerance_ms", at_least=0.0, unit=" ms")
        if not 0.0 <= self.min_score <= 1.0:
            raise ValueError(f"min_score must be in [0, 1], got {self.min_score}")
        if self.fsync_every < 0:
            raise ValueError(f"fsync_every must be >= 0, got {self.fsync_every}")


class Codetect:
    role = "codetect"

    def __init__(self, settings: CodetectSettings) -> None:
        self.settings = settings
        nodes = load_virtual(settings.virtual) if settings.virtual else None
        self.pairer = CoDetectionPairer(round(settings.tolerance_ms * 1e6),
                                        settings.min_score, nodes)
        self.store: CodetectStore | None = None
        self.store_error = ""

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        ctx.subscribe(ctx.keys.detection(), Detection, self.on_detection)

    def _store(self) -> CodetectStore | None:
        """The log, opened on first use (so a process that pairs nothing writes nothing)."""
        if self.store is None and self.settings.log and not self.store_error:
            try:
                self.store = CodetectStore.open(self.settings.log, self.settings.fsync_every)
            except (StoreError, OSError) as exc:
                self.store_error = str(exc)
                self.ctx.log.error("co-detections will not be stored: %s", exc)
            else:
                self.ctx.log.info("co-detection log %s: %d records", self.settings.log,
                                  len(self.store.recovered))
        return self.store

    def on_detection(self, key: str, det: Detection) -> list[tuple[str, CoDetection]]:
        pairs = self.pairer.add(det)
        store = self._store() if pairs else None
        for pair in pairs:
            if store is not None:
                try:
                    store.append(pair)
                except (StoreError, OSError) as exc:  # still published: the graph learns
                    count = self.ctx.stats.bump(f"log:{self.settings.log}", "handler_errors",
                                                f"append failed: {exc}")
                    if count <= 3 or count % 100 == 0:
                        self.ctx.log.warning("co-detection log append failed (#%d): %s",
                                             count, exc)
        return [(self.ctx.keys.codetect(p.cam_a, p.cam_b), p) for p in pairs]

    def on_stop(self) -> None:
        if self.store is not None:
            self.store.close()
            self.ctx.log.info("co-detection log %s: %d records appended",
                              self.settings.log, self.store.appended)


def main(argv: list[str] | None = None) -> int:
    return runtime.main(Codetect, argv, role="codetect", settings=CodetectSettings,
                        description=__doc__)
