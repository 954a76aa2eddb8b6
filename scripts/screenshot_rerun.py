"""Screenshots of a Rerun recording for the docs: record a scene, then shoot it.

1. ``scene OUT.rrd``: a traversal of the simulated building, recorded by the real viz
   operator (``operators/viz.py`` with :class:`relay.viz.Recorder`): the real controller
   operator drives the simulated robot along a plan over several cameras. For the docs
   only, and like ``benchmarks/eval_controller.py``, it stands in for parts of the system
   that are being built elsewhere: detections and co-detections come from the simulator's
   ground truth, masks are the true drivable masks, and the camera graph is built from the
   cameras' true overlaps (handover points where both see the robot). Everything runs in
   one process without Zenoh, so the scene is the same on every run (fixed seed).

       .venv/bin/python scripts/screenshot_rerun.py scene /tmp/scene.rrd \\
           --seconds 26 --frame-hz 2 --frames-last-s 2 [--focus 8]

   ``--focus 8`` lays the recording out with camera 8 large, for a close-up.

2. ``shoot IN.rrd OUT.png``: serves the recording with the Rerun web viewer (``rerun
   --serve-web``, the viewer shipped in the rerun-sdk wheel) and takes a screenshot in
   headless Chromium (WebGL on SwiftShader). Needs a system ``chromium`` and the
   ``playwright`` Python package in *any* environment (its own browser download is not
   used); it imports nothing from this repository::

       python3 -m venv /tmp/pw && /tmp/pw/bin/pip install playwright pillow
       /tmp/pw/bin/python scripts/screenshot_rerun.py shoot /tmp/scene.rrd \\
           docs/images/viz-overview.png --rerun .venv/bin/rerun
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


# -------------------------------------------------------------------------------- scene


def record_scene(args: argparse.Namespace) -> int:
    sys.path.insert(0, str(REPO))
    import numpy as np

    from edge.drivers.base import GovernorConfig, SafetyGovernor
    from edge.robot import RobotEdgeCore
    from edge.sim.render import encode_jpeg
    from edge.sim.scenario import load_scenario
    from edge.sim.world import World
    from edge.sim_node import CONTROL_PERIOD_NS, WorldBase, resolve_scenario
    from operators.controller import Controller, ControllerOperatorSettings
    from operators.viz import Viz, VizSettings
    from relay import viz
    from relay.drivable import save_mask
    from relay.fakebus import OperatorHarness
    from relay.keys import Keys
    from relay.messages import (
        CameraGraph,
        CmdVel,
        CoDetection,
        Detection,
        Frame,
        GraphUpdate,
        HandoverEdge,
        Plan,
        PlanStep,
        Status,
    )

    keys = Keys()
    robot = "tb2"
    world = World.from_scenario(load_scenario(resolve_scenario(args.scenario)), args.seed)
    path = args.path
    unknown = sorted(set(path) - set(world.camera_ids))
    if unknown or len(path) < 2:
        print(f"--path needs two or more of the cameras {world.camera_ids}", file=sys.stderr)
        return 2
    print(f"scene: {args.scenario}, plan through cameras {' -> '.join(path)}", flush=True)

    def cells(cam: str) -> set[tuple[int, int]]:
        return {tuple(p) for p in np.round(world.viewable_positions(cam) / 0.05).astype(int)}

    seen_cells = {c: cells(c) for c in world.camera_ids}

    def truth_centre(cam: str, x: float, y: float) -> tuple[float, float] | None:
        world.place_robot(x, y, 0.0)
        t = world.truth(cam)
        return tuple(map(float, t.center)) if t.visible and t.center is not None else None

    def handover_point(a: str, b: str) -> tuple[float, float] | None:
        """A floor point both cameras see, at the middle of their common area."""
        common = np.array(sorted(seen_cells[a] & seen_cells[b]), float) * 0.05
        if len(common) == 0:
            return None
        centre = common.mean(0)
        x, y = common[np.argmin(np.hypot(*(common - centre).T))]
        return float(x), float(y)

    edges = []
    points: dict[tuple[str, str], tuple[float, float]] = {}
    cams = world.camera_ids
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            area = len(seen_cells[a] & seen_cells[b]) * 0.05 * 0.05
            xy = handover_point(a, b) if area >= 0.5 else None
            if xy is None:
                continue
            pa, pb = truth_centre(a, *xy), truth_centre(b, *xy)
            if pa is None or pb is None:
                continue
            points[(a, b)] = points[(b, a)] = xy
            support = round(area * 20)  # a stand-in for the co-detection count
            edges += [HandoverEdge(a, b, pa, pb, support), HandoverEdge(b, a, pb, pa, support)]
    missing = [(a, b) for a, b in itertools.pairwise(path) if (a, b) not in points]
    if missing:
        print(f"cameras {missing} do not overlap enough for a handover", file=sys.stderr)
        return 2
    graph = CameraGraph(nodes=tuple(cams), edges=tuple(edges), revision=1)

    # Start well inside the first camera, the goal well inside the last one.
    rng = np.random.default_rng(args.seed)

    def far_point(cam: str, ref: tuple[float, float]) -> tuple[float, float]:
        own = np.array(sorted(seen_cells[cam]), float) * 0.05
        dist = np.hypot(*(own - np.array(ref)).T)
        pick = own[dist >= np.quantile(dist, 0.6)]
        x, y = pick[rng.integers(len(pick))]
        return float(x), float(y)

    start = far_point(path[0], points[(path[0], path[1])])
    goal_xy = far_point(path[-1], points[(path[-2], path[-1])])
    goal_px = truth_centre(path[-1], *goal_xy)
    steps = []
    for here, there in itertools.pairwise(path):
        u, v = truth_centre(here, *points[(here, there)])
        steps.append(PlanStep(here, u, v, there))
    steps.append(PlanStep(path[-1], goal_px[0], goal_px[1], None))
    world.place_robot(start[0], start[1], float(rng.uniform(-math.pi, math.pi)))

    mask_dir = Path(tempfile.mkdtemp(prefix="relay-scene-masks-"))
    for cam in cams:
        save_mask(mask_dir / f"{cam}.png", world.drivable_mask(cam),
                  {"cam": cam, "prompt": [0, 0], "backend": "simulator truth (docs scene)"})

    sim_clock = lambda: world.time_ns / 1e9  # noqa: E731 - both operators run on sim time
    controller = OperatorHarness(Controller(ControllerOperatorSettings(
        robot=robot, cam=tuple(path), mask_dir=str(mask_dir), wall_timeout_s=1e6),
        clock=sim_clock))
    recorder = viz.Recorder(viz.SinkSpec(save=args.out), cameras=cams)
    viewer = OperatorHarness(Viz(VizSettings(save=args.out, mask_dir=str(mask_dir),
                                             image_hz=0.0), recorder, wall_clock=sim_clock))

    spec = world.scenario.robot
    core = RobotEdgeCore(SafetyGovernor(GovernorConfig(
        max_linear=spec.max_linear, max_angular=spec.max_angular, timeout_s=0.5)),
        WorldBase(world))
    pending: list[tuple[int, CmdVel]] = []
    latency_ns = round(0.05e9)
    period = {c: round(1e9 / world.camera(c).fps) for c in cams}
    frame_period = round(1e9 / args.frame_hz)
    next_det = dict.fromkeys(cams, world.time_ns)
    next_frame = dict.fromkeys(cams, world.time_ns)
    seq = dict.fromkeys(cams, 0)
    next_control = world.time_ns
    end_ns = world.time_ns + round(args.seconds * 1e9)
    frames_from_ns = end_ns - round(args.frames_last_s * 1e9)
    final: Status | None = None

    def deliver(out: list) -> None:
        nonlocal final
        for key, msg in out:
            viewer.send(key, msg)
            if isinstance(msg, CmdVel):
                pending.append((world.time_ns + latency_ns, msg))
            elif isinstance(msg, Status) and msg.state in ("succeeded", "failed", "aborted"):
                final = msg

    viewer.send(keys.graph_update(), GraphUpdate(graph, "built from the scene's overlaps"))
    plan = Plan(robot, "docs-1", world.time_ns, tuple(steps), cost=len(steps) - 1)
    viewer.send(keys.plan(robot), plan)
    deliver(controller.send(keys.plan(robot), plan))
    started = time.monotonic()
    while final is None and world.time_ns < end_ns:
        now = world.time_ns
        tick = [c for c in cams if next_det[c] <= now]
        visible = {}
        for cam in tick:
            if next_frame[cam] <= now and now >= frames_from_ns:
                frame = Frame(cam, seq[cam], now, world.camera(cam).width,
                              world.camera(cam).height, encode_jpeg(world.render(cam), 80))
                viewer.send(keys.frame(cam), frame)
                next_frame[cam] += frame_period
            t = world.truth(cam)
            seen = bool(t.visible) and t.center is not None
            det = Detection(cam, seq[cam], now, seen, bbox=t.bbox if seen else None,
                            center=tuple(map(float, t.center)) if seen else None,
                            heading=float(t.heading_img) if seen and t.heading_img is not None
                            else None, score=1.0 if seen else 0.0,
                            width=world.camera(cam).width, height=world.camera(cam).height,
                            detector="truth")
            if seen:
                visible[cam] = (det.center, seq[cam])
            seq[cam] += 1
            next_det[cam] += period[cam]
            viewer.send(keys.detection(cam), det)
            deliver(controller.send(keys.detection(cam), det))
        names = sorted(visible)
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                viewer.send(keys.codetect(a, b), CoDetection(
                    now, a, b, visible[a][1], visible[b][1], visible[a][0], visible[b][0]))
        if now >= next_control or any(ts <= now for ts, _ in pending):
            for cmd in [c for ts, c in pending if ts <= now]:
                core.on_command(cmd, now / 1e9)
            pending[:] = [(ts, c) for ts, c in pending if ts > now]
            core.tick(now / 1e9)
            while next_control <= now:
                next_control += CONTROL_PERIOD_NS
        nxt = max(min(*next_det.values(), next_control, *(ts for ts, _ in pending), end_ns),
                  now + 1)
        world.step((nxt - now) / 1e9)
        world.time_ns = nxt
    if args.focus:  # replaces the operator's layout, for a close-up screenshot
        recorder.rec.send_blueprint(focus_blueprint(args.focus), make_active=True,
                                    make_default=True)
    viewer.operator.on_stop()
    outcome = final.state if final else f"still driving after {args.seconds:g} s"
    print(f"scene: {outcome} at {world.time_ns / 1e9:.1f} s simulated "
          f"({time.monotonic() - started:.0f} s wall); wrote {args.out}")
    return 0


def focus_blueprint(cam: str):
    """A layout with one camera large, the graph, the commands and the log."""
    import rerun.blueprint as rrb

    from relay import viz

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin=viz.cam_path(cam), name=f"camera {cam}"),
            rrb.Vertical(rrb.GraphView(origin=viz.GRAPH_PATH, name="camera graph"),
                         rrb.TimeSeriesView(origin="robots", name="commands"),
                         rrb.TextLogView(origin=viz.LOG_PATH, name="status and errors")),
            column_shares=[2.2, 1]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"))


# -------------------------------------------------------------------------------- shoot


def shoot(args: argparse.Namespace) -> int:
    from playwright.sync_api import sync_playwright

    rrd = Path(args.rrd).resolve()
    if not rrd.is_file():
        print(f"no recording {rrd}", file=sys.stderr)
        return 2
    grpc = f"rerun+http://127.0.0.1:{args.grpc_port}/proxy"
    url = f"http://127.0.0.1:{args.web_port}/?url={urllib.parse.quote(grpc, safe='')}"
    # Its own process group: `rerun` is a launcher that starts the viewer binary as a child.
    server = subprocess.Popen([args.rerun, "--serve-web", "--web-viewer-port",
                               str(args.web_port), "--port", str(args.grpc_port), str(rrd)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        time.sleep(0.5)
        if server.poll() is not None:
            print(f"rerun --serve-web exited at once (ports {args.web_port}/{args.grpc_port} "
                  "taken?)", file=sys.stderr)
            return 1
        while True:  # the HTTP server answers once it is up (a poll: nothing to wait on)
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{args.web_port}/", timeout=1)
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    print("the Rerun web viewer did not start", file=sys.stderr)
                    return 1
                time.sleep(0.3)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=args.chromium, headless=True,
                args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                      "--ignore-gpu-blocklist"])
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(url)
            # The wasm viewer loads, then streams the recording; it has no "done" event.
            time.sleep(args.wait_s)
            raw = Path(args.png).with_suffix(".raw.png")
            page.screenshot(path=str(raw))
            browser.close()
        _compress(raw, Path(args.png))
        print(f"wrote {args.png} ({Path(args.png).stat().st_size // 1024} KB) from {url}")
        return 0
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)


def _compress(raw: Path, out: Path) -> None:
    """A 256-colour PNG: screenshots of the viewer stay well under 500 KB."""
    try:
        from PIL import Image
    except ImportError:
        raw.replace(out)
        return
    with Image.open(raw) as img:
        img.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT).save(
            out, optimize=True)
    raw.unlink()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    sc = sub.add_parser("scene", help="record a simulated traversal with the viz operator")
    sc.add_argument("out", help=".rrd file to write")
    sc.add_argument("--scenario", default="default")
    sc.add_argument("--path", nargs="+", default=["7", "8", "5"],
                    help="cameras of the plan, in order (neighbours must overlap)")
    sc.add_argument("--seed", type=int, default=3)
    sc.add_argument("--seconds", type=float, default=60.0, help="simulated time limit (s)")
    sc.add_argument("--frame-hz", type=float, default=5.0,
                    help="rendered frames per camera per simulated second (detections come "
                         "at each camera's frame rate)")
    sc.add_argument("--focus", metavar="CAM",
                    help="lay the recording out with this one camera large (a close-up)")
    sc.add_argument("--frames-last-s", type=float, default=1e9,
                    help="render frames only in the last this many seconds before "
                         "--seconds (a small recording that the web viewer loads quickly; "
                         "detections and everything else are logged throughout)")
    sh = sub.add_parser("shoot", help="screenshot a recording in the Rerun web viewer")
    sh.add_argument("rrd")
    sh.add_argument("png")
    sh.add_argument("--rerun", default=str(REPO / ".venv/bin/rerun"),
                    help="the rerun executable (from the rerun-sdk wheel)")
    sh.add_argument("--chromium", default="/usr/bin/chromium")
    sh.add_argument("--width", type=int, default=1600)
    sh.add_argument("--height", type=int, default=1000)
    sh.add_argument("--wait-s", type=float, default=25.0,
                    help="time for the viewer to load and draw the recording (s)")
    sh.add_argument("--web-port", type=int, default=9190)
    sh.add_argument("--grpc-port", type=int, default=9977)
    args = ap.parse_args(argv)
    return record_scene(args) if args.command == "scene" else shoot(args)


if __name__ == "__main__":
    sys.exit(main())
