"""A Zenoh router in a Python process (eclipse-zenoh ships no zenohd binary).

It holds no application logic: it routes, announces itself by liveliness like every other
process, and prints one ``listening on`` line once its endpoints are bound, which
``relay launch`` waits for before starting the processes that connect to it.
"""

from __future__ import annotations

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
        where = ", ".join(self.listen) or "the endpoints of its config file"
        print(f"relay router: listening on {where}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = runtime.ArgumentParser(prog="relay router", description=__doc__)
    runtime.add_network_arguments(parser)
    args = parser.parse_args(argv)
    args.mode = "router"
    if not args.listen and not args.zenoh_config:
        args.listen = [DEFAULT_LISTEN]  # else the file's endpoints (e.g. lan-router.json5)
    runtime.setup_logging(args.log_level)
    try:
        from relay.keys import Keys, check_name

        keys = Keys(args.prefix)
        if args.ident is not None:
            check_name(args.ident, "process id")
        options = runtime.network_options(args)
        listen = tuple(args.listen) or configured_listen(options)
        bus = ZenohBus.open(options, "router")
    except (ValueError, BusError) as exc:
        print(f"relay router: error: {exc}", file=sys.stderr)
        return 2
    return runtime.Runner(Router(listen), bus, keys=keys, ident=args.ident).run()


def configured_listen(options) -> tuple[str, ...]:
    """The listen endpoints a Zenoh config file names."""
    import json

    path = options.resolve_file("router")
    if path is None:
        return ()
    import zenoh

    try:
        endpoints = json.loads(zenoh.Config.from_file(str(path)).get_json("listen/endpoints"))
    except (zenoh.ZError, ValueError) as exc:
        raise BusError(f"bad zenoh configuration in {path}: {exc}") from None
    if isinstance(endpoints, dict):  # per-mode form: {router: [...], peer: [...]}
        endpoints = endpoints.get("router", [])
    return tuple(endpoints)
