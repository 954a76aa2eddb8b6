"""The ``relay`` command.

    relay router [--listen EP]            a Zenoh router (Python; no zenohd needed)
    relay run NAME [options]              one operator or edge process (``relay run --list``)
    relay launch FILE [--only LABEL]      a dataflow of processes, supervised
    relay status                          processes alive on the network, with counters
    relay graph [--edge A B]              the learned handover graph, as JSON
    relay demo [--smoke]                  the simulated building end to end (or the smoke dataflow)
    relay install STEP ...                learn per-camera detectors (``relay install -h``)
    relay traverse ROBOT CAM U V [--wait] send a traversal goal to the planner, follow it
    relay experiment [--scenario S]       the paper's experiment on the learned system

Every failure a user can cause (bad flag, unreachable router, unknown name, bad file) ends in
one line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from relay import __version__

DATAFLOWS = Path(__file__).parent / "dataflows"


def _network_parser() -> argparse.ArgumentParser:
    from relay import runtime
    from relay.runtime import ArgumentParser

    parent = ArgumentParser(add_help=False)
    runtime.add_network_arguments(parent)
    return parent


def _open_bus(args: argparse.Namespace, role: str):
    from relay import runtime
    from relay.bus import ZenohBus

    return ZenohBus.open(runtime.network_options(args), role)


def cmd_status(args: argparse.Namespace) -> int:
    from relay.keys import Keys

    keys = Keys(args.prefix)
    bus = _open_bus(args, "status")
    try:
        alive = bus.alive(keys.alive_all(), timeout_s=args.timeout)
        stats = {}
        for _key, payload in bus.query(keys.stats("*", "*"), timeout_s=args.timeout):
            try:
                body = json.loads(payload)
                stats[(body["role"], body["id"])] = body
            except (ValueError, KeyError, TypeError):
                continue
    finally:
        bus.close()
    rows = []
    for key in alive:
        try:
            parsed = keys.parse(key)
        except ValueError:  # a token of some other software under our prefix
            continue
        body = stats.get((parsed.role, parsed.ident), {})
        counters = body.get("keys", {})
        total = {name: sum(c.get(name, 0) for c in counters.values())
                 for name in ("received", "published", "stale_dropped", "decode_errors",
                              "handler_errors")}
        rows.append({"role": parsed.role, "id": parsed.ident, "pid": body.get("pid"), **total})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("no Robot-Relay process is alive on this network")
        return 0
    cols = ("role", "id", "pid", "received", "published", "stale_dropped", "decode_errors",
            "handler_errors")
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[c]).ljust(w) for c, w in zip(cols, widths, strict=True)))
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    from relay.keys import Keys
    from relay.messages import CameraGraph, DecodeError, HandoverEdge

    if args.edge and args.export:
        print("relay graph: error: --export writes the whole graph; drop --edge",
              file=sys.stderr)
        return 2
    if args.export and args.export[0] not in ("graphml", "json"):
        print(f"relay graph: error: --export format must be graphml or json, got "
              f"{args.export[0]!r}", file=sys.stderr)
        return 2
    keys = Keys(args.prefix)
    selector = keys.graph_edge(*args.edge) if args.edge else keys.graph()
    bus = _open_bus(args, "graph")
    try:
        replies = bus.query(selector, timeout_s=args.timeout)
    finally:
        bus.close()
    if not replies:
        print(f"relay graph: error: no graph service answered on {selector}", file=sys.stderr)
        return 1
    _key, payload = replies[0]
    try:
        if args.edge:
            body = json.loads(payload)
            HandoverEdge(**{k: tuple(v) if isinstance(v, list) else v for k, v in body.items()})
            print(json.dumps(body, indent=2, sort_keys=True))
        else:
            graph = CameraGraph.from_json(payload)
            if not args.export:
                print(graph.to_json())
    except (DecodeError, ValueError, TypeError) as exc:
        print(f"relay graph: error: the graph service sent an invalid graph: {exc}",
              file=sys.stderr)
        return 1
    if args.export:
        return _export_graph(graph, *args.export)
    return 0


def _export_graph(graph, fmt: str, path: str) -> int:
    from relay.atomic import write_atomic
    from relay.camgraph import export_bytes

    try:
        write_atomic(path, export_bytes(graph, fmt))
    except (OSError, ValueError) as exc:
        print(f"relay graph: error: cannot write {path}: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {fmt} graph ({len(graph.nodes)} cameras, {len(graph.edges)} edges) to {path}")
    return 0


def cmd_run(args: argparse.Namespace, rest: list[str]) -> int:
    from relay.registry import PROCESSES, UnknownProcess, resolve

    if args.list or not args.name:
        for name in sorted(PROCESSES):
            print(name)
        return 0 if args.list else 2
    try:
        entry = resolve(args.name)
    except UnknownProcess as exc:
        print(f"relay run: error: {exc}", file=sys.stderr)
        return 2
    return entry(rest)


def cmd_launch(args: argparse.Namespace) -> int:
    from relay import launch

    return launch.main_launch(args.file, only=args.only, prefix=args.prefix,
                              connect=tuple(args.connect), log_level=args.log_level)


#: The main job's experiment: the default building, one destination cycle, an install
#: short enough for a fresh machine (see README, "The paper's experiment"). Training is
#: bounded by steps, not by CPU seconds, so the detectors do not depend on the machine's
#: load; the seconds are a backstop far out of reach (a step costs more CPU time on a busy
#: machine: at 120 s, the orientation training of an install run beside other work
#: stopped at step 1001 of 1200, and a different detector came out).
DEMO_EXPERIMENT = ("--scenario", "default", "--cycles", "1", "--walk-frames", "150",
                   "--train", "max_steps=300", "--train", "orientation_steps=1000",
                   "--train", "refiner_steps=700",
                   "--train", "max_seconds=600")


def _recording(text: str) -> Path | None:
    """``--record``: :func:`relay.viz.recording_arg`, imported only when it is used."""
    from relay.viz import recording_arg

    return recording_arg(text)


def cmd_demo(args: argparse.Namespace) -> int:
    if not args.smoke:
        from relay.experiment_run import main as experiment_main

        print("relay demo: the simulated building: install every camera (cached in "
              f"{args.dir}), learn the handover graph, one destination cycle", flush=True)
        extra = ["--record", str(args.record)] if args.record else []
        return experiment_main([*DEMO_EXPERIMENT, "--dir", args.dir, *extra,
                                "--csv", str(Path(args.dir) / "demo.csv"),
                                "--json", str(Path(args.dir) / "demo.json")])
    from relay import launch
    from relay.bus import free_loopback_endpoint

    listen = args.listen or free_loopback_endpoint()
    print("relay demo: smoke dataflow (synthetic camera -> blob detector -> sink) through a "
          f"router on {listen}")
    flow_file = DATAFLOWS / "smoke.json5"
    text = flow_file.read_text().replace("tcp/127.0.0.1:7447", listen)
    flow = launch.parse_dataflow(text, str(flow_file))
    record = args.record.resolve() if args.record else None
    if record is not None:
        from relay import viz

        viz_process = launch.ProcessSpec(**viz.demo_process(record))
        flow = dataclasses.replace(flow, processes=(*flow.processes, viz_process))
    code = launch.run_until_signalled(
        launch.Launcher(flow, prefix=args.prefix, log_level=args.log_level))
    print("relay demo: " + ("finished" if code == 0 else f"failed (exit {code})"))
    if record is not None and record.is_file():
        print("relay demo: " + viz.open_instructions(record))
    return code


def build_parser() -> argparse.ArgumentParser:
    from relay.runtime import ArgumentParser

    parser = ArgumentParser(prog="relay", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"robot-relay {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    net = _network_parser()

    sub.add_parser("router", help="run a Zenoh router", add_help=False)
    run = sub.add_parser("run", help="run one operator or edge process", add_help=False)
    run.add_argument("name", nargs="?", help="process name (see --list)")
    run.add_argument("--list", action="store_true", help="list the known names")

    launch = sub.add_parser("launch", help="start a dataflow file's processes")
    launch.add_argument("file", help="dataflow json5 file")
    launch.add_argument("--only", metavar="LABEL", help="start only processes with this host")
    launch.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                        help="router endpoint(s) for the processes (default: from the file)")
    launch.add_argument("--prefix", default=os.environ.get("RELAY_PREFIX", "relay"))
    launch.add_argument("--log-level", default="info",
                        choices=("debug", "info", "warning", "error"))

    status = sub.add_parser("status", parents=[net], help="list live processes")
    status.add_argument("--timeout", type=float, default=1.0, help="query timeout (s)")
    status.add_argument("--json", action="store_true", help="print JSON")

    graph = sub.add_parser("graph", parents=[net], help="print the handover graph")
    graph.add_argument("--edge", nargs=2, metavar=("SRC", "DST"), help="one edge only")
    graph.add_argument("--export", nargs=2, metavar=("graphml|json", "FILE"),
                       help="write the whole graph to FILE instead of printing it")
    graph.add_argument("--timeout", type=float, default=2.0, help="query timeout (s)")

    sub.add_parser("install", help="learn per-camera detectors (see relay install -h)",
                   add_help=False)
    sub.add_parser("traverse", help="send a traversal goal to the planner (see relay "
                                    "traverse -h)", add_help=False)
    sub.add_parser("experiment", help="install, learn the graph, run the paper's experiment "
                                      "(see relay experiment -h)", add_help=False)
    demo = sub.add_parser("demo", help="the simulated building end to end: install, learn "
                                       "the graph, one destination cycle, a Rerun recording")
    demo.add_argument("--smoke", action="store_true",
                      help="instead: the smoke dataflow (synthetic camera -> blob detector -> "
                           "sink), in seconds")
    demo.add_argument("--dir", default="experiment/default",
                      help="install and graph cache of the full demo (default: %(default)s)")
    demo.add_argument("--listen", help="smoke: router endpoint (default: a free loopback port)")
    demo.add_argument("--record", default="relay-demo.rrd", metavar="FILE.rrd",
                      type=_recording,
                      help="Rerun recording of the whole dataflow ('' for none; "
                           "default: relay-demo.rrd)")
    demo.add_argument("--prefix", default=os.environ.get("RELAY_PREFIX", "relay"))
    demo.add_argument("--log-level", default="warning",
                      choices=("debug", "info", "warning", "error"))
    return parser


def main(argv: list[str] | None = None) -> int:
    from relay.bus import BusError
    from relay.config import ConfigError

    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "install":  # installer tooling, with its own parser
        from relay.install import main as install_main

        return install_main(argv[1:])
    if argv and argv[0] == "traverse":  # with its own parser and network flags
        from relay.traverse import main as traverse_main

        return traverse_main(argv[1:])
    if argv and argv[0] == "experiment":  # with its own parser
        from relay.experiment_run import main as experiment_main

        return experiment_main(argv[1:])
    parser = build_parser()
    # `router` and `run` hand their remaining flags to the process's own parser (its --help).
    if argv and argv[0] in ("router", "run"):
        head, rest = argv[0], argv[1:]
        if head == "router":
            from relay.router import main as router_main

            return router_main(rest)
        if rest and not rest[0].startswith("-"):
            return cmd_run(argparse.Namespace(name=rest[0], list=False), rest[1:])
        if "--list" in rest:
            return cmd_run(argparse.Namespace(name=None, list=True), [])
        print("usage: relay run NAME [options]   (relay run --list shows the names; "
              "relay run NAME --help its options)", file=sys.stderr)
        return 2 if "-h" not in rest and "--help" not in rest else 0
    args = parser.parse_args(argv)
    handlers = {"status": cmd_status, "graph": cmd_graph, "launch": cmd_launch,
                "demo": cmd_demo}
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return handlers[args.command](args)
    except (BusError, ConfigError, ValueError) as exc:  # ValueError: bad names and keys
        print(f"relay {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
