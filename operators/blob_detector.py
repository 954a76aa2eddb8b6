"""A trivial detector: the brightest blob of each frame, as a Detection.

It exists to exercise the dataflow end to end (smoke runs, transport benchmarks) without a
trained model; its heading is unknown.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from relay import runtime
from relay.config import setting
from relay.keys import check_name
from relay.messages import Detection, Frame


@dataclass(frozen=True)
class BlobDetectorSettings:
    cam: str = setting("*", "camera id to serve, or * for all")
    threshold: int = setting(230, "grey level above which a pixel is part of the blob (0-255)")
    min_area: int = setting(20, "smallest blob that counts as seen (px^2)")

    def __post_init__(self) -> None:
        if self.cam != "*":
            check_name(self.cam, "camera id")
        if not 0 <= self.threshold <= 255:
            raise ValueError(f"threshold must be in 0..255, got {self.threshold}")


def find_blob(grey: np.ndarray, threshold: int, min_area: int):
    """(bbox, centre) of the largest bright blob, or None."""
    _, mask = cv2.threshold(grey, threshold, 255, cv2.THRESH_BINARY)
    n, _labels, stats, centroids = cv2.connectedComponentsWithStats(mask)
    if n <= 1:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h, area = stats[best]
    if area < min_area:
        return None
    # Pixel centres are at integer coordinates, so the box spans half a pixel further out.
    bbox = (x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5)
    return tuple(map(float, bbox)), tuple(map(float, centroids[best]))


class BlobDetector:
    role = "blob-detector"

    def __init__(self, settings: BlobDetectorSettings) -> None:
        self.settings = settings

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx
        ctx.subscribe(ctx.keys.frame(self.settings.cam), Frame, self.on_frame)

    def on_frame(self, key: str, frame: Frame):
        # Half-resolution decoding (done inside libjpeg) is four times less work.
        grey = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_2)
        if grey is None:
            raise ValueError(f"frame {frame.cam}/{frame.seq} is not a decodable JPEG")
        scale = frame.width / grey.shape[1]
        found = find_blob(grey, self.settings.threshold,
                          max(1, round(self.settings.min_area / scale**2)))
        bbox, centre = (None, None)
        if found:
            # Back to full-resolution pixels (centres at integers in both images).
            bbox = tuple((c + 0.5) * scale - 0.5 for c in found[0])
            centre = tuple((c + 0.5) * scale - 0.5 for c in found[1])
        return self.ctx.keys.detection(frame.cam), Detection(
            cam=frame.cam, seq=frame.seq, stamp_ns=frame.stamp_ns, seen=found is not None,
            bbox=bbox, center=centre, score=1.0 if found else 0.0, width=frame.width,
            height=frame.height, detector="blob-1")


def main(argv: list[str] | None = None) -> int:
    return runtime.main(BlobDetector, argv, role="blob-detector",
                        settings=BlobDetectorSettings, description=__doc__)
