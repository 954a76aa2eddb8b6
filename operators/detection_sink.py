"""Counts detections of one camera and reports throughput and latency, then exits.

The smoke dataflow's last stage: it exits 0 once it has the detection of frame ``last_seq``
(latest-only delivery always keeps a camera's newest frame, so the last one is never
skipped) and at least ``min_fraction`` of the frames before it, or 1 after ``timeout_s``.
Latency is the wall clock at arrival minus the frame's capture stamp, so it is meaningful
only for sources stamped with this host's wall clock.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import numpy as np

from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import Detection


@dataclass(frozen=True)
class DetectionSinkSettings:
    cam: str = setting("synthetic", "camera id to listen to")
    last_seq: int = setting(99, "sequence number of the final frame")
    min_fraction: float = setting(0.5, "fraction of frames that must arrive (0-1)")
    timeout_s: float = setting(60.0, "give up after this long without finishing (s)")
    report: str = setting("", "also write the JSON summary to this file")

    def __post_init__(self) -> None:
        check_name(self.cam, "camera id")
        if not 0 <= self.min_fraction <= 1:
            raise ValueError(f"min_fraction must be in [0, 1], got {self.min_fraction}")
        if self.timeout_s <= 0:
            raise ValueError("timeout_s must be > 0 s")


class DetectionSink:
    role = "detection-sink"

    def __init__(self, settings: DetectionSinkSettings) -> None:
        self.settings = settings
        self.latencies_ns: list[int] = []
        self.seqs: set[int] = set()
        self.seen = 0
        self.started = time.monotonic()
        self.first_arrival: float | None = None

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        ctx.subscribe(ctx.keys.detection(self.settings.cam), Detection, self.on_detection)
        ctx.every(0.25, self.check_timeout)

    def on_detection(self, key: str, det: Detection) -> None:
        now = time.time_ns()
        self.first_arrival = self.first_arrival or time.monotonic()
        self.latencies_ns.append(now - det.stamp_ns)
        self.seqs.add(det.seq)
        self.seen += det.seen
        if det.seq >= self.settings.last_seq:
            self.finish()

    def check_timeout(self) -> None:
        if time.monotonic() - self.started > self.settings.timeout_s:
            self.ctx.log.error("timed out after %.1f s with %d detections",
                               self.settings.timeout_s, len(self.seqs))
            self.finish(timed_out=True)

    def summary(self) -> dict:
        lat = np.array(self.latencies_ns, dtype=float) / 1e6
        span = time.monotonic() - (self.first_arrival or time.monotonic())
        return {
            "detections": len(self.seqs), "seen": self.seen,
            "expected": self.settings.last_seq + 1,
            "rate_hz": round(len(self.seqs) / span, 2) if span > 0 else 0.0,
            "latency_ms_p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            "latency_ms_p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        }

    def finish(self, timed_out: bool = False) -> None:
        body = self.summary()
        ok = not timed_out and body["detections"] >= self.settings.min_fraction * body["expected"]
        body["ok"] = ok
        text = json.dumps(body)
        print(text, file=sys.stdout, flush=True)
        self.ctx.stop(0 if ok else 1)
        if self.settings.report:
            try:
                with open(self.settings.report, "w") as fh:
                    fh.write(text + "\n")
            except OSError as exc:
                self.ctx.log.error("cannot write the report %s: %s", self.settings.report, exc)
                self.ctx.stop_code = 1


def main(argv: list[str] | None = None) -> int:
    return runtime.main(DetectionSink, argv, role="detection-sink",
                        settings=DetectionSinkSettings, description=__doc__)
