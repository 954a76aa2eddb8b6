"""The fast clock end to end: 60 s of simulated time, six cameras, through a router.

Two figures from one run:

* baseline: the simulator's own work in this process (physics, rendering, JPEG, message
  encoding) with nothing on the network, driven tick by tick;
* through the network: `relay run sim SCENARIO --clock fast` as its own process, publishing
  through a `relay router`, first with nothing subscribed, then to a `blob-detector`
  process that decodes every frame and answers with a detection, so every tick waits
  (lockstep) for that pipeline stage.

    .venv/bin/python benchmarks/bench_sim_fast.py [--scenario default] [--seconds 60]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time

from edge.sim.scenario import load_scenario
from edge.sim.world import World
from edge.sim_node import SimNode, SimSettings
from relay.bus import free_loopback_endpoint
from relay.fakebus import OperatorHarness


def baseline(scenario: str, seconds: float) -> tuple[float, int, int]:
    world = World.from_scenario(load_scenario(scenario))
    for cam in world.camera_ids:
        world.static_view(cam)
    sim = SimNode(SimSettings(scenario=scenario, clock="fast", duration_s=seconds), world=world)
    harness = OperatorHarness(sim)
    frames = size = 0
    start = time.perf_counter()
    while harness.stop_code is None:
        for key, msg in harness.tick("pump_fast"):
            if key.endswith("/frame"):
                frames += 1
                size += len(msg.jpeg)
    return time.perf_counter() - start, frames, size // max(frames, 1)


def end_to_end(scenario: str, seconds: float, detector_on: bool) -> tuple[float, float, str]:
    endpoint = free_loopback_endpoint()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    relay = [sys.executable, "-m", "relay"]
    router = subprocess.Popen([*relay, "router", "--listen", endpoint, "--log-level",
                               "warning"], stdout=subprocess.PIPE, text=True, env=env)
    detector = None
    try:
        assert router.stdout is not None and "listening" in router.stdout.readline()
        if detector_on:
            detector = subprocess.Popen([*relay, "run", "blob-detector", "--connect",
                                         endpoint, "--log-level", "warning"], env=env)
        start = time.perf_counter()
        sim = subprocess.run([*relay, "run", "sim", scenario, "--clock", "fast",
                              "--duration-s", str(seconds), "--connect", endpoint],
                             capture_output=True, text=True, env=env, timeout=600)
        total = time.perf_counter() - start
        if sim.returncode != 0:
            raise SystemExit(f"sim failed ({sim.returncode}):\n{sim.stderr[-2000:]}")
        found = re.search(r"simulated ([\d.]+) s in ([\d.]+) s wall: (\d+) ticks, (\d+) lock",
                          sim.stderr)
        if not found:
            raise SystemExit(f"no summary line from the simulator:\n{sim.stderr[-2000:]}")
        return total, float(found.group(2)), found.group(0)
    finally:
        for proc in (detector, router):
            if proc and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                proc.wait(10)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="default")
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated time (s)")
    args = parser.parse_args()
    sc = load_scenario(args.scenario)
    sizes = {f"{c.width}x{c.height_px}" for c in sc.cameras}
    print(f"scenario {args.scenario}: {len(sc.cameras)} cameras, frames {', '.join(sizes)}, "
          f"{args.seconds:g} s simulated")
    base_s, frames, jpeg = baseline(args.scenario, args.seconds)
    print(f"baseline (in process, no network): {base_s:.2f} s wall for {frames} frames "
          f"({base_s / frames * 1e3:.2f} ms/frame, mean JPEG {jpeg / 1e3:.1f} kB)")
    for label, detector_on in (("sim process -> router, no subscriber", False),
                               ("sim process -> router -> blob-detector, lockstep", True)):
        total_s, loop_s, line = end_to_end(args.scenario, args.seconds, detector_on)
        print(f"{label}: {loop_s:.2f} s wall in the sim loop, {total_s:.2f} s including "
              f"process start and world build")
        print(f"  sim says: {line}")
        print(f"  ratios: loop / baseline = {loop_s / base_s:.2f}x; simulated / wall = "
              f"{args.seconds / loop_s:.2f}x (loop), {args.seconds / total_s:.2f}x (total)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
