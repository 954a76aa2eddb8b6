"""Install per-camera detectors in the simulator and score them against ground truth.

Usage::

    .venv/bin/python benchmarks/eval_detector.py                      # default, all cameras
    .venv/bin/python benchmarks/eval_detector.py --cameras 7 8        # quick
    .venv/bin/python benchmarks/eval_detector.py --scenario two_rooms
    .venv/bin/python benchmarks/eval_detector.py --cameras 5 --out D           # keep models
    .venv/bin/python benchmarks/eval_detector.py --cameras 5 --out D --reuse --heading-report

Per camera: the whole install (spins, negatives, training, walks, orientation training;
wall time printed), then evaluation on held-out frames from new random trajectories in a
world with another seed (new sensor noise), driven with ground truth (the scorer, not the
system). Frames go through JPEG at the scenario's quality, as over the network. The
detector runs as the operator runs it, with its empty-scene gate (``--empty-scene-levels``).

Columns: centre error median / p95 (px, full resolution, frames where the robot is fully
visible and detected); heading error median / p95 (deg, same frames while the robot moves
at >= 0.05 m/s); missed (% of fully visible frames without a detection); false (% of
frames without the robot with a detection); inference (median ms per frame, position +
orientation, one thread: wall, and CPU time of the thread); install (s of wall time, and
CPU s of this process: the machine may be shared, CPU time is the less noisy figure);
label error (deg, the walk's heading-from-motion labels against truth, median / p95: what
the orientation estimator learns from, to tell label error from model error); heading
error median / p95 after the per-camera heading track (:mod:`relay.detector.track`), fed
every detection in trajectory order at the camera's frame rate (between trajectories the
stamps jump by more than the track's ``max_gap_s``, the same reset as when the robot is
unseen for a while): ``f_`` without the centres (front/back from the turn-rate bound
alone), ``t_`` with them (the motion cue too): what the detector operator publishes.

``--heading-report`` adds, per camera, where the heading errors are: the share over 90 deg
(front/back flips), per-frame and tracked, by box height and by image row of the centre,
and the lengths of runs of consecutive flipped frames. ``--out DIR --reuse`` evaluates the
checkpoints already in DIR instead of installing again (same data: before/after figures of
a change to inference or tracking).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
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
from operators.detector import EMPTY_SCENE_LEVELS
from relay.detector.collect import CollectSettings, jpeg_roundtrip, out_of_view_positions
from relay.detector.labels import wrap_angle
from relay.detector.model import Detector, empty_scene_known, load_checkpoint
from relay.detector.track import HeadingTrack, HeadingTrackSettings
from relay.detector.train import TrainSettings, install_camera, task_threads

FULLY_VISIBLE = 0.99  # visible_fraction for "fully visible"


def eval_frames(world: World, cam: str, n_pos: int, n_neg: int, seed: int):
    """Yield (trajectory, frame, truth, speed m/s) from random truth-driven trajectories
    (numbered from 0), then negatives (truth None, trajectory -1)."""
    rng = np.random.default_rng([seed, 99])
    fps = world.scenario.camera(cam).fps
    pts = world.viewable_positions(cam)
    q = world.scenario.sensor.jpeg_quality
    got = traj = 0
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
            yield traj, jpeg_roundtrip(world.render(cam), q), t, abs(v)
            got += 1
        traj += 1
    world.set_command(0.0, 0.0)
    for x, y in out_of_view_positions(world, cam, n_neg, rng):
        world.place_robot(x, y, float(rng.uniform(-math.pi, math.pi)))
        world.step(1.0 / fps)
        yield -1, jpeg_roundtrip(world.render(cam), q), None, 0.0


TRAJECTORY_GAP_S = 10.0  # stamps jump this much between trajectories (robot unseen)


def evaluate(det: Detector, world: World, cam: str, n_pos: int, n_neg: int, seed: int,
             track: HeadingTrackSettings | None = None) -> dict:
    track = track or HeadingTrackSettings()
    if track.max_gap_s >= TRAJECTORY_GAP_S:
        raise ValueError("the gap between trajectories must exceed the track's max_gap_s")
    tracker = HeadingTrack(track)
    # The same track without the centres: front/back from the turn-rate bound alone.
    flip_tracker = HeadingTrack(dataclasses.replace(track, motion_window_s=0.0))
    period = 1.0 / world.scenario.camera(cam).fps
    stamp = 0.0
    cerr, times, cpu_times = [], [], []
    rows = []  # per moving, fully visible, detected frame: (traj, err, tracked err, h, v)
    full = missed = negs = false = 0
    visible = []  # per fully visible frame: (true box height px, true centre row px, missed, score)
    last_traj = None
    # Every measurement the track was fed, in order, for replays with other track settings
    # (benchmarks/eval_track.py): stamp, heading, opposite mass, centre, and the true
    # heading where the frame is scored (moving, fully visible), else NaN.
    fed: list[tuple[float, ...]] = []
    for traj, frame, t, speed in eval_frames(world, cam, n_pos, n_neg, seed):
        stamp += period if traj == last_traj else TRAJECTORY_GAP_S
        last_traj = traj
        t0, c0 = time.perf_counter(), time.thread_time()
        o = det.detect(frame)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.thread_time() - c0)
        tracked = flip_tracked = action = None
        if o.seen and o.heading is not None:  # what the operator feeds its track
            mass = o.extra.get("opposite_mass")
            step = tracker.update(stamp, o.heading, mass, o.center, o.bbox[3] - o.bbox[1])
            tracked, action = step.heading, step.action
            flip_tracked = flip_tracker.update(stamp, o.heading, mass).heading
            scored = (t is not None and t.visible_fraction >= FULLY_VISIBLE and speed >= 0.05
                      and t.heading_img is not None)
            fed.append((stamp, o.heading, math.nan if mass is None else mass, *o.center,
                        t.heading_img if scored else math.nan, o.bbox[3] - o.bbox[1]))
        if t is None:
            negs += 1
            false += o.seen
            continue
        if t.visible_fraction < FULLY_VISIBLE:
            continue
        full += 1
        visible.append((t.bbox[3] - t.bbox[1] if t.bbox else math.nan, t.center[1],
                        not o.seen, o.score))
        if not o.seen:
            missed += 1
            continue
        cerr.append(math.dist(o.center, t.center))
        if speed >= 0.05 and o.heading is not None:
            err = abs(math.degrees(wrap_angle(o.heading - t.heading_img)))
            terr = abs(math.degrees(wrap_angle(tracked - t.heading_img)))
            ferr = abs(math.degrees(wrap_angle(flip_tracked - t.heading_img)))
            rows.append((traj, err, terr, o.bbox[3] - o.bbox[1], o.center[1], ferr, action))
    c = np.array(cerr or [np.nan])
    h = np.array([r[1] for r in rows] or [np.nan])
    th = np.array([r[2] for r in rows] or [np.nan])
    fh = np.array([r[5] for r in rows] or [np.nan])
    return {"c_med": float(np.median(c)), "c_p95": float(np.percentile(c, 95)),
            "h_med": float(np.median(h)), "h_p95": float(np.percentile(h, 95)),
            "t_med": float(np.median(th)), "t_p95": float(np.percentile(th, 95)),
            "f_med": float(np.median(fh)), "f_p95": float(np.percentile(fh, 95)),
            "missed": 100 * missed / max(full, 1), "false": 100 * false / max(negs, 1),
            "ms": 1000 * float(np.median(times)), "cpu_ms": 1000 * float(np.median(cpu_times)),
            "n_full": full, "n_neg": negs, "heading_rows": rows, "visible_rows": visible,
            "track_feed": np.array(fed, np.float64).reshape(-1, 7)}


def miss_report(cam: str, visible: list[tuple]) -> str:
    """Where the misses are: rates by true box height and image row, and their scores."""
    if not visible:
        return f"camera {cam}: no fully visible frames"
    a = np.array(visible, float)
    miss = a[:, 2] > 0

    def by(col: int, edges: list[float]) -> str:
        out = []
        for lo, hi in itertools.pairwise(edges):
            sel = (a[:, col] >= lo) & (a[:, col] < hi)
            if sel.any():
                out.append(f"[{lo:.0f},{hi:.0f}) n={sel.sum()} miss {100 * miss[sel].mean():.1f}%")
        return "  ".join(out)

    scores = np.sort(a[miss, 3])
    return (f"camera {cam}: {miss.sum()} of {len(a)} fully visible frames missed; scores of "
            f"the missed: {np.round(scores, 3).tolist()[:12]}\n"
            f"  by true box height px: {by(0, [0, 30, 40, 50, 70, 100, 1000])}\n"
            f"  by true centre row px: {by(1, [0, 120, 240, 360, 480])}")


def heading_report(cam: str, rows: list[tuple], frame_h: int) -> str:
    """Where the heading errors are: flips (> 90 deg) by box height and image row, and the
    lengths of runs of consecutive flipped frames of one trajectory."""
    if not rows:
        return f"camera {cam}: no heading rows"
    a = np.array([r[1:6] for r in rows], float)
    actions = np.array([r[6] for r in rows])
    traj = np.array([r[0] for r in rows])
    err, terr, box_h, row, ferr = a.T
    lines = [f"camera {cam}: {len(a)} moving frames; error > 90 deg (flip): per-frame "
             f"{100 * np.mean(err > 90):.1f}%, flip track {100 * np.mean(ferr > 90):.1f}%, "
             f"tracked {100 * np.mean(terr > 90):.1f}%; "
             f"45-90 deg: {100 * np.mean((err > 45) & (err <= 90)):.1f}% / "
             f"{100 * np.mean((terr > 45) & (terr <= 90)):.1f}%; "
             f"share of p95 frames (> {np.percentile(err, 95):.0f} deg) that are flips: "
             f"{100 * np.mean(err[err >= np.percentile(err, 95)] > 90):.0f}%"]

    def table(name: str, values: np.ndarray, edges: list[float]) -> None:
        lines.append(f"  by {name}: " + "  ".join(
            f"[{lo:.0f},{hi:.0f}) n={int(sel.sum())} flip {100 * np.mean(err[sel] > 90):.0f}%"
            f"->{100 * np.mean(terr[sel] > 90):.0f}% med {np.median(err[sel]):.1f}"
            for lo, hi in itertools.pairwise(edges)
            if (sel := (values >= lo) & (values < hi)).any()))

    table("box height px", box_h, [0, 30, 40, 50, 70, 100, 1e9])
    table("centre row px", row, [0, frame_h / 4, frame_h / 2, 3 * frame_h / 4, frame_h + 1])
    lines.append("  tracked by the track's action: " + "  ".join(
        f"{act} n={int(sel.sum())} med {np.median(terr[sel]):.1f} (per-frame "
        f"{np.median(err[sel]):.1f}) flip {100 * np.mean(terr[sel] > 90):.0f}%"
        for act in sorted(set(actions)) if (sel := actions == act).any()))
    runs, n = [], 0
    for k in range(len(err)):
        n = n + 1 if err[k] > 90 else 0
        if n and (k + 1 == len(err) or err[k + 1] <= 90 or traj[k + 1] != traj[k]):
            runs.append(n)
            n = 0
    lines.append(f"  flip runs (consecutive moving frames): {len(runs)} runs, lengths "
                 f"{np.bincount(runs).tolist() if runs else []} (index = length)")
    return "\n".join(lines)


HEADER = (f"{'cam':>4} {'c_med':>6} {'c_p95':>6} {'h_med':>6} {'h_p95':>6} {'miss%':>6} "
          f"{'false%':>6} {'ms':>5} {'cpu_ms':>6} {'inst_s':>6} {'cpu_s':>6} {'lab_med':>7} "
          f"{'lab_p95':>7} {'f_med':>6} {'f_p95':>6} {'t_med':>6} {'t_p95':>6} {'n_vis':>5} "
          f"{'n_neg':>5}")


def _row(cam: str, r: dict[str, float]) -> str:
    return (f"{cam:>4} {r['c_med']:6.2f} {r['c_p95']:6.2f} {r['h_med']:6.1f} {r['h_p95']:6.1f} "
            f"{r['missed']:6.2f} {r['false']:6.2f} {r['ms']:5.1f} {r['cpu_ms']:6.1f} "
            f"{r['install_s']:6.1f} {r['cpu_s']:6.1f} {r['lab_med']:7.2f} {r['lab_p95']:7.2f} "
            f"{r['f_med']:6.1f} {r['f_p95']:6.1f} {r['t_med']:6.1f} {r['t_p95']:6.1f} "
            f"{r['n_full']:5d} {r['n_neg']:5d}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="default", help="shipped name or json5 path")
    ap.add_argument("--cameras", nargs="*", help="camera ids (default: all)")
    ap.add_argument("--out", type=Path, help="dataset/checkpoint dir (default: a temp dir)")
    ap.add_argument("--threads", type=int, default=0,
                    help="cores for the install (0: every core; one or two give the same "
                         "networks, see relay.detector.train.task_threads)")
    # 1600 frames are ~40-60 trajectories: at 400 (~10-15) the p95 heading error is set by
    # one or two trajectories, and two evaluation seeds differed by up to a factor of two.
    ap.add_argument("--n-eval", type=int, default=1600, help="frames with the robot per camera")
    ap.add_argument("--n-neg", type=int, default=200, help="frames without it per camera")
    ap.add_argument("--train-seconds", type=float, default=TrainSettings().max_seconds,
                    help="s of CPU time at most per model")
    ap.add_argument("--walk-frames", type=int, default=CollectSettings().walk_frames)
    ap.add_argument("--paste-frames", type=int, default=TrainSettings().paste_frames,
                    help="copy-paste frames for position training (0: spins only)")
    ap.add_argument("--quiet", action="store_true", help="no training progress lines")
    ap.add_argument("--eval-seed", type=int, default=7,
                    help="seed of the evaluation trajectories (another set of the same kind)")
    ap.add_argument("--reuse", action="store_true",
                    help="evaluate the checkpoints already in --out (no install)")
    ap.add_argument("--heading-report", action="store_true",
                    help="where the heading errors are (flips by box size and image row)")
    ap.add_argument("--empty-scene-levels", type=float, default=EMPTY_SCENE_LEVELS,
                    help="the detector's empty-scene gate, as the operator runs it (grey "
                         "levels; 0: off)")
    ap.add_argument("--dump-track", type=Path, metavar="DIR",
                    help="write what each camera's heading track was fed to DIR/<cam>.npz "
                         "(replay it with other settings: benchmarks/eval_track.py)")
    a = ap.parse_args(argv)
    if a.reuse and not a.out:
        ap.error("--reuse needs --out DIR holding cam_<C>.pt checkpoints")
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
        ckpt = out / f"cam_{cam}.pt"
        t0, c0 = time.perf_counter(), time.process_time()
        if a.reuse:
            if not ckpt.is_file():
                print(f"camera {cam}: --reuse but no {ckpt}", file=sys.stderr)
                return 2
            summ = load_checkpoint(ckpt).data_summary
            wall = cpu = math.nan
        else:
            summ = install_camera(world, cam, out / f"cam_{cam}", ckpt, cs, ts, cb=cb)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        walk_err = summ["walk_center_err_median_px"] or math.nan
        print(f"camera {cam}: install {wall:.1f} s wall (walk center err median "
              f"{walk_err:.2f} px, {summ['heading_labels']} heading labels, "
              f"{summ['walk_missed_fully_visible']} walk frames missed)", flush=True)
        ck = load_checkpoint(ckpt)
        det = Detector(ck.model, ck.camera_id, ck.version,
                       empty_scene_levels=a.empty_scene_levels
                       if empty_scene_known(ck.data_summary) else 0.0)
        torch.set_num_threads(1)
        r = evaluate(det, World(sc, seed=sc.seed + 1000), cam, a.n_eval, a.n_neg,
                     seed=a.eval_seed)
        if a.dump_track:
            a.dump_track.mkdir(parents=True, exist_ok=True)
            np.savez(a.dump_track / f"{cam}.npz", feed=r["track_feed"],
                     fps=world.scenario.camera(cam).fps)
        if a.heading_report:
            print(heading_report(cam, r["heading_rows"], det.cfg.frame_h), flush=True)
            print(miss_report(cam, r["visible_rows"]), flush=True)
        torch.set_num_threads(task_threads(a.threads))
        r.update(install_s=wall, cpu_s=cpu,
                 lab_med=summ.get("walk_label_err_median_deg", math.nan),
                 lab_p95=summ.get("walk_label_err_p95_deg", math.nan))
        rows.append((cam, r))
        print(f"camera {cam}: {_row(cam, r)}", flush=True)
    print(f"\nscenario {sc.name}, data in {out}")
    print(HEADER)
    for cam, r in rows:
        print(_row(cam, r))
    print("targets: c_med<=2 c_p95<=5 h_med<=5 h_p95<=15 (t_med, t_p95 alike) miss<=1 "
          "false<=0.5 ms<=10 inst<=180")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
