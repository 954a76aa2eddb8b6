"""``relay traverse ROBOT CAM U V``: send a traversal goal to the planner, follow its status.

    relay traverse tb2 4 320 400 [--goal-id ID] [--wait] [--timeout 600] [network flags]

Publishes a :class:`~relay.messages.Goal` on ``robot/<ROBOT>/traverse`` once the planner
(``relay run planner``) is subscribed to it, and prints the planner's first status for it
(its receipt). With ``--wait`` it prints the traversal's statuses (those with its goal id)
until it ends: exit 0 when it succeeded, 1 when it failed or was aborted or ``--timeout``
passed, 2 on bad input or when no planner serves the robot.
"""

from __future__ import annotations

import math
import sys
import threading
import uuid

from relay import messages, runtime
from relay.bus import BusError, ZenohBus
from relay.keys import Keys, KeySpaceError, check_name

END_STATES = ("succeeded", "failed", "aborted")


def main(argv: list[str] | None = None) -> int:
    parser = runtime.ArgumentParser(prog="relay traverse", description=__doc__.split("\n\n")[0])
    parser.add_argument("robot", help="robot id")
    parser.add_argument("cam", help="target camera")
    parser.add_argument("u", type=float, help="target pixel column (px)")
    parser.add_argument("v", type=float, help="target pixel row (px)")
    parser.add_argument("--goal-id", help="traversal id (default: a fresh one)")
    parser.add_argument("--wait", action="store_true", help="follow the status until the end")
    parser.add_argument("--timeout", type=float, default=600.0,
                        help="give up waiting after this long (s, wall clock)")
    parser.add_argument("--planner-timeout", type=float, default=5.0,
                        help="wait this long for a planner to subscribe (s)")
    runtime.add_network_arguments(parser)
    args = parser.parse_args(argv)
    try:
        check_name(args.robot, "robot id")
        check_name(args.cam, "camera id")
        if not (math.isfinite(args.u) and math.isfinite(args.v)):
            raise ValueError("the target pixel must be finite")
        keys = Keys(args.prefix)
        bus = ZenohBus.open(runtime.network_options(args), "traverse")
    except (ValueError, KeySpaceError, BusError) as exc:
        print(f"relay traverse: error: {exc}", file=sys.stderr)
        return 2
    goal_id = args.goal_id or f"{args.robot}-{uuid.uuid4().hex[:8]}"
    done, heard = threading.Event(), threading.Event()
    final: list[messages.Status] = []

    def on_status(_key: str, payload: bytes) -> None:
        try:
            status = messages.decode(payload, messages.Status)
        except messages.DecodeError:
            return
        if status.goal_id != goal_id:
            return  # the controllers' step statuses, other traversals
        heard.set()
        print(f"{status.state:<10} cam {status.cam or '-':<4} step {status.step}/{status.steps}"
              f" handovers {status.handovers}  {status.detail}", flush=True)
        if status.state in END_STATES:
            final.append(status)
            done.set()

    try:
        handle = bus.subscribe(keys.status(args.robot), on_status)
        key = keys.traverse(args.robot)
        if not bus.wait_for_subscribers(key, args.planner_timeout):
            print(f"relay traverse: error: no planner serves robot {args.robot} (nothing "
                  f"subscribes to {key} after {args.planner_timeout:g} s)", file=sys.stderr)
            return 2
        goal = messages.Goal(args.robot, args.cam, args.u, args.v, goal_id)
        print(f"traversal {goal_id}: camera {args.cam} pixel ({args.u:g}, {args.v:g})",
              flush=True)  # before publishing: the statuses print from another thread
        bus.publish(key, messages.encode(goal), latest_only=False)
        if not args.wait:
            if not heard.wait(args.planner_timeout):
                print(f"relay traverse: error: the planner did not answer within "
                      f"{args.planner_timeout:g} s", file=sys.stderr)
                return 1
            return 1 if final and final[0].state != "succeeded" else 0
        if not done.wait(args.timeout):
            print(f"relay traverse: no outcome after {args.timeout:g} s", file=sys.stderr)
            return 1
        handle.undeclare()
        return 0 if final[0].state == "succeeded" else 1
    except KeyboardInterrupt:
        return 130
    finally:
        bus.close()
