"""Install per-camera detectors in the simulator and score them against ground truth.

Usage::

    .venv/bin/python benchmarks/eval_detector.py                      # default, all cameras
    .venv/bin/python benchmarks/eval_detector.py --cameras 7 8        # quick
    .venv/bin/python benchmarks/eval_detector.py --scenario two_rooms

Per camera: the whole install (spins, negatives, training, walks, orientation training;
wall time printed), then evaluation on held-out frames from new random trajectories in a
world with another seed (new sensor noise), driven with ground truth (the scorer, not the
system). Frames go through JPEG at the scenario's quality, as over the network.

Columns: centre error median / p95 (px, full resolution, frames where the robot is fully
visible and detected); heading error median / p95 (deg, same frames while the robot moves
at >= 0.05 m/s); missed (% of fully visible frames without a detection); false (% of
frames without the robot with a detection); inference (median ms per frame, position +
orientation, one thread: wall, and CPU time of the thread); install (s of wall time, and
CPU s of this process: the machine may be shared, CPU time is the less noisy figure);
label error (deg, the walk's heading-from-motion labels against truth, median / p95: what
the orientation estimator learns from, to tell label error from model error).
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.sim.scenario import SCENARIO_DIR, load_scenario
from edge.sim.world import World
from relay.detector.collect import CollectSettings, jpeg_roundtrip, out_of_view_positions
from relay.detector.labels import wrap_angle
from relay.detector.model import Detector
from relay.detector.train import TrainSettings, install_camera

FULLY_VISIBLE = 0.99  # visible_fraction for "fully visible"


def eval_frames(world: World, cam: str, n_pos: int, n_neg: int, seed: int):
    """Yield (frame, truth, speed m/s) from random truth-driven trajectories, then negatives
    (truth None)."""
    rng = np.random.default_rng([seed, 99])
    fps = world.scenario.camera(cam).fps
    pts = world.viewable_positions(cam)
    q = world.scenario.sensor.jpeg_quality
    got = 0
    while got < n_pos:
        x, y = pts[rng.integers(len(pts))]
        world.place_robot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
        hits = len(world.collisions)
        for k in range(40):
            if k % 12 == 0:
                world.set_command(float(rng.uniform(0.1, 0.3)), float(rng.normal(0, 0.5)))
            world.step(1.0 / fps)
            t = world.truth(cam)
            # A trajectory ends when the robot leaves the view or hits something (it would
            # stand still against the obstacle, the same frame over and over).
            if not t.visible or len(world.collisions) > hits:
                break
            v, _ = world.robot_velocity()
            yield jpeg_roundtrip(world.render(cam), q), t, abs(v)
            got += 1
    world.set_command(0.0, 0.0)
    for x, y in out_of_view_positions(world, cam, n_neg, rng):
        world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
        world.step(1.0 / fps)
        yield jpeg_roundtrip(world.render(cam), q), None, 0.0


def evaluate(det: Detector, world: World, cam: str, n_pos: int, n_neg: int,
             seed: int) -> dict[str, float]:
    cerr, herr, times, cpu_times = [], [], [], []
    full = missed = negs = false = 0
    for frame, t, speed in eval_frames(world, cam, n_pos, n_neg, seed):
        t0, c0 = time.perf_counter(), time.thread_time()
        o = det.detect(frame)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.thread_time() - c0)
        if t is None:
            negs += 1
            false += o.seen
            continue
        if t.visible_fraction < FULLY_VISIBLE:
            continue
        full += 1
        if not o.seen:
            missed += 1
            continue
        cerr.append(math.dist(o.center, t.center))
        if speed >= 0.05 and o.heading is not None:
            herr.append(abs(math.degrees(wrap_angle(o.heading - t.heading_img))))
    c = np.array(cerr or [np.nan])
    h = np.array(herr or [np.nan])
    return {"c_med": float(np.median(c)), "c_p95": float(np.percentile(c, 95)),
            "h_med": float(np.median(h)), "h_p95": float(np.percentile(h, 95)),
            "missed": 100 * missed / max(full, 1), "false": 100 * false / max(negs, 1),
            "ms": 1000 * float(np.median(times)), "cpu_ms": 1000 * float(np.median(cpu_times)),
            "n_full": full, "n_neg": negs}


HEADER = (f"{'cam':>4} {'c_med':>6} {'c_p95':>6} {'h_med':>6} {'h_p95':>6} {'miss%':>6} "
          f"{'false%':>6} {'ms':>5} {'cpu_ms':>6} {'inst_s':>6} {'cpu_s':>6} {'lab_med':>7} "
          f"{'lab_p95':>7} {'n_vis':>5} {'n_neg':>5}")


def _row(cam: str, r: dict[str, float]) -> str:
    return (f"{cam:>4} {r['c_med']:6.2f} {r['c_p95']:6.2f} {r['h_med']:6.1f} {r['h_p95']:6.1f} "
            f"{r['missed']:6.2f} {r['false']:6.2f} {r['ms']:5.1f} {r['cpu_ms']:6.1f} "
            f"{r['install_s']:6.1f} {r['cpu_s']:6.1f} {r['lab_med']:7.2f} {r['lab_p95']:7.2f} "
            f"{r['n_full']:5d} {r['n_neg']:5d}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="default", help="shipped name or json5 path")
    ap.add_argument("--cameras", nargs="*", help="camera ids (default: all)")
    ap.add_argument("--out", type=Path, help="dataset/checkpoint dir (default: a temp dir)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for training")
    ap.add_argument("--n-eval", type=int, default=400, help="frames with the robot per camera")
    ap.add_argument("--n-neg", type=int, default=200, help="frames without it per camera")
    ap.add_argument("--train-seconds", type=float, default=TrainSettings().max_seconds,
                    help="s of CPU time at most per model")
    ap.add_argument("--walk-frames", type=int, default=CollectSettings().walk_frames)
    ap.add_argument("--paste-frames", type=int, default=TrainSettings().paste_frames,
                    help="copy-paste frames for position training (0: spins only)")
    ap.add_argument("--quiet", action="store_true", help="no training progress lines")
    a = ap.parse_args(argv)
    path = Path(a.scenario)
    if not path.exists():
        path = SCENARIO_DIR / f"{a.scenario}.json5"
    sc = load_scenario(path)
    world = World(sc)
    cams = a.cameras or world.camera_ids
    out = a.out or Path(tempfile.mkdtemp(prefix="relay-detector-"))
    ts = TrainSettings(threads=a.threads, max_seconds=a.train_seconds,
                       paste_frames=a.paste_frames)
    cs = CollectSettings(walk_frames=a.walk_frames)
    cb = (lambda *_: None) if a.quiet else None
    rows = []
    for cam in cams:
        t0, c0 = time.perf_counter(), time.process_time()
        summ = install_camera(world, cam, out / f"cam_{cam}", out / f"cam_{cam}.pt", cs, ts,
                              cb=cb)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        walk_err = summ["walk_center_err_median_px"] or math.nan
        print(f"camera {cam}: install {wall:.1f} s wall (walk center err median "
              f"{walk_err:.2f} px, {summ['heading_labels']} heading labels, "
              f"{summ['walk_missed_fully_visible']} walk frames missed)", flush=True)
        det = Detector.load(out / f"cam_{cam}.pt")
        torch.set_num_threads(1)
        r = evaluate(det, World(sc, seed=sc.seed + 1000), cam, a.n_eval, a.n_neg, seed=7)
        torch.set_num_threads(a.threads)
        r.update(install_s=wall, cpu_s=cpu,
                 lab_med=summ.get("walk_label_err_median_deg", math.nan),
                 lab_p95=summ.get("walk_label_err_p95_deg", math.nan))
        rows.append((cam, r))
        print(f"camera {cam}: {_row(cam, r)}", flush=True)
    print(f"\nscenario {sc.name}, data in {out}")
    print(HEADER)
    for cam, r in rows:
        print(_row(cam, r))
    print("targets: c_med<=2 c_p95<=5 h_med<=5 h_p95<=15 miss<=1 false<=0.5 ms<=10 inst<=180")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
