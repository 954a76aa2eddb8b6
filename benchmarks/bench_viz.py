"""Can the viz operator keep up? Its cost per message, against decoding alone.

Feeds the :class:`operators.viz.Viz` operator (through :class:`relay.fakebus.OperatorHarness`,
so no network is measured) one camera's 640x480 frames and detections plus a command per
frame, recording to an .rrd file, and compares the time per frame with the bare cost of
decoding the same messages (what any operator pays). Also times drawing a field (building
it, its colour levels and arrow grid), which happens only when a target or mask changes.

    .venv/bin/python benchmarks/bench_viz.py [--frames 300]

Timings on a shared machine are noisy; compare ratios from one run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from operators.viz import Viz, VizSettings
from relay import messages as m
from relay import viz
from relay.fakebus import OperatorHarness
from relay.field import make_field
from relay.keys import Keys

W, H = 640, 480


def inputs(n: int) -> list[tuple[str, bytes]]:
    keys = Keys()
    rng = np.random.default_rng(1)
    # Distinct JPEGs (the recording's compression would shrink repeats of one), more than
    # its 64 KB matching window apart when they cycle.
    jpegs = []
    for _ in range(8):
        img = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), np.uint8), (0, 0), 3)
        jpegs.append(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes())
    out = []
    for i in range(n):
        stamp = 1_000_000_000 + i * 100_000_000
        u = 100.0 + i % 400
        out.append((keys.frame("A"), m.encode(m.Frame("A", i, stamp, W, H, jpegs[i % 8]))))
        out.append((keys.detection("A"), m.encode(m.Detection(
            "A", i, stamp, True, (u - 20, 200, u + 20, 240), (u, 220), 0.3, 0.9, W, H))))
        out.append((keys.cmd_vel("tb2"), m.encode(m.CmdVel("tb2", 0.2, 0.1, stamp, i, "A"))))
    return out


def run_viz(msgs: list[tuple[str, bytes]], path: Path) -> float:
    settings = VizSettings(save=str(path), image_hz=0.0)
    harness = OperatorHarness(Viz(settings, viz.Recorder(settings.sinks())))
    t0 = time.perf_counter()
    for key, payload in msgs:
        harness.send(key, payload)
    harness.operator.on_stop()  # includes flushing everything to the file
    return time.perf_counter() - t0


def run_decode(msgs: list[tuple[str, bytes]]) -> float:
    types = {"frame": m.Frame, "detection": m.Detection, "cmd_vel": m.CmdVel}
    keys = Keys()
    t0 = time.perf_counter()
    for key, payload in msgs:
        m.decode(payload, types[keys.parse(key).kind])
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    msgs = inputs(args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.rrd"
        base = min(run_decode(msgs) for _ in range(3))
        full = min(run_viz(msgs, path) for _ in range(3))
        size = path.stat().st_size
    per_frame_ms = 1e3 * full / args.frames
    print(f"{args.frames} frames (640x480 JPEG {len(msgs[0][1]) // 1024} KB) + detections + "
          f"commands, recorded to .rrd ({size / 1e6:.1f} MB)")
    print(f"  decode only      : {1e3 * base / args.frames:8.3f} ms per frame")
    print(f"  viz operator     : {per_frame_ms:8.3f} ms per frame "
          f"({full / base:.1f}x decoding) -> keeps up with {1e3 / per_frame_ms:.0f} frames/s")

    mask = np.full((H, W), 255, np.uint8)
    mask[:60] = 0
    mask[200:300, 250:350] = 0
    for kind in ("geodesic", "potential"):
        t0 = time.perf_counter()
        reps = 5
        for i in range(reps):
            fld = make_field(kind, mask, (500.0 + i, 400.0))
            viz.field_classes(fld.values, fld.free)
            viz.arrow_grid(fld, 32.0)
        print(f"  field drawing ({kind:9s}): {1e3 * (time.perf_counter() - t0) / reps:6.1f} ms "
              "per new target (build + colour levels + arrows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
