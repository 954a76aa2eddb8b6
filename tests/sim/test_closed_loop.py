"""Closed loop in the simulator: the controller operator drives the robot to a pixel target.

The in-process World stands in for camera and robot; the simulator's truth becomes perfect
detections (allowed here, as in benchmarks/eval_controller.py: the operator itself only
sees Detection messages). Camera 5 of the default scenario sees the L-shaped corridor
corner: the start is in one arm and the target in the other, so the straight image line
between them crosses the wall and the field must lead around the corner.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from edge.sim.world import World
from operators.controller import Controller, ControllerOperatorSettings
from relay.drivable import save_mask
from relay.fakebus import OperatorHarness
from relay.messages import CmdVel, Detection, Goal, Status

CAM = "5"
LATENCY_NS = 50_000_000  # a command acts this long after it is published (s, simulated)


def nearest_viewable(world: World, x: float, y: float) -> tuple[float, float]:
    pos = world.viewable_positions(CAM)
    return tuple(map(float, pos[np.argmin(np.hypot(pos[:, 0] - x, pos[:, 1] - y))]))


def segment_blocked(mask: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> bool:
    t = np.linspace(0.0, 1.0, 200)[:, None]
    pts = np.rint(np.array(a) + t * (np.array(b) - np.array(a))).astype(int)
    return bool((mask[pts[:, 1], pts[:, 0]] == 0).any())


@pytest.mark.parametrize("field", ["geodesic"])
def test_controller_drives_around_the_corner_to_the_target(default_scenario, tmp_path,
                                                           field: str) -> None:
    world = World.from_scenario(default_scenario)  # its own: the robot is moved
    mask = world.drivable_mask(CAM)
    save_mask(tmp_path / f"{CAM}.png", mask, {"cam": CAM, "prompt": [320, 400],
                                               "backend": "truth"})
    # Start in the horizontal arm facing east, target in the vertical arm.
    sx, sy = nearest_viewable(world, 6.6, 0.9)
    world.place_robot(sx, sy, 0.0)
    start_px = world.truth(CAM).center
    gx, gy = nearest_viewable(world, 8.6, 3.2)
    world.place_robot(gx, gy, 0.0)
    goal_px = world.truth(CAM).center
    world.place_robot(sx, sy, 0.0)
    assert segment_blocked(mask, start_px, goal_px), "the test needs a target around the corner"

    op = Controller(ControllerOperatorSettings(robot="tb2", cam=(CAM,), mask_dir=str(tmp_path),
                                               field=field, wall_timeout_s=1e6),
                    clock=lambda: world.time_ns / 1e9)
    h = OperatorHarness(op)
    keys = h.keys
    out = h.send(keys.goal("tb2"), Goal(robot="tb2", cam=CAM, u=goal_px[0], v=goal_px[1],
                                        goal_id="g", stamp_ns=world.time_ns))
    assert [m.state for _k, m in out if isinstance(m, Status)] == ["driving"]

    period_ns = round(1e9 / world.camera(CAM).fps)
    pending: list[tuple[int, CmdVel]] = []
    final: Status | None = None
    seq = 0
    coll0 = len(world.collisions)
    end_ns = world.time_ns + 60_000_000_000
    while final is None and world.time_ns < end_ns:
        t = world.truth(CAM)
        det = Detection(cam=CAM, seq=seq, stamp_ns=world.time_ns, seen=bool(t.visible),
                        center=tuple(map(float, t.center)) if t.visible else None,
                        heading=float(t.heading_img) if t.visible else None,
                        score=1.0 if t.visible else 0.0, bbox=t.bbox if t.visible else None,
                        width=640, height=480, detector="truth")
        seq += 1
        for key, msg in h.send(keys.detection(CAM), det):
            if isinstance(msg, CmdVel):
                pending.append((world.time_ns + LATENCY_NS, msg))
            elif key == keys.status("tb2") and msg.state in ("succeeded", "failed"):
                final = msg
        frame_end = world.time_ns + period_ns
        while world.time_ns < frame_end:  # commands take effect after the latency
            due = [c for ts, c in pending if ts <= world.time_ns]
            pending[:] = [(ts, c) for ts, c in pending if ts > world.time_ns]
            for c in due:
                world.set_command(c.v, c.w)
            world.step(0.01)
    # Let the last zero command act before scoring the position.
    for _ in range(10):
        for _ts, c in pending:
            world.set_command(c.v, c.w)
        pending.clear()
        world.step(0.01)

    assert final is not None and final.state == "succeeded", final
    assert math.dist(world.truth(CAM).center, goal_px) <= 5.0
    assert len(world.collisions) == coll0
