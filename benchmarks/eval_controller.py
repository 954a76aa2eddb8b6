"""Closed-loop controller evaluation with perfect detections (issue 5, "Done when").

For each camera of a scenario: store the camera's true mask (``--mask drivable``:
:meth:`World.drivable_mask`, the robot-centre-reachable floor; ``--mask floor``:
:meth:`World.floor_mask`) with :func:`relay.drivable.save_mask` in a temporary directory, run
the :class:`operators.controller.Controller` operator under :class:`relay.fakebus.OperatorHarness`
and drive the simulated robot to ``--targets`` random pixel targets. No Zenoh, no rendered
frames: every frame tick the simulator's ground truth becomes a perfect
:class:`~relay.messages.Detection` (score 1), which is allowed for this evaluation only.

The loop mirrors ``edge/sim_node.py``: a command acts ``--latency`` s of simulated time after
it is published, through :class:`edge.robot.RobotEdgeCore` (ordering, the scenario robot's
limits, 0.5 s watchdog) ticked every 10 ms, driving :meth:`World.set_command`; physics steps
between events; frames come at the camera's fps.

Trials (the same for every field, fixed seed): a start pose from
:meth:`World.viewable_positions` with a random heading, and a goal pixel that is the truth
centre pixel of another viewable position, inside the mask, at least ``--min-dist-px`` from
the start pixel. A traversal succeeds when the controller reports ``succeeded`` and the final
truth centre is within ``--success-px`` of the goal; it ends on ``succeeded``/``failed`` or
after ``--time-limit`` s (simulated).

    .venv/bin/python benchmarks/eval_controller.py --fields geodesic potential
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge.drivers.base import GovernorConfig, SafetyGovernor
from edge.robot import RobotEdgeCore
from edge.sim.scenario import load_scenario
from edge.sim.world import World
from edge.sim_node import CONTROL_PERIOD_NS, WorldBase, resolve_scenario
from operators.controller import Controller, ControllerOperatorSettings
from relay.drivable import save_mask
from relay.fakebus import OperatorHarness
from relay.messages import CmdVel, Detection, Goal, Status

ROBOT = "tb2"


@dataclass
class Trial:
    start: tuple[float, float, float]  # x, y, theta (m, m, rad)
    start_px: tuple[float, float]
    goal_px: tuple[float, float]
    around: bool = False  # the straight image line start -> goal crosses an obstacle


@dataclass
class Result:
    success: bool
    status: str  # succeeded / failed / timeout
    detail: str
    time_s: float
    collisions: int
    final_err_px: float
    path_px: float


def in_mask(mask: np.ndarray, uv: tuple[float, float]) -> bool:
    iu, iv = round(uv[0]), round(uv[1])
    return 0 <= iv < mask.shape[0] and 0 <= iu < mask.shape[1] and mask[iv, iu] > 0


def make_trials(world: World, cam: str, mask: np.ndarray, n: int, seed: int,
                min_dist_px: float, require_start_in_mask: bool) -> tuple[list[Trial], dict]:
    rng = np.random.default_rng(seed)
    pos = world.viewable_positions(cam)
    stats = {"place_errors": 0, "start_off_mask": 0, "goal_off_mask": 0, "too_close": 0}
    trials: list[Trial] = []
    if len(pos) < 2:
        return trials, stats
    attempts = 0
    while len(trials) < n and attempts < 200 * n:
        attempts += 1
        i, j = rng.integers(len(pos), size=2)
        th = float(rng.uniform(-math.pi, math.pi))
        x, y = map(float, pos[i])
        t0 = _visible_centre(world, cam, (x, y, th), stats)
        if t0 is None:
            continue
        if require_start_in_mask and not in_mask(mask, t0.center):
            stats["start_off_mask"] += 1
            continue
        tg = _visible_centre(world, cam, (*map(float, pos[j]), th), stats)
        if tg is None:
            continue
        if not in_mask(mask, tg.center):
            stats["goal_off_mask"] += 1
            continue
        if math.dist(t0.center, tg.center) < min_dist_px:
            stats["too_close"] += 1
            continue
        trials.append(Trial((x, y, th), t0.center, tg.center,
                            line_blocked(mask, t0.center, tg.center)))
    return trials, stats


def line_blocked(mask: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether the straight image segment a -> b leaves the mask (a corner or obstacle
    lies between them, so the robot must go around it)."""
    n = max(2, math.ceil(2 * math.dist(a, b)))
    t = np.linspace(0.0, 1.0, n)[:, None]
    pts = np.rint(np.asarray(a) + t * (np.asarray(b) - np.asarray(a))).astype(int)
    h, w = mask.shape
    inside = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    pts = pts[inside]
    return bool((mask[pts[:, 1], pts[:, 0]] == 0).any())


def _visible_centre(world: World, cam: str, pose: tuple[float, float, float],
                    stats: dict[str, int]):
    """Place the robot at ``pose``; its truth in ``cam`` if it is visible there, else None."""
    try:
        world.place_robot(*pose)
    except ValueError:
        stats["place_errors"] += 1
        return None
    truth = world.truth(cam)
    return truth if truth.visible and truth.center is not None else None


def run_trial(world: World, cam: str, harness: OperatorHarness, trial: Trial, index: int,
              args: argparse.Namespace) -> Result:
    keys = harness.keys
    spec = world.scenario.robot
    world.place_robot(*trial.start)
    world.set_command(0.0, 0.0)
    core = RobotEdgeCore(SafetyGovernor(GovernorConfig(
        max_linear=spec.max_linear, max_angular=spec.max_angular, timeout_s=0.5)),
        WorldBase(world))
    model = world.camera(cam)
    period_ns = round(1e9 / model.fps)
    latency_ns = round(args.latency * 1e9)
    t_start = world.time_ns
    end_ns = t_start + round(args.time_limit * 1e9)
    coll0 = len(world.collisions)
    pending: list[tuple[int, CmdVel]] = []
    status_key = keys.status(ROBOT)
    cmd_key = keys.cmd_vel(ROBOT)
    final: Status | None = None

    def handle(out: list) -> Status | None:
        done = None
        for key, msg in out:
            if key == cmd_key and isinstance(msg, CmdVel):
                pending.append((world.time_ns + latency_ns, msg))
            elif (key == status_key and isinstance(msg, Status)
                  and msg.state in ("succeeded", "failed", "handover", "aborted")):
                done = msg
        return done

    goal = Goal(robot=ROBOT, cam=cam, u=float(trial.goal_px[0]), v=float(trial.goal_px[1]),
                goal_id=f"{cam}-{index}", stamp_ns=world.time_ns)
    final = handle(harness.send(keys.goal(ROBOT), goal))
    next_frame = world.time_ns
    next_control = world.time_ns
    seq = 0
    path = 0.0
    last_c: tuple[float, float] | None = None
    while final is None and world.time_ns < end_ns:
        now = world.time_ns
        if next_frame <= now:
            t = world.truth(cam)
            det = Detection(cam=cam, seq=seq, stamp_ns=now, seen=bool(t.visible),
                            bbox=t.bbox if t.visible else None,
                            center=tuple(map(float, t.center)) if t.visible else None,
                            heading=float(t.heading_img) if t.visible else None,
                            score=1.0 if t.visible else 0.0,
                            width=model.width, height=model.height, detector="truth")
            seq += 1
            next_frame += period_ns
            if t.visible and last_c is not None:
                path += math.dist(last_c, t.center)
            last_c = t.center if t.visible else last_c
            final = handle(harness.send(keys.detection(cam), det))
            if final is not None:
                break
        if now >= next_control or any(ts <= now for ts, _ in pending):
            due = [c for ts, c in pending if ts <= now]
            pending[:] = [(ts, c) for ts, c in pending if ts > now]
            for c in due:
                core.on_command(c, now / 1e9)
            core.tick(now / 1e9)
            while next_control <= now:
                next_control += CONTROL_PERIOD_NS
        nxt = min(next_frame, next_control, *(ts for ts, _ in pending), end_ns)
        nxt = max(nxt, now + 1)
        world.step((nxt - now) / 1e9)
        world.time_ns = nxt
    # Let the final zero command act and the robot settle before scoring the position.
    settle_end = world.time_ns + latency_ns + 2 * CONTROL_PERIOD_NS
    while world.time_ns < settle_end:
        now = world.time_ns
        due = [c for ts, c in pending if ts <= now]
        pending[:] = [(ts, c) for ts, c in pending if ts > now]
        for c in due:
            core.on_command(c, now / 1e9)
        core.tick(now / 1e9)
        world.step(CONTROL_PERIOD_NS / 1e9)
        world.time_ns = now + CONTROL_PERIOD_NS
    world.set_command(0.0, 0.0)
    elapsed = (world.time_ns - t_start) / 1e9
    t = world.truth(cam)
    err = math.dist(t.center, trial.goal_px) if t.center is not None else math.inf
    if final is None:
        # Leave the controller idle: a fresh goal replaces the target anyway.
        state, detail = "timeout", f"no result after {args.time_limit:g} s"
    else:
        state, detail = final.state, final.detail
        if final.stamp_ns:
            elapsed = (final.stamp_ns - t_start) / 1e9
    ok = state == "succeeded" and err <= args.success_px
    if state == "succeeded" and not ok:
        detail = f"reported reached but final error {err:.1f} px"
    return Result(ok, state, detail, elapsed, len(world.collisions) - coll0, err, path)


def build_harness(cam: str, fld: str, mask_dir: str, args: argparse.Namespace,
                  world: World) -> OperatorHarness:
    extra = {}
    for name in ("kp", "kd", "linear_speed", "max_angular_speed", "goal_radius_px",
                 "slowdown_radius_px", "image_yaw_sign", "mask_margin_px"):
        value = getattr(args, name)
        if value is not None:
            extra[name] = value
    if args.no_guard:
        extra["guard"] = False
    settings = ControllerOperatorSettings(robot=ROBOT, cam=(cam,), mask_dir=mask_dir,
                                          field=fld, lost_timeout_s=args.lost_timeout,
                                          wall_timeout_s=1e6, **extra)
    op = Controller(settings, clock=lambda: world.time_ns / 1e9)
    return OperatorHarness(op)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="default", help="shipped name or json5 path")
    ap.add_argument("--cameras", nargs="*", default=None, help="camera ids (default: all)")
    ap.add_argument("--fields", nargs="+", default=["geodesic", "potential"],
                    choices=("geodesic", "potential"))
    ap.add_argument("--mask", choices=("drivable", "floor"), default="drivable")
    ap.add_argument("--targets", type=int, default=20, help="traversals per camera")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-limit", type=float, default=90.0, help="per traversal (s, sim)")
    ap.add_argument("--latency", type=float, default=0.05, help="command latency (s, sim)")
    ap.add_argument("--success-px", type=float, default=5.0)
    ap.add_argument("--min-dist-px", type=float, default=60.0)
    ap.add_argument("--lost-timeout", type=float, default=1.0)
    ap.add_argument("--require-start-in-mask", action="store_true",
                    help="only starts whose truth centre pixel lies in the mask")
    ap.add_argument("--kp", type=float, default=None)
    ap.add_argument("--kd", type=float, default=None)
    ap.add_argument("--linear-speed", type=float, default=None)
    ap.add_argument("--max-angular-speed", type=float, default=None)
    ap.add_argument("--goal-radius-px", type=float, default=None)
    ap.add_argument("--slowdown-radius-px", type=float, default=None)
    ap.add_argument("--image-yaw-sign", type=int, default=None, choices=(-1, 1))
    ap.add_argument("--mask-margin-px", type=float, default=None,
                    help="controller's mask margin (px), e.g. with --mask floor")
    ap.add_argument("--no-guard", action="store_true", help="the paper's constant-speed law")
    ap.add_argument("--verbose", action="store_true", help="one line per traversal")
    args = ap.parse_args(argv)

    sc = load_scenario(resolve_scenario(args.scenario))
    world = World(sc)
    cams = args.cameras or world.camera_ids
    unknown = sorted(set(cams) - set(world.camera_ids))
    if unknown:
        ap.error(f"unknown camera(s) {unknown}; scenario has {world.camera_ids}")
    print(f"scenario {sc.name!r}: cameras {' '.join(cams)}, fields {' '.join(args.fields)}, "
          f"mask {args.mask}, {args.targets} targets/camera, seed {args.seed}, "
          f"latency {args.latency:g} s, limit {args.time_limit:g} s, success <= "
          f"{args.success_px:g} px", flush=True)
    rows: dict[tuple[str, str], list[Result]] = {}
    trial_sets: dict[str, list[Trial]] = {}
    walls: dict[tuple[str, str], float] = {}
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="eval_controller_") as mask_dir:
        for cam in cams:
            ci = world.camera_ids.index(cam)
            world = World(sc)  # fresh per camera: results do not depend on --cameras
            mask = world.drivable_mask(cam) if args.mask == "drivable" else world.floor_mask(cam)
            save_mask(Path(mask_dir) / f"{cam}.png", mask,
                      {"cam": cam, "prompt": [0, 0], "backend": f"truth-{args.mask}"})
            trials, tstats = make_trials(world, cam, mask, args.targets, args.seed * 1000 + ci,
                                         args.min_dist_px, args.require_start_in_mask)
            off = sum(not in_mask(mask, t.start_px) for t in trials)
            trial_sets[cam] = trials
            print(f"camera {cam}: {len(trials)} trials ({off} start centre px off the mask; "
                  f"rejected {tstats})", flush=True)
            for fld in args.fields:
                w0 = time.perf_counter()
                world = World(sc)  # fresh per field: same physics noise for every field
                harness = build_harness(cam, fld, mask_dir, args, world)
                res = []
                for i, trial in enumerate(trials):
                    r = run_trial(world, cam, harness, trial, i, args)
                    res.append(r)
                    if args.verbose or not r.success:
                        print(f"  {cam} {fld:9s} #{i:2d} start ({trial.start_px[0]:6.1f},"
                              f"{trial.start_px[1]:6.1f}) goal ({trial.goal_px[0]:6.1f},"
                              f"{trial.goal_px[1]:6.1f}) {r.status:9s} t={r.time_s:5.1f}s "
                              f"err={r.final_err_px:6.1f}px coll={r.collisions} "
                              f"path={r.path_px:6.0f}px {r.detail}", flush=True)
                errors = harness.ctx.stats.total("handler_errors")
                if errors:  # the harness logs and swallows handler exceptions: say so
                    print(f"  {cam} {fld}: {errors} controller handler error(s)", flush=True)
                rows[(cam, fld)] = res
                walls[(cam, fld)] = time.perf_counter() - w0
                ok = sum(r.success for r in res)
                print(f"  {cam} {fld}: {ok}/{len(res)} succeeded, "
                      f"{sum(r.collisions for r in res)} collisions, "
                      f"{walls[(cam, fld)]:.1f} s wall", flush=True)

    def line(name: str, fld: str, res: list[Result], wall: float) -> str:
        ok = [r for r in res if r.success]
        coll = sum(r.collisions for r in res)
        hit = sum(r.collisions > 0 for r in res)
        mean_t = sum(r.time_s for r in ok) / len(ok) if ok else float("nan")
        errs = [r.final_err_px for r in ok]
        mean_e = sum(errs) / len(errs) if errs else float("nan")
        rate = len(ok) / len(res) if res else float("nan")
        around = [r for r, t in zip(res, trial_sets[name], strict=True) if t.around]
        around_ok = f"{sum(r.success for r in around)}/{len(around)}"
        return (f"{name:>6} {fld:>9} {len(ok):>3}/{len(res):<3} {100 * rate:6.1f}% "
                f"{coll:>6} {hit:>9} {mean_t:>9.1f} {mean_e:>8.2f} {around_ok:>7} "
                f"{wall:>7.1f}")

    print()
    print(f"{'camera':>6} {'field':>9} {'ok/n':>7} {'rate':>7} {'contacts':>6} "
          f"{'runs hit':>9} {'mean t s':>9} {'err px':>8} {'around':>7} {'wall s':>7}")
    for cam in cams:
        for fld in args.fields:
            print(line(cam, fld, rows[(cam, fld)], walls[(cam, fld)]))
    trial_sets["total"] = [t for cam in cams for t in trial_sets[cam]]
    for fld in args.fields:
        allres = [r for cam in cams for r in rows[(cam, fld)]]
        print(line("total", fld, allres, sum(walls[(c, fld)] for c in cams)))
    print("around: traversals whose straight image line from start to goal leaves the mask "
          "(the robot must go around a corner or obstacle), succeeded/total")
    print(f"wall time {time.perf_counter() - wall0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
