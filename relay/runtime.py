"""The one runner every operator and edge process uses.

An operator is a small object with a ``role`` and a ``setup(ctx)`` method that registers what
it consumes and serves::

    class Echo:
        role = "echo"
        def setup(self, ctx):
            ctx.subscribe(ctx.keys.detection(), Detection, self.on_detection)
        def on_detection(self, key, det):
            return [(ctx.keys.status("r1"), Status(...))]   # (key, message) pairs to publish

Handlers receive decoded messages and return ``None``, one ``(key, message)`` pair, or a list
of them. The runner owns everything else: the Zenoh session, a liveliness token
``<prefix>/alive/<role>/<id>``, delivery semantics, counters, signals and shutdown.

Delivery. All handlers run on one dispatcher thread, so operators need no locks.
* latest-only inputs (frames by default) keep one slot per concrete key: a frame that arrives
  before the previous one of the same camera was handled replaces it (counted as stale), so a
  slow consumer always works on the newest frame of every camera;
* reliable inputs (everything else) are queued and handled in arrival order, before frames.

Bad input is counted per key (decode errors, handler exceptions) and logged with rate limits;
the operator keeps serving.
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
import traceback
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from relay import config as relay_config
from relay import messages
from relay.bus import Bus, BusError, Handle, QueryRequest, ZenohBus, ZenohOptions, undeclare_all
from relay.keys import DEFAULT_PREFIX, Keys, check_name, touches_sim

Publication = tuple[str, Any]
log = logging.getLogger("relay.runtime")


@dataclass
class Subscription:
    key_expr: str
    message_type: type | None  # None = raw bytes
    handler: Callable[[str, Any], Any]
    latest_only: bool


@dataclass
class Timer:
    period_s: float
    handler: Callable[[], Any]
    next_due: float = 0.0


@dataclass
class Served:
    key_expr: str
    handler: Callable[[str, str], Any]  # (key, parameters) -> publications to reply with


@dataclass
class KeyStats:
    received: int = 0
    handled: int = 0
    stale_dropped: int = 0
    decode_errors: int = 0
    handler_errors: int = 0
    published: int = 0
    last_error: str = ""


class Stats:
    """Counters per concrete key, safe to update from transport threads."""

    def __init__(self) -> None:
        self._lock = threading.Condition()
        self.keys: dict[str, KeyStats] = collections.defaultdict(KeyStats)

    def bump(self, key: str, counter: str, error: str = "") -> int:
        with self._lock:
            entry = self.keys[key]
            value = getattr(entry, counter) + 1
            setattr(entry, counter, value)
            if error:
                entry.last_error = error
            self._lock.notify_all()
            return value

    def wait_for(self, predicate: Callable[[Stats], bool], timeout_s: float) -> bool:
        """Block until ``predicate(self)`` holds (re-checked on every count) or time runs out."""
        with self._lock:
            return self._lock.wait_for(lambda: predicate(self), timeout_s)

    def get(self, key: str) -> KeyStats:
        with self._lock:  # re-entrant: also called from predicates inside wait_for
            return KeyStats(**vars(self.keys[key])) if key in self.keys else KeyStats()

    def total(self, counter: str) -> int:
        with self._lock:
            return sum(getattr(s, counter) for s in self.keys.values())

    def as_dict(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {k: dict(vars(v)) for k, v in sorted(self.keys.items())}


def _should_log(count: int) -> bool:
    return count <= 3 or count % 100 == 0


@dataclass
class Context:
    """What an operator sees of the runtime; also usable without a network (tests)."""

    keys: Keys
    role: str
    ident: str
    bus: Bus | None = None
    stats: Stats = field(default_factory=Stats)
    subscriptions: list[Subscription] = field(default_factory=list)
    timers: list[Timer] = field(default_factory=list)
    served: list[Served] = field(default_factory=list)
    stop_code: int | None = None
    wake: Callable[[], None] = lambda: None
    #: Frames are published latest-only (dropped under congestion). A source that paces
    #: itself by the pipeline (the simulator's fast clock) sets this so none is ever lost.
    reliable_frames: bool = False
    #: Operators (code under operators/) must never see the simulator's ground truth.
    forbid_sim: bool = False

    def __post_init__(self) -> None:
        self.log = logging.getLogger(f"relay.{self.role}")

    # --- registration (call from setup) --------------------------------------------------
    def subscribe(self, key_expr: str, message_type: type | None,
                  handler: Callable[[str, Any], Any], *, latest_only: bool | None = None) -> None:
        if latest_only is None:
            latest_only = message_type is messages.Frame
        if self.forbid_sim and touches_sim(key_expr, self.keys.prefix):
            raise ValueError(f"{self.role} may not subscribe to {key_expr}: it can receive "
                             "the simulator's ground truth, which operators must never read")
        self.subscriptions.append(Subscription(key_expr, message_type, handler, latest_only))

    def every(self, period_s: float, handler: Callable[[], Any]) -> None:
        if period_s <= 0:
            raise ValueError("timer period must be > 0 s")
        self.timers.append(Timer(period_s, handler))

    def serve(self, key_expr: str, handler: Callable[[str, str], Any]) -> None:
        self.served.append(Served(key_expr, handler))

    # --- services ------------------------------------------------------------------------
    def stop(self, code: int = 0) -> None:
        """Ask the runner to shut down and exit with ``code``."""
        if self.stop_code is None:
            self.stop_code = code
        self.wake()

    def query(self, selector: str, message_type: type | None = None,
              timeout_s: float = 2.0) -> list[Publication]:
        """Ask queryables; replies that fail to decode are counted and skipped."""
        if self.bus is None:
            raise RuntimeError("query needs a bus")
        if self.forbid_sim and touches_sim(selector.partition("?")[0], self.keys.prefix):
            raise ValueError(f"{self.role} may not query {selector}: operators must never "
                             "read the simulator's ground truth")
        out = []
        for key, payload in self.bus.query(selector, timeout_s):
            if message_type is None:
                out.append((key, payload))
                continue
            try:
                out.append((key, messages.decode(payload, message_type)))
            except messages.DecodeError as exc:
                self._count_error(key, "decode_errors", f"reply: {exc}")
        return out

    def has_subscribers(self, key: str) -> bool:
        return self.bus is not None and self.bus.has_subscribers(key)

    def wait_for_subscribers(self, key: str, timeout_s: float) -> bool:
        return self.bus is not None and self.bus.wait_for_subscribers(key, timeout_s)

    # --- dispatch (used by the runner and by OperatorHarness) ----------------------------
    def deliver(self, sub: Subscription, key: str, payload: bytes) -> list[Publication]:
        if sub.message_type is None:
            msg: Any = payload
        else:
            try:
                msg = messages.decode(payload, sub.message_type)
            except messages.DecodeError as exc:
                self._count_error(key, "decode_errors", str(exc))
                return []
        return self._call(key, sub.handler, key, msg)

    def fire(self, timer: Timer) -> list[Publication]:
        return self._call(f"timer:{timer.handler.__name__}", timer.handler)

    def answer(self, served: Served, key: str, parameters: str) -> list[Publication]:
        return self._call(f"query:{served.key_expr}", served.handler, key, parameters)

    def _call(self, counter_key: str, fn: Callable[..., Any], *args: Any) -> list[Publication]:
        try:
            out = normalise(fn(*args))
        except Exception as exc:
            self._count_error(counter_key, "handler_errors",
                              f"{type(exc).__name__}: {exc}", with_trace=True)
            return []
        self.stats.bump(counter_key, "handled")
        return out

    def _count_error(self, key: str, counter: str, text: str, with_trace: bool = False) -> None:
        count = self.stats.bump(key, counter, text)
        if _should_log(count):
            self.log.warning("%s on %s (#%d): %s", counter.replace("_", " ")[:-1], key, count,
                             text)
            if with_trace and count == 1:
                self.log.debug("%s", traceback.format_exc())


def normalise(result: Any) -> list[Publication]:
    """Accept None, one (key, message) pair, or an iterable of pairs."""
    if result is None:
        return []
    if isinstance(result, tuple) and len(result) == 2 and isinstance(result[0], str):
        return [result]
    if isinstance(result, Iterable):
        out = list(result)
        for item in out:
            if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)):
                raise TypeError(f"handlers must return (key, message) pairs, got {item!r}")
        return out
    raise TypeError(f"handlers must return (key, message) pairs, got {result!r}")


class Runner:
    """Runs one operator on a bus until a signal, ``ctx.stop()`` or :meth:`request_stop`."""

    def __init__(self, operator: Any, bus: Bus, *, keys: Keys | None = None,
                 ident: str | None = None, install_signals: bool = True) -> None:
        self.operator = operator
        self.bus = bus
        role = getattr(operator, "role", type(operator).__name__.lower())
        self.ctx = Context(keys=keys or Keys(), role=check_name(role, "role"),
                           ident=check_name(ident or default_ident(), "process id"), bus=bus,
                           forbid_sim=is_operator(operator))
        self.ctx.wake = self._wake
        self.install_signals = install_signals
        self._cond = threading.Condition()
        self._reliable: collections.deque[tuple[Subscription, str, bytes]] = collections.deque()
        self._latest: dict[tuple[int, str], tuple[Subscription, bytes]] = {}
        self._queries: collections.deque[tuple[Served, QueryRequest]] = collections.deque()
        self._handles: list[Handle] = []
        self.started = threading.Event()

    @property
    def stats(self) -> Stats:
        return self.ctx.stats

    def request_stop(self, code: int = 0) -> None:
        self.ctx.stop(code)

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    # --- transport callbacks (Zenoh threads): enqueue only ---------------------------------
    def _on_sample(self, index: int, sub: Subscription, key: str, payload: bytes) -> None:
        self.ctx.stats.bump(key, "received")
        with self._cond:
            if sub.latest_only:
                slot = (index, key)
                if slot in self._latest:
                    self.ctx.stats.bump(key, "stale_dropped")
                    del self._latest[slot]  # re-insert so the round-robin order stays fair
                self._latest[slot] = (sub, payload)
            else:
                self._reliable.append((sub, key, payload))
            self._cond.notify()

    def _on_query(self, served: Served, request: QueryRequest) -> None:
        with self._cond:
            self._queries.append((served, request))
            self._cond.notify()

    # --- main loop -----------------------------------------------------------------------
    def run(self) -> int:
        ctx = self.ctx
        previous = self._install_signals() if self.install_signals else {}
        try:
            self._handles.append(self.bus.token(ctx.keys.alive(ctx.role, ctx.ident)))
            self.operator.setup(ctx)
            for index, sub in enumerate(ctx.subscriptions):
                self._handles.append(self.bus.subscribe(
                    sub.key_expr, lambda k, p, i=index, s=sub: self._on_sample(i, s, k, p)))
            for served in ctx.served:
                self._handles.append(self.bus.serve(
                    served.key_expr, lambda r, s=served: self._on_query(s, r)))
            on_start = getattr(self.operator, "on_start", None)
            if on_start:
                self._publish(ctx._call("on_start", on_start))
            # Served once on_start has run: an answer on the stats key means the operator is
            # ready (subscribed, and done with what it prepares at start).
            self._handles.append(self.bus.serve(ctx.keys.stats(ctx.role, ctx.ident),
                                                self._answer_stats))
            now = time.monotonic()
            for timer in ctx.timers:
                timer.next_due = now + timer.period_s
            log.info("%s/%s running", ctx.role, ctx.ident)
            self.started.set()
            self._loop()
            on_stop = getattr(self.operator, "on_stop", None)
            if on_stop:
                self._publish(ctx._call("on_stop", on_stop))
        finally:
            undeclare_all(list(reversed(self._handles)))
            self._handles.clear()
            self.bus.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            self.started.set()
        code = ctx.stop_code or 0
        log.info("%s/%s stopped (exit %d)", ctx.role, ctx.ident, code)
        return code

    def _loop(self) -> None:
        ctx = self.ctx
        timer_turn = False  # alternate with input so neither can starve the other
        while ctx.stop_code is None:
            with self._cond:
                now = time.monotonic()
                timer = min(ctx.timers, key=lambda t: t.next_due, default=None)
                timer_due = timer is not None and timer.next_due <= now
                has_input = bool(self._queries or self._reliable or self._latest)
                if timer is not None and timer_due and (timer_turn or not has_input):
                    # Skip missed periods instead of bursting to catch up.
                    timer.next_due = max(timer.next_due + timer.period_s, now)
                    work = functools.partial(ctx.fire, timer)
                    timer_turn = False
                elif has_input:
                    work = self._next_input()
                    timer_turn = True
                else:
                    wait = None if timer is None else max(0.0, timer.next_due - now)
                    self._cond.wait(timeout=wait)
                    continue
            self._publish(work())

    def _next_input(self) -> Callable[[], list[Publication]]:
        """The next queued input as a thunk (call with the condition held)."""
        ctx = self.ctx
        if self._queries:
            served, request = self._queries.popleft()
            return lambda: self._serve(served, request)
        if self._reliable:
            sub, key, payload = self._reliable.popleft()
            return lambda: ctx.deliver(sub, key, payload)
        slot = next(iter(self._latest))
        sub, payload = self._latest.pop(slot)
        return lambda: ctx.deliver(sub, slot[1], payload)

    def _serve(self, served: Served, request: QueryRequest) -> list[Publication]:
        try:
            for key, msg in self.ctx.answer(served, request.key, request.parameters):
                try:
                    request.reply(key, _payload(msg))
                except Exception as exc:  # a bad reply must not take the process down
                    self.ctx._count_error(f"query:{served.key_expr}", "handler_errors",
                                          f"reply on {key} failed: {exc}")
        finally:
            request.done()
        return []

    def _answer_stats(self, request: QueryRequest) -> None:
        body = {"role": self.ctx.role, "id": self.ctx.ident, "pid": os.getpid(),
                "keys": self.ctx.stats.as_dict()}
        try:
            request.reply(self.ctx.keys.stats(self.ctx.role, self.ctx.ident),
                          json.dumps(body).encode())
        finally:
            request.done()

    def _publish(self, publications: list[Publication]) -> None:
        for key, msg in publications:
            try:
                payload = _payload(msg)
                frame = isinstance(msg, messages.Frame)
                self.bus.publish(key, payload, latest_only=frame and not self.ctx.reliable_frames,
                                 bulk=frame)
            except Exception as exc:  # a bad key or a closed session must not kill the loop
                self.ctx._count_error(key, "handler_errors", f"publish failed: {exc}")
                continue
            self.ctx.stats.bump(key, "published")

    def _install_signals(self) -> dict[int, Any]:
        if threading.current_thread() is not threading.main_thread():
            return {}
        previous = {}

        def on_signal(signum: int, _frame: Any) -> None:
            if self.ctx.stop_code is not None:
                # A second signal while a handler is stuck (e.g. a camera reconnecting).
                print(f"{self.ctx.role}: stopping now", file=sys.stderr, flush=True)
                os._exit(128 + signum)
            self.request_stop(0)

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.getsignal(sig)
            signal.signal(sig, on_signal)
        return previous


def is_operator(obj: Any) -> bool:
    """True for instances of classes defined under the ``operators`` package."""
    return type(obj).__module__.split(".")[0] == "operators"


def _payload(msg: Any) -> bytes:
    if isinstance(msg, bytes | bytearray):
        return bytes(msg)
    if isinstance(msg, str):
        return msg.encode()
    return messages.encode(msg)


def default_ident() -> str:
    host = socket.gethostname().split(".")[0] or "host"
    return f"{host}-{os.getpid()}"


# ---------------------------------------------------------------------------------------------
# Command-line entry shared by every operator and edge process.


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (and a pointer to --help) instead of the usage block."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def add_network_arguments(parser: argparse.ArgumentParser) -> None:
    net = parser.add_argument_group("network")
    net.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                     help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    net.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                     help="Zenoh endpoint to listen on (repeatable)")
    net.add_argument("--mode", "-m", choices=("peer", "client", "router"),
                     help="Zenoh mode (default: from the config file, else client)")
    net.add_argument("--zenoh-config", metavar="FILE",
                     help="Zenoh json5 config (default: zenoh-config/<role>.json5, "
                          "else zenoh-config/<mode>.json5)")
    net.add_argument("--prefix", default=os.environ.get("RELAY_PREFIX", DEFAULT_PREFIX),
                     help="key prefix of this site (default: relay, or $RELAY_PREFIX)")
    net.add_argument("--id", dest="ident", help="process id in liveliness (default: host-pid)")
    net.add_argument("--log-level", default=os.environ.get("RELAY_LOG", "info"),
                     choices=("debug", "info", "warning", "error"))


def network_options(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(config=args.zenoh_config, mode=args.mode,
                        connect=tuple(args.connect), listen=tuple(args.listen))


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname).1s %(name)s: %(message)s")


def main(factory: Callable[[Any], Any], argv: list[str] | None, *, role: str,
         settings: type | None = None, description: str = "") -> int:
    """Parse the standard flags (+ a settings dataclass), build the operator, run it."""
    parser = ArgumentParser(prog=f"relay run {role}", description=description)
    if settings is not None:
        relay_config.add_arguments(parser, settings)
    add_network_arguments(parser)
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        cfg = relay_config.load(settings, args) if settings is not None else None
        operator = factory(cfg)
        keys = Keys(args.prefix)
        if args.ident is not None:
            check_name(args.ident, "process id")
        bus = ZenohBus.open(network_options(args), role)
        runner = Runner(operator, bus, keys=keys, ident=args.ident)
    except (ValueError, OSError, BusError) as exc:  # ConfigError and KeySpaceError included
        print(f"relay run {role}: error: {exc}", file=sys.stderr)
        return 2
    try:
        return runner.run()
    except ValueError as exc:  # an operator refusing its own setup (bad key, bad settings)
        print(f"relay run {role}: error: {exc}", file=sys.stderr)
        return 2
