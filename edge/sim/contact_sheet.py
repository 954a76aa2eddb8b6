"""Contact sheet of a scenario: every camera view plus a top-down plan, as one PNG.

Usage: ``python -m edge.sim.contact_sheet SCENARIO OUT.png [--pose X Y THETA_DEG]``

Without ``--pose`` the robot is placed at the reachable floor point fully seen by the most
cameras. Each tile is labelled with its camera id and whether it sees the robot; the plan
shows rooms, walls, furniture, each camera's visible floor (tinted) and the robot.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter

import cv2
import numpy as np

from edge.sim.render import FLOOR
from edge.sim.scenario import load_scenario
from edge.sim.world import World

_PALETTE = [(66, 135, 245), (245, 130, 48), (60, 180, 75), (230, 25, 75), (145, 30, 180),
            (70, 240, 240), (240, 50, 230), (210, 245, 60)]  # BGR-agnostic distinct colours


def best_pose(world: World) -> tuple[float, float, float]:
    """Reachable point fully visible in the most cameras (heading: toward +x)."""
    counts: Counter[tuple[float, float]] = Counter()
    for cam in world.camera_ids:
        for x, y in world.viewable_positions(cam, step=0.25):
            counts[(round(x, 3), round(y, 3))] += 1
    if not counts:
        p = world.scenario.start_pose
        return p.x, p.y, p.theta
    (x, y), _ = counts.most_common(1)[0]
    return x, y, math.radians(30)


def plan_view(world: World, size: tuple[int, int]) -> np.ndarray:
    """Top-down map (BGR) fitted into size = (w, h)."""
    w, h = size
    fm = world.floor_map
    sc = world.scenario
    img = np.full((h, w, 3), 30, np.uint8)
    ext_x, ext_y = fm.nx * fm.res, fm.ny * fm.res
    scale = min(w / ext_x, h / ext_y)

    def px(x: float, y: float) -> tuple[int, int]:
        return int((x - fm.x0) * scale), int(h - 1 - (y - fm.y0) * scale)

    for r in sc.rooms:
        pts = np.array([px(*p) for p in r.polygon], np.int32)
        cv2.fillPoly(img, [pts], tuple(int(c) for c in r.floor.color[::-1]))
    for i, cam in enumerate(world.camera_ids):
        view = world.static_view(cam)
        fl = view.points[view.surface == FLOOR][::7]
        col = _PALETTE[i % len(_PALETTE)]
        for x, y in fl[:, :2]:
            u, v = px(x, y)
            if 0 <= u < w and 0 <= v < h:
                img[v, u] = (0.5 * img[v, u] + 0.5 * np.array(col)).astype(np.uint8)
    for ob in world.obstacles:
        c, s = math.cos(ob.yaw), math.sin(ob.yaw)
        pts = np.array([px(ob.cx + c * a - s * b, ob.cy + s * a + c * b)
                        for a, b in ((-ob.hx, -ob.hy), (ob.hx, -ob.hy), (ob.hx, ob.hy),
                                     (-ob.hx, ob.hy))], np.int32)
        color = (235, 235, 235) if ob.kind == "wall" else tuple(int(v) for v in ob.color[::-1])
        cv2.fillPoly(img, [pts], color)
        cv2.polylines(img, [pts], True, (0, 0, 0), 1)
    for i, cam_id in enumerate(world.camera_ids):
        cam = world.camera(cam_id)
        cu, cv_ = px(*cam.spec.position)
        col = _PALETTE[i % len(_PALETTE)]
        tip = px(cam.spec.position[0] + 0.8 * math.cos(cam.spec.yaw),
                 cam.spec.position[1] + 0.8 * math.sin(cam.spec.yaw))
        cv2.arrowedLine(img, (cu, cv_), tip, col, 2, tipLength=0.3)
        cv2.circle(img, (cu, cv_), 5, col, -1)
        cv2.putText(img, cam_id, (cu + 6, cv_ - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.7, col, 2)
    x, y, th = world.robot_pose()
    rc = px(x, y)
    cv2.circle(img, rc, max(2, int(sc.robot.radius * scale)), (20, 20, 20), -1)
    cv2.line(img, rc, px(x + 0.35 * math.cos(th), y + 0.35 * math.sin(th)), (0, 120, 255), 2)
    return img


def contact_sheet(world: World, cols: int = 3, tile_w: int = 480) -> np.ndarray:
    tiles = []
    for cam_id in world.camera_ids:
        cam = world.camera(cam_id)
        frame = world.render(cam_id)
        t = world.truth(cam_id)
        if t.bbox is not None:
            x0, y0, x1, y1 = (round(b) for b in t.bbox)
            cv2.rectangle(frame, (x0, y0), (x1, y1), (0, 255, 0), 1)
        tile_h = round(tile_w * cam.height / cam.width)
        tile = cv2.resize(frame, (tile_w, tile_h), interpolation=cv2.INTER_AREA)
        label = f"cam {cam_id}" + (f"  robot {t.visible_fraction:.0%}" if t.bbox else "")
        cv2.rectangle(tile, (0, 0), (tile_w, 26), (0, 0, 0), -1)
        cv2.putText(tile, label, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1)
        tiles.append(tile)
    tile_h = max(t.shape[0] for t in tiles)
    tiles.append(plan_view(world, (tile_w, tile_h)))
    rows = math.ceil(len(tiles) / cols)
    sheet = np.zeros((rows * tile_h, cols * tile_w, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * tile_h:r * tile_h + tile.shape[0], c * tile_w:(c + 1) * tile_w] = tile
    return sheet


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="scenario .json5 path or shipped name")
    ap.add_argument("out", help="output PNG path")
    ap.add_argument("--pose", type=float, nargs=3, metavar=("X", "Y", "THETA_DEG"))
    args = ap.parse_args(argv)
    world = World.from_scenario(load_scenario(args.scenario))
    if args.pose:
        world.place_robot(args.pose[0], args.pose[1], math.radians(args.pose[2]))
    else:
        world.place_robot(*best_pose(world))
    cv2.imwrite(args.out, contact_sheet(world))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
