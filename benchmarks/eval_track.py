"""Replay the per-camera heading track on what it was fed in an evaluation, with other
settings: before/after figures of a change to tracking in seconds, on the same detections.

Usage::

    .venv/bin/python benchmarks/eval_detector.py --out D --reuse --dump-track T   # once
    .venv/bin/python benchmarks/eval_track.py T --set motion_weight=0.5
    .venv/bin/python benchmarks/eval_track.py T --set motion_window_s=1.0 --set motion_weight=0.5

Per camera: the estimator's own heading error (per frame), then the tracked error with the
default :class:`relay.detector.track.HeadingTrackSettings` (as ``eval_detector.py``'s
``t_`` columns) and with the settings given: median / p95 in degrees over the scored frames
(robot moving, fully visible), and the ratio of the variant's p95 to the default's.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from relay.detector.labels import wrap_angle
from relay.detector.track import HeadingTrack, HeadingTrackSettings
from relay.install import apply_overrides


def replay(feed: np.ndarray, settings: HeadingTrackSettings) -> np.ndarray:
    """Tracked heading error (deg) of every scored row of ``feed`` (see eval_detector)."""
    track = HeadingTrack(settings)
    errs = []
    for stamp, heading, mass, cu, cv, truth, box_h in feed:
        out = track.update(float(stamp), float(heading), None if math.isnan(mass) else
                           float(mass), (float(cu), float(cv)), float(box_h))
        if not math.isnan(truth):
            errs.append(abs(math.degrees(wrap_angle(out.heading - truth))))
    return np.array(errs or [math.nan])


def parse_settings(pairs: list[str]) -> HeadingTrackSettings:
    try:
        return apply_overrides(HeadingTrackSettings(), pairs, "--set")
    except ValueError as exc:  # InstallError (a bad pair) or the settings' own checks
        raise SystemExit(f"--set: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dumps", type=Path, help="eval_detector.py --dump-track directory")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a HeadingTrackSettings field for the variant; repeatable")
    ap.add_argument("--cameras", nargs="*", help="cameras (default: every dump)")
    a = ap.parse_args(argv)
    variant = parse_settings(a.set)
    paths = sorted(a.dumps.glob("*.npz"))
    if a.cameras:
        paths = [a.dumps / f"{cam}.npz" for cam in a.cameras]
    missing = [p for p in paths if not p.is_file()]
    if missing or not paths:
        print(f"no track dumps: {', '.join(map(str, missing)) or a.dumps}", file=sys.stderr)
        return 2
    print(f"variant: {', '.join(a.set) or 'the defaults'}")
    print(f"{'cam':>4} {'n':>5} {'est_med':>7} {'est_p95':>7} {'t_med':>6} {'t_p95':>6} "
          f"{'v_med':>6} {'v_p95':>6} {'v/t p95':>7}")
    for path in paths:
        with np.load(path) as z:
            feed = z["feed"]
        scored = ~np.isnan(feed[:, 5])
        est = np.degrees(np.abs(wrap_angle(feed[scored, 1] - feed[scored, 5])))
        base = replay(feed, HeadingTrackSettings())
        var = replay(feed, variant)
        print(f"{path.stem:>4} {int(scored.sum()):5d} {np.median(est):7.1f} "
              f"{np.percentile(est, 95):7.1f} {np.median(base):6.1f} "
              f"{np.percentile(base, 95):6.1f} {np.median(var):6.1f} "
              f"{np.percentile(var, 95):6.1f} "
              f"{np.percentile(var, 95) / np.percentile(base, 95):7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
