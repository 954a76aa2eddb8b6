"""A Zenoh router in a Python process (eclipse-zenoh ships no zenohd binary).

It holds no application logic: it routes, announces itself by liveliness like every other
process, and prints one ``listening on`` line once its endpoints are bound, which
``relay launch`` waits for before starting the processes that connect to it.
"""

from __future__ import annotations

import argparse
import sys

from relay import runtime
from relay.bus import BusError, ZenohBus

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


class Router:
    role = "router"

    def __init__(self, listen: tuple[str, ...]) -> None:
        self.listen = listen

    def setup(self, ctx: runtime.Context) -> None:
        self.ctx = ctx

    def on_start(self) -> None:
        print(f"relay router: listening on {', '.join(self.listen)}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="relay router", description=__doc__)
    runtime.add_network_arguments(parser)
    args = parser.parse_args(argv)
    args.mode = "router"
    args.listen = args.listen or [DEFAULT_LISTEN]
    runtime.setup_logging(args.log_level)
    try:
        from relay.keys import Keys

        keys = Keys(args.prefix)
        bus = ZenohBus.open(runtime.network_options(args), "router")
    except (ValueError, BusError) as exc:
        print(f"relay router: error: {exc}", file=sys.stderr)
        return 2
    return runtime.Runner(Router(tuple(args.listen)), bus, keys=keys, ident=args.ident).run()
